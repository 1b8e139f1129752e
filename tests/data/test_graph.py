"""Graph building and padding: shapes, invariances, masks, radius and cap rules, truncation,
lane splitting, interpolation."""

from __future__ import annotations

import dataclasses
import pathlib

import chex
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hdgt_jax import scene as scene_lib
from hdgt_jax.batch import collate
from hdgt_jax.data import graph as graph_module
from hdgt_jax.data import polylines as pl
from hdgt_jax.data.graph import agent_radius, build_graph
from hdgt_jax.data.graph_config import GraphConfig
from hdgt_jax.enums import (
    AGENT_FEATURES,
    EDGE_TYPES,
    AgentType,
    BoundaryType,
    EdgeType,
    LaneType,
    LightState,
)
from hdgt_jax.ops import geometry
from hdgt_jax.scene import Agents, Lane, Scene
from tests.scene_factory import random_scene, transform_scene

SMALL = GraphConfig(
    max_agents=8,
    max_lanes=16,
    max_signs=6,
    lane_points=10,
    sign_points=8,
    lane_split_m=15.0,
    max_in_edges={**GraphConfig().max_in_edges, "lane2agent": 6, "agent2agent": 4},
)
ROOMY = dataclasses.replace(
    SMALL, max_agents=64, max_lanes=128, max_signs=64, max_in_edges={k: 64 for k in EDGE_TYPES}
)
seeds = st.integers(0, 2**31 - 1)


def _graph64(scene, cfg=SMALL):
    """The float64 graph with its reference poses in the scene's own (global) frame, which
    the tests compare with: graph building makes them relative to ``scene_origin``."""
    g = build_graph(scene, cfg, float_dtype=np.float64)
    refs = {}
    for node in ("agent", "lane", "sign"):
        ref = np.array(getattr(g, f"{node}_ref"))
        ref[..., :2] += g.scene_origin
        refs[f"{node}_ref"] = ref
    return g.replace(**refs)


def test_shapes_and_dtypes_of_graph_and_batch():
    g = build_graph(random_scene(1), SMALL, scene_index=3)
    g.validate()
    a, h, f = SMALL.max_agents, SMALL.num_history, SMALL.num_future
    chex.assert_shape(g.agent_hist, (a, h, len(AGENT_FEATURES)))
    chex.assert_shape(g.agent_future, (a, f, 2))
    chex.assert_shape(g.lane_points, (SMALL.max_lanes, SMALL.lane_points, 2))
    chex.assert_shape(g.sign_points, (SMALL.max_signs, SMALL.sign_points, 2))
    for name in EDGE_TYPES:
        dst = {"agent": a, "lane": SMALL.max_lanes, "sign": SMALL.max_signs}[EdgeType(name).dst]
        chex.assert_shape(g.edges[name].src, (dst, SMALL.max_in_edges[name]))
        chex.assert_shape(g.edges[name].pose, (dst, SMALL.max_in_edges[name], 4))
    assert int(g.scene_index) == 3
    batch = collate([g, build_graph(random_scene(2), SMALL, scene_index=4)])
    batch.validate()
    chex.assert_shape(batch.agent_hist, (2, a, h, len(AGENT_FEATURES)))
    chex.assert_shape(batch.edges["lane_next"].mask, (2, SMALL.max_lanes, 4))
    np.testing.assert_array_equal(batch.scene_index, [3, 4])


@settings(max_examples=12, deadline=None)
@given(
    seed=seeds, rotation=st.floats(-np.pi, np.pi), tx=st.floats(-5e3, 5e3), ty=st.floats(-5e3, 5e3)
)
def test_rigid_transform_leaves_features_and_delta_pose_unchanged(seed, rotation, tx, ty):
    scene = random_scene(seed)
    g0 = _graph64(scene)
    g1 = _graph64(transform_scene(scene, rotation, (tx, ty)))
    for field in ("agent_hist", "agent_future", "lane_points", "sign_points"):
        np.testing.assert_allclose(getattr(g1, field), getattr(g0, field), atol=1e-6, err_msg=field)
    for name in EDGE_TYPES:
        np.testing.assert_array_equal(g1.edges[name].src, g0.edges[name].src, err_msg=name)
        np.testing.assert_array_equal(g1.edges[name].mask, g0.edges[name].mask, err_msg=name)
        np.testing.assert_allclose(
            g1.edges[name].pose, g0.edges[name].pose, atol=1e-6, err_msg=name
        )
    for node in ("agent", "lane", "sign"):
        mask = getattr(g0, f"{node}_mask")
        moved = geometry.transform_poses(getattr(g0, f"{node}_ref")[mask], rotation, (tx, ty))
        got = getattr(g1, f"{node}_ref")[mask]
        np.testing.assert_allclose(got[:, :2], moved[:, :2], atol=1e-6)
        np.testing.assert_allclose(geometry.wrap_angle(got[:, 2] - moved[:, 2]), 0, atol=1e-9)


def _node_counts(g):
    return {
        "agent": int(g.agent_mask.sum()),
        "lane": int(g.lane_mask.sum()),
        "sign": int(g.sign_mask.sum()),
    }


def _candidates(scene, g, etype: EdgeType):
    """Independent reference: bool [N_dst, N_src] over real nodes, and distances."""
    n = _node_counts(g)
    refs = {k: getattr(g, f"{k}_ref")[: n[k]] for k in n}
    dist = np.linalg.norm(refs[etype.dst][:, None, :2] - refs[etype.src][None, :, :2], axis=-1)
    row = {int(i): r for r, i in enumerate(scene.agents.ids)}
    rows = [row[int(i)] for i in g.agent_id[: n["agent"]]]
    h = scene.num_history
    speed = []
    for r in rows:
        last = np.flatnonzero(scene.agents.valid[r, :h])[-1]
        speed.append(np.linalg.norm(scene.agents.vel[r, last]))
    agents = {"speed": np.array(speed), "type": g.agent_type[: n["agent"]]}
    eps = agent_radius(agents, SMALL, scene.dt * scene.num_future)
    if etype == EdgeType.AGENT2AGENT:  # symmetric: either agent's radius links both ways
        return (dist < eps[:, None]) | (dist < eps[None, :]), dist
    return dist < (eps[:, None] if etype.dst == "agent" else eps[None, :]), dist


