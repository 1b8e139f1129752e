"""Waymo Open Motion Dataset metrics: minADE, minFDE, miss rate, overlap rate, mAP and soft mAP
per horizon and object type, as Waymo's motion-metrics op computes them.

Follows ``motion_metrics.cc`` / ``motion_metrics_utils.cc`` of waymo-open-dataset 1.6.7 with
the challenge config (DATA_FORMATS.md §2.5) for single-agent predictions, and matches the op
on ``shared/fixtures/metrics`` (``score_scenarios``). Units: metres, seconds, m/s, radians.
Rows are target agents; futures are at 10 Hz (``dt`` 0.1 s).

* Predictions and GT are subsampled to 2 Hz: prediction step s is future index
  (s + 1) * 5 - 1 (0.5 s, 1.0 s, ...). Measurement steps 5 / 9 / 15 are 3 / 5 / 8 s.
* Only the first ``max_predictions`` modes are scored (``GetSortedTrajectoryIndices``),
  ranked by their score.
* minADE at step m: min over modes of the mean L2 over prediction steps 0..m where GT is
  valid (a target with no valid step up to m does not count).
* minFDE, MR, mAP and soft mAP at step m count only targets whose GT is valid at step m.
* MR: the error at step m is rotated into the GT heading at that step (x longitudinal,
  y lateral), divided by the speed scale (0.5 below 1.4 m/s, 1 above 11 m/s, linear in
  between, speed at the current step) and compared with (lateral, longitudinal)
  thresholds (1.0, 2.0), (1.8, 3.6), (3.0, 6.0) m; a target is a miss when no mode is
  within both.
* Overlap rate at step m (``ComputeOverlapRate``): the most likely mode's box at prediction
  steps 0..m against every other object of the scene valid at the current step and at that
  step; the box is centred on the predicted point, with the target's own GT length and
  width at that step (the values stored there, valid or not, as the op reads them) and the
  heading of the predicted path (the direction to the next point at step 0, from the
  previous point at the last step, the mean of both directions in between). Boxes overlap
  when their intersection has positive area. Every target counts, whether or not its GT is
  valid at step m. Needs the scene's other objects: ``accumulate(rows, objects=...)``.
* mAP (``ComputeMeanAveragePrecision``): each target falls in the bucket of its GT shape
  (``classify_track``, from the current state to the last valid state of the whole track;
  Waymo bins RIGHT_U_TURN with RIGHT_TURN, so there are 7 buckets). Its modes, in descending
  score order, are samples: the first within the thresholds is a true positive, every
  other one is a false positive (also a later one within the thresholds). Per bucket, AP is
  the area under the precision/recall curve with precision made monotone (the op's
  backwards scan, equal to VOC all-points), samples sorted by score with false positives
  first among equal scores, recall over the bucket's number of targets. mAP is the mean
  over buckets with samples. **Soft mAP** (the leaderboard's ranking metric since 2023) is
  the same with the later modes within the thresholds left out instead of counted as false
  positives. mAP needs every target of a split in one accumulator: the samples of batches
  and hosts concatenate (``merge``) and AP is computed once, in ``finalize``.
* Results per object type (vehicle, pedestrian, cyclist; OTHER rows are ignored, as Waymo
  scores only these three) and horizon; a type's metric is the mean over its horizons, and
  the headline values are the mean over the types that have targets (the leaderboard / MTR
  convention).
* A value over no target is None (the op reports -1 for a type without targets: a sentinel,
  not a value); ``finalize`` gives the number of targets behind every per-horizon value in
  ``count``.
* The current state (``cur_*``) is assumed valid, as it is for Waymo's tracks_to_predict.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from hdgt_jax.enums import AgentType
from hdgt_jax.leaderboard import _common
from hdgt_jax.scene import Scene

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
# Waymo's Track.ObjectType codes (DATA_FORMATS §2.3) of the three scored types.
WAYMO_OBJECT_TYPES: dict[int, int] = {1: int(AgentType.VEHICLE), 2: int(AgentType.PEDESTRIAN)}
WAYMO_OBJECT_TYPES[3] = int(AgentType.CYCLIST)
METRICS: tuple[str, ...] = ("minADE", "minFDE", "MR", "overlap_rate", "mAP", "soft_mAP")
HEADLINE: tuple[str, ...] = ("soft_mAP", "mAP", "minADE", "minFDE", "MR", "overlap_rate")
SELECTION: dict[str, str] = {
    "minADE": "min over the top-K modes of ADE up to the horizon (Waymo rule)",
    "minFDE": "min over the top-K modes of the error at the horizon",
    "MR": "miss when none of the top-K modes is within the speed-scaled lateral/longitudinal box",
    "overlap_rate": "the most likely mode's box overlaps another object valid now and then",
    "mAP": "per GT-shape bucket: highest-scoring mode within the box is the TP, others FP",
    "soft_mAP": "as mAP, but later modes within the box are left out instead of counted FP",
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
# ``accumulate(rows, objects=...)``: the objects of the rows' scenes, one entry per object
# (O objects, the rows' F future steps), global frame like the rows.
OBJECT_FIELDS: dict[str, tuple[str | int, ...]] = {
    "scene": ("O",),  # int: the scene, as rows["scene"]
    "id": ("O",),  # int: the track id, as rows["agent_id"]
    "valid_now": ("O",),  # bool: valid at the current step
    "xy": ("O", "F", 2),  # box centre, m
    "heading": ("O", "F"),  # rad
    "length": ("O", "F"),  # m, the value stored at every step (valid or not)
    "width": ("O", "F"),  # m
    "valid": ("O", "F"),  # bool
}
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
        **{m: np.zeros(0, np.float64) for m in ("minADE", "minFDE", "MR", "overlap_rate")},
        "mAP": {b: _bucket_zeros() for b in MAP_BUCKETS},
    }


def _bucket_zeros() -> dict:
    return {
        "score": np.zeros(0, np.float64),
        "tp": np.zeros(0, bool),
        "dup": np.zeros(0, bool),
        "num_gt": 0,
    }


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
    future state; each target on its own.

    The op compares the heading change, the displacement in the start frame and the speeds
    as float32 with float32 thresholds (the displacement norm as float64); so does this.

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
    f32 = np.float32
    dx, dy = (v.astype(f32) for v in _common.to_frame(delta, cur_heading))
    dheading = np.angle(np.exp(1j * (gt_heading[rows, last] - cur_heading))).astype(f32)
    speed = np.maximum(
        np.linalg.norm(cur_vel, axis=-1).astype(f32),
        np.linalg.norm(gt_vel[rows, last], axis=-1).astype(f32),
    )
    # Thresholds of ClassifyTrack (motion_metrics_utils.cc), float32 constants there.
    stationary = (speed < f32(2.0)) & (np.linalg.norm(delta, axis=-1) < 3.0)
    straight_heading = np.abs(dheading) < f32(np.pi / 6.0)
    t = TrajectoryType
    shape = np.select(
        [
            stationary,
            straight_heading & (np.abs(dy) < f32(2.5)),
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
    """AP of one bucket (``ComputeMeanAveragePrecision``).

    The op scans the precision/recall curve backwards and adds a rectangle wherever the
    precision rises; that is the area under the curve with precision made monotone (VOC
    all-points), computed here in one pass.

    Args:
      score: float [M] sample confidences; tp: bool [M] true positives; num_gt: targets.

    Returns:
      The area; 0 without samples.
    """
    if len(score) == 0 or num_gt == 0:
        return 0.0
    order = np.lexsort((tp, -score))  # score descending, false positives first on ties
    hits = np.cumsum(tp[order])
    precision = hits / np.arange(1, len(order) + 1)
    recall = hits / num_gt
    best_after = np.maximum.accumulate(precision[::-1])[::-1]
    return float(np.sum(np.diff(recall, prepend=0.0) * best_after))


def path_heading(points: np.ndarray) -> np.ndarray:
    """Heading of a predicted path at each of its points (``PredictionToPolygon``).

    Args:
      points: float [..., S, 2], S >= 2.

    Returns:
      float [..., S] rad: the direction to the next point at the first point, from the
      previous point at the last, the mean of both directions (``AverageAngle``) between.
    """
    step = np.diff(points, axis=-2)  # [..., S-1, 2]
    angle = np.arctan2(step[..., 1], step[..., 0])
    before, after = angle[..., :-1], angle[..., 1:]
    mean = np.arctan2(np.sin(before) + np.sin(after), np.cos(before) + np.cos(after))
    return np.concatenate([angle[..., :1], mean, angle[..., -1:]], axis=-1)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether two oriented boxes intersect with positive area.

    Separating axes: convex polygons have interiors in common exactly when their
    projections overlap over an interval of positive length on every edge normal of both,
    so the op's polygon clipping (``ComputeIntersectionArea(...) > 0``) and this agree
    (up to float rounding of boxes that just touch). A box with zero length or width has
    zero area and overlaps nothing.

    Args:
      a, b: float [..., 5] boxes (x, y, heading, length, width), broadcastable.

    Returns:
      bool [...].
    """
    axes_a = _box_axes(a[..., 2])  # [..., 2 axes, 2]
    axes_b = _box_axes(b[..., 2])
    centre = b[..., None, :2] - a[..., None, :2]  # [..., 1, 2]
    separated = np.zeros(np.broadcast_shapes(a.shape[:-1], b.shape[:-1]), bool)
    for axes in (axes_a, axes_b):
        dist = np.abs(np.sum(centre * axes, -1))  # [..., 2]
        reach = _box_reach(a, axes) + _box_reach(b, axes)
        separated |= np.any(dist >= reach, axis=-1)
    solid = (a[..., 3] > 0) & (a[..., 4] > 0) & (b[..., 3] > 0) & (b[..., 4] > 0)
    return ~separated & solid


