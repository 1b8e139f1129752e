"""Generic building blocks: MLPs, a 1-D convolution, and per-type parameter sets.

Shape letters: N rows (nodes or slots), T time steps, C channels, G parameter groups.
"""

from __future__ import annotations

from collections.abc import Sequence

import chex
import flax.linen as nn
import jax.numpy as jnp


class MLP(nn.Module):
    """Dense layers with ReLU between them (none after the last).

    Attributes:
      features: output width of every layer, e.g. ``(H, H)``.
    """

    features: Sequence[int]

    @nn.compact
    def __call__(self, x: chex.Array) -> chex.Array:
        for i, width in enumerate(self.features):
            x = nn.Dense(width, name=f"dense_{i}")(x)
            if i < len(self.features) - 1:
                x = nn.relu(x)
        return x


class Conv1D(nn.Module):
    """'SAME'-padded 1-D convolution over the second-to-last axis, as im2col + one matmul.

    Written as a Dense over stacked shifted copies so that stacking parameter sets with
    ``per_type`` turns into one batched matmul rather than a grouped convolution.

    Attributes:
      features: output channels.
      kernel_size: odd window length.
      stride: output step; the output has ``ceil(T / stride)`` steps.
      use_bias: add a bias.
    """

    features: int
    kernel_size: int = 3
    stride: int = 1
    use_bias: bool = True

    @nn.compact
    def __call__(self, x: chex.Array) -> chex.Array:
        """x: [..., T, C] -> [..., ceil(T / stride), features]."""
        if self.kernel_size % 2 != 1:
            raise ValueError(f"Conv1D.kernel_size must be odd, got {self.kernel_size}")
        steps = x.shape[-2]
        half = self.kernel_size // 2
        padded = jnp.pad(x, [(0, 0)] * (x.ndim - 2) + [(half, half), (0, 0)])
        cols = jnp.concatenate(
            [padded[..., i : i + steps, :] for i in range(self.kernel_size)], axis=-1
        )
        return nn.Dense(self.features, use_bias=self.use_bias, name="kernel")(
            cols[..., :: self.stride, :]
        )


def per_type(module_cls: type[nn.Module], num_types: int) -> type[nn.Module]:
    """Wraps ``module_cls`` so that it holds ``num_types`` independent parameter sets.

    The wrapped module takes the same arguments (broadcast to every set) and returns the
    outputs of all sets stacked on a new leading axis G; pick each row's set with
    ``select_by_type``. Computing every set and selecting keeps shapes static; it costs G
    times the per-row FLOPs, so use it for per-node work (encoders, heads), not per edge.
    """
    return nn.vmap(
        module_cls,
        variable_axes={"params": 0},
        split_rngs={"params": True},
        in_axes=None,
        out_axes=0,
        axis_size=num_types,
    )


def select_by_type(stacked: chex.Array, types: chex.Array) -> chex.Array:
    """Row n of the output is ``stacked[types[n], n]``.

    Args:
      stacked: [G, N, ...] outputs of every parameter set.
      types: int [N] set index of each row, in [0, G).

    Returns:
      [N, ...]. Rows of unselected sets get exactly zero gradient.
    """
    chex.assert_shape(types, stacked.shape[1:2])
    return stacked[types, jnp.arange(stacked.shape[1])]