@settings(max_examples=12, deadline=None)
@given(seed=seeds)
def test_masks_radius_rule_cap_order_and_truncation_counts(seed):
    scene = random_scene(seed, num_agents=14, num_lanes=10, num_signs=8)
    g = _graph64(scene)
    n = _node_counts(g)
    sizes = {"agent": SMALL.max_agents, "lane": SMALL.max_lanes, "sign": SMALL.max_signs}
    for name in EDGE_TYPES:
        et, e = EdgeType(name), g.edges[name]
        # Valid slots point at real sources and live on real destinations.
        assert (e.src[e.mask] < n[et.src]).all(), name
        assert not e.mask[n[et.dst] :].any(), name
        # Padded slots are safe: index 0, identity pose.
        assert (e.src[~e.mask] == 0).all() and (e.src < sizes[et.src]).all()
        np.testing.assert_array_equal(e.pose[~e.mask], np.tile([0, 0, 1, 0], ((~e.mask).sum(), 1)))
        if et.value.startswith("lane_"):
            continue
        candidate, dist = _candidates(scene, g, et)
        kept = np.zeros_like(candidate)
        rows, slots = np.nonzero(e.mask)
        kept[rows, e.src[rows, slots]] = True
        assert (candidate | ~kept).all(), f"{name}: an edge breaks the radius rule"
        assert int(g.num_truncated[name]) == int(candidate.sum() - kept.sum()), name
        for v in range(n[et.dst]):
            cut = candidate[v] & ~kept[v]
            if cut.any():
                assert dist[v, kept[v]].max() <= dist[v, cut].min() + 1e-9, name
                assert kept[v].sum() == SMALL.max_in_edges[name]
        # Slots are nearest first.
        if n[et.src]:
            d = np.take_along_axis(dist, e.src[: n[et.dst]], 1)
            both = e.mask[: n[et.dst], 1:] & e.mask[: n[et.dst], :-1]
            assert (np.diff(d, axis=1)[both] >= -1e-9).all(), name


def _two_agent_scene(gap_m: float, vehicle_speed: float):
    """A static pedestrian (the target) and a vehicle ``gap_m`` ahead, no map."""
    t, h = 40, 10
    xy = np.zeros((2, t, 2))
    xy[1, :, 0] = gap_m
    vel = np.zeros((2, t, 2))
    vel[1, :, 0] = vehicle_speed  # the reported velocity decides the radius
    agents = Agents(
        ids=np.array([1, 2]),
        types=np.array([AgentType.PEDESTRIAN, AgentType.VEHICLE], np.int32),
        xy=xy,
        vel=vel,
        heading=np.zeros((2, t)),
        length=np.full((2, t), 1.0),
        width=np.full((2, t), 1.0),
        valid=np.ones((2, t), bool),
        is_target=np.array([True, False]),
    )
    return Scene("two-agents", 0.1, h - 1, agents)


@pytest.mark.parametrize("gap_m", [20.0, 45.0])
def test_agent_agent_edges_are_symmetric_with_the_larger_radius(gap_m):
    # Pedestrian radius: 10 m (standing); vehicle radius: 10 m/s * 3 s + 30 m = 60 m. Both
    # gaps are outside the pedestrian's radius and inside the vehicle's, so both agents hear
    # each other (paper Alg. 1); a one-sided rule would cut the vehicle -> pedestrian edge.
    g = _graph64(_two_agent_scene(gap_m, vehicle_speed=10.0), ROOMY)
    e = g.edges["agent2agent"]
    ped, veh = (int(np.flatnonzero(g.agent_id == i)[0]) for i in (1, 2))
    heard_by = {v: set(e.src[v][e.mask[v]].tolist()) for v in (ped, veh)}
    assert heard_by[ped] == {ped, veh}
    assert heard_by[veh] == {ped, veh}
    # Beyond both radii neither hears the other.
    far = _graph64(_two_agent_scene(70.0, vehicle_speed=10.0), ROOMY).edges["agent2agent"]
    assert far.mask.sum() == 2  # the two self-loops


@settings(max_examples=6, deadline=None)
@given(seed=seeds)
def test_agent_agent_adjacency_is_symmetric_without_a_cap(seed):
    g = _graph64(random_scene(seed, num_agents=14), ROOMY)
    e = g.edges["agent2agent"]
    n = int(g.agent_mask.sum())
    adj = np.zeros((n, n), bool)
    rows, slots = np.nonzero(e.mask)
    adj[rows, e.src[rows, slots]] = True
    np.testing.assert_array_equal(adj, adj.T)


@settings(max_examples=10, deadline=None)
@given(seed=seeds)
def test_node_truncation_keeps_targets_and_nearest_and_counts_cuts(seed):
    scene = random_scene(seed, num_agents=20, num_lanes=12, num_signs=10)
    small, roomy = _graph64(scene), _graph64(scene, ROOMY)
    targets = scene.agents.ids[scene.agents.is_target]
    assert set(targets) <= set(small.agent_id[small.agent_mask])
    target_xy = small.agent_ref[small.agent_is_target][:, :2]

    def dist(refs):
        return np.linalg.norm(refs[:, None, :2] - target_xy[None], axis=-1).min(1)

    for node, key in (("agent", "agents"), ("lane", "lanes"), ("sign", "signs")):
        total = int(getattr(roomy, f"{node}_mask").sum())
        kept = int(getattr(small, f"{node}_mask").sum())
        assert int(small.num_truncated[key]) == total - kept
        assert int(roomy.num_truncated[key]) == 0
        # Every kept non-target node is at least as near to the targets as every cut one.
        all_refs = getattr(roomy, f"{node}_ref")[:total]
        kept_refs = getattr(small, f"{node}_ref")[:kept]
        is_kept = (np.abs(all_refs[:, None] - kept_refs[None]).max(-1) < 1e-9).any(1)
        if node == "agent":
            is_kept_nt = is_kept & ~roomy.agent_is_target[:total]
            cut = ~is_kept
        else:
            is_kept_nt, cut = is_kept, ~is_kept
        if cut.any() and is_kept_nt.any():
            assert dist(all_refs[is_kept_nt]).max() <= dist(all_refs[cut]).min() + 1e-6


def test_truncation_keeps_the_ego_agent():
    scene = random_scene(21, num_agents=20)
    a = scene.agents
    d = np.linalg.norm(
        a.xy[:, scene.current_step] - a.xy[a.is_target, scene.current_step][0], axis=-1
    )
    # The non-target agent farthest from the first target is the ego: padding keeps it.
    candidates = np.flatnonzero(~a.is_target & a.valid[:, scene.current_step])
    ego = candidates[np.argmax(d[candidates])]
    scene = _agents_with(scene, is_ego=np.arange(a.num) == ego)
    g = _graph64(scene)
    assert int(g.num_truncated["agents"]) > 0
    row = np.flatnonzero(g.agent_id == a.ids[ego])
    assert len(row) == 1 and g.agent_is_ego[row[0]] and g.agent_is_ego.sum() == 1
    assert not _graph64(random_scene(21, num_agents=20)).agent_is_ego.any()


