"""Tests of the synthetic scene generator: determinism, validity and traffic behaviour."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hdgt_jax.data.simulators.synthetic import (
    INTERACTION_LIKE,
    SPLITS,
    WAYMO_LIKE,
    LaneRole,
    SyntheticConfig,
    generate,
    lane_role,
    make_scene,
    split_seed,
)
from hdgt_jax.enums import AgentType, LightState, SignType
from hdgt_jax.scene import Scene


@pytest.fixture(scope="module")
def interaction_scenes() -> list[Scene]:
    return generate(60, "train", seed=1)


@pytest.fixture(scope="module")
def waymo_scenes() -> list[Scene]:
    return generate(50, "train", seed=1, cfg=WAYMO_LIKE)


@pytest.fixture(scope="module")
def intersection_scenes() -> list[Scene]:
    cfg = dataclasses.replace(INTERACTION_LIKE, layouts=(("intersection", 1.0),))
    return generate(150, "train", seed=2, cfg=cfg)


@pytest.fixture(params=["interaction", "waymo"])
def scenes(request, interaction_scenes, waymo_scenes) -> list[Scene]:
    return {"interaction": interaction_scenes, "waymo": waymo_scenes}[request.param]


def _assert_same_scene(a: Scene, b: Scene) -> None:
    assert (a.scene_id, a.dt, a.current_step) == (b.scene_id, b.dt, b.current_step)
    for field in dataclasses.fields(a.agents):
        np.testing.assert_array_equal(
            getattr(a.agents, field.name), getattr(b.agents, field.name), err_msg=field.name
        )
    assert len(a.lanes) == len(b.lanes) and len(a.signs) == len(b.signs)
    for la, lb in zip(a.lanes, b.lanes, strict=True):
        assert (la.id, la.lane_type, la.left, la.right, la.prev, la.next, la.stop_controlled) == (
            lb.id,
            lb.lane_type,
            lb.left,
            lb.right,
            lb.prev,
            lb.next,
            lb.stop_controlled,
        )
        np.testing.assert_array_equal(la.centerline, lb.centerline)
        np.testing.assert_array_equal(la.light, lb.light)
    for sa, sb in zip(a.signs, b.signs, strict=True):
        assert (sa.id, sa.sign_type) == (sb.id, sb.sign_type)
        np.testing.assert_array_equal(sa.points, sb.points)


def _target_rows(scene: Scene) -> np.ndarray:
    return np.flatnonzero(scene.agents.is_target)


# ----------------------------------------------------------------------------------------
# Determinism and seed streams
# ----------------------------------------------------------------------------------------


def test_same_seed_gives_identical_scenes():
    first, second = generate(6, "val", seed=3), generate(6, "val", seed=3)
    for a, b in zip(first, second, strict=True):
        _assert_same_scene(a, b)


def test_scene_alone_equals_scene_in_list():
    scenes = generate(8, "train", seed=5)
    for i in (0, 3, 7):
        _assert_same_scene(make_scene(i, "train", seed=5), scenes[i])


def test_scene_ids_name_split_seed_and_index():
    assert make_scene(12, "test", seed=4).scene_id == "synthetic-test-4-000012"


def test_splits_have_disjoint_seed_streams():
    roots = {split_seed(split, seed) for split in SPLITS for seed in range(200)}
    assert len(roots) == len(SPLITS) * 200
    first = [make_scene(0, split, seed=0) for split in SPLITS]
    for a, b in ((0, 1), (0, 2), (1, 2)):
        xa, xb = first[a].agents.xy, first[b].agents.xy
        assert xa.shape != xb.shape or not np.allclose(np.nan_to_num(xa), np.nan_to_num(xb))


def test_different_seeds_give_different_scenes():
    a, b = make_scene(0, seed=0), make_scene(0, seed=1)
    assert a.agents.xy.shape != b.agents.xy.shape or not np.allclose(
        np.nan_to_num(a.agents.xy), np.nan_to_num(b.agents.xy)
    )


def test_bad_arguments_raise_clear_errors():
    with pytest.raises(ValueError, match="unknown split 'dev'"):
        make_scene(0, "dev")
    with pytest.raises(ValueError, match="unknown split"):
        split_seed("training", 0)
    with pytest.raises(ValueError, match="seed must be >= 0"):
        split_seed("train", -1)
    with pytest.raises(ValueError, match="index must be >= 0"):
        make_scene(-1)
    with pytest.raises(ValueError, match="unknown layout 'highway'"):
        SyntheticConfig(layouts=(("highway", 1.0),))
    with pytest.raises(ValueError, match="num_future"):
        SyntheticConfig(num_future=0)


# ----------------------------------------------------------------------------------------
# Validity, shapes, content
# ----------------------------------------------------------------------------------------


def test_presets_have_the_dataset_horizons():
    assert (INTERACTION_LIKE.num_history, INTERACTION_LIKE.num_future) == (10, 30)
    assert WAYMO_LIKE.num_steps == 91
    scene = make_scene(0, cfg=WAYMO_LIKE)
    assert scene.agents.xy.shape[1] == 91 and scene.current_step == 10


def test_scenes_validate_and_match_the_config(scenes):
    cfg = WAYMO_LIKE if scenes[0].agents.num_steps == WAYMO_LIKE.num_steps else INTERACTION_LIKE
    for scene in scenes:
        scene.validate()
        a = scene.agents
        assert a.xy.shape == (a.num, cfg.num_steps, 2) and a.xy.dtype == np.float64
        assert scene.current_step == cfg.num_history - 1 and scene.dt == cfg.dt
        assert 1 <= a.is_target.sum() <= cfg.max_targets
        assert set(a.types[a.is_target].tolist()) <= set(cfg.target_types)
        assert a.num <= cfg.max_agents
        for lane in scene.lanes:
            assert lane.light.shape == (cfg.num_history,) and lane.light.dtype == np.int32
            assert lane_role(lane.id) in LaneRole
            assert np.linalg.norm(np.diff(lane.centerline, axis=0), axis=1).max() <= 2.0


def test_agent_counts_are_typical(scenes):
    counts = np.array([s.agents.num for s in scenes])
    assert 8 <= np.median(counts) <= 40
    assert counts.min() >= 2


def test_waymo_like_has_pedestrian_and_cyclist_targets(waymo_scenes):
    types = np.concatenate([s.agents.types[s.agents.is_target] for s in waymo_scenes])
    assert (types == AgentType.VEHICLE).mean() > 0.5
    assert (types == AgentType.PEDESTRIAN).any() and (types == AgentType.CYCLIST).any()


def test_every_layout_appears_with_its_map_elements(interaction_scenes):
    seen = set()
    for scene in interaction_scenes:
        roles = {lane_role(lane.id) for lane in scene.lanes}
        signs = {s.sign_type for s in scene.signs}
        if LaneRole.CONNECTOR in roles:
            seen.add("intersection")
            assert SignType.CROSSWALK in signs
            lit = any(lane.light.any() for lane in scene.lanes)
            stop = any(lane.stop_controlled for lane in scene.lanes)
            assert lit != stop, "an intersection has either traffic lights or stop signs"
            assert stop == (SignType.STOP_SIGN in signs)
        elif LaneRole.RING in roles:
            seen.add("roundabout")
            assert {LaneRole.ENTRY, LaneRole.EXIT, LaneRole.APPROACH} <= roles
        elif LaneRole.RAMP in roles:
            seen.add("merge")
            assert any(len(lane.prev) == 2 for lane in scene.lanes), "a lane where two merge"
        else:
            seen.add("road")
            assert roles <= {LaneRole.ROAD, LaneRole.BIKE}
            assert {SignType.LINE_BROKEN_WHITE, SignType.ROAD_EDGE} <= signs
            assert signs & {SignType.LINE_SOLID_YELLOW, SignType.LINE_DOUBLE_YELLOW}
            assert any(lane.left for lane in scene.lanes) and any(
                lane.right for lane in scene.lanes
            )
    assert seen == {"road", "intersection", "roundabout", "merge"}


def test_scenes_live_in_a_global_frame(interaction_scenes):
    centres = np.array(
        [np.mean([lane.centerline.mean(0) for lane in s.lanes], axis=0) for s in interaction_scenes]
    )
    assert np.median(np.linalg.norm(centres, axis=1)) > 500.0
    directions = [
        np.arctan2(*np.diff(s.lanes[0].centerline[:2], axis=0)[0][::-1]) for s in interaction_scenes
    ]
    assert np.std(np.cos(directions)) > 0.4, "layouts are randomly rotated"


def test_traffic_lights_cycle_and_crossing_arms_never_go_together(intersection_scenes):
    states = set()
    for scene in intersection_scenes:
        arms: dict[int, np.ndarray] = {}
        for lane in scene.lanes:
            if lane.light.any():
                arm = (lane.id // 100) % 10
                np.testing.assert_array_equal(arms.setdefault(arm, lane.light), lane.light)
                states |= set(lane.light.tolist())
        for a, b in ((0, 1), (1, 2), (2, 3), (3, 0)):
            if a in arms and b in arms:
                both = (arms[a] == LightState.GO) & (arms[b] == LightState.GO)
                assert not both.any(), (scene.scene_id, a, b)
    assert states == {LightState.GO, LightState.CAUTION, LightState.STOP}


# ----------------------------------------------------------------------------------------
# Agents
# ----------------------------------------------------------------------------------------


def _corners(xy, heading, length, width) -> np.ndarray:
    f = np.array([np.cos(heading), np.sin(heading)]) * length / 2
    s = np.array([-np.sin(heading), np.cos(heading)]) * width / 2
    return np.array([xy + f + s, xy - f + s, xy - f - s, xy + f - s])


def _boxes_intersect(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test for two convex quadrilaterals [4, 2]."""
    for box in (a, b):
        for i in range(4):
            edge = box[(i + 1) % 4] - box[i]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def test_box_test_detects_overlap():
    a = _corners(np.zeros(2), 0.0, 4.5, 1.9)
    assert _boxes_intersect(a, _corners(np.array([4.0, 1.0]), 0.3, 4.5, 1.9))
    assert not _boxes_intersect(a, _corners(np.array([4.0, 2.5]), 0.0, 4.5, 1.9))