def _box_axes(heading: np.ndarray) -> np.ndarray:
    c, s = np.cos(heading), np.sin(heading)
    return np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], -2)


def _box_reach(box: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Half the extent of ``box`` [..., 5] projected on each of ``axes`` [..., 2, 2]."""
    own = _box_axes(box[..., 2])
    along = np.abs(np.sum(axes * own[..., None, 0, :], -1))
    across = np.abs(np.sum(axes * own[..., None, 1, :], -1))
    return 0.5 * box[..., None, 3] * along + 0.5 * box[..., None, 4] * across


def _check_objects(objects: Mapping[str, np.ndarray], num_future: int) -> None:
    dims: dict[str, int] = {"F": num_future}
    for name, spec in OBJECT_FIELDS.items():
        if name not in objects:
            raise KeyError(f"waymo overlap rate needs objects[{name!r}]; got {sorted(objects)}")
        shape = np.shape(objects[name])
        ok = len(shape) == len(spec) and all(
            size == want if isinstance(want, int) else dims.setdefault(want, size) == size
            for size, want in zip(shape, spec, strict=False)
        )
        if not ok:
            raise ValueError(
                f"objects[{name!r}] has shape {shape}, expected {spec} with {dims} (F: the "
                "rows' future steps)"
            )


def _overlaps(
    rows: Mapping[str, np.ndarray],
    objects: Mapping[str, np.ndarray],
    top_traj: np.ndarray,
    sample: np.ndarray,
) -> np.ndarray:
    """bool [N, S]: the most likely mode's box overlaps another object at prediction step s.

    ``top_traj``: float [N, S, 2] the most likely mode at the 2 Hz steps ``sample`` (future
    indices).
    """
    _check_objects(objects, len(rows["gt_mask"][0]) if len(rows["gt_mask"]) else 0)
    scene = np.asarray(rows["scene"])
    agent_id = np.asarray(rows["agent_id"])
    obj_scene = np.asarray(objects["scene"])
    obj_id = np.asarray(objects["id"])
    obj_box = np.concatenate(
        [
            np.asarray(objects["xy"], np.float64)[:, sample],
            *(np.asarray(objects[k], np.float64)[:, sample, None] for k in ("heading", "length")),
            np.asarray(objects["width"], np.float64)[:, sample, None],
        ],
        -1,
    )  # [O, S, 5]
    obj_live = (
        np.asarray(objects["valid"], bool)[:, sample]
        & np.asarray(objects["valid_now"], bool)[:, None]
    )
    heading = path_heading(top_traj)
    out = np.zeros(top_traj.shape[:2], bool)
    for s in np.unique(scene):
        here = np.flatnonzero(scene == s)
        others = np.flatnonzero(obj_scene == s)
        for i in here:
            own = others[obj_id[others] == agent_id[i]]
            if len(own) != 1:
                raise ValueError(
                    f"waymo overlap rate: scene {s} has {len(own)} objects with the id "
                    f"{agent_id[i]} of a target; objects must hold every target once"
                )
            size = obj_box[own[0], :, 3:]  # [S, 2] the target's own length and width
            box = np.concatenate([top_traj[i], heading[i, :, None], size], -1)  # [S, 5]
            rest = others[obj_id[others] != agent_id[i]]
            hit = boxes_overlap(box[None], obj_box[rest]) & obj_live[rest]  # [R, S]
            out[i] = hit.any(0)
    return out


def accumulate(
    rows: Mapping[str, np.ndarray],
    *,
    objects: Mapping[str, np.ndarray] | None = None,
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
    """Metric sums, counts and mAP samples of one batch; every target is scored on its own.

    Args:
      rows: the benchmark rows (see ``hdgt_jax.leaderboard``); uses ``REQUIRED``, and
        with ``objects`` also "scene" and "agent_id".
      objects: the objects of the rows' scenes (``OBJECT_FIELDS``), targets included; None
        leaves the overlap rate uncounted.
      measurement_steps: 2 Hz prediction steps to measure at; lateral_thresholds_m,
        longitudinal_thresholds_m: the unscaled miss thresholds of each (m).
      max_predictions: modes scored (the first ones).
      step_stride: future (10 Hz) steps per prediction step; dt: future step (s).
      speed_*: the threshold scale ramp (m/s and unitless).

    Returns:
      {type: {"num_targets": int, horizon: {"minADE" | "minFDE" | "MR" | "overlap_rate":
       float [n] the value of each target counted, "mAP": {bucket: {"score": float [M],
       "tp": bool [M] (the first mode within the thresholds), "dup": bool [M] (a later
       one), "num_gt": int}}}}}.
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
    # The op's most likely mode: the first maximum in the given order (order[:, 0]).
    overlap = None if objects is None else _overlaps(rows, objects, traj[:, 0], sample)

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
                "minADE": _values(ade.min(-1), sel & (steps[:, 0] > 0)),
                "minFDE": _values(dist[:, :, m].min(-1), valid),
                "MR": _values(~within.any(-1), valid),
                "overlap_rate": _values(
                    np.zeros(len(sel)) if overlap is None else overlap[:, : m + 1].any(-1),
                    sel & (overlap is not None),
                ),
                "mAP": {
                    b: {
                        "score": score[valid & (bucket == t)].ravel(),
                        "tp": first_tp[valid & (bucket == t)].ravel(),
                        "dup": (within & ~first_tp)[valid & (bucket == t)].ravel(),
                        "num_gt": int(np.sum(valid & (bucket == t))),
                    }
                    for b, t in ((b, TrajectoryType[b]) for b in MAP_BUCKETS)
                },
            }
    return acc