def test_too_many_targets_is_an_error():
    scene = random_scene(5, num_agents=12)
    a = dataclasses.replace(
        scene.agents,
        is_target=np.ones(12, bool),
        valid=np.ones_like(scene.agents.valid),
        xy=np.nan_to_num(scene.agents.xy),
    )
    with pytest.raises(ValueError, match="max_agents"):
        build_graph(dataclasses.replace(scene, agents=a), SMALL)


def test_targets_beyond_max_targets_are_an_error_and_the_bound_changes_no_graph():
    scene = random_scene(5, num_agents=6)
    targets = np.zeros(6, bool)
    targets[[1, 3, 4]] = True
    a = dataclasses.replace(
        scene.agents,
        is_target=targets,
        valid=np.ones_like(scene.agents.valid),
        xy=np.nan_to_num(scene.agents.xy),
    )
    scene = dataclasses.replace(scene, agents=a)
    bounded = build_graph(scene, dataclasses.replace(SMALL, max_targets=3))
    chex.assert_trees_all_equal(bounded, build_graph(scene, SMALL))
    with pytest.raises(ValueError, match=r"'agents.is_target': 3 targets exceed max_targets=2"):
        build_graph(scene, dataclasses.replace(SMALL, max_targets=2))
    with pytest.raises(ValueError, match=r"GraphConfig.max_targets must be in \[0, max_agents=8\]"):
        dataclasses.replace(SMALL, max_targets=9)


def test_max_targets_is_in_the_cache_key_only_when_set():
    from hdgt_jax.data.cache.store import cache_key

    class Source:
        def describe(self):
            return {"name": "fixed"}

    # The key of a config without a bound is the key it had before the field existed.
    before = dataclasses.make_dataclass(
        "GraphConfigBefore",
        [(f.name, f.type) for f in dataclasses.fields(GraphConfig) if f.name != "max_targets"],
    )
    unbounded = {k: v for k, v in dataclasses.asdict(SMALL).items() if k != "max_targets"}
    assert cache_key(Source(), SMALL) == cache_key(Source(), before(**unbounded))
    assert cache_key(Source(), SMALL) != cache_key(
        Source(), dataclasses.replace(SMALL, max_targets=2)
    )


@settings(max_examples=8, deadline=None)
@given(seed=seeds)
def test_more_padding_changes_no_real_content(seed):
    scene = random_scene(seed, num_agents=6, num_lanes=4, num_signs=3)
    bigger = dataclasses.replace(
        ROOMY, max_in_edges={k: v + 3 for k, v in ROOMY.max_in_edges.items()}
    )
    g0, g1 = _graph64(scene, ROOMY), _graph64(scene, bigger)
    for field in (
        "agent_hist",
        "agent_ref",
        "agent_future",
        "lane_points",
        "lane_ref",
        "sign_points",
        "sign_ref",
    ):
        x0 = getattr(g0, field)
        np.testing.assert_array_equal(getattr(g1, field)[: len(x0)], x0)
    for name in EDGE_TYPES:
        e0, e1 = g0.edges[name], g1.edges[name]
        k = e0.src.shape[1]
        np.testing.assert_array_equal(e1.src[: len(e0.src), :k], e0.src)
        np.testing.assert_array_equal(e1.mask[: len(e0.src), :k], e0.mask)
        assert not e1.mask[:, k:].any() and not e1.mask[len(e0.src) :].any()


def _global_piece(g, p):
    return geometry.to_global(g.lane_points[p], g.lane_ref[p])


def _one_lane_scene(lanes):
    scene = random_scene(0, num_agents=2, num_lanes=0, num_signs=0)
    return dataclasses.replace(scene, lanes=tuple(lanes))


@settings(max_examples=20, deadline=None)
@given(length=st.floats(1.0, 200.0), split=st.floats(3.0, 40.0), n_pts=st.integers(2, 50))
def test_split_pieces_are_short_cover_the_line_and_are_resampled_along_it(length, split, n_pts):
    s = np.sort(np.concatenate([[0.0, length], np.linspace(0, length, n_pts)[1:-1]]))
    line = np.stack([s, 0.01 * s**1.5], -1)
    total = pl.arc_length(line)[-1]
    pieces = pl.split_and_resample(line, split, 7)
    n = len(pieces.cuts) - 1
    assert n == max(1, int(np.ceil(total / split - 1e-9)))
    assert np.diff(pieces.cuts).max() <= split + 1e-9
    np.testing.assert_allclose(pieces.cuts[[0, -1]], [0.0, total], atol=1e-9)
    np.testing.assert_allclose(pieces.first[0], line[0])
    np.testing.assert_allclose(pieces.last[-1], line[-1])
    np.testing.assert_allclose(pieces.last[:-1], pieces.first[1:])  # shared cut points
    np.testing.assert_allclose(pieces.points[:, 0], pieces.first)
    np.testing.assert_allclose(pieces.points[:, -1], pieces.last)
    # Samples equally spaced in arc length: on this gently curved line each chord is at most
    # (and nearly) the piece's length / 6.
    chords = np.linalg.norm(np.diff(pieces.points, axis=1), axis=-1)  # [n, 6]
    expected = np.broadcast_to(np.diff(pieces.cuts)[:, None] / 6, chords.shape)
    np.testing.assert_allclose(chords, expected, rtol=1e-2)
    # Reference: the middle point in arc length, the first -> last direction.
    mid = pl.interpolate_at(line, (pieces.cuts[:-1] + pieces.cuts[1:]) / 2)
    np.testing.assert_allclose(pieces.reference[:, :2], mid)
    d = pieces.last - pieces.first
    np.testing.assert_allclose(pieces.reference[:, 2], np.arctan2(d[:, 1], d[:, 0]))


