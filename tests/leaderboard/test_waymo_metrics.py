"""Waymo motion metrics against Waymo's own op (``shared/fixtures/metrics``) and hand cases:
overlap rate, soft mAP, per-target trajectory shapes, empty types."""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib

import numpy as np
import pytest

from hdgt_jax.leaderboard import waymo

SHARED = pathlib.Path(__file__).resolve().parents[2] / ".." / "shared" / "fixtures"
FIXTURES = SHARED / "metrics"
WAYMO = SHARED / "waymo"
TYPES = {"VEHICLE": "vehicle", "PEDESTRIAN": "pedestrian", "CYCLIST": "cyclist"}
HORIZON = {5: "3s", 9: "5s", 15: "8s"}
# The op's key -> ours, and the agreement asked for (the op computes in float32).
KEYS = {
    "min_ade": ("minADE", 1e-4),
    "min_fde": ("minFDE", 1e-4),
    "miss_rate": ("MR", 0.0),  # exact
    "overlap_rate": ("overlap_rate", 1e-3),
    "mean_average_precision": ("mAP", 1e-3),
}


@pytest.fixture(scope="module")
def scenarios() -> dict[str, np.ndarray]:
    return dict(np.load(FIXTURES / "waymo_scenarios_seed1.npz"))


@pytest.fixture(scope="module")
def official() -> dict:
    return json.loads((FIXTURES / "waymo_official_seed1.json").read_text())


def test_score_scenarios_matches_waymo_op(scenarios, official):
    got = waymo.score_scenarios(**scenarios)
    assert len(official) == 9
    for breakdown, values in official.items():
        _, kind, step = breakdown.split("_")
        for op_key, (key, tol) in KEYS.items():
            ours = got[TYPES[kind]][f"{key}_{HORIZON[int(step)]}"]
            if tol == 0.0:  # exact, at the op's float32
                assert np.float32(ours) == np.float32(values[op_key]), (breakdown, op_key)
            else:
                assert abs(ours - values[op_key]) <= tol, (breakdown, op_key)
    for g in TYPES.values():  # soft mAP >= mAP: it only drops false positives
        for h in HORIZON.values():
            assert got[g][f"soft_mAP_{h}"] >= got[g][f"mAP_{h}"] - 1e-12
    assert got["num_targets"] == int(scenarios["target_mask"].sum())


def test_reference_values_are_not_trivial(official):
    """The fixture separates right from wrong: overlaps and mAP well inside (0, 1)."""
    assert all(0 < v["overlap_rate"] < 1 for v in official.values())
    assert all(0.5 < v["mean_average_precision"] < 0.95 for v in official.values())


def test_one_scenario_at_a_time_merges_to_the_whole(scenarios):
    rows, objects = waymo.scenario_rows(**scenarios)
    whole = waymo.finalize(waymo.accumulate(rows, objects=objects))
    acc = waymo.zeros()
    for b in range(len(scenarios["gt"])):
        r = {k: v[rows["scene"] == b] for k, v in rows.items()}
        o = {k: v[objects["scene"] == b] for k, v in objects.items()}
        acc = waymo.merge(acc, waymo.accumulate(r, objects=o))
    assert waymo.finalize(acc) == whole


def test_trajectory_shape_is_per_target():
    """Each target's shape comes from its own speeds, whatever the other rows of the batch
    (the end speed was once one matrix norm over the whole batch)."""
    slow_then_fast = _track_rows(speed=0.3)  # 2.4 m in 8 s, but 2.5 m/s at the end
    slow_then_fast["gt_vel"][:, -1] = [2.5, 0.0]
    parked = _track_rows(speed=0.1)
    fast = _track_rows(speed=15.0)
    args = ("cur_xy", "cur_heading", "cur_vel", "gt", "gt_mask", "gt_heading", "gt_vel")
    t = waymo.TrajectoryType
    batch = (slow_then_fast, parked, fast)
    alone = [int(waymo.classify_track(*(r[k] for k in args))[0]) for r in batch]
    assert alone == [t.STRAIGHT, t.STATIONARY, t.STRAIGHT]
    together = waymo.classify_track(*(np.concatenate([r[k] for r in batch]) for k in args))
    assert together.tolist() == alone


