"""Masked reductions over dst-major slot layouts.

A graph's in-edges of one type are stored dst-major: slot ``[v, k]`` is the k-th in-edge of
destination v and ``mask[v, k]`` says whether it is real. Each row is a segment of fixed
length K, so a segment softmax is a softmax along axis 1 restricted to the real slots.

Padded slots may hold any finite or non-finite value: they never reach the outputs and
never receive gradient. A row with no real slot (an empty segment) yields zeros.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp


def masked_segment_softmax(scores: chex.Array, mask: chex.Array) -> chex.Array:
    """Softmax over the real slots of every destination row.

    Args:
      scores: float [N, K, heads] attention logits per slot and head.
      mask: bool [N, K] real slots.

    Returns:
      float [N, K, heads] weights: each head of a row sums to 1 over its real slots; zero at
      padded slots and everywhere in rows without a real slot.
    """
    chex.assert_rank(scores, 3)
    chex.assert_shape(mask, scores.shape[:2])
    m = mask[..., None]
    # Row maximum over real slots only; rows without any real slot get 0 instead of -inf.
    row_max = jnp.max(jnp.where(m, scores, -jnp.inf), axis=1, keepdims=True)
    row_max = jax.lax.stop_gradient(jnp.where(jnp.isfinite(row_max), row_max, 0.0))
    # Double where: padded slots are replaced by the row maximum *before* exp (so neither the
    # value nor its derivative can overflow or be NaN) and zeroed after it.
    safe = jnp.where(m, scores, row_max)
    expd = jnp.where(m, jnp.exp(safe - row_max), 0.0)
    denom = jnp.sum(expd, axis=1, keepdims=True)
    return expd / jnp.where(denom > 0, denom, 1.0)


def masked_segment_sum(values: chex.Array, mask: chex.Array) -> chex.Array:
    """Sum of the real slots of every destination row (the GCN ablation's aggregation).

    Args:
      values: float [N, K, ...] per-slot values.
      mask: bool [N, K] real slots; padded values are dropped with a select (no ``0 * inf``).

    Returns:
      float [N, ...]: the sum over real slots; zeros for rows without a real slot.
    """
    chex.assert_shape(mask, values.shape[:2])
    m = mask.reshape(mask.shape + (1,) * (values.ndim - 2))
    return jnp.sum(jnp.where(m, values, 0.0), axis=1)