def test_lane_pieces_chain_through_prev_next_and_keep_lane_topology():
    straight = np.stack([np.linspace(0, 100, 40), np.zeros(40)], -1)
    lanes = [
        Lane(id=7, centerline=straight, next=(9,)),
        Lane(id=9, centerline=straight + [100, 0], prev=(7,)),
    ]
    g = _graph64(_one_lane_scene(lanes), ROOMY)
    n = int(g.lane_mask.sum())
    assert n == 2 * int(np.ceil(100 / ROOMY.lane_split_m))
    nxt, prv = g.edges["lane_next"], g.edges["lane_prev"]
    # Walk the next chain from the first piece: it visits every piece in order, once.
    order, p = [0], 0
    while nxt.mask[p].any():
        assert nxt.mask[p].sum() == 1
        p = int(nxt.src[p][nxt.mask[p]][0])
        order.append(p)
    assert order == list(range(n))
    for u, v in zip(order[:-1], order[1:], strict=True):
        np.testing.assert_allclose(_global_piece(g, u)[-1], _global_piece(g, v)[0], atol=1e-9)
        assert prv.mask[v].sum() == 1 and prv.src[v][prv.mask[v]][0] == u
    np.testing.assert_allclose(_global_piece(g, 0)[0], [0, 0], atol=1e-9)
    np.testing.assert_allclose(_global_piece(g, n - 1)[-1], [200, 0], atol=1e-9)
    assert not prv.mask[0].any() and not nxt.mask[n - 1].any()


def test_left_right_relations_land_on_overlapping_pieces():
    xs = np.linspace(0, 100, 60)
    right = np.stack([xs, np.zeros_like(xs)], -1)
    left = np.stack([xs[:45] + 7.0, np.full(45, 3.5)], -1)  # shorter, shifted: other cut points
    lanes = [Lane(id=1, centerline=right, left=(2,)), Lane(id=2, centerline=left, right=(1,))]
    g = _graph64(_one_lane_scene(lanes), ROOMY)
    spans = {}
    for p in range(int(g.lane_mask.sum())):
        pts = _global_piece(g, p)
        spans[p] = (pts[0, 0], pts[-1, 0])
    for name in ("lane_left", "lane_right"):
        e = g.edges[name]
        assert e.mask.any()
        for v, k in zip(*np.nonzero(e.mask), strict=True):
            u = int(e.src[v, k])
            (a0, a1), (b0, b1) = spans[u], spans[v]
            assert min(a1, b1) - max(a0, b0) > 0, (name, u, v)
            assert abs(_global_piece(g, u)[0, 1] - _global_piece(g, v)[0, 1]) == pytest.approx(3.5)
    # Each piece of the right lane that lies beside the left lane has a left neighbour.
    left_e = g.edges["lane_left"]
    for p, (a0, a1) in spans.items():
        beside = _global_piece(g, p)[0, 1] == 0 and min(a1, 7 + xs[44]) - max(a0, 7) > 1e-6
        assert left_e.mask[p].any() == beside


def test_left_right_edges_stay_inside_the_stretch_the_map_states():
    """Two parallel 100 m lanes that the map calls neighbours along x in [30, 60] only (as a
    Waymo LaneNeighbor's index ranges do): only pieces meeting that stretch on both lanes
    are joined; without the span every piece pair beside each other is."""
    xs = np.linspace(0, 100, 101)
    right = np.stack([xs, np.zeros_like(xs)], -1)
    left = np.stack([xs, np.full_like(xs, 3.5)], -1)
    cfg = dataclasses.replace(ROOMY, lane_split_m=10.0)

    def left_edges(span):
        spans = {} if span is None else {2: span}
        lanes = [
            Lane(id=1, centerline=right, left=(2,), neighbor_spans=spans),
            Lane(id=2, centerline=left, right=(1,)),
        ]
        g = _graph64(_one_lane_scene(lanes), cfg)
        e = g.edges["lane_left"]
        x = {p: (_global_piece(g, p)[0, 0], _global_piece(g, p)[-1, 0]) for p in range(20)}
        return [(x[v], x[int(e.src[v, k])]) for v, k in zip(*np.nonzero(e.mask), strict=True)]

    assert len(left_edges(None)) == 10
    # The repair pass mirrors the span onto lane 2's right link (tests/data/test_repair.py).
    got = left_edges((30.0, 60.0, 30.0, 60.0))
    assert sorted(piece[0] for piece, _ in got) == pytest.approx([30.0, 40.0, 50.0])
    for (a0, a1), (b0, b1) in got:
        assert min(a1, b1) - max(a0, b0) > 0
    # The neighbour's stretch counts too: lane 2 only from x = 50 on.
    got = left_edges((30.0, 60.0, 50.0, 100.0))
    assert [piece[0] for piece, _ in got] == pytest.approx([50.0])
    # A one-point stretch joins the pieces that hold it.
    assert len(left_edges((45.0, 45.0, 45.0, 45.0))) == 1


def test_lane_pieces_carry_boundaries_speed_limit_and_intersection():
    xs = np.linspace(0, 60, 61)
    line = np.stack([xs, np.zeros_like(xs)], -1)
    lane = Lane(
        id=1,
        centerline=line,
        speed_limit=13.4,
        is_intersection=True,
        left_boundary=(
            (0.0, 25.0, int(BoundaryType.BROKEN)),
            (25.0, 60.0, int(BoundaryType.SOLID)),
        ),
        right_boundary=((40.0, 60.0, int(BoundaryType.ROAD_EDGE)),),
    )
    plain = Lane(id=2, centerline=line + [0, 50])
    cfg = dataclasses.replace(ROOMY, lane_split_m=20.0)
    g = build_graph(_one_lane_scene([lane, plain]), cfg)
    n = int(g.lane_mask.sum())
    assert n == 6
    # Pieces [0, 20], [20, 40], [40, 60]: middles 10, 30, 50.
    np.testing.assert_array_equal(
        g.lane_boundary[:n],
        [[2, 0], [3, 0], [3, 7], [0, 0], [0, 0], [0, 0]],
    )
    np.testing.assert_allclose(g.lane_speed_limit[:n], [13.4] * 3 + [0.0] * 3, rtol=1e-6)
    np.testing.assert_array_equal(g.lane_intersection[:n], [True] * 3 + [False] * 3)
    assert not g.lane_intersection[n:].any() and not g.lane_boundary[n:].any()


