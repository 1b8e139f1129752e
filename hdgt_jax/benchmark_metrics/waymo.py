"""Waymo Open Motion Dataset metrics: minADE, minFDE, miss rate and mAP per horizon and type.

Follows ``motion_metrics.cc`` / ``motion_metrics_utils.cc`` of waymo-open-dataset with the
challenge config (DATA_FORMATS.md §2.5) for single-agent predictions. Units: metres,
seconds, m/s, radians. Rows are target agents; futures are at 10 Hz (``dt`` 0.1 s).

* Predictions and GT are subsampled to 2 Hz: prediction step s is future index
  (s + 1) * 5 - 1 (0.5 s, 1.0 s, ...). Measurement steps 5 / 9 / 15 are 3 / 5 / 8 s.
* Only the first ``max_predictions`` modes (the most likely) are scored.
* minADE at step m: min over modes of the mean L2 over prediction steps 0..m where GT is
  valid (a target with no valid step up to m does not count).
* minFDE, MR and mAP at step m count only targets whose GT is valid at step m.
* MR: the error at step m is rotated into the GT heading at that step (x longitudinal,
  y lateral), divided by the speed scale (0.5 below 1.4 m/s, 1 above 11 m/s, linear in
  between, speed at the current step) and compared with (lateral, longitudinal)
  thresholds (1.0, 2.0), (1.8, 3.6), (3.0, 6.0) m; a target is a miss when no mode is
  within both.
* mAP: each target falls in the bucket of its GT shape (``classify_track``; Waymo bins
  RIGHT_U_TURN with RIGHT_TURN, so there are 7 buckets). Its modes, in descending score
  order, are samples: the first within the thresholds is a true positive, every other is
  a false positive (also a later one within the thresholds). Per bucket, AP is the area
  under the precision/recall curve with precision made monotone (VOC all-points), samples
  sorted by score with false positives first among equal scores, recall over the bucket's
  number of targets. mAP is the mean over buckets with targets.
* Results per object type (vehicle, pedestrian, cyclist; OTHER rows are ignored, as Waymo
  scores only these three) and horizon; a type's metric is the mean over its horizons,
  and the headline values are the mean over types (the leaderboard / MTR convention; here
  over the types that have targets).
* The current state (``cur_*``) is assumed valid, as it is for Waymo's tracks_to_predict.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping, Sequence

import numpy as np

from hdgt_jax.benchmark_metrics import _common
from hdgt_jax.benchmark_metrics._common import leaf_mean, mean_leaf, mean_zero, nanmean
from hdgt_jax.types import AgentType

merge = _common.merge


class TrajectoryType(enum.IntEnum):
    """GT trajectory shapes of ``ClassifyTrack`` (motion_metrics.proto order)."""

    STATIONARY = 0
    STRAIGHT = 1
    STRAIGHT_LEFT = 2
    STRAIGHT_RIGHT = 3
    LEFT_U_TURN = 4
    LEFT_TURN = 5
    RIGHT_U_TURN = 6
    RIGHT_TURN = 7


# mAP buckets: RIGHT_U_TURN is binned with RIGHT_TURN in ComputeMeanAveragePrecision.
MAP_BUCKETS: tuple[str, ...] = tuple(t.name for t in TrajectoryType if t.name != "RIGHT_U_TURN")
TYPE_GROUPS: dict[str, int] = {
    "vehicle": int(AgentType.VEHICLE),
    "pedestrian": int(AgentType.PEDESTRIAN),
    "cyclist": int(AgentType.CYCLIST),
}
METRICS: tuple[str, ...] = ("minADE", "minFDE", "MR", "mAP")
HEADLINE: tuple[str, ...] = ("mAP", "minADE", "minFDE", "MR")
SELECTION: dict[str, str] = {
    "minADE": "min over the top-K modes of ADE up to the horizon (Waymo rule)",
    "minFDE": "min over the top-K modes of the error at the horizon",
    "MR": "miss when none of the top-K modes is within the speed-scaled lateral/longitudinal box",
    "mAP": "per GT-shape bucket: highest-scoring mode within the box is the TP, others FP",
}
REQUIRED: tuple[str, ...] = (
    "agent_type",
    "traj",
    "prob",
    "gt",
    "gt_mask",
    "gt_heading",
    "gt_vel",
    "cur_xy",
    "cur_heading",
    "cur_vel",
)
MEASUREMENT_STEPS: tuple[int, ...] = (5, 9, 15)
LATERAL_THRESHOLDS_M: tuple[float, ...] = (1.0, 1.8, 3.0)
LONGITUDINAL_THRESHOLDS_M: tuple[float, ...] = (2.0, 3.6, 6.0)
STEP_STRIDE = 5  # 10 Hz track / 2 Hz predictions


def horizon_name(measurement_step: int, step_stride: int = STEP_STRIDE, dt: float = 0.1) -> str:
    """'3s' for measurement step 5 at 2 Hz: the time of prediction step (step + 1)."""
    return f"{round((measurement_step + 1) * step_stride * dt, 6):g}s"


HORIZONS: tuple[str, ...] = tuple(horizon_name(m) for m in MEASUREMENT_STEPS)


def _horizon_zeros() -> dict:
    return {
        **{m: mean_zero() for m in ("minADE", "minFDE", "MR")},
        "mAP": {b: _bucket_zeros() for b in MAP_BUCKETS},
    }


def _bucket_zeros() -> dict:
    return {"score": np.zeros(0, np.float64), "tp": np.zeros(0, bool), "num_gt": 0}


def zeros() -> dict:
    """The neutral element of ``merge`` (for the default horizons)."""
    return {g: {"num_targets": 0, **{h: _horizon_zeros() for h in HORIZONS}} for g in TYPE_GROUPS}


def speed_scale(
    speed: np.ndarray,
    speed_lower_bound: float = 1.4,
    speed_upper_bound: float = 11.0,
    speed_scale_lower: float = 0.5,
    speed_scale_upper: float = 1.0,
) -> np.ndarray:
    """Miss-threshold scale from the speed at the current step (float [...] m/s)."""
    return _common.speed_ramp(
        speed, speed_lower_bound, speed_upper_bound, speed_scale_lower, speed_scale_upper
    )


def classify_track(
    cur_xy: np.ndarray,
    cur_heading: np.ndarray,
    cur_vel: np.ndarray,
    gt: np.ndarray,
    gt_mask: np.ndarray,
    gt_heading: np.ndarray,
    gt_vel: np.ndarray,
) -> np.ndarray:
    """GT trajectory shape (``ClassifyTrack``), from the current state to the last valid
    future state.

    Args:
      cur_xy: float [N, 2]; cur_heading: float [N]; cur_vel: float [N, 2];
      gt: float [N, F, 2]; gt_mask: bool [N, F]; gt_heading: float [N, F]; gt_vel: [N, F, 2].

    Returns:
      int [N] ``TrajectoryType`` values; -1 where no future step is valid.
    """
    n, f = gt_mask.shape
    last = f - 1 - np.argmax(gt_mask[:, ::-1], axis=-1)
    rows = np.arange(n)
    delta = gt[rows, last] - cur_xy
    dx, dy = _common.to_frame(delta, cur_heading)
    dheading = np.angle(np.exp(1j * (gt_heading[rows, last] - cur_heading)))  # wrap to (-pi, pi]
    max_speed = np.maximum(np.linalg.norm(cur_vel, axis=-1), np.linalg.norm(gt_vel[rows, last], -1))
    # Thresholds of ClassifyTrack (motion_metrics_utils.cc).
    stationary = (max_speed < 2.0) & (np.linalg.norm(delta, axis=-1) < 3.0)
    straight_heading = np.abs(dheading) < np.pi / 6
    t = TrajectoryType
    shape = np.select(
        [
            stationary,
            straight_heading & (np.abs(dy) < 2.5),
            straight_heading & (dy < 0),
            straight_heading,
            (dy < 0) & (dx < 0.0),
            dy < 0,
            dx < 0.0,
        ],
        [t.STATIONARY, t.STRAIGHT, t.STRAIGHT_RIGHT, t.STRAIGHT_LEFT, t.RIGHT_U_TURN]
        + [t.RIGHT_TURN, t.LEFT_U_TURN],
        default=t.LEFT_TURN,
    )
    return np.where(gt_mask.any(-1), shape, -1)


def average_precision(score: np.ndarray, tp: np.ndarray, num_gt: int) -> float:
    """VOC all-points AP of one bucket (``ComputeMeanAveragePrecision``).

    Args:
      score: float [M] sample confidences; tp: bool [M] true positives; num_gt: targets.

    Returns:
      Area under the monotone precision/recall curve; 0 without samples.
    """
    if len(score) == 0 or num_gt == 0:
        return 0.0
    order = np.lexsort((tp, -score))  # score descending, false positives first on ties
    hits = np.cumsum(tp[order])
    precision = hits / np.arange(1, len(order) + 1)
    recall = hits / num_gt
    best_after = np.maximum.accumulate(precision[::-1])[::-1]
    return float(np.sum(np.diff(recall, prepend=0.0) * best_after))


def accumulate(
    rows: Mapping[str, np.ndarray],
    *,
    measurement_steps: Sequence[int] = MEASUREMENT_STEPS,
    lateral_thresholds_m: Sequence[float] = LATERAL_THRESHOLDS_M,
    longitudinal_thresholds_m: Sequence[float] = LONGITUDINAL_THRESHOLDS_M,
    max_predictions: int = 6,
    step_stride: int = STEP_STRIDE,
    dt: float = 0.1,
    speed_lower_bound: float = 1.4,
    speed_upper_bound: float = 11.0,
    speed_scale_lower: float = 0.5,
    speed_scale_upper: float = 1.0,
) -> dict:
    """Metric sums, counts and mAP samples of one batch.

    Args:
      rows: the benchmark rows (see ``hdgt_jax.benchmark_metrics``); uses ``REQUIRED``.
      measurement_steps: 2 Hz prediction steps to measure at; lateral_thresholds_m,
        longitudinal_thresholds_m: the unscaled miss thresholds of each (m).
      max_predictions: modes scored (the first ones, i.e. the most likely).
      step_stride: future (10 Hz) steps per prediction step; dt: future step (s).
      speed_*: the threshold scale ramp (m/s and unitless).

    Returns:
      {type: {"num_targets": int, horizon: {"minADE" | "minFDE" | "MR": {"sum", "count"},
       "mAP": {bucket: {"score": float [M], "tp": bool [M], "num_gt": int}}}}}.
    """
    dims = _common.check_rows(rows, REQUIRED)
    num_steps = dims["F"] // step_stride
    if not len(measurement_steps) == len(lateral_thresholds_m) == len(longitudinal_thresholds_m):
        raise ValueError("one lateral and one longitudinal threshold per measurement step")
    if max(measurement_steps) >= num_steps:
        raise ValueError(
            f"measurement step {max(measurement_steps)} needs more than {num_steps} prediction "
            f"steps ({dims['F']} future steps at stride {step_stride})"
        )
    sample = (np.arange(num_steps) + 1) * step_stride - 1
    score = np.asarray(rows["prob"], np.float64)[:, :max_predictions]
    order = np.argsort(-score, axis=-1, kind="stable")  # GetSortedTrajectoryIndices
    score = np.take_along_axis(score, order, -1)
    traj = np.asarray(rows["traj"], np.float64)[:, :max_predictions][:, :, sample]
    traj = np.take_along_axis(traj, order[:, :, None, None], 1)  # [N, K, S, 2]
    gt = np.asarray(rows["gt"], np.float64)[:, sample]
    mask = np.asarray(rows["gt_mask"], bool)[:, sample]
    heading = np.asarray(rows["gt_heading"], np.float64)[:, sample]
    err = traj - gt[:, None]
    dist = np.linalg.norm(err, axis=-1)  # [N, K, S]
    scale = speed_scale(
        np.linalg.norm(rows["cur_vel"], axis=-1),
        speed_lower_bound,
        speed_upper_bound,
        speed_scale_lower,
        speed_scale_upper,
    )
    shape = classify_track(
        *(np.asarray(rows[k], np.float64) for k in ("cur_xy", "cur_heading", "cur_vel", "gt")),
        np.asarray(rows["gt_mask"], bool),
        *(np.asarray(rows[k], np.float64) for k in ("gt_heading", "gt_vel")),
    )
    bucket = np.where(shape == TrajectoryType.RIGHT_U_TURN, TrajectoryType.RIGHT_TURN, shape)
    agent_type = np.asarray(rows["agent_type"])

    acc = {}
    for g, code in TYPE_GROUPS.items():
        sel = agent_type == code
        acc[g] = {"num_targets": int(np.sum(sel))}
        for m, lat_thr, lon_thr in zip(
            measurement_steps, lateral_thresholds_m, longitudinal_thresholds_m, strict=True
        ):
            upto = mask[:, None, : m + 1]
            steps = np.sum(upto, axis=-1)  # [N, 1]
            ade = np.sum(np.where(upto, dist[:, :, : m + 1], 0.0), -1) / np.maximum(steps, 1)
            lon, lat = _common.to_frame(err[:, :, m], heading[:, m, None])
            within = (np.abs(lat) / scale[:, None] <= lat_thr) & (
                np.abs(lon) / scale[:, None] <= lon_thr
            )
            valid = sel & mask[:, m]
            # First mode within the thresholds, in score order, is the only true positive.
            first_tp = within & (np.cumsum(within, axis=-1) == 1)
            acc[g][horizon_name(m, step_stride, dt)] = {
                "minADE": mean_leaf(ade.min(-1), sel & (steps[:, 0] > 0)),
                "minFDE": mean_leaf(dist[:, :, m].min(-1), valid),
                "MR": mean_leaf(~within.any(-1), valid),
                "mAP": {
                    b: {
                        "score": score[valid & (bucket == t)].ravel(),
                        "tp": first_tp[valid & (bucket == t)].ravel(),
                        "num_gt": int(np.sum(valid & (bucket == t))),
                    }
                    for b, t in ((b, TrajectoryType[b]) for b in MAP_BUCKETS)
                },
            }
    return acc


def _mean_ap(buckets: Mapping[str, Mapping]) -> float:
    """Mean AP over the buckets that have targets; NaN when none has."""
    return nanmean(
        average_precision(v["score"], v["tp"], v["num_gt"])
        for v in buckets.values()
        if v["num_gt"] > 0
    )


def finalize(acc: Mapping) -> dict[str, float | int | dict]:
    """Per type: "{metric}_{horizon}" and "{metric}" (mean over horizons), "num_targets";
    at the top level the same keys averaged over the types with targets, the per-type
    dicts under their names and the total "num_targets". NaN where nothing was counted."""
    out: dict[str, float | int | dict] = {}
    for g, per_type in acc.items():
        res: dict[str, float | int] = {}
        horizons = [h for h in per_type if h != "num_targets"]
        for h in horizons:
            for m in ("minADE", "minFDE", "MR"):
                res[f"{m}_{h}"] = leaf_mean(per_type[h][m])
            res[f"mAP_{h}"] = _mean_ap(per_type[h]["mAP"])
        for m in METRICS:
            res[m] = nanmean(res[f"{m}_{h}"] for h in horizons)
        res["num_targets"] = per_type["num_targets"]
        out[g] = res
    keys = [k for k in next(iter(out.values())) if k != "num_targets"] if out else []
    for k in keys:
        out[k] = nanmean(out[g][k] for g in acc)
    out["num_targets"] = sum(acc[g]["num_targets"] for g in acc)
    return out
