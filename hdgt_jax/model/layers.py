"""Generic building blocks: MLPs and per-type parameter sets.

Shape letters: N rows (nodes or slots), G parameter sets.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

MATMUL_DTYPES = ("float32", "bfloat16")


@jax.custom_vjp
def bf16_matmul(x: chex.Array, kernel: chex.Array) -> chex.Array:
    """``x @ kernel`` ([M, C] x [C, F]) on bfloat16 operands with float32 accumulation and a
    float32 result; the backward pass is bfloat16 too (cotangents rounded to bfloat16, float32
    accumulation), as in the usual mixed-precision recipe.

    Each product is written in the form that XLA's CPU backend hands to its bfloat16 (AMX)
    kernels; the weight gradient as a plain ``dot_general`` over rows would go to a generic
    kernel several times slower (``benchmarks/NOTES.md``).
    """
    return _bf16_forward(x, kernel)[0]


def _bf16_forward(x, kernel):
    xb, kb = x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16)
    return jnp.dot(xb, kb, preferred_element_type=jnp.float32), (xb, kb)


def _bf16_backward(residuals, grad):
    xb, kb = residuals
    gb = grad.astype(jnp.bfloat16)
    dx = jax.lax.dot_general(gb, kb, (((1,), (1,)), ((), ())), preferred_element_type=jnp.float32)
    dk = jnp.einsum("bmc,bmf->cf", xb[None], gb[None], preferred_element_type=jnp.float32)
    return dx, dk


bf16_matmul.defvjp(_bf16_forward, _bf16_backward)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def bf16_split_matmul(
    x: chex.Array, kernel: chex.Array, widths: tuple[int, ...]
) -> tuple[chex.Array, ...]:
    """``bf16_matmul(x, kernel)`` split into column blocks of ``widths``, one matmul per
    block (no slice of a wide result). The backward pass keeps one bfloat16 copy of ``x``
    and runs one matmul for the input gradient and one for the kernel's, on the blocks'
    cotangents concatenated in bfloat16 (a differentiated loop of ``bf16_matmul`` calls
    would keep one copy of ``x`` per block, which a scanned layer stacks)."""
    return _bf16_split_forward(x, kernel, widths)[0]


def _bf16_split_forward(x, kernel, widths):
    xb, kb = x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16)
    bounds = _block_bounds(widths)
    outs = tuple(jnp.dot(xb, kb[:, a:b], preferred_element_type=jnp.float32) for a, b in bounds)
    return outs, (xb, kb)


def _bf16_split_backward(widths, residuals, grads):
    del widths
    return _bf16_backward(residuals, jnp.concatenate([g.astype(jnp.bfloat16) for g in grads], -1))


bf16_split_matmul.defvjp(_bf16_split_forward, _bf16_split_backward)


def _block_bounds(widths: Sequence[int]) -> list[tuple[int, int]]:
    """[start, stop) of consecutive blocks of ``widths``."""
    ends = [int(e) for e in np.cumsum(widths)]
    return list(zip([0, *ends[:-1]], ends, strict=True))


class Dense(nn.Dense):
    """``nn.Dense`` over the last axis, computed as one 2-D matmul: leading axes are merged
    into rows first (a free reshape). Same parameters (and initialisation) as ``nn.Dense``.

    XLA's CPU backend turns the weight gradient of a dot over several leading axes into a
    physical transpose of the input (several contracting dimensions); on edge tensors
    [N_dst, K, W] those transposes cost more than the matmuls themselves
    (``benchmarks/NOTES.md``). With one row axis the gradient is a plain matmul.

    Attributes:
      matmul_dtype: "float32", or "bfloat16" for ``bf16_matmul`` (float32 parameters, result
        and bias; only the product's operands are rounded). Use it for inputs of unit scale
        (normalised features), not for raw coordinates.
    """

    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, inputs: chex.Array) -> chex.Array:
        lead = inputs.shape[:-1]
        x = inputs.reshape(-1, inputs.shape[-1])
        if self.matmul_dtype == "float32":
            out = super().__call__(x)
        elif self.matmul_dtype == "bfloat16":
            kernel = self.param(
                "kernel", self.kernel_init, (x.shape[-1], self.features), self.param_dtype
            )
            out = bf16_matmul(x, kernel)
            if self.use_bias:
                out = out + self.param("bias", self.bias_init, (self.features,), self.param_dtype)
        else:
            raise ValueError(
                f"matmul_dtype must be one of {MATMUL_DTYPES}, got {self.matmul_dtype!r}"
            )
        return out.reshape(*lead, self.features)


class SplitDense(nn.Module):
    """A ``Dense`` layer (one kernel [C, sum(widths)], one bias) whose output column blocks
    come back as separate arrays, each computed by its own matmul against its block of the
    kernel (with bfloat16 matmuls: ``bf16_split_matmul``, whose backward pass is one matmul
    for the input's gradient and one for the kernel's). Same parameters and initialisation
    as ``Dense(sum(widths))``.

    Slicing the one wide output instead costs a copy per block in the forward pass and, in
    the backward pass, a pad-and-add that assembles the wide gradient in memory; on edge
    tensors [N_dst, K, 3H] those were about a fifth of a train step (``benchmarks/NOTES.md``,
    attempts 13 and 14). Slicing the kernel ([C, F]) is cheap.

    Attributes:
      widths: output width of every block.
      use_bias: add the bias (float32) to every block.
      matmul_dtype: see ``Dense``.
    """

    widths: Sequence[int]
    use_bias: bool = True
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(
        self, inputs: chex.Array, only: Sequence[int] | None = None, weights_only: bool = False
    ) -> tuple[chex.Array, ...]:
        """inputs [..., C] -> one [..., widths[i]] per block; ``only``: the indices of the
        blocks to compute (and return, in that order), e.g. when some blocks are needed on
        fewer rows (call again on those rows). ``weights_only``: return each chosen block's
        (kernel [C, widths[i]], bias [widths[i]] or None) instead, for a caller that applies
        them in another order (nothing is computed from ``inputs`` but its width)."""
        if self.matmul_dtype not in MATMUL_DTYPES:
            raise ValueError(
                f"matmul_dtype must be one of {MATMUL_DTYPES}, got {self.matmul_dtype!r}"
            )
        lead, c = inputs.shape[:-1], inputs.shape[-1]
        x = inputs.reshape(-1, c)
        total, bounds = sum(self.widths), _block_bounds(self.widths)
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (c, total), jnp.float32)
        bias = (
            self.param("bias", nn.initializers.zeros, (total,), jnp.float32)
            if self.use_bias
            else None
        )
        if weights_only:
            chosen = range(len(bounds)) if only is None else only
            return tuple(
                (kernel[:, a:b], None if bias is None else bias[a:b])
                for a, b in (bounds[i] for i in chosen)
            )
        if only is not None:
            bounds = [bounds[i] for i in only]
            # The chosen blocks' columns, one kernel (and bias) again.
            kernel = jnp.concatenate([kernel[:, a:b] for a, b in bounds], axis=1)
            if bias is not None:
                bias = jnp.concatenate([bias[a:b] for a, b in bounds])
            bounds = _block_bounds([b - a for a, b in bounds])
        widths = tuple(b - a for a, b in bounds)
        if self.matmul_dtype == "bfloat16":
            outs = bf16_split_matmul(x, kernel, widths)
        else:
            outs = tuple(jnp.dot(x.astype(jnp.float32), kernel[:, a:b]) for a, b in bounds)
        if bias is not None:
            outs = tuple(o + bias[a:b] for o, (a, b) in zip(outs, bounds, strict=True))
        outs = [o.reshape(*lead, o.shape[-1]) for o in outs]
        return tuple(outs)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def layer_norm(x: chex.Array, scale: chex.Array, bias: chex.Array, epsilon: float) -> chex.Array:
    """LayerNorm over the last axis, ``(x - mean) / sqrt(var + epsilon) * scale + bias``,
    whose backward pass keeps only the input and the per-row mean and reciprocal standard
    deviation, recomputing the normalised input from them. (Differentiated as written, the
    centred input, its square and the normalised input are kept: three [rows, H] arrays,
    most of a train step's saved activations on edge features, ``benchmarks/NOTES.md``.)"""
    return _layer_norm_forward(x, scale, bias, epsilon)[0]


def _layer_norm_stats(x, epsilon):
    mean = jnp.mean(x, axis=-1, keepdims=True)
    centred = x - mean
    var = jnp.mean(centred * centred, axis=-1, keepdims=True)
    return mean, jax.lax.rsqrt(var + epsilon)


def _layer_norm_forward(x, scale, bias, epsilon):
    mean, rstd = _layer_norm_stats(x, epsilon)
    return (x - mean) * rstd * scale + bias, (x, mean, rstd, scale)


def _layer_norm_backward(epsilon, residuals, grad):
    del epsilon
    x, mean, rstd, scale = residuals
    x_hat = (x - mean) * rstd
    rows = tuple(range(x.ndim - 1))
    d_scale = jnp.sum(grad * x_hat, axis=rows)
    d_bias = jnp.sum(grad, axis=rows)
    g = grad * scale
    d_x = rstd * (
        g
        - jnp.mean(g, axis=-1, keepdims=True)
        - x_hat * jnp.mean(g * x_hat, axis=-1, keepdims=True)
    )
    return d_x, d_scale, d_bias


layer_norm.defvjp(_layer_norm_forward, _layer_norm_backward)


class LayerNorm(nn.Module):
    """``nn.LayerNorm`` over the last axis (same parameters, ``scale`` and ``bias``, and
    epsilon) with ``layer_norm``'s lean backward pass. Float32 throughout."""

    epsilon: float = 1e-6

    @nn.compact
    def __call__(self, x: chex.Array) -> chex.Array:
        h = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (h,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (h,), jnp.float32)
        return layer_norm(x.astype(jnp.float32), scale, bias, self.epsilon)


class MLP(nn.Module):
    """Dense layers with ReLU between them (none after the last).

    Attributes:
      features: output width of every layer, e.g. ``(H, H)``.
      matmul_dtype: see ``Dense``.
    """

    features: Sequence[int]
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: chex.Array) -> chex.Array:
        for i, width in enumerate(self.features):
            x = Dense(width, matmul_dtype=self.matmul_dtype, name=f"dense_{i}")(x)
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