def test_bad_lane_attributes_name_lane_and_field():
    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    base = _one_lane_scene([Lane(id=4, centerline=line)])
    for changes, field, message in (
        ({"speed_limit": -1.0}, "speed_limit", "finite speed"),
        ({"speed_limit": float("nan")}, "speed_limit", "finite speed"),
        ({"is_intersection": 1}, "is_intersection", "expected a bool"),
        ({"left_boundary": ((0.0, 5.0, 99),)}, "left_boundary", "unknown boundary type id 99"),
        ({"right_boundary": ((5.0, 1.0, 2),)}, "right_boundary", "start before it ends"),
        ({"neighbor_spans": {9: (0.0, 1.0, 0.0, 1.0)}}, "neighbor_spans", "not a left or right"),
        ({"left_boundary": ((0.0, True, 2),)}, "left_boundary", "finite numbers"),
        ({"left_boundary": ((0.0, "5", 2),)}, "left_boundary", "finite numbers"),
        ({"left_boundary": ((0.0, np.inf, 2),)}, "left_boundary", "finite numbers"),
        ({"left_boundary": ((0.0, 5.0),)}, "left_boundary", "expected 3 numbers"),
        ({"right": (5,), "neighbor_spans": {5: (0.0, 1.0, 2.0, 1.0)}}, "neighbor_spans", "start"),
        ({"right": (5,), "neighbor_spans": {5: (0.0, 1.0, 2.0)}}, "neighbor_spans", "4 numbers"),
    ):
        lanes = (dataclasses.replace(base.lanes[0], **changes),)
        if "right" in changes:
            lanes += (Lane(id=5, centerline=line + [0, 3.5]),)
        with pytest.raises(ValueError, match=f"lanes\\[4\\].{field}.*{message}"):
            dataclasses.replace(base, lanes=lanes).validate()


def test_well_formed_lane_attributes_of_any_number_type_pass_the_fast_check():
    """Every map's lanes are first checked at once (``scene._lanes_pass``); numpy scalars
    and lists are as good as Python numbers and tuples there and in the lane-by-lane
    checks."""
    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    lanes = (
        Lane(
            id=4,
            centerline=line,
            right=(5,),
            speed_limit=np.float32(13.4),
            is_intersection=np.bool_(True),
            left_boundary=((np.float64(0.0), np.float32(5.0), np.int64(2)), [5.0, 10.0, 3]),
            neighbor_spans={5: (0.0, 10, np.float32(0.0), 10.0)},
        ),
        Lane(id=5, centerline=line + [0, 3.5], left=(4,)),
    )
    scene = dataclasses.replace(_one_lane_scene([]), lanes=lanes)
    ids = {lane.id for lane in lanes}
    assert scene_lib._lanes_pass(
        scene, ids, {int(v) for v in LaneType}, {int(v) for v in LightState}
    )
    scene.validate()


def test_missing_observed_steps_are_interpolated_and_flagged():
    scene = random_scene(3, num_agents=4, missing_prob=0.0)
    a = scene.agents
    valid = a.valid.copy()
    valid[0, 4] = False
    valid[0, 0] = False
    xy = a.xy.copy()
    xy[0, 4] = np.nan
    scene = dataclasses.replace(scene, agents=dataclasses.replace(a, valid=valid, xy=xy))
    g = _graph64(scene, ROOMY)
    row = int(np.flatnonzero(g.agent_id == a.ids[0])[0])
    hist = g.agent_hist[row]
    np.testing.assert_array_equal(hist[:, 8], valid[0, : scene.num_history])
    np.testing.assert_allclose(hist[4, :2], (hist[3, :2] + hist[5, :2]) / 2, atol=1e-9)
    np.testing.assert_allclose(hist[0, :2], hist[1, :2], atol=1e-12)
    # Future labels are in the agent frame and map back onto the scene.
    fut = geometry.to_global(g.agent_future[row], g.agent_ref[row])
    m = g.agent_future_mask[row]
    np.testing.assert_allclose(fut[m], a.xy[0, scene.num_history :][m], atol=1e-9)
    assert np.isfinite(g.agent_hist).all() and np.isfinite(g.agent_future).all()


def test_agents_unseen_at_the_current_step_are_extrapolated_and_flagged():
    scene = random_scene(3, num_agents=4, missing_prob=0.0)
    a = scene.agents
    h, dt = scene.num_history, scene.dt
    row_in = int(np.flatnonzero(~a.is_target)[0])
    valid = a.valid.copy()
    valid[row_in, h - 3 : h] = False  # last seen two steps before the current one
    scene = dataclasses.replace(scene, agents=dataclasses.replace(a, valid=valid))
    g = _graph64(scene, ROOMY)
    row = int(np.flatnonzero(g.agent_id == a.ids[row_in])[0])
    last = h - 4
    expected_xy = a.xy[row_in, last] + 3 * dt * a.vel[row_in, last]
    np.testing.assert_allclose(g.agent_ref[row, :2], expected_xy, atol=1e-9)
    np.testing.assert_allclose(g.agent_ref[row, 2], geometry.wrap_angle(a.heading[row_in, last]))
    hist = g.agent_hist[row]
    col = {name: i for i, name in enumerate(AGENT_FEATURES)}
    np.testing.assert_array_equal(hist[:, col["extrapolated"]], np.arange(h) > last)
    np.testing.assert_array_equal(hist[:, col["valid"]], valid[row_in, :h])
    # The carried-on steps follow the last velocity and end at the reference (the origin).
    path = geometry.to_global(hist[last:, :2], g.agent_ref[row])
    expected = a.xy[row_in, last] + np.outer(np.arange(4) * dt, a.vel[row_in, last])
    np.testing.assert_allclose(path, expected, atol=1e-9)
    np.testing.assert_allclose(hist[-1, :2], 0.0, atol=1e-9)
    # Future labels are relative to the extrapolated pose and map back onto the scene.
    fut = geometry.to_global(g.agent_future[row], g.agent_ref[row])
    m = g.agent_future_mask[row]
    np.testing.assert_allclose(fut[m], a.xy[row_in, h:][m], atol=1e-9)
    # Agents observed at the current step are not flagged.
    others = g.agent_mask & (np.arange(len(g.agent_mask)) != row)
    assert not g.agent_hist[others][..., col["extrapolated"]].any()


def test_unobserved_agents_are_counted():
    scene = random_scene(4, num_agents=6, missing_prob=0.0)
    a = scene.agents
    non_target = int(np.flatnonzero(~a.is_target)[0])
    valid = a.valid.copy()
    valid[non_target, : scene.num_history] = False
    g = _graph64(dataclasses.replace(scene, agents=dataclasses.replace(a, valid=valid)), ROOMY)
    assert int(g.num_truncated["agents_unobserved"]) == 1
    assert int(g.agent_mask.sum()) == 5
    assert a.ids[non_target] not in g.agent_id


# ----------------------------------------------------------------------------------------
# Bad input
# ----------------------------------------------------------------------------------------


def _agents_with(scene: Scene, **changes) -> Scene:
    return dataclasses.replace(scene, agents=dataclasses.replace(scene.agents, **changes))


