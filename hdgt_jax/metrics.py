"""Trajectory metrics as mergeable sum/count accumulators: minADE, minFDE, MR, brier-minFDE.

Pure, jit-able, masked. ``accumulate`` turns one batch into per-group sums and counts,
``merge`` adds two accumulators (across batches or devices), ``finalize`` divides.

Definitions, for one target with K modes (only targets with >= 1 valid future step count):
* ADE_k: mean Euclidean error over the valid future steps; minADE = min_k ADE_k.
* FDE_k: Euclidean error at the *last valid* future step (the final step when it is
  observed; otherwise the latest observed one, so a target whose final label is missing
  still counts); minFDE = min_k FDE_k.
* MR (miss rate): the target is a miss when every mode has FDE_k > ``miss_threshold_m``
  (i.e. minFDE > threshold; 2 m by default, the Argoverse convention).
* brier-minFDE: FDE of the best-FDE mode plus (1 - p)^2, p its softmax probability.

Groups: "overall" (every valid target, any type) and one per agent type in
``TYPE_GROUPS``. Errors are rotation invariant, so agent-frame and global-frame
trajectories give the same values.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from hdgt_jax.enums import AgentType
from hdgt_jax.losses import valid_targets

TYPE_GROUPS: dict[str, int] = {
    "vehicle": int(AgentType.VEHICLE),
    "pedestrian": int(AgentType.PEDESTRIAN),
    "cyclist": int(AgentType.CYCLIST),
}
GROUPS: tuple[str, ...] = ("overall", *TYPE_GROUPS)
METRICS: tuple[str, ...] = ("minADE", "minFDE", "MR", "brier_minFDE")

Accumulators = dict[str, dict[str, chex.Array]]


def displacement_errors(
    traj: chex.Array, gt: chex.Array, gt_mask: chex.Array
) -> tuple[chex.Array, chex.Array]:
    """ADE and FDE of every mode.

    Args:
      traj: float [..., K, F, 2]; gt: float [..., F, 2]; gt_mask: bool [..., F].

    Returns:
      ade, fde: float [..., K] in metres (0 for rows without a valid step).
    """
    dist = jnp.sqrt(jnp.sum((traj - gt[..., None, :, :]) ** 2, axis=-1))  # [..., K, F]
    m = gt_mask[..., None, :]
    steps = jnp.sum(gt_mask, axis=-1, keepdims=True).astype(dist.dtype)
    ade = jnp.sum(jnp.where(m, dist, 0.0), axis=-1) / jnp.maximum(steps, 1.0)
    num_future = gt_mask.shape[-1]
    last = num_future - 1 - jnp.argmax(gt_mask[..., ::-1], axis=-1)  # last valid step
    fde = jnp.take_along_axis(dist, last[..., None, None], axis=-1)[..., 0]
    return ade, fde


def accumulate(
    traj: chex.Array,
    logits: chex.Array,
    gt: chex.Array,
    gt_mask: chex.Array,
    target_mask: chex.Array,
    agent_type: chex.Array,
    miss_threshold_m: float = 2.0,
) -> Accumulators:
    """Per-group metric sums and target counts of one batch.

    Args:
      traj: float [..., K, F, 2] predictions; logits: float [..., K] mode logits;
      gt: float [..., F, 2] in the same frame; gt_mask: bool [..., F];
      target_mask: bool [...]; agent_type: int [...] ``AgentType``.
      miss_threshold_m: the FDE above which a mode misses, metres.

    Returns:
      group -> {metric: float32 sum over the group's valid targets, "count": int32}.
    """
    ade, fde = displacement_errors(traj, gt, gt_mask)
    best = jnp.argmin(fde, axis=-1)
    min_fde = jnp.min(fde, axis=-1)
    p_best = jnp.take_along_axis(jax.nn.softmax(logits, axis=-1), best[..., None], -1)[..., 0]
    per_target = {
        "minADE": jnp.min(ade, axis=-1),
        "minFDE": min_fde,
        "MR": (min_fde > miss_threshold_m).astype(min_fde.dtype),
        "brier_minFDE": min_fde + (1.0 - p_best) ** 2,
    }
    valid = valid_targets(target_mask, gt_mask)
    selections = {"overall": valid}
    selections.update({g: valid & (agent_type == t) for g, t in TYPE_GROUPS.items()})
    return {
        g: {
            **{
                k: jnp.sum(jnp.where(sel, v, 0.0)).astype(jnp.float32)
                for k, v in per_target.items()
            },
            "count": jnp.sum(sel).astype(jnp.int32),
        }
        for g, sel in selections.items()
    }


def zeros() -> Accumulators:
    """The neutral element of ``merge``."""
    return {
        g: {**{k: jnp.zeros((), jnp.float32) for k in METRICS}, "count": jnp.zeros((), jnp.int32)}
        for g in GROUPS
    }


def merge(a: Accumulators, b: Accumulators) -> Accumulators:
    """Adds two accumulators (from different batches, steps or devices)."""
    return jax.tree.map(jnp.add, a, b)


def finalize(acc: Accumulators) -> dict[str, dict[str, chex.Array]]:
    """group -> {"minADE", "minFDE", "MR", "brier_minFDE", "num_targets"}.

    Means over the group's valid targets; NaN for a group without any target (so an empty
    group cannot pass for a perfect score).
    """
    out = {}
    for g, sums in acc.items():
        count = sums["count"]
        safe = jnp.maximum(count, 1).astype(jnp.float32)
        out[g] = {k: jnp.where(count > 0, sums[k] / safe, jnp.nan) for k in METRICS}
        out[g]["num_targets"] = count
    return out