def test_vehicles_do_not_overlap_at_the_current_step(
    interaction_scenes, waymo_scenes, intersection_scenes
):
    checked = 0
    for scene in interaction_scenes + waymo_scenes + intersection_scenes:
        a, c = scene.agents, scene.current_step
        rows = np.flatnonzero((a.types == AgentType.VEHICLE) & a.valid[:, c])
        boxes = [_corners(a.xy[i, c], a.heading[i, c], a.length[i, c], a.width[i, c]) for i in rows]
        for i in range(len(rows)):
            for j in range(i + 1, len(rows)):
                assert not _boxes_intersect(boxes[i], boxes[j]), (scene.scene_id, rows[i], rows[j])
                checked += 1
    assert checked > 10_000


def test_missing_steps_occur_and_hold_nan(interaction_scenes):
    missing_non_targets = 0
    for scene in interaction_scenes:
        a, c = scene.agents, scene.current_step
        missing_non_targets += (~a.valid[~a.is_target]).sum()
        assert a.valid[a.is_target, c].all()
        assert a.valid[a.is_target, : c + 1].all(), "targets are observed over the history"
        for name in ("xy", "vel", "heading", "length", "width"):
            values = getattr(a, name)
            invalid = values[~a.valid]
            assert np.isnan(invalid).all(), name
            assert np.isfinite(values[a.valid]).all(), name
    assert missing_non_targets > 100
    future = np.concatenate(
        [
            s.agents.valid[s.agents.is_target, s.current_step + 1 :].ravel()
            for s in interaction_scenes
        ]
    )
    assert future.mean() > 0.98, "targets are (almost) fully observed in the future"