def _bad_cases():
    s = random_scene(11, num_agents=5, num_lanes=4, num_signs=2, missing_prob=0.0)
    a = s.agents
    nan_xy = a.xy.copy()
    nan_xy[1, 2, 0] = np.nan
    inf_heading = a.heading.copy()
    inf_heading[0, 3] = np.inf
    bad_types = a.types.copy()
    bad_types[2] = 17
    empty = dataclasses.replace(
        a,
        **{
            k: getattr(a, k)[:0]
            for k in (
                "ids",
                "types",
                "xy",
                "vel",
                "heading",
                "length",
                "width",
                "valid",
                "is_target",
            )
        },
    )
    lane0 = s.lanes[0]
    return {
        "no agents": (dataclasses.replace(s, agents=empty), "agents.ids"),
        "no target": (_agents_with(s, is_target=np.zeros(5, bool)), "agents.is_target"),
        "nan coordinate": (_agents_with(s, xy=nan_xy), "agents.xy"),
        "inf heading": (_agents_with(s, heading=inf_heading), "agents.heading"),
        "unknown agent type": (_agents_with(s, types=bad_types), "agents.types"),
        "two egos": (_agents_with(s, is_ego=np.arange(5) < 2), "agents.is_ego"),
        "ego as integers": (_agents_with(s, is_ego=np.eye(5, dtype=int)[0]), "agents.is_ego"),
        "ego unseen now": (
            _agents_with(
                s,
                is_ego=np.arange(5) == 0,
                valid=np.where(
                    np.arange(a.num_steps) == s.current_step, np.arange(5)[:, None] > 0, a.valid
                ),
            ),
            "agents.is_ego",
        ),
        "short lane": (
            dataclasses.replace(
                s,
                lanes=(dataclasses.replace(lane0, centerline=lane0.centerline[:1]),) + s.lanes[1:],
            ),
            f"lanes[{lane0.id}]",
        ),
        "short sign": (
            dataclasses.replace(
                s, signs=(dataclasses.replace(s.signs[0], points=s.signs[0].points[:1]),)
            ),
            f"signs[{s.signs[0].id}]",
        ),
        "dangling lane id": (
            dataclasses.replace(s, lanes=(dataclasses.replace(lane0, next=(999,)),) + s.lanes[1:]),
            f"lanes[{lane0.id}].next",
        ),
        "unknown sign type": (
            dataclasses.replace(s, signs=(dataclasses.replace(s.signs[0], sign_type=99),)),
            f"signs[{s.signs[0].id}].sign_type",
        ),
        "inconsistent lengths": (_agents_with(s, heading=a.heading[:, :-1]), "agents.heading"),
        "inconsistent agent count": (_agents_with(s, types=a.types[:-1]), "agents.types"),
        "bad light length": (
            dataclasses.replace(
                s, lanes=(dataclasses.replace(lane0, light=np.zeros(3, np.int32)),) + s.lanes[1:]
            ),
            f"lanes[{lane0.id}].light",
        ),
    }


@pytest.mark.parametrize("case", list(_bad_cases()))
def test_bad_input_names_scene_and_field(case):
    scene, field = _bad_cases()[case]
    with pytest.raises(ValueError) as err:
        build_graph(scene, SMALL)
    assert field in str(err.value) and scene.scene_id in str(err.value)


def test_step_count_mismatch_with_config_is_an_error():
    scene = random_scene(2, num_history=11, num_future=80)
    with pytest.raises(ValueError, match="num_history"):
        build_graph(scene, SMALL)


# Batched helpers: each gives, per polyline / agent / row, the very floats of the one-at-a-time
# computation it replaced (graph building must not change when it gets faster).


def _random_polylines(rng, num):
    """Polylines of 2-60 points at map-scale offsets, some with repeated points."""
    lines = []
    for _ in range(num):
        n = int(rng.integers(2, 60))
        line = np.cumsum(rng.normal(0.0, 3.0, (n, 2)), axis=0) + rng.uniform(-1e4, 1e4, 2)
        if rng.random() < 0.4 and n > 2:
            line = line[np.sort(np.concatenate([np.arange(n), rng.integers(0, n, 3)]))]
        lines.append(line)
    return lines


def test_batched_arc_length_and_interpolation_equal_the_per_polyline_ones():
    rng = np.random.default_rng(0)
    lines = _random_polylines(rng, 25)
    b = pl.batch(lines)
    rows, s = [], []
    for i, line in enumerate(lines):
        cum = pl.arc_length(line)
        np.testing.assert_array_equal(b.cum[b.start[i] : b.start[i] + len(line)], cum)
        # Inside, on vertices, at and beyond both ends.
        q = np.concatenate([rng.uniform(-1.0, cum[-1] + 1.0, 30), cum[:5], [0.0, cum[-1]]])
        rows.append(np.full(len(q), i))
        s.append(q)
    got = pl.interpolate_rows(b, np.concatenate(rows), np.concatenate(s))
    want = np.concatenate([pl.interpolate_at(lines[i], q) for i, q in enumerate(s)])
    np.testing.assert_array_equal(got, want)


def test_batched_split_and_resample_equals_the_per_polyline_one():
    rng = np.random.default_rng(1)
    lines = _random_polylines(rng, 25)
    for split, num in ((7.5, 5), (20.0, 10), (1e3, 2)):
        many = pl.split_and_resample_many(pl.batch(lines), split, num)
        assert len(many.owner) == many.num_pieces.sum()
        for i, line in enumerate(lines):
            one = pl.split_and_resample(line, split, num)
            at = many.owner == i
            assert many.num_pieces[i] == len(one.cuts) - 1
            np.testing.assert_array_equal(many.start[at], one.cuts[:-1])
            np.testing.assert_array_equal(many.end[at], one.cuts[1:])
            for field in ("points", "first", "last", "reference"):
                np.testing.assert_array_equal(getattr(many, field)[at], getattr(one, field))


def test_batched_polygons_equal_the_per_polygon_ones():
    rng = np.random.default_rng(2)
    polygons = [rng.normal(0.0, 5.0, (int(rng.integers(3, 9)), 2)) + 3e3 for _ in range(20)]
    polygons.append(np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]))  # collinear
    refs = pl.polygon_references(polygons)
    shapes = pl.resample_polygons(polygons, 7)
    for i, p in enumerate(polygons):
        np.testing.assert_array_equal(refs[i], pl.polygon_reference(p))
        np.testing.assert_array_equal(shapes[i], pl.resample_polygon(p, 7))


def test_batched_projection_equals_the_per_polyline_one():
    rng = np.random.default_rng(3)
    lines = _random_polylines(rng, 12)
    b = pl.batch(lines)
    rows = rng.integers(0, len(lines), 200)
    # Near their polyline, and exactly on its vertices (ties between two segments).
    query = np.stack([lines[r][rng.integers(len(lines[r]))] for r in rows])
    query[::2] += rng.normal(0.0, 4.0, query[::2].shape)
    got = pl.project_arc_length_rows(b, rows, query)
    want = [pl.project_arc_length(lines[r], query[k : k + 1])[0] for k, r in enumerate(rows)]
    np.testing.assert_array_equal(got, want)