def _track_rows(speed: float, f: int = 80) -> dict[str, np.ndarray]:
    t = (np.arange(f) + 1) * 0.1
    gt = np.stack([speed * t, np.zeros(f)], -1)[None]
    return {
        "scene": np.zeros(1, int),
        "agent_id": np.zeros(1, int),
        "agent_type": np.zeros(1, int),
        "traj": gt[:, None].copy(),
        "prob": np.ones((1, 1)),
        "gt": gt,
        "gt_mask": np.ones((1, f), bool),
        "gt_heading": np.zeros((1, f)),
        "gt_vel": np.tile([speed, 0.0], (1, f, 1)),
        "cur_xy": np.zeros((1, 2)),
        "cur_heading": np.zeros(1),
        "cur_vel": np.array([[speed, 0.0]]),
    }


def test_path_heading_averages_directions_across_pi():
    """West-bound with a wiggle: the directions are +/-(pi - 0.1); their mean is pi, not 0."""
    points = np.array([[0.0, 0.0], [-1.0, 0.1], [-2.0, 0.0], [-3.0, 0.0]])
    heading = waymo.path_heading(points)
    assert heading[0] == pytest.approx(math.atan2(0.1, -1.0))
    assert abs(math.remainder(heading[1] - math.pi, 2 * math.pi)) < 1e-9
    assert heading[-1] == pytest.approx(math.pi)


