"""Masked segment ops on the dst-major slot layout: agreement with a flat-edge-list
reference (jax.ops.segment_max / segment_sum), zeros on padding and empty segments, and
no NaN in values or gradients whatever the padded slots hold."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from hdgt_jax.ops.segment import masked_segment_softmax, masked_segment_sum

N, K, HEADS, D = 7, 5, 3, 4
softmax = jax.jit(masked_segment_softmax)


def reference_softmax(scores: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Segment softmax over the equivalent flat edge list (segment id = destination row)."""
    dst, slot = np.nonzero(mask)
    flat = jnp.asarray(scores[dst, slot])  # [E, heads]
    seg = jnp.asarray(dst)
    seg_max = jax.ops.segment_max(flat, seg, num_segments=N)
    expd = jnp.exp(flat - seg_max[seg])
    seg_sum = jax.ops.segment_sum(expd, seg, num_segments=N)
    out = np.zeros_like(scores)
    out[dst, slot] = np.asarray(expd / seg_sum[seg])
    return out


def random_case(seed: int, density: float, scale: float):
    rng = np.random.default_rng(seed)
    scores = (scale * rng.normal(size=(N, K, HEADS))).astype(np.float32)
    mask = rng.random((N, K)) < density
    mask[rng.integers(0, N)] = False  # at least one empty segment
    return scores, mask


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    density=st.floats(0.0, 1.0),
    scale=st.sampled_from([0.1, 1.0, 30.0, 300.0]),
)
def test_softmax_matches_flat_segment_reference(seed, density, scale):
    scores, mask = random_case(seed, density, scale)
    got = np.asarray(softmax(scores, mask))
    np.testing.assert_allclose(got, reference_softmax(scores, mask), rtol=1e-5, atol=1e-6)
    assert np.all(got[~mask] == 0.0)
    sums = got.sum(axis=1)  # [N, heads]
    np.testing.assert_allclose(sums[mask.any(1)], 1.0, rtol=1e-5)
    assert np.all(sums[~mask.any(1)] == 0.0)


@jax.jit
def _loss_and_grad(scores, mask, cotangent):
    return jax.value_and_grad(lambda s: jnp.sum(masked_segment_softmax(s, mask) * cotangent))(
        scores
    )


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), density=st.floats(0.0, 1.0))
def test_gradients_are_finite_and_zero_on_padding(seed, density):
    scores, mask = random_case(seed, density, 50.0)
    rng = np.random.default_rng(seed + 1)
    # Padded slots hold garbage, including non-finite values and huge magnitudes.
    junk = rng.choice(np.array([np.inf, -np.inf, np.nan, 1e30, -1e30], np.float32), scores.shape)
    scores = np.where(mask[..., None], scores, junk)
    value, grad = _loss_and_grad(scores, mask, rng.normal(size=scores.shape).astype(np.float32))
    grad = np.asarray(grad)
    assert np.isfinite(value)
    assert np.all(np.isfinite(grad))
    assert np.all(grad[~mask] == 0.0)


def test_extreme_real_scores_do_not_overflow():
    scores = np.full((N, K, HEADS), -1e4, np.float32)
    scores[:, 0] = -2e4
    mask = np.ones((N, K), bool)
    mask[0] = False
    mask[1, 1:] = False
    got = np.asarray(softmax(scores, mask))
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got[1, 0], 1.0)
    np.testing.assert_allclose(got[2:, 1:], 0.25, rtol=1e-6)
    assert np.all(got[0] == 0.0)


def test_masked_sum():
    rng = np.random.default_rng(0)
    values = rng.normal(size=(N, K, HEADS, D)).astype(np.float32)
    mask = rng.random((N, K)) < 0.5
    mask[3] = False
    values[~mask] = np.nan  # padded values must not leak, not even as NaN
    total = np.asarray(jax.jit(masked_segment_sum)(values, mask))
    for n in range(N):
        expected = values[n, mask[n]].sum(0) if mask[n].any() else np.zeros((HEADS, D))
        np.testing.assert_allclose(total[n], expected, rtol=1e-5, atol=1e-6)