def test_batched_history_fill_and_unwrap_equal_the_per_agent_ones():
    rng = np.random.default_rng(4)
    m, h = 40, 11
    valid = rng.random((m, h)) < 0.5
    valid[np.arange(m), rng.integers(0, h, m)] = True  # at least one valid step per agent
    values = rng.normal(0.0, 10.0, (m, h, 3))
    values[~valid] = np.nan  # never read
    heading = np.where(valid, rng.uniform(-3 * np.pi, 3 * np.pi, (m, h)), np.nan)
    filled = graph_module._interpolate_history(values, valid)
    unwrapped = graph_module._unwrap_valid(heading, valid)
    steps = np.arange(h)
    for i in range(m):
        good = np.flatnonzero(valid[i])
        for c in range(3):
            np.testing.assert_array_equal(
                filled[i, :, c], np.interp(steps, good, values[i, good, c])
            )
        np.testing.assert_array_equal(unwrapped[i, good], np.unwrap(heading[i, good]))
        np.testing.assert_array_equal(unwrapped[i, ~valid[i]], heading[i, ~valid[i]])


def test_nearest_candidates_from_a_matrix_and_from_a_list_agree_ties_by_index():
    rng = np.random.default_rng(5)
    dist = np.round(rng.uniform(0.0, 5.0, (30, 25)), 0)  # many ties
    candidate = rng.random((30, 25)) < 0.4
    rows, cols = np.nonzero(candidate)
    for k in (1, 3, 40):
        index, mask = graph_module.select_nearest(dist, candidate, k)
        from_list = graph_module._nearest_of(rows, cols, dist[rows, cols], 30, k)
        np.testing.assert_array_equal(from_list[0], index)
        np.testing.assert_array_equal(from_list[1], mask)
        for v in range(30):
            nearest = sorted(np.flatnonzero(candidate[v]), key=lambda u: (dist[v, u], u))[:k]
            np.testing.assert_array_equal(index[v, : len(nearest)], nearest)
            assert mask[v].sum() == len(nearest) and not index[v, len(nearest) :].any()


def test_the_first_bad_lane_and_sign_are_named_when_several_are_bad():
    s = random_scene(6, num_lanes=6, num_signs=4)
    l1, l3 = s.lanes[1], s.lanes[3]
    lanes = list(s.lanes)
    lanes[1] = dataclasses.replace(l1, lane_type=77)
    lanes[3] = dataclasses.replace(l3, centerline=l3.centerline[:1])
    with pytest.raises(ValueError, match=rf"lanes\[{l1.id}\]\.lane_type"):
        dataclasses.replace(s, lanes=tuple(lanes)).validate()
    signs = list(s.signs)
    signs[0] = dataclasses.replace(signs[0], sign_type=99)
    signs[2] = dataclasses.replace(signs[2], points=np.full((3, 2), np.nan))
    with pytest.raises(ValueError, match=rf"signs\[{signs[0].id}\]\.sign_type"):
        dataclasses.replace(s, signs=tuple(signs)).validate()


# ----------------------------------------------------------------------------------------
# semantic_edges=False: the fully connected ablation within the same caps
# ----------------------------------------------------------------------------------------

_LANE_SETS = ("lane_next", "lane_prev", "lane_left", "lane_right")
_INTERACTION = pathlib.Path(__file__).resolve().parents[2] / ".." / "shared" / "fixtures"
_INTERACTION = _INTERACTION / "interaction"


def _fully_connected(cfg: GraphConfig) -> GraphConfig:
    return dataclasses.replace(cfg, semantic_edges=False)


def _fixture_scene() -> Scene:
    """The real AV2 scene of the INTERACTION-layout fixture (32 agents, 71 lanes, 51 signs)."""
    from hdgt_jax.data.datasets import interaction

    csv, osm = _INTERACTION / "av2_0a1e6f0a.csv", _INTERACTION / "av2_0a1e6f0a.osm"
    (scene,) = interaction.scenes_from_path(str(csv), map_path=str(osm))
    return scene


def _cfg_for(scene: Scene, cfg: GraphConfig) -> GraphConfig:
    return dataclasses.replace(cfg, num_history=scene.num_history, num_future=scene.num_future)


def _brute_force_nearest(dst_ref, src_ref, k, exclude_self):
    """Per destination, the ``k`` nearest real sources by (distance rounded to the graph's
    decimals, index), one Python sort per row."""
    out = []
    for v in range(len(dst_ref)):
        d = [float(np.linalg.norm(dst_ref[v, :2] - src_ref[u, :2])) for u in range(len(src_ref))]
        order = sorted(
            (u for u in range(len(src_ref)) if not (exclude_self and u == v)),
            key=lambda u, d=d: (round(d[u], graph_module._DIST_DECIMALS), u),
        )
        out.append(order[:k])
    return out


def _check_fully_connected(g, cfg: GraphConfig) -> dict:
    """Asserts that every real destination's slots hold its nearest real sources up to the
    cap (the four lane-lane sets together: the nearest other lanes) and that the truncation
    counts are every candidate beyond the cap. Returns the kept edges per type."""
    n = _node_counts(g)
    refs = {k: np.asarray(getattr(g, f"{k}_ref"))[: n[k]] for k in n}
    kept_total = {}
    for name in EDGE_TYPES:
        if name in _LANE_SETS:
            continue
        et, e = EdgeType(name), g.edges[name]
        k = cfg.max_in_edges[name]
        want = _brute_force_nearest(refs[et.dst], refs[et.src], k, exclude_self=False)
        for v in range(n[et.dst]):
            assert e.src[v][e.mask[v]].tolist() == want[v], (name, v)
            assert not e.mask[v, len(want[v]) :].any(), (name, v)
        kept = int(e.mask.sum())
        assert int(g.num_truncated[name]) == n[et.dst] * n[et.src] - kept, name
        kept_total[name] = kept
    k = sum(cfg.max_in_edges[name] for name in _LANE_SETS)
    want = _brute_force_nearest(refs["lane"], refs["lane"], k, exclude_self=True)
    src = np.concatenate([g.edges[name].src for name in _LANE_SETS], axis=1)
    mask = np.concatenate([g.edges[name].mask for name in _LANE_SETS], axis=1)
    for v in range(n["lane"]):
        assert src[v][mask[v]].tolist() == want[v], ("lane-lane", v)
        assert not mask[v, len(want[v]) :].any(), ("lane-lane", v)
    cut = [int(g.num_truncated[name]) for name in _LANE_SETS]
    assert cut == [0, 0, 0, n["lane"] * (n["lane"] - 1) - int(mask.sum())]
    kept_total["lane-lane"] = int(mask.sum())
    # DeltaPoses as for any edge: the source's reference pose in the destination's frame.
    for name in EDGE_TYPES:
        et, e = EdgeType(name), g.edges[name]
        rows, slots = np.nonzero(e.mask)
        want_pose = geometry.delta_pose(
            np.asarray(getattr(g, f"{et.src}_ref"))[e.src[rows, slots]],
            np.asarray(getattr(g, f"{et.dst}_ref"))[rows],
        )
        np.testing.assert_allclose(e.pose[rows, slots], want_pose, rtol=0, atol=1e-12)
    return kept_total