def test_sizes_and_speeds_are_realistic(scenes):
    dims = {t: [] for t in AgentType}
    for scene in scenes:
        a = scene.agents
        speed = np.linalg.norm(a.vel, axis=-1)
        for t in (AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.CYCLIST):
            rows = a.types == t
            dims[t].append(
                np.stack(
                    [a.length[rows].ravel(), a.width[rows].ravel(), speed[rows].ravel()], axis=1
                )
            )
    limits = {
        AgentType.VEHICLE: ((3.5, 13.0), (1.5, 2.7), 26.0),
        AgentType.PEDESTRIAN: ((0.3, 1.0), (0.3, 1.0), 2.2),
        AgentType.CYCLIST: ((1.4, 2.2), (0.4, 0.9), 7.5),
    }
    for t, ((l_lo, l_hi), (w_lo, w_hi), v_hi) in limits.items():
        values = np.concatenate(dims[t])
        values = values[np.isfinite(values).all(axis=1)]
        assert len(values), t
        assert l_lo <= values[:, 0].min() and values[:, 0].max() <= l_hi, t
        assert w_lo <= values[:, 1].min() and values[:, 1].max() <= w_hi, t
        assert values[:, 2].max() <= v_hi, t
    vehicles = np.concatenate(dims[AgentType.VEHICLE])
    assert np.nanmedian(vehicles[:, 0]) == pytest.approx(4.6, abs=0.4)


