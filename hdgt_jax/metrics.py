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
``TYPE_GROUPS``; with ``trajectory_type`` also one per trajectory type
(``TRAJECTORY_GROUPS``: Waymo Open Motion's classes of what the target does in its future,
``trajectory_types``). Errors are rotation invariant, so agent-frame and global-frame
trajectories give the same values.
"""

from __future__ import annotations

import math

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

# Waymo Open Motion's trajectory types, in the order of its ``TrajectoryType`` enum, then the
# targets it leaves unclassified (not observed at the current step).
TRAJECTORY_TYPES: tuple[str, ...] = (
    "stationary",
    "straight",
    "straight_left",
    "straight_right",
    "left_u_turn",
    "left_turn",
    "right_u_turn",
    "right_turn",
    "unclassified",
)
TRAJECTORY_GROUPS: tuple[str, ...] = tuple(f"trajectory/{t}" for t in TRAJECTORY_TYPES)
# The thresholds of Waymo's ``ClassifyTrack`` (``motion_metrics_utils.cc``).
_STATIONARY_MAX_SPEED = 2.0  # m/s
_STATIONARY_MAX_DISPLACEMENT = 5.0  # m
_STRAIGHT_MAX_LATERAL = 5.0  # m
_U_TURN_MAX_LONGITUDINAL = -5.0  # m (a U-turn ends at least 5 m behind its start)
_STRAIGHT_MAX_HEADING_CHANGE = math.pi / 6  # rad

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


def trajectory_types(
    current: chex.Array, gt: chex.Array, gt_state: chex.Array, gt_mask: chex.Array
) -> chex.Array:
    """Each agent's trajectory type (index into ``TRAJECTORY_TYPES``), Waymo's rule from the
    state at the current step and at the last valid future step.

    The rule (Waymo's ``ClassifyTrack``): stationary when both speeds are under 2 m/s and the
    displacement under 5 m; else, with a heading change under 30 degrees, straight when the
    displacement across the start heading is under 5 m, otherwise straight-left / -right by
    its side; else a right turn when the heading turned right and the end lies to the right
    (a right U-turn when it also ends more than 5 m behind the start); else a left U-turn when
    it ends more than 5 m behind, otherwise a left turn. One departure: Waymo subtracts the
    two headings without wrapping; here the change is wrapped to [-pi, pi), so the type does
    not depend on the scene's frame.

    Args:
      current: float [..., C] the agent's features at the current step (``AGENT_FEATURES``:
        x, y, vx, vy, cos_h, sin_h, ..., valid), in its own frame.
      gt: float [..., F, 2] future positions; gt_state: float [..., F, 3] future (vx, vy,
        heading), the same frame; gt_mask: bool [..., F].

    Returns:
      int32 [...]; "unclassified" for an agent not observed at the current step or without a
      valid future step.
    """
    num_future = gt_mask.shape[-1]
    last = num_future - 1 - jnp.argmax(gt_mask[..., ::-1], axis=-1)
    end = jnp.take_along_axis(gt, last[..., None, None], axis=-2)[..., 0, :]
    end_state = jnp.take_along_axis(gt_state, last[..., None, None], axis=-2)[..., 0, :]
    start_heading = jnp.arctan2(current[..., 5], current[..., 4])
    delta = end - current[..., :2]
    cos, sin = jnp.cos(start_heading), jnp.sin(start_heading)
    dx = cos * delta[..., 0] + sin * delta[..., 1]  # along the start heading
    dy = -sin * delta[..., 0] + cos * delta[..., 1]  # to its left
    turn = jnp.mod(end_state[..., 2] - start_heading + jnp.pi, 2 * jnp.pi) - jnp.pi
    max_speed = jnp.maximum(
        jnp.hypot(current[..., 2], current[..., 3]), jnp.hypot(end_state[..., 0], end_state[..., 1])
    )
    index = {t: i for i, t in enumerate(TRAJECTORY_TYPES)}
    straight = jnp.abs(turn) < _STRAIGHT_MAX_HEADING_CHANGE
    behind = dx < _U_TURN_MAX_LONGITUDINAL
    kind = jnp.where(behind, index["left_u_turn"], index["left_turn"])
    right = (turn < -_STRAIGHT_MAX_HEADING_CHANGE) & (dy < 0)
    kind = jnp.where(right, jnp.where(behind, index["right_u_turn"], index["right_turn"]), kind)
    sideways = jnp.where(dy < 0, index["straight_right"], index["straight_left"])
    kind = jnp.where(
        straight, jnp.where(jnp.abs(dy) < _STRAIGHT_MAX_LATERAL, index["straight"], sideways), kind
    )
    stationary = (max_speed < _STATIONARY_MAX_SPEED) & (
        jnp.hypot(delta[..., 0], delta[..., 1]) < _STATIONARY_MAX_DISPLACEMENT
    )
    kind = jnp.where(stationary, index["stationary"], kind)
    observed = (current[..., 8] > 0) & jnp.any(gt_mask, axis=-1)
    return jnp.where(observed, kind, index["unclassified"]).astype(jnp.int32)


def accumulate(
    traj: chex.Array,
    logits: chex.Array,
    gt: chex.Array,
    gt_mask: chex.Array,
    target_mask: chex.Array,
    agent_type: chex.Array,
    miss_threshold_m: float = 2.0,
    trajectory_type: chex.Array | None = None,
) -> Accumulators:
    """Per-group metric sums and target counts of one batch.

    Args:
      traj: float [..., K, F, 2] predictions; logits: float [..., K] mode logits;
      gt: float [..., F, 2] in the same frame; gt_mask: bool [..., F];
      target_mask: bool [...]; agent_type: int [...] ``AgentType``.
      miss_threshold_m: the FDE above which a mode misses, metres.
      trajectory_type: int [...] (``trajectory_types``): adds the ``TRAJECTORY_GROUPS``.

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
    if trajectory_type is not None:
        selections.update(
            {g: valid & (trajectory_type == i) for i, g in enumerate(TRAJECTORY_GROUPS)}
        )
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


def zeros(trajectory_groups: bool = False) -> Accumulators:
    """The neutral element of ``merge`` (of accumulators with the ``TRAJECTORY_GROUPS``)."""
    groups = GROUPS + (TRAJECTORY_GROUPS if trajectory_groups else ())
    return {
        g: {**{k: jnp.zeros((), jnp.float32) for k in METRICS}, "count": jnp.zeros((), jnp.int32)}
        for g in groups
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
