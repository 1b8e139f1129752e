"""Generic building blocks: MLPs and per-type parameter sets.

Shape letters: N rows (nodes or slots), G parameter sets.
"""

from __future__ import annotations

from collections.abc import Sequence

import chex
import flax.linen as nn
import jax.numpy as jnp


class Dense(nn.Dense):
    """``nn.Dense`` over the last axis, computed as one 2-D matmul: leading axes are merged
    into rows first (a free reshape). Same parameters as ``nn.Dense``.

    XLA's CPU backend turns the weight gradient of a dot over several leading axes into a
    physical transpose of the input (several contracting dimensions); on edge tensors
    [N_dst, K, W] those transposes cost more than the matmuls themselves
    (``benchmarks/NOTES.md``). With one row axis the gradient is a plain matmul.
    """

    def __call__(self, inputs: chex.Array) -> chex.Array:
        lead = inputs.shape[:-1]
        out = super().__call__(inputs.reshape(-1, inputs.shape[-1]))
        return out.reshape(*lead, self.features)


class MLP(nn.Module):
    """Dense layers with ReLU between them (none after the last).

    Attributes:
      features: output width of every layer, e.g. ``(H, H)``.
    """

    features: Sequence[int]

    @nn.compact
    def __call__(self, x: chex.Array) -> chex.Array:
        for i, width in enumerate(self.features):
            x = Dense(width, name=f"dense_{i}")(x)
            if i < len(self.features) - 1:
                x = nn.relu(x)
        return x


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
