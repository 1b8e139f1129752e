"""Training objective (paper Sec. 3.5): winner-take-all smooth-L1 + lambda x cross-entropy.

Pure masked functions of arrays with any leading axes ``...`` (e.g. [B, A] or [A]):

* per target and mode, the regression cost is the smooth-L1 distance averaged over the
  valid future steps and both coordinates (the paper's 1/(2T) sum_t [d(x) + d(y)], with T
  the number of valid steps);
* the winner k* is the mode of lowest cost; the regression loss is the winner's cost and the
  classification loss is the cross-entropy of the mode logits against k*;
* only target agents with at least one valid future step count, and the loss is the mean
  over those valid targets (0, with zero gradient, when there is none).
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp


def smooth_l1(diff: chex.Array, beta: float = 1.0) -> chex.Array:
    """Elementwise smooth-L1: 0.5 x^2 / beta where |x| < beta, else |x| - beta / 2."""
    ad = jnp.abs(diff)
    return jnp.where(ad < beta, 0.5 * diff**2 / beta, ad - 0.5 * beta)


def mode_regression_cost(traj: chex.Array, gt: chex.Array, gt_mask: chex.Array) -> chex.Array:
    """Smooth-L1 cost of every mode, averaged over valid steps and both coordinates.

    Args:
      traj: float [..., K, F, 2] predicted positions.
      gt: float [..., F, 2] ground truth in the same frame.
      gt_mask: bool [..., F] valid future steps.

    Returns:
      float [..., K]; 0 for rows without a valid step.
    """
    chex.assert_equal_shape_prefix([traj, gt, gt_mask], traj.ndim - 3)
    chex.assert_equal_shape_suffix([traj, gt], 2)
    per_step = jnp.sum(smooth_l1(traj - gt[..., None, :, :]), axis=-1)  # [..., K, F]
    m = gt_mask[..., None, :]
    total = jnp.sum(jnp.where(m, per_step, 0.0), axis=-1)
    steps = jnp.sum(gt_mask, axis=-1)[..., None].astype(traj.dtype)
    return total / (2.0 * jnp.maximum(steps, 1.0))


def valid_targets(target_mask: chex.Array, gt_mask: chex.Array) -> chex.Array:
    """Targets that have at least one valid future step: bool [...]."""
    return target_mask & jnp.any(gt_mask, axis=-1)


def winner_take_all_loss(
    traj: chex.Array,
    logits: chex.Array,
    gt: chex.Array,
    gt_mask: chex.Array,
    target_mask: chex.Array,
    cls_weight: float = 0.1,
) -> dict[str, chex.Array]:
    """The HDGT loss, averaged over valid targets.

    Args:
      traj: float [..., K, F, 2] predictions in the agent frame (metres).
      logits: float [..., K] mode logits.
      gt: float [..., F, 2] future positions in the agent frame.
      gt_mask: bool [..., F] valid future steps.
      target_mask: bool [...] prediction targets.
      cls_weight: lambda, the weight of the classification loss (paper: 0.1).

    Returns:
      dict of float scalars: "loss" = reg_loss + cls_weight * cls_loss, "reg_loss",
      "cls_loss", and "num_targets" (the number of valid targets, float).
    """
    chex.assert_equal_shape_prefix([traj, logits], logits.ndim)
    cost = mode_regression_cost(traj, gt, gt_mask)  # [..., K]
    winner = jax.lax.stop_gradient(jnp.argmin(cost, axis=-1))
    reg = jnp.take_along_axis(cost, winner[..., None], axis=-1)[..., 0]
    log_p = jax.nn.log_softmax(logits, axis=-1)
    cls = -jnp.take_along_axis(log_p, winner[..., None], axis=-1)[..., 0]
    valid = valid_targets(target_mask, gt_mask)
    count = jnp.sum(valid).astype(traj.dtype)
    denom = jnp.maximum(count, 1.0)
    reg_loss = jnp.sum(jnp.where(valid, reg, 0.0)) / denom
    cls_loss = jnp.sum(jnp.where(valid, cls, 0.0)) / denom
    return {
        "loss": reg_loss + cls_weight * cls_loss,
        "reg_loss": reg_loss,
        "cls_loss": cls_loss,
        "num_targets": count,
    }
