"""INTERACTION (INTERPRET challenge) metrics: per-target, joint, and collision metrics.

Follows the challenge READMEs (DATA_FORMATS.md §1.5). Units: metres, seconds, m/s. Rows
are target agents in one global frame, modes sorted by probability (most likely first);
only the first ``max_modes`` modes are scored (the challenge accepts up to 6).

Per target (every target whose future is fully observed, the interesting agent included):
* minADE = min_k mean_t ||p_t^k - p_t||, minFDE = min_k ||p_T^k - p_T|| at the final step T.
* MR: the error at T is rotated into the GT yaw at T (x longitudinal, y lateral); a mode
  misses if |lateral| > 1 m or |longitudinal| > thr(v), v the GT speed at T: 1 m below
  1.4 m/s, 1 + (v - 1.4) / (11 - 1.4) m up to 11 m/s, 2 m above; the target is a miss
  when every mode misses.
* Targets with a missing label anywhere in the future are excluded from every metric and
  counted in ``num_skipped`` (the challenge's targets are always fully observed).

Per scene (a "case"), over its counted non-ego targets (``is_ego`` marks the interesting
agent); a scene counts when it has at least one such target:
* minJointADE / minJointFDE: per mode the mean over agents of ADE / FDE, min over modes.
* minJointMR: per mode the fraction of agents that miss, min over modes.
* CrossCollisionRate: modes in which any two predicted agents collide at any step (mode k
  of one agent against mode k of the other: the modes are joint worlds), divided by
  ``max_modes`` (the challenge's 6) whatever the model's K: 1 collision in 3 modes is 1/6.
* EgoCollisionRate: 1 when in every mode the interesting agent's GT collides with some
  predicted agent; counted only in scenes whose interesting agent is fully observed.
* ConsistentMinJointMR: minJointMR over the collision-free modes; 1 when all collide.

Collision model (``calculate_collision.py``): each agent is a row of circle centres along
its heading: l < 4 m -> 2 centres at +-(l - w)/2; 4 <= l < 8 -> those and the box centre;
l >= 8 -> the centre, +-(l - w)/2 and +-(l - w)/4. Two agents collide at a step when some
pair of their centres is closer than (w1 + w2) / sqrt(3.8). The challenge reads predicted
yaws from the submission; HDGT predicts positions only, so ``motion_heading`` derives them:
the direction of motion from the previous position (the current position for the first
step), held from the last step that moved more than ``HEADING_MIN_STEP_M`` (the current
heading if none did yet: a parked car keeps its own heading), because the direction of a
near-zero displacement is noise. The submission writer (``evaluation.write_submission``)
writes the same function's yaws, so the file scores what is scored here. Agents with a
non-finite length or width never collide (their centres are NaN).

``finalize``: a mean over nothing (no target, no scene) is None; ``num_targets`` counts
the per-target values, ``num_scenes`` the joint ones, ``num_ego_scenes`` EgoCollisionRate.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from hdgt_jax.leaderboard import _common
from hdgt_jax.leaderboard._common import leaf_value, mean_leaf, mean_zero

merge = _common.merge

TARGET_METRICS: tuple[str, ...] = ("minADE", "minFDE", "MR")
SCENE_METRICS: tuple[str, ...] = (
    "minJointADE",
    "minJointFDE",
    "minJointMR",
    "CrossCollisionRate",
    "EgoCollisionRate",
    "ConsistentMinJointMR",
)
HEADLINE: tuple[str, ...] = (
    "minJointMR",
    "ConsistentMinJointMR",
    "CrossCollisionRate",
    "minJointADE",
    "minJointFDE",
    "MR",
    "minADE",
    "minFDE",
)
SELECTION: dict[str, str] = {
    "minADE": "min over modes of ADE (INTERACTION rule: mode chosen per metric)",
    "minFDE": "min over modes of FDE at the final step",
    "MR": "miss when every mode is outside the lateral/longitudinal box at the final step",
    "minJointADE": "min over joint modes of the agent-mean ADE",
    "minJointFDE": "min over joint modes of the agent-mean FDE",
    "minJointMR": "min over joint modes of the fraction of agents that miss",
    "CrossCollisionRate": "joint modes with a collision between predicted agents / 6",
    "EgoCollisionRate": "1 when every joint mode collides with the interesting agent's GT",
    "ConsistentMinJointMR": "min over collision-free joint modes of the miss fraction",
}
REQUIRED: tuple[str, ...] = (
    "scene",
    "traj",
    "gt",
    "gt_mask",
    "gt_heading",
    "gt_vel",
    "cur_xy",
    "cur_heading",
    "length",
    "width",
    "is_ego",
)

HEADING_MIN_STEP_M = 0.05  # m per step (0.5 m/s): a shorter step keeps the previous yaw
_CIRCLE_DIVISOR = np.sqrt(3.8)  # calculate_collision.py: threshold (w1 + w2) / sqrt(3.8)


def zeros() -> dict:
    """The neutral element of ``merge``."""
    return {
        "target": {m: mean_zero() for m in TARGET_METRICS},
        "scene": {m: mean_zero() for m in SCENE_METRICS},
        "num_skipped": 0,
    }


def mode_misses(
    traj_final: np.ndarray,
    gt_final: np.ndarray,
    gt_heading_final: np.ndarray,
    gt_speed_final: np.ndarray,
    lateral_threshold_m: float = 1.0,
    lon_threshold_low_m: float = 1.0,
    lon_threshold_high_m: float = 2.0,
    speed_low_mps: float = 1.4,
    speed_high_mps: float = 11.0,
) -> np.ndarray:
    """Which modes miss at the final step.

    Args:
      traj_final: float [N, K, 2] predicted positions at T; gt_final: float [N, 2];
      gt_heading_final: float [N] GT yaw at T (rad); gt_speed_final: float [N] m/s.
      The thresholds: lateral (m) and the speed-dependent longitudinal ramp (m, m/s).

    Returns:
      bool [N, K]: |lateral| > lateral threshold or |longitudinal| > thr_lon(speed).
    """
    lon, lat = _common.to_frame(traj_final - gt_final[:, None], gt_heading_final[:, None])
    thr_lon = _common.speed_ramp(
        gt_speed_final, speed_low_mps, speed_high_mps, lon_threshold_low_m, lon_threshold_high_m
    )
    return (np.abs(lat) > lateral_threshold_m) | (np.abs(lon) > thr_lon[:, None])


def motion_heading(
    traj: np.ndarray,
    cur_xy: np.ndarray,
    cur_heading: np.ndarray,
    min_step_m: float = HEADING_MIN_STEP_M,
) -> np.ndarray:
    """Predicted yaw: the direction of motion, held over near-stationary steps. The one rule
    for the predicted yaw, used by the collision metrics and the submission's psi_rad.

    Args:
      traj: float [M, K, F, 2]; cur_xy: float [M, 2]; cur_heading: float [M] rad.
      min_step_m: a step moving at most this far keeps the previous heading.

    Returns:
      float [M, K, F] rad.
    """
    prev = np.concatenate(
        [np.broadcast_to(cur_xy[:, None, None], traj[:, :, :1].shape), traj[:, :, :-1]], axis=2
    )
    step = traj - prev
    raw = np.arctan2(step[..., 1], step[..., 0])
    moved = np.hypot(step[..., 0], step[..., 1]) > min_step_m
    # Index of the latest step that moved (-1: none yet), forward-filled along time.
    last = np.maximum.accumulate(np.where(moved, np.arange(traj.shape[2]), -1), axis=-1)
    held = np.take_along_axis(raw, np.maximum(last, 0), axis=-1)
    return np.where(last >= 0, held, cur_heading[:, None, None])


def circle_centres(
    xy: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray
) -> np.ndarray:
    """Collision circle centres of ``calculate_collision.py``.

    Args:
      xy: float [M, ..., 2] box centres (m); heading: float [M, ...] rad;
      length, width: float [M] metres.

    Returns:
      float [M, ..., 5, 2]; slots an agent's length does not use are NaN.
    """
    half = (length - width) / 2
    nan = np.full_like(half, np.nan)
    zero = np.zeros_like(half)
    offsets = np.where(  # [M, 5] signed offsets along the heading
        (length < 4.0)[:, None],
        np.stack([-half, half, nan, nan, nan], -1),
        np.where(
            (length < 8.0)[:, None],
            np.stack([zero, -half, half, nan, nan], -1),
            np.stack([zero, -half, half, -half / 2, half / 2], -1),
        ),
    )
    offsets = offsets.reshape(offsets.shape[:1] + (1,) * (heading.ndim - 1) + (5,))
    direction = np.stack([np.cos(heading), np.sin(heading)], -1)[..., None, :]  # [M, ..., 1, 2]
    return xy[..., None, :] + offsets[..., None] * direction


def circles_collide(c1: np.ndarray, c2: np.ndarray, w1: np.ndarray, w2: np.ndarray) -> np.ndarray:
    """Per-step collision of two sets of agents.

    Args:
      c1, c2: float [..., 5, 2] circle centres (broadcastable); w1, w2: float [...] widths
        (m), broadcastable against ``c1[..., 0, 0]``.

    Returns:
      bool [...]: some pair of centres is closer than (w1 + w2) / sqrt(3.8).
    """
    diff = c1[..., :, None, :] - c2[..., None, :, :]
    dist = np.hypot(diff[..., 0], diff[..., 1])  # [..., 5, 5], NaN for unused slots
    threshold = (w1 + w2) / _CIRCLE_DIVISOR
    return np.any(dist < threshold[..., None, None], axis=(-2, -1))


def accumulate(
    rows: Mapping[str, np.ndarray],
    *,
    lateral_threshold_m: float = 1.0,
    lon_threshold_low_m: float = 1.0,
    lon_threshold_high_m: float = 2.0,
    speed_low_mps: float = 1.4,
    speed_high_mps: float = 11.0,
    max_modes: int = 6,
    heading_min_step_m: float = HEADING_MIN_STEP_M,
) -> dict:
    """Metric sums and counts of one batch (whole scenes).

    Args:
      rows: the benchmark rows (see ``hdgt_jax.leaderboard``); uses ``REQUIRED``.
      lateral_threshold_m, lon_threshold_low_m, lon_threshold_high_m, speed_low_mps,
        speed_high_mps: the MR box (see the module docstring).
      max_modes: modes scored (the first ones, i.e. the most likely), and CrossCollisionRate's
        divisor.
      heading_min_step_m: displacement below which the predicted heading is held.

    Returns:
      {"target": {metric: {"sum", "count"}}, "scene": {metric: {"sum", "count"}},
       "num_skipped": int}.
    """
    _common.check_rows(rows, REQUIRED)
    traj = np.asarray(rows["traj"], np.float64)[:, :max_modes]
    gt = np.asarray(rows["gt"], np.float64)
    full = np.all(rows["gt_mask"], axis=-1)
    dist = np.linalg.norm(traj - gt[:, None], axis=-1)  # [N, K, F]
    ade, fde = dist.mean(-1), dist[..., -1]
    miss = mode_misses(
        traj[:, :, -1],
        gt[:, -1],
        np.asarray(rows["gt_heading"])[:, -1],
        np.linalg.norm(np.asarray(rows["gt_vel"])[:, -1], axis=-1),
        lateral_threshold_m,
        lon_threshold_low_m,
        lon_threshold_high_m,
        speed_low_mps,
        speed_high_mps,
    )
    per_target = {"minADE": ade.min(-1), "minFDE": fde.min(-1), "MR": miss.all(-1)}
    acc = zeros()
    acc["target"] = {m: mean_leaf(v, full) for m, v in per_target.items()}
    acc["num_skipped"] = int(np.sum(~full))

    heading = motion_heading(
        traj, np.asarray(rows["cur_xy"]), np.asarray(rows["cur_heading"]), heading_min_step_m
    )
    length, width = np.asarray(rows["length"], np.float64), np.asarray(rows["width"], np.float64)
    centres = circle_centres(traj, heading, length, width)  # [N, K, F, 5, 2]
    gt_centres = circle_centres(gt, np.asarray(rows["gt_heading"]), length, width)  # [N, F, 5, 2]
    is_ego = np.asarray(rows["is_ego"], bool)
    scene = np.asarray(rows["scene"])
    for s in np.unique(scene):
        agents = np.flatnonzero((scene == s) & full & ~is_ego)
        if len(agents) == 0:
            continue
        egos = np.flatnonzero((scene == s) & full & is_ego)
        values = _scene_values(
            ade[agents], fde[agents], miss[agents], centres[agents], width[agents], max_modes
        )
        if len(egos):
            e = egos[0]
            hits = circles_collide(  # [M, K, F]
                gt_centres[e][None, None], centres[agents], width[e], width[agents][:, None, None]
            )
            values["EgoCollisionRate"] = float(np.all(np.any(hits, axis=(0, 2))))
        for m, v in values.items():
            acc["scene"][m] = merge(acc["scene"][m], {"sum": v, "count": 1})
    return acc


def _scene_values(
    ade: np.ndarray,
    fde: np.ndarray,
    miss: np.ndarray,
    centres: np.ndarray,
    width: np.ndarray,
    max_modes: int,
) -> dict[str, float]:
    """Joint metrics of one scene from its M agents' ade, fde, miss [M, K], centres
    [M, K, F, 5, 2] and widths [M]; CrossCollisionRate is collisions / ``max_modes``."""
    i, j = np.triu_indices(len(width), k=1)
    collide = circles_collide(centres[i], centres[j], width[i, None, None], width[j, None, None])
    collided = np.any(collide, axis=(0, 2))  # [K]: any pair, any step
    miss_rate = miss.mean(0)  # [K]
    return {
        "minJointADE": float(ade.mean(0).min()),
        "minJointFDE": float(fde.mean(0).min()),
        "minJointMR": float(miss_rate.min()),
        "CrossCollisionRate": float(collided.sum() / max_modes),
        "ConsistentMinJointMR": float(miss_rate[~collided].min()) if (~collided).any() else 1.0,
    }


def finalize(acc: Mapping) -> dict[str, float | int | None]:
    """Means of the accumulated metrics (None where nothing was counted) and the counts they
    are over: ``num_targets`` (scored targets: minADE, minFDE, MR), ``num_scenes`` (scenes
    with a scored non-ego target: the joint metrics), ``num_ego_scenes`` (those whose
    interesting agent is fully observed: EgoCollisionRate), and ``num_skipped`` (targets
    with missing labels)."""
    out: dict[str, float | int | None] = {m: leaf_value(acc["target"][m]) for m in TARGET_METRICS}
    out.update({m: leaf_value(acc["scene"][m]) for m in SCENE_METRICS})
    out["num_targets"] = acc["target"]["minADE"]["count"]
    out["num_skipped"] = acc["num_skipped"]
    out["num_scenes"] = acc["scene"]["minJointADE"]["count"]
    out["num_ego_scenes"] = acc["scene"]["EgoCollisionRate"]["count"]
    return out


def write_submission(
    out: str,
    rows: Mapping[str, np.ndarray],
    scene_meta: Sequence[Mapping],
    *,
    header: Mapping[str, Any] | None = None,
    num_parameters: int | None = None,
    failed: Sequence[Mapping] = (),
    source: Any = None,
) -> list[str]:
    """``out/single_agent/<Scenario>_sub.csv`` and ``out/multi_agent/<Scenario>_sub.csv`` from
    the target rows of a whole split (``evaluation.write_submission``); the yaws are the
    collision metrics' own (``motion_heading``). ``header``, ``num_parameters``, ``failed``
    and ``source`` are unused (the format has no place for them)."""
    del header, num_parameters, failed, source
    from hdgt_jax.data.datasets import interaction

    metas = [scene_meta[i] for i in rows["scene"]]
    future = slice(interaction.NUM_HISTORY, None)
    traj = np.asarray(rows["traj"], np.float64)[:, : interaction.MAX_MODES]
    sub = {
        "scenario": np.asarray([m["scenario"] for m in metas], str),
        "case_id": np.asarray([m["case_id"] for m in metas], np.int64),
        "track_id": np.asarray(rows["agent_id"], np.int64),
        "frame_ids": np.asarray([m["frame_ids"][future] for m in metas], np.int64),
        "timestamps_ms": np.asarray([m["timestamps_ms"][future] for m in metas], np.int64),
        "interesting_agent": np.asarray(rows["is_ego"], bool),
        "trajectories": traj,
        "yaws": motion_heading(traj, np.asarray(rows["cur_xy"]), np.asarray(rows["cur_heading"])),
    }
    return [
        *interaction.write_submission(os.path.join(out, "single_agent"), sub, multi_agent=False),
        *interaction.write_submission(os.path.join(out, "multi_agent"), sub, multi_agent=True),
    ]