def test_velocity_and_heading_follow_the_positions(interaction_scenes):
    vel_err, head_err = [], []
    window = 10  # steps: long enough for the position noise to average out
    for scene in interaction_scenes:
        a, dt = scene.agents, scene.dt
        for i in np.flatnonzero(a.types == AgentType.VEHICLE):
            ok = a.valid[i, :-window] & a.valid[i, window:]
            disp = (a.xy[i, window:] - a.xy[i, :-window])[ok] / (window * dt)
            mean_vel = np.stack(
                [a.vel[i, k : k + window + 1].mean(0) for k in range(a.num_steps - window)]
            )[ok]
            vel_err.append(np.linalg.norm(disp - mean_vel, axis=1))
            moving = np.linalg.norm(disp, axis=1) > 3.0
            h = a.heading[i, :-window][ok][moving]
            d = np.arctan2(disp[moving, 1], disp[moving, 0])
            head_err.append(np.abs(np.angle(np.exp(1j * (d - h)))))
    vel_err, head_err = np.concatenate(vel_err), np.concatenate(head_err)
    vel_err = vel_err[np.isfinite(vel_err)]
    assert np.median(vel_err) < 0.15 and np.percentile(vel_err, 95) < 0.6
    assert np.median(head_err) < 0.05 and np.percentile(head_err, 95) < 0.3


def test_futures_are_learnable_not_constant_velocity_nor_noise(scenes):
    """Constant-velocity extrapolation is off by 0.1-5 m per second of horizon on average
    (0.3-15 m over INTERACTION's 3 s): futures are neither trivial nor noise."""
    fde = []
    horizon_s = scenes[0].num_future * scenes[0].dt
    for scene in scenes:
        a, c = scene.agents, scene.current_step
        for i in _target_rows(scene):
            last = c + 1 + np.flatnonzero(a.valid[i, c + 1 :])[-1]
            predicted = a.xy[i, c] + a.vel[i, c] * (last - c) * scene.dt
            fde.append(np.linalg.norm(predicted - a.xy[i, last]))
    fde = np.array(fde)
    assert 0.1 * horizon_s < fde.mean() < 5.0 * horizon_s
    assert (fde < 0.3 * horizon_s).mean() > 0.05, "some futures are nearly constant velocity"
    assert (fde > 1.5 * horizon_s).mean() > 0.05, "some futures turn, brake or accelerate"


def _approach_lane(scene: Scene, i: int) -> int | None:
    """The approach lane a vehicle is driving along at the current step, if any."""
    a, c = scene.agents, scene.current_step
    p, h = a.xy[i, c], a.heading[i, c]
    for lane in scene.lanes:
        if lane_role(lane.id) != LaneRole.APPROACH:
            continue
        d = np.linalg.norm(lane.centerline - p, axis=1)
        k = int(np.argmin(d))
        step = np.diff(lane.centerline[max(k - 1, 0) : k + 2], axis=0).mean(0)
        if d[k] < 1.2 and np.cos(np.arctan2(step[1], step[0]) - h) > 0.9:
            return lane.id
    return None