@settings(max_examples=8, deadline=None)
@given(seed=seeds)
def test_fully_connected_edges_are_the_nearest_sources_up_to_the_cap(seed):
    scene = random_scene(seed, num_agents=14, num_lanes=10, num_signs=8)
    cfg = _fully_connected(SMALL)
    g = build_graph(scene, cfg, float_dtype=np.float64)
    kept = _check_fully_connected(g, cfg)
    n = _node_counts(g)
    # The caps bind: SMALL has more real sources than slots for the agent destinations.
    assert kept["agent2agent"] == n["agent"] * min(n["agent"], 4)
    assert kept["lane2agent"] == n["agent"] * min(n["lane"], 6)
    # The node content is the semantic graph's: only the edges differ.
    semantic = build_graph(scene, SMALL, float_dtype=np.float64)
    for field in ("agent_hist", "agent_ref", "agent_id", "lane_points", "lane_ref", "sign_ref"):
        np.testing.assert_array_equal(getattr(g, field), getattr(semantic, field), field)


def test_fully_connected_edges_on_a_real_fixture_scene():
    scene = _fixture_scene()
    caps = {k: 3 for k in EDGE_TYPES} | {"lane_next": 2, "lane_left": 1}
    base = dataclasses.replace(SMALL, max_agents=32, max_lanes=48, max_in_edges=caps)
    cfg = _fully_connected(_cfg_for(scene, base))
    g = build_graph(scene, cfg, float_dtype=np.float64)
    n = _node_counts(g)
    assert n["agent"] > 3 and n["lane"] > 9 and n["sign"] > 3  # the caps bind on every type
    kept = _check_fully_connected(g, cfg)
    assert kept["lane-lane"] == n["lane"] * 9
    # The semantic graph of the same scene has fewer edges: the radius and topology bind.
    semantic = build_graph(scene, _cfg_for(scene, base), float_dtype=np.float64)
    assert sum(int(e.mask.sum()) for e in semantic.edges.values()) < sum(kept.values())


def test_fully_connected_has_no_radius_limit():
    # 500 m apart: far beyond both radii (10 m and 60 m), so the semantic graph has only the
    # self-loops; fully connected, both agents hear each other while slots are free.
    scene = _two_agent_scene(500.0, vehicle_speed=10.0)
    assert _graph64(scene, ROOMY).edges["agent2agent"].mask.sum() == 2
    g = _graph64(scene, _fully_connected(ROOMY))
    e = g.edges["agent2agent"]
    ped, veh = (int(np.flatnonzero(g.agent_id == i)[0]) for i in (1, 2))
    assert e.src[ped][e.mask[ped]].tolist() == [ped, veh]  # nearest first: itself at 0 m
    assert e.src[veh][e.mask[veh]].tolist() == [veh, ped]
    assert int(g.num_truncated["agent2agent"]) == 0
    # With one slot the farther agent is cut and counted.
    one = dataclasses.replace(ROOMY, max_in_edges={**ROOMY.max_in_edges, "agent2agent": 1})
    g = _graph64(scene, _fully_connected(one))
    assert int(g.num_truncated["agent2agent"]) == 2


def test_fully_connected_lane_slots_ignore_the_topology():
    scene = random_scene(11, num_lanes=8)
    bare = tuple(
        dataclasses.replace(lane, next=(), prev=(), left=(), right=()) for lane in scene.lanes
    )
    no_topology = dataclasses.replace(scene, lanes=bare)
    # Unsplit lanes (one piece each): without topology the semantic graph has no lane-lane
    # edge at all, the fully connected one the nearest lanes, the same with or without it.
    cfg = dataclasses.replace(SMALL, lane_split_m=1000.0)
    semantic = build_graph(no_topology, cfg, float_dtype=np.float64)
    assert sum(int(semantic.edges[name].mask.sum()) for name in _LANE_SETS) == 0
    topology = build_graph(scene, cfg)
    assert sum(int(topology.edges[name].mask.sum()) for name in _LANE_SETS) > 0
    with_topology = build_graph(scene, _fully_connected(cfg), float_dtype=np.float64)
    without = build_graph(no_topology, _fully_connected(cfg), float_dtype=np.float64)
    assert _check_fully_connected(without, _fully_connected(cfg))["lane-lane"] == 8 * 7
    for name in _LANE_SETS:
        for field in ("src", "mask", "pose"):
            a, b = getattr(with_topology.edges[name], field), getattr(without.edges[name], field)
            np.testing.assert_array_equal(a, b, f"{name}.{field}")
    # 7 other lanes fill lane_next (4), lane_prev (3 of 4); lane_left / lane_right stay empty.
    assert [int(without.edges[n].mask[:8].sum(axis=1).max()) for n in _LANE_SETS] == [4, 3, 0, 0]


def test_semantic_edges_is_a_config_field_and_part_of_the_cache_key():
    from configs import default
    from hdgt_jax import run_config
    from hdgt_jax.data.cache.store import cache_key

    config = default.get_config()
    assert run_config.graph_config(config.data, 10, 30).semantic_edges is True
    config.data.semantic_edges = False
    assert run_config.graph_config(config.data, 10, 30).semantic_edges is False
    # A config saved before the field existed built semantic edges.
    del config.data["semantic_edges"]
    assert run_config.graph_config(config.data, 10, 30).semantic_edges is True

    class Source:
        def describe(self):
            return {"name": "fixed"}

    assert cache_key(Source(), SMALL) != cache_key(Source(), _fully_connected(SMALL))
    with pytest.raises(ValueError, match="GraphConfig.semantic_edges must be a bool, got 'no'"):
        GraphConfig(semantic_edges="no")