def _clip_area(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection area of two boxes (x, y, heading, length, width) by polygon clipping."""

    def corners(box):
        x, y, h, length, width = box
        c, s = math.cos(h), math.sin(h)
        local = [(length / 2, width / 2), (-length / 2, width / 2)]
        local += [(-length / 2, -width / 2), (length / 2, -width / 2)]
        return [(x + c * u - s * v, y + s * u + c * v) for u, v in local]

    poly, clip = corners(a), corners(b)
    for i in range(4):
        edge = (clip[i], clip[(i + 1) % 4])

        def inside(p, edge=edge):
            (x1, y1), (x2, y2) = edge
            return (x2 - x1) * (p[1] - y1) - (y2 - y1) * (p[0] - x1) >= 0

        out = []
        for j in range(len(poly)):
            p, q = poly[j], poly[(j + 1) % len(poly)]
            if inside(q):
                if not inside(p):
                    out.append(_cross(p, q, *edge))
                out.append(q)
            elif inside(p):
                out.append(_cross(p, q, *edge))
        poly = out
        if not poly:
            return 0.0
    return 0.5 * abs(
        sum(p[0] * q[1] - q[0] * p[1] for p, q in zip(poly, poly[1:] + poly[:1], strict=True))
    )


def _cross(p, q, a, b):
    dx, dy = q[0] - p[0], q[1] - p[1]
    ex, ey = b[0] - a[0], b[1] - a[1]
    t = ((a[0] - p[0]) * ey - (a[1] - p[1]) * ex) / (dx * ey - dy * ex)
    return (p[0] + t * dx, p[1] + t * dy)


def test_boxes_overlap_matches_polygon_clipping():
    rng = np.random.default_rng(0)
    a = np.column_stack([rng.uniform(-4, 4, (400, 2)), rng.uniform(-4, 4, 400)])
    a = np.column_stack([a, rng.uniform(0.5, 5, (400, 2))])
    b = np.column_stack([rng.uniform(-4, 4, (400, 2)), rng.uniform(-4, 4, 400)])
    b = np.column_stack([b, rng.uniform(0.5, 5, (400, 2))])
    want = np.array([_clip_area(x, y) > 1e-9 for x, y in zip(a, b, strict=True)])
    assert 50 < want.sum() < 350
    np.testing.assert_array_equal(waymo.boxes_overlap(a, b), want)


def test_boxes_overlap_hand_cases():
    car = np.array([0.0, 0.0, 0.0, 4.0, 2.0])
    cases = [
        ([3.9, 0.0, 0.0, 4.0, 2.0], True),  # bumpers 0.1 m into each other
        ([4.0, 0.0, 0.0, 4.0, 2.0], False),  # touching: no area
        ([0.0, 2.1, 0.0, 4.0, 2.0], False),  # side by side
        ([2.5, 1.5, math.pi / 4, 1.0, 1.0], False),  # a diamond off the corner, boxes' AABBs meet
        ([2.3, 1.3, math.pi / 4, 1.0, 1.0], True),  # the same diamond over the corner
        ([0.0, 0.0, 0.0, 0.0, 0.0], False),  # no size (an unset state): no area
    ]
    for other, want in cases:
        assert bool(waymo.boxes_overlap(car, np.array(other))) is want, other
        assert bool(waymo.boxes_overlap(np.array(other), car)) is want, other


def _scene(parked_valid_now: bool = True, parked_id: int = 1) -> tuple[dict, dict]:
    """One target driving east at 5 m/s; a car parked 10 m ahead on its path."""
    rows = _track_rows(speed=5.0)
    f = rows["gt"].shape[1]
    rows["traj"] = rows["gt"][:, None].copy()
    objects = {
        "scene": np.zeros(2, int),
        "id": np.array([0, parked_id]),
        "valid_now": np.array([True, parked_valid_now]),
        "xy": np.stack([rows["gt"][0], np.tile([10.0, 0.0], (f, 1))]),
        "heading": np.zeros((2, f)),
        "length": np.full((2, f), 4.5),
        "width": np.full((2, f), 2.0),
        "valid": np.ones((2, f), bool),
    }
    return rows, objects


def test_overlap_rate_hand_case():
    rows, objects = _scene()
    res = waymo.finalize(waymo.accumulate(rows, objects=objects))["vehicle"]
    # The box reaches 10 m - 4.5 m = 5.5 m (centre distance < 4.5 m) after 1.1 s: the first
    # 2 Hz step within 3 s where it overlaps is 1.5 s.
    assert res["overlap_rate_3s"] == 1.0 and res["overlap_rate_8s"] == 1.0
    short = waymo.accumulate(
        rows,
        objects=objects,
        measurement_steps=(1,),
        lateral_thresholds_m=(1.0,),
        longitudinal_thresholds_m=(2.0,),
    )
    assert waymo.finalize(short)["vehicle"]["overlap_rate_1s"] == 0.0  # 5 m at 1 s: clear
    not_now, _ = _scene(parked_valid_now=False)
    for objs in (_scene(parked_valid_now=False)[1], _scene(parked_id=0)[1]):
        if objs["id"][1] == 0:  # the same id as the target: itself, never an obstacle
            objs = {k: v[1:] for k, v in objs.items()}
            objs["xy"] = objs["xy"].copy()
        res = waymo.finalize(waymo.accumulate(not_now, objects=objs))["vehicle"]
        assert res["overlap_rate_8s"] == 0.0
    with pytest.raises(ValueError, match="objects with the id"):
        waymo.accumulate(rows, objects={k: v[1:] for k, v in objects.items()})


def test_overlap_uses_the_most_likely_mode():
    rows, objects = _scene()
    away = rows["gt"][:, None].copy()
    away[..., 1] += 5.0  # a mode 5 m to the left of the parked car
    for probs, want in (([0.3, 0.7], 0.0), ([0.7, 0.3], 1.0)):
        r = dict(rows, traj=np.concatenate([rows["traj"], away], 1), prob=np.array([probs]))
        res = waymo.finalize(waymo.accumulate(r, objects=objects))["vehicle"]
        assert res["overlap_rate_8s"] == want, probs


def test_soft_map_leaves_later_matches_out():
    """Target A: both modes within the thresholds (scores 0.9, 0.8); target B: 0.7 within,
    0.3 far off. mAP counts A's second mode as a false positive ranked above B's true one
    (precision 1, 1/2, 2/3, 2/4 at recall 1/2, 1/2, 1, 1: AP 5/6); soft mAP leaves it out
    (AP 1)."""
    one = _track_rows(speed=5.0)
    rows = {k: np.concatenate([v, v]) for k, v in one.items()}
    rows["traj"] = np.repeat(rows["gt"][:, None], 2, 1)
    rows["traj"][0, 1] += 0.1
    rows["traj"][1, 1] += 50.0
    rows["prob"] = np.array([[0.9, 0.8], [0.7, 0.3]])
    res = waymo.finalize(waymo.accumulate(rows))["vehicle"]
    assert res["mAP_8s"] == pytest.approx(5 / 6)
    assert res["soft_mAP_8s"] == pytest.approx(1.0)
    assert res["MR_8s"] == 0.0


def test_empty_types_are_none_and_left_out_of_means():
    rows = _track_rows(speed=5.0)  # one vehicle, no pedestrian, no cyclist
    res = waymo.finalize(waymo.accumulate(rows))
    assert res["pedestrian"]["num_targets"] == 0
    for key in waymo.HEADLINE:
        assert res["pedestrian"][key] is None and res["cyclist"][key] is None
    assert res["minADE"] == res["vehicle"]["minADE"] == pytest.approx(0.0)
    assert res["overlap_rate"] is None  # no objects given: not counted at all
    assert res["vehicle"]["count"]["minFDE_8s"] == 1 and res["count"]["mAP_3s"] == 1
    assert res["pedestrian"]["count"]["minFDE_8s"] == 0
    empty = waymo.finalize(waymo.zeros())
    assert empty["num_targets"] == 0 and all(empty[k] is None for k in waymo.HEADLINE)


@dataclasses.dataclass
class _Cached:
    scene_ids: tuple[str, ...]
    failed: tuple[dict, ...]
    directory: str = "cache/val-x"

    def __len__(self) -> int:
        return len(self.scene_ids)


def test_evaluation_reads_every_object_of_the_right_scene(tmp_path):
    """Overlaps are tested against every object of the scenario, read again from the
    TFRecords (the graph keeps only what fits its padding), skipping failed scenes."""
    from hdgt_jax import evaluation
    from hdgt_jax.data.datasets import waymo as waymo_data

    for name in ("womd_real_scenario_a", "womd_real_scenario_b", "av2_0a1e6f0a"):
        (tmp_path / "validation").mkdir(exist_ok=True)
        (tmp_path / "validation" / f"{name}.tfrecord").symlink_to(WAYMO / f"{name}.tfrecord")
    source = waymo_data.open_split(str(tmp_path), "val", 0)
    full = [source[i] for i in range(len(source))]
    only = source.agents_only(2)
    assert only.scene_id == full[2].scene_id and not only.lanes
    np.testing.assert_array_equal(only.agents.xy, full[2].agents.xy)
    np.testing.assert_array_equal(only.agents.length, full[2].agents.length)
    cached = _Cached((full[0].scene_id, full[2].scene_id), ({"index": 1, "error": "x"},))
    agents = [full[0].agents, full[2].agents]
    for workers in (0, 2):  # in this process, and read ahead in 2 processes
        with evaluation.SceneObjects(waymo, source, cached, workers=workers) as reader:
            objects = reader.get(np.array([0, 0]))
            objects = {
                k: np.concatenate([v, reader.get(np.array([1]))[k]]) for k, v in objects.items()
            }
        assert len(objects["id"]) == sum(a.num for a in agents) > 50
        np.testing.assert_array_equal(objects["scene"], np.repeat([0, 1], [a.num for a in agents]))
        np.testing.assert_array_equal(objects["id"][objects["scene"] == 1], full[2].agents.ids)
        assert objects["xy"].shape[1] == waymo_data.NUM_FUTURE
    with pytest.raises(ValueError, match="delete the cache"):
        evaluation.SceneObjects(waymo, source, _Cached(cached.scene_ids, ()))
    swapped = _Cached(cached.scene_ids[::-1], cached.failed)
    for workers in (0, 2):
        with evaluation.SceneObjects(waymo, source, swapped, workers=workers) as reader:
            with pytest.raises(ValueError, match="the dataset has"):
                reader.get(np.array([0]))
