"""The winner-take-all loss equals a plain numpy loop, counts only valid targets, and sends
regression gradient to the winning mode only."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from hdgt_jax.losses import smooth_l1, winner_take_all_loss

B, A, K, F = 2, 4, 3, 5
loss_fn = jax.jit(winner_take_all_loss, static_argnames="cls_weight")


def random_inputs(seed: int):
    rng = np.random.default_rng(seed)
    traj = rng.normal(0, 2, (B, A, K, F, 2)).astype(np.float32)
    logits = rng.normal(0, 1, (B, A, K)).astype(np.float32)
    gt = rng.normal(0, 2, (B, A, F, 2)).astype(np.float32)
    gt_mask = rng.random((B, A, F)) < 0.7
    gt_mask[0, 1] = False  # a target without any valid future step does not count
    target = rng.random((B, A)) < 0.6
    target[0, 1] = True
    return traj, logits, gt, gt_mask, target


def numpy_loss(traj, logits, gt, gt_mask, target, cls_weight):
    def huber(x):
        return np.where(np.abs(x) < 1, 0.5 * x * x, np.abs(x) - 0.5)

    reg, cls = [], []
    for b in range(B):
        for a in range(A):
            steps = np.flatnonzero(gt_mask[b, a])
            if not target[b, a] or len(steps) == 0:
                continue
            costs = [
                huber(traj[b, a, k, steps] - gt[b, a, steps]).sum() / (2 * len(steps))
                for k in range(K)
            ]
            winner = int(np.argmin(costs))
            z = logits[b, a].astype(np.float64)
            log_p = z - z.max() - np.log(np.exp(z - z.max()).sum())
            reg.append(costs[winner])
            cls.append(-log_p[winner])
    reg_loss, cls_loss = np.mean(reg), np.mean(cls)
    return reg_loss + cls_weight * cls_loss, reg_loss, cls_loss, len(reg)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), cls_weight=st.sampled_from([0.1, 1.0]))
def test_loss_matches_numpy(seed, cls_weight):
    inputs = random_inputs(seed)
    out = loss_fn(*inputs, cls_weight=cls_weight)
    loss, reg, cls, count = numpy_loss(*inputs, cls_weight)
    np.testing.assert_allclose(out["loss"], loss, rtol=1e-5)
    np.testing.assert_allclose(out["reg_loss"], reg, rtol=1e-5)
    np.testing.assert_allclose(out["cls_loss"], cls, rtol=1e-5)
    assert out["num_targets"] == count


def test_smooth_l1_values():
    x = jnp.array([-3.0, -1.0, -0.5, 0.0, 0.5, 2.0])
    np.testing.assert_allclose(smooth_l1(x), [2.5, 0.5, 0.125, 0.0, 0.125, 1.5])


def test_gradient_reaches_only_winner_mode_of_valid_targets():
    traj, logits, gt, gt_mask, target = random_inputs(3)
    grad = jax.grad(lambda t: winner_take_all_loss(t, logits, gt, gt_mask, target)["loss"])(
        jnp.asarray(traj)
    )
    grad = np.asarray(grad)
    for b in range(B):
        for a in range(A):
            valid = target[b, a] and gt_mask[b, a].any()
            nonzero_modes = np.flatnonzero(np.abs(grad[b, a]).sum(axis=(1, 2)) > 0)
            assert len(nonzero_modes) == (1 if valid else 0)
            if valid:  # masked steps of the winner get no gradient either
                assert np.all(grad[b, a, nonzero_modes[0], ~gt_mask[b, a]] == 0)


def test_no_valid_target_gives_zero_loss_and_zero_gradient():
    traj, logits, gt, gt_mask, _ = random_inputs(4)
    target = np.zeros((B, A), bool)

    def total(t, z):
        return winner_take_all_loss(t, z, gt, gt_mask, target)["loss"]

    value, grads = jax.value_and_grad(total, argnums=(0, 1))(jnp.asarray(traj), logits)
    assert value == 0.0
    for g in grads:
        assert np.all(np.asarray(g) == 0.0)