def test_same_approach_lane_has_several_turn_outcomes(intersection_scenes):
    """Approach lanes are named alike in every scene (arm, lane); targets on the same one
    turn left, go straight or turn right: the history does not give the future away."""
    outcomes: dict[int, list[str]] = {}
    for scene in intersection_scenes:
        a, c = scene.agents, scene.current_step
        for i in _target_rows(scene):
            lane = _approach_lane(scene, i)
            last = c + 1 + np.flatnonzero(a.valid[i, c + 1 :])[-1]
            if lane is None or np.linalg.norm(a.xy[i, last] - a.xy[i, c]) < 5.0:
                continue
            turn = np.angle(np.exp(1j * (a.heading[i, last] - a.heading[i, c])))
            kind = "left" if turn > 0.7 else "right" if turn < -0.7 else "straight"
            outcomes.setdefault(lane, []).append(kind)
    kinds = {lane: set(v) for lane, v in outcomes.items()}
    assert sum(len(k) == 3 for k in kinds.values()) >= 2
    assert all(len(kinds[lane]) >= 2 for lane, v in outcomes.items() if len(v) >= 20)


def _relative_to_lane_end(scene: Scene, lane) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance (m) of every agent position [N, T] past the end of a lane along its
    direction, and whether it is within 1.5 m of the lane's axis there."""
    end, before = lane.centerline[-1], lane.centerline[-2]
    forward = (end - before) / np.linalg.norm(end - before)
    rel = scene.agents.xy - end
    beside = np.abs(rel @ np.array([-forward[1], forward[0]])) < 1.5
    return rel @ forward, beside


def test_vehicles_wait_at_red_lights(intersection_scenes):
    checked = 0
    for scene in intersection_scenes:
        a, c = scene.agents, scene.current_step
        for lane in scene.lanes:
            if not (lane.light == LightState.STOP).all():
                continue
            along, beside = _relative_to_lane_end(scene, lane)
            along, beside = along[:, : c + 1], beside[:, : c + 1]
            on_lane = beside & (along < 0.0) & (along > -30.0)
            for i in np.flatnonzero(on_lane.any(axis=1) & (a.types == AgentType.VEHICLE)):
                later = along[i, np.flatnonzero(on_lane[i])[0] :]
                assert not (later[np.isfinite(later)] > 2.0).any(), (scene.scene_id, lane.id)
                checked += 1
    assert checked > 20


def test_vehicles_cross_stop_lines_slowly(intersection_scenes):
    """Whoever crosses a stop line came to a stop just before it."""
    speeds = []
    for scene in intersection_scenes:
        a = scene.agents
        speed = np.linalg.norm(a.vel, axis=-1)
        vehicles = (a.types == AgentType.VEHICLE)[:, None]
        for lane in scene.lanes:
            if lane.stop_controlled:
                along, beside = _relative_to_lane_end(scene, lane)
                cross = beside[:, :-1] & (along[:, :-1] < 0.0) & (along[:, 1:] >= 0.0)
                speeds += speed[:, :-1][cross & vehicles].tolist()
    assert len(speeds) > 10
    assert max(speeds) < 6.0


def _nearest_lane(lanes: list, point: np.ndarray):
    return min(lanes, key=lambda lane: np.linalg.norm(lane.centerline - point, axis=1).min())


def test_vehicles_sometimes_change_lanes_on_roads():
    cfg = dataclasses.replace(INTERACTION_LIKE, layouts=(("road", 1.0),))
    changes = 0
    for scene in generate(30, "train", seed=3, cfg=cfg):
        a = scene.agents
        lanes = [lane for lane in scene.lanes if lane_role(lane.id) == LaneRole.ROAD]
        for i in np.flatnonzero(a.types == AgentType.VEHICLE):
            seen = np.flatnonzero(a.valid[i])
            first = _nearest_lane(lanes, a.xy[i, seen[0]])
            last = _nearest_lane(lanes, a.xy[i, seen[-1]])
            if first.id != last.id:
                assert last.id in first.left + first.right, "changes go to a neighbour lane"
                changes += 1
    assert changes >= 5