def _values(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """float64 [n] the values of the counted targets. Means keep every value (not a running
    sum) and add them with ``math.fsum`` in ``finalize``: exactly rounded, so the result is
    the same for any split into batches and hosts and any merge order."""
    return np.asarray(values, np.float64)[np.asarray(mask, bool)]


def _mean_ap(buckets: Mapping[str, Mapping], *, soft: bool) -> float | None:
    """Mean AP over the buckets with samples (``ComputeMapMetric``); None when none has.

    mAP counts a later mode within the thresholds as a false positive; soft mAP leaves it
    out."""
    aps = []
    for v in buckets.values():
        if v["num_gt"] == 0:
            continue
        keep = ~v["dup"] if soft else np.ones(len(v["score"]), bool)
        aps.append(average_precision(v["score"][keep], v["tp"][keep], v["num_gt"]))
    return float(np.mean(aps)) if aps else None


def _mean(values: Sequence[float | None]) -> float | None:
    present = [v for v in values if v is not None]
    return float(np.mean(present)) if present else None


def finalize(acc: Mapping) -> dict[str, Any]:
    """Per type: "{metric}_{horizon}", "{metric}" (the mean over horizons), "num_targets"
    and "count" ({"{metric}_{horizon}": targets the value is over}); at the top level the
    same keys averaged over the types that have a value (counts summed), the per-type dicts
    under their names and the total "num_targets". None where nothing was counted."""
    out: dict[str, Any] = {}
    for g, per_type in acc.items():
        res: dict[str, Any] = {}
        count: dict[str, int] = {}
        horizons = [h for h in per_type if h != "num_targets"]
        for h in horizons:
            for m in ("minADE", "minFDE", "MR", "overlap_rate"):
                values = per_type[h][m]
                res[f"{m}_{h}"] = math.fsum(values) / len(values) if len(values) else None
                count[f"{m}_{h}"] = len(values)
            num_gt = sum(v["num_gt"] for v in per_type[h]["mAP"].values())
            for m, soft in (("mAP", False), ("soft_mAP", True)):
                res[f"{m}_{h}"] = _mean_ap(per_type[h]["mAP"], soft=soft)
                count[f"{m}_{h}"] = int(num_gt)
        for m in METRICS:
            res[m] = _mean([res[f"{m}_{h}"] for h in horizons])
        res["num_targets"] = per_type["num_targets"]
        res["count"] = count
        out[g] = res
    first = next(iter(out.values()), {})
    for k in (k for k in first if k not in ("num_targets", "count")):
        out[k] = _mean([out[g][k] for g in acc])
    out["count"] = {k: sum(out[g]["count"][k] for g in acc) for k in first.get("count", {})}
    out["num_targets"] = sum(acc[g]["num_targets"] for g in acc)
    return out


def scenario_rows(
    gt: np.ndarray,
    valid: np.ndarray,
    obj: np.ndarray,
    target: np.ndarray,
    target_mask: np.ndarray,
    traj: np.ndarray,
    prob: np.ndarray,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Benchmark rows and objects of scenarios given in the layout of Waymo's op
    (``py_metrics_ops.motion_metrics``; ``shared/fixtures/metrics/README.md``).

    B scenarios, A objects, M prediction slots, K modes, 91 track steps at 0.1 s (step 10
    the current one), 80 future steps. The op reads its inputs as float32; they are rounded
    to float32 here as well (and scored in float64). Object ids are their indices in A.

    Args:
      gt: float [B, A, 91, 7] x, y, length, width, heading, vx, vy of every object.
      valid: bool [B, A, 91]. obj: int [B, A] Waymo object type (1 vehicle, 2 pedestrian,
        3 cyclist; other codes are obstacles only).
      target: int [B, M] the object each slot predicts; target_mask: bool [B, M].
      traj: float [B, M, K, 80, 2] predictions at every future step (the 2 Hz ones are
        scored); prob: float [B, M, K] mode scores.

    Returns:
      (rows, objects) for ``accumulate(rows, objects=objects)``; rows["scene"] is b.
    """
    gt, traj, prob = (np.asarray(x, np.float32).astype(np.float64) for x in (gt, traj, prob))
    valid, obj = np.asarray(valid, bool), np.asarray(obj)
    cur = 10
    b, m = np.nonzero(np.asarray(target_mask, bool))
    a = np.asarray(target)[b, m]
    state = gt[b, a]  # [N, 91, 7]
    types = [WAYMO_OBJECT_TYPES.get(int(t), int(AgentType.OTHER)) for t in obj[b, a]]
    rows = {
        "scene": b,
        "agent_id": a,
        "agent_type": np.asarray(types, np.int32),
        "traj": traj[b, m],
        "prob": prob[b, m],
        "gt": state[:, cur + 1 :, :2],
        "gt_mask": valid[b, a, cur + 1 :],
        "gt_heading": state[:, cur + 1 :, 4],
        "gt_vel": state[:, cur + 1 :, 5:7],
        "cur_xy": state[:, cur, :2],
        "cur_heading": state[:, cur, 4],
        "cur_vel": state[:, cur, 5:7],
        "length": state[:, cur, 2],
        "width": state[:, cur, 3],
    }
    ob, oa = np.nonzero(valid.any(-1))  # the op's tracks: objects valid at some step
    future = gt[ob, oa, cur + 1 :]
    objects = {
        "scene": ob,
        "id": oa,
        "valid_now": valid[ob, oa, cur],
        "xy": future[..., :2],
        "heading": future[..., 4],
        "length": future[..., 2],
        "width": future[..., 3],
        "valid": valid[ob, oa, cur + 1 :],
    }
    return rows, objects


def score_scenarios(
    gt: np.ndarray,
    valid: np.ndarray,
    obj: np.ndarray,
    target: np.ndarray,
    target_mask: np.ndarray,
    traj: np.ndarray,
    prob: np.ndarray,
    **kwargs: Any,
) -> dict[str, Any]:
    """Scores scenarios given in the layout of Waymo's op with the same ``accumulate`` /
    ``finalize`` code as evaluation (arguments: ``scenario_rows``; ``kwargs``: thresholds
    and steps of ``accumulate``).

    Returns:
      ``finalize``'s dict: per type ``minADE_3s`` ... ``soft_mAP_8s``, ``overlap_rate_*``,
      the means. Where the op reports -1 (a type without any target) it holds None; a type
      with targets but none valid at a horizon has None for minADE / minFDE / MR there,
      where the op reports the mean of an empty accumulator.
    """
    rows, objects = scenario_rows(gt, valid, obj, target, target_mask, traj, prob)
    return finalize(accumulate(rows, objects=objects, **kwargs))


def scene_objects(scene: Scene, scene_index: int) -> dict[str, np.ndarray]:
    """The objects of one loaded scene for ``accumulate(rows, objects=...)``: every agent
    the loader kept (the Waymo loader drops only tracks of unset type and tracks never
    observed in the history, which cannot be valid at the current step and so are never
    tested by the op), over the scene's future steps, global frame."""
    agents, future = scene.agents, slice(scene.current_step + 1, None)
    return {
        "scene": np.full(agents.num, scene_index, np.int64),
        "id": np.asarray(agents.ids, np.int64),
        "valid_now": np.asarray(agents.valid[:, scene.current_step], bool),
        "xy": np.asarray(agents.xy[:, future], np.float64),
        "heading": np.asarray(agents.heading[:, future], np.float64),
        "length": np.asarray(agents.length[:, future], np.float64),
        "width": np.asarray(agents.width[:, future], np.float64),
        "valid": np.asarray(agents.valid[:, future], bool),
    }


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
    """The challenge's ``.tar.gz`` of ``MotionChallengeSubmission`` shards from the target rows
    of a whole split (``evaluation.write_submission``), with ``header``
    (``waymo_submission.HEADER_FLAGS`` fields) and ``num_parameters``; the tracks and scenes
    it lacks (``failed``, named through ``source``) go to a report next to it."""
    from hdgt_jax.data.datasets import waymo_submission

    paths, _ = waymo_submission.write(
        out,
        rows,
        scene_meta,
        header or {},
        num_parameters=num_parameters,
        failed=failed,
        source=source,
    )
    return paths
