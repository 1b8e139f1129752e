"""Waymo loader: the lane attributes of the map (speed limits, intersections, lane boundaries,
neighbour spans) and the counts of the map attributes it does not read.

Every expected value is computed here from the raw ``Scenario`` proto of the real WOMD fixtures
(parsed once per module), field by field, with the RoadLineType -> BoundaryType table written
out by name below (independent of the loader's table).
"""

from __future__ import annotations

import collections
import functools
import pathlib

import numpy as np
import pytest

from hdgt_jax.data.datasets import tfrecord, waymo
from hdgt_jax.data.datasets import waymo_proto as wp
from hdgt_jax.data.polylines import arc_length
from hdgt_jax.enums import BoundaryType

FIXTURES = pathlib.Path(__file__).resolve().parents[3] / ".." / "shared" / "fixtures" / "waymo"
REAL_A = "womd_real_scenario_a.tfrecord"
REAL_B = "womd_real_scenario_b.tfrecord"
AV2 = "av2_0a1e6f0a.tfrecord"
REAL = (REAL_A, REAL_B)

# RoadLine.RoadLineType name -> BoundaryType (issue 28); a road-edge feature is ROAD_EDGE.
BOUNDARY_BY_NAME = {
    "TYPE_UNKNOWN": BoundaryType.UNKNOWN,
    "TYPE_BROKEN_SINGLE_WHITE": BoundaryType.BROKEN,
    "TYPE_BROKEN_SINGLE_YELLOW": BoundaryType.BROKEN,
    "TYPE_SOLID_SINGLE_WHITE": BoundaryType.SOLID,
    "TYPE_SOLID_SINGLE_YELLOW": BoundaryType.SOLID,
    "TYPE_SOLID_DOUBLE_WHITE": BoundaryType.DOUBLE_SOLID,
    "TYPE_SOLID_DOUBLE_YELLOW": BoundaryType.DOUBLE_SOLID,
    "TYPE_BROKEN_DOUBLE_YELLOW": BoundaryType.DOUBLE_BROKEN,
    "TYPE_PASSING_DOUBLE_YELLOW": BoundaryType.MIXED,
}
MPH = 0.44704  # m/s


def _path(name: str) -> pathlib.Path:
    if not FIXTURES.is_dir():
        pytest.skip(f"fixture folder {FIXTURES} is missing")
    return FIXTURES / name


@functools.cache
def _record(name: str) -> bytes:
    (data,) = tfrecord.iter_records(str(_path(name)))
    return data


def _proto(name: str):
    """A fresh parse of the fixture's scenario (callers may edit it)."""
    scenario = wp.Scenario()
    scenario.ParseFromString(_record(name))
    return scenario


@functools.cache
def _raw(name: str) -> dict:
    """The fixture's map features by kind: {kind: {feature id: message}}."""
    features = collections.defaultdict(dict)
    for feature in _proto(name).map_features:
        kind = feature.WhichOneof("feature_data")
        features[kind][feature.id] = getattr(feature, kind)
    return features


@functools.cache
def _scene(name: str):
    (scene,) = waymo.scenes_from_path(str(_path(name)))
    return scene


def _arc(lane) -> np.ndarray:
    return arc_length(np.array([(p.x, p.y) for p in lane.polyline], np.float64))


def _boundary(name: str, lane, segments) -> list[tuple[float, float, BoundaryType]]:
    """The stretches the proto's segments stand for: arc length at the segment's indices,
    ROAD_EDGE where the feature is a road edge, else the type through BOUNDARY_BY_NAME."""
    arc, edges = _arc(lane), _raw(name)["road_edge"]
    out = []
    for s in segments:
        if s.boundary_feature_id in edges:
            kind = BoundaryType.ROAD_EDGE
        else:
            kind = BOUNDARY_BY_NAME[wp.RoadLine.RoadLineType.Name(s.boundary_type)]
        out.append((arc[s.lane_start_index], arc[s.lane_end_index], kind))
    return out


def _assert_stretches(actual, expected):
    assert len(actual) == len(expected)
    for (a0, a1, at), (e0, e1, et) in zip(actual, expected, strict=True):
        assert abs(a0 - e0) <= 1e-9 and abs(a1 - e1) <= 1e-9
        assert at == et and type(at) is int


# ----------------------------------------------------------------------------------------
# Neighbour spans
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", REAL)
def test_every_kept_neighbour_has_the_span_of_the_proto_indices(name):
    scene, lanes = _scene(name), _raw(name)["lane"]
    present = {lane.id for lane in scene.lanes}
    links = partial = 0
    for lane in scene.lanes:
        raw = lanes[lane.id]
        arc = _arc(raw)
        neighbours = list(raw.left_neighbors) + list(raw.right_neighbors)
        kept = [n for n in neighbours if n.feature_id in present]
        assert set(lane.neighbor_spans) == set(lane.left) | set(lane.right)
        assert set(lane.neighbor_spans) == {n.feature_id for n in kept}
        for n in kept:
            other = _arc(lanes[n.feature_id])
            expected = (
                arc[n.self_start_index],
                arc[n.self_end_index],
                other[n.neighbor_start_index],
                other[n.neighbor_end_index],
            )
            span = lane.neighbor_spans[n.feature_id]
            assert all(type(v) is float for v in span)
            np.testing.assert_allclose(span, expected, rtol=0, atol=1e-9)
            links += 1
            partial += span[0] > 0 or span[1] < arc[-1]
    assert links == sum(len(lane.left) + len(lane.right) for lane in scene.lanes)
    # Most spans cover part of the lane only (what graph building needs the span for).
    assert {REAL_A: (382, 248), REAL_B: (112, 97)}[name] == (links, partial)


def _edit_scene(edit, name=REAL_A):
    scenario = _proto(name)
    edit(scenario)
    return waymo.scene_from_proto(scenario, path=name)


def _lane_features(scenario) -> dict:
    return {f.id: f.lane for f in scenario.map_features if f.WhichOneof("feature_data") == "lane"}


def _delta(scene, name=REAL_A) -> dict:
    base = _scene(name).meta["dropped_map"]
    edited = scene.meta["dropped_map"]
    return {k: edited.get(k, 0) - base.get(k, 0) for k in {*base, *edited}}


def _first_with_left(lanes, present, skip=()):
    for fid, lane in lanes.items():
        if fid in present and fid not in skip and lane.left_neighbors:
            if lane.left_neighbors[0].feature_id in present:
                return fid
    raise AssertionError("no lane with a left neighbour")


def test_neighbour_indices_clipped_swapped_merged_and_optional():
    present = {lane.id for lane in _scene(REAL_A).lanes}
    chosen = {}

    def edit(scenario):
        lanes = _lane_features(scenario)
        a = _first_with_left(lanes, present)
        b = _first_with_left(lanes, present, skip={a})
        c = _first_with_left(lanes, present, skip={a, b})
        chosen.update(a=a, b=b, c=c)
        n = lanes[a].left_neighbors[0]
        chosen["a_other"] = n.feature_id
        # a: out-of-range indices on both lanes (4 clipped), then the same neighbour again.
        n.self_start_index, n.self_end_index = -3, len(lanes[a].polyline) + 5
        n.neighbor_start_index, n.neighbor_end_index = -1, 10**6
        again = lanes[a].left_neighbors.add()
        again.CopyFrom(n)
        del again.boundaries[:]
        again.self_start_index = again.self_end_index = 1
        again.neighbor_start_index = again.neighbor_end_index = 0
        # b: start after end (swapped).
        m = lanes[b].left_neighbors[0]
        m.self_start_index, m.self_end_index = m.self_end_index, m.self_start_index
        chosen["b_other"] = m.feature_id
        # c: no index set: no span.
        k = lanes[c].left_neighbors[0]
        for field in ("self_start_index", "self_end_index"):
            k.ClearField(field)
        for field in ("neighbor_start_index", "neighbor_end_index"):
            k.ClearField(field)
        chosen["c_other"] = k.feature_id

    scene = _edit_scene(edit)
    by_id = {lane.id: lane for lane in scene.lanes}
    base = {lane.id: lane for lane in _scene(REAL_A).lanes}
    lanes = _raw(REAL_A)["lane"]
    a, other = by_id[chosen["a"]], chosen["a_other"]
    whole = (0.0, _arc(lanes[a.id])[-1], 0.0, _arc(lanes[other])[-1])
    np.testing.assert_allclose(a.neighbor_spans[other], whole, rtol=0, atol=1e-9)
    assert a.left.count(other) == 1
    b = by_id[chosen["b"]]
    assert b.neighbor_spans[chosen["b_other"]] == base[b.id].neighbor_spans[chosen["b_other"]]
    c = by_id[chosen["c"]]
    assert chosen["c_other"] in c.left and chosen["c_other"] not in c.neighbor_spans
    assert {k: v for k, v in _delta(scene).items() if v} == {
        "neighbor_index_clipped": 4,
        "neighbor_span_merged": 1,
        "neighbor_span_reversed": 1,
    }


# ----------------------------------------------------------------------------------------
# Boundaries
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", REAL)
def test_boundaries_equal_the_proto_segments(name):
    scene, lanes = _scene(name), _raw(name)["lane"]
    counts = collections.Counter()
    for lane in scene.lanes:
        raw = lanes[lane.id]
        left = _boundary(name, raw, raw.left_boundaries)
        right = _boundary(name, raw, raw.right_boundaries)
        _assert_stretches(lane.left_boundary, left)
        _assert_stretches(lane.right_boundary, right)
        counts.update(BoundaryType(t).name for *_, t in lane.left_boundary + lane.right_boundary)
    expected = {
        REAL_A: {"ROAD_EDGE": 172, "BROKEN": 126, "SOLID": 65},
        REAL_B: {"ROAD_EDGE": 174, "SOLID": 79, "DOUBLE_SOLID": 18},
    }
    assert counts == expected[name]


def test_every_road_line_type_maps_and_road_edges_win():
    assert set(waymo._BOUNDARY_TYPES) == set(wp.RoadLine.RoadLineType.values())
    raw = _raw(REAL_A)
    line, edge = min(raw["road_line"]), min(raw["road_edge"])
    present = {lane.id for lane in _scene(REAL_A).lanes}
    target = min(fid for fid, lane in raw["lane"].items() if fid in present)
    n = len(raw["lane"][target].polyline)
    values = sorted(wp.RoadLine.RoadLineType.values())

    def edit(scenario):
        lane = _lane_features(scenario)[target]
        del lane.left_boundaries[:], lane.right_boundaries[:]
        for i, value in enumerate(values):
            lane.left_boundaries.add(
                lane_start_index=i % n,
                lane_end_index=min(i + 1, n - 1),
                boundary_feature_id=line,
                boundary_type=value,
            )
        # A road edge typed SOLID, an unknown feature, an index past the end, a reversed one.
        lane.right_boundaries.add(
            lane_start_index=0, lane_end_index=1, boundary_feature_id=edge, boundary_type=2
        )
        lane.right_boundaries.add(
            lane_start_index=0, lane_end_index=1, boundary_feature_id=987654321, boundary_type=1
        )
        lane.right_boundaries.add(
            lane_start_index=1, lane_end_index=n + 7, boundary_feature_id=line, boundary_type=2
        )
        lane.right_boundaries.add(
            lane_start_index=1, lane_end_index=0, boundary_feature_id=line, boundary_type=3
        )

    scene = _edit_scene(edit)
    lane = next(lane for lane in scene.lanes if lane.id == target)
    arc = _arc(raw["lane"][target])
    expected = [
        (arc[i % n], arc[min(i + 1, n - 1)], BOUNDARY_BY_NAME[wp.RoadLine.RoadLineType.Name(v)])
        for i, v in enumerate(values)
    ]
    _assert_stretches(lane.left_boundary, expected)
    _assert_stretches(
        lane.right_boundary,
        [
            (arc[0], arc[1], BoundaryType.ROAD_EDGE),
            (arc[0], arc[1], BoundaryType.BROKEN),
            (arc[1], arc[-1], BoundaryType.SOLID),
            (arc[0], arc[1], BoundaryType.DOUBLE_SOLID),
        ],
    )
    assert {k: v for k, v in _delta(scene).items() if v} == {
        "boundary_feature_unknown": 1,
        "boundary_index_clipped": 1,
        "boundary_reversed": 1,
    }


# ----------------------------------------------------------------------------------------
# Speed limits and intersections
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", REAL)
def test_speed_limits_in_metres_per_second(name):
    scene, lanes = _scene(name), _raw(name)["lane"]
    for lane in scene.lanes:
        assert lane.speed_limit == lanes[lane.id].speed_limit_mph * MPH
        assert lane.is_intersection is bool(lanes[lane.id].interpolating) is False
    limits = collections.Counter(round(lane.speed_limit / MPH, 9) for lane in scene.lanes)
    expected = {
        # 199 lanes in the file (15 mph 75, 45 mph 63, 40 mph 56, 10 mph 4, unset 1); the
        # dropped lane of a single point is a 40 mph one.
        REAL_A: {0.0: 1, 10.0: 4, 15.0: 75, 40.0: 55, 45.0: 63},
        REAL_B: {15.0: 114},
    }
    assert limits == expected[name]


def test_interpolating_lanes_are_intersections_and_bad_limits_unknown():
    present = sorted(lane.id for lane in _scene(REAL_A).lanes)
    interpolating, bad = set(present[::7]), present[1:3]

    def edit(scenario):
        lanes = _lane_features(scenario)
        for fid in interpolating:
            lanes[fid].interpolating = True
        lanes[bad[0]].speed_limit_mph = -5.0
        lanes[bad[1]].speed_limit_mph = float("nan")

    scene = _edit_scene(edit)
    assert {lane.id for lane in scene.lanes if lane.is_intersection} == interpolating
    assert all(type(lane.is_intersection) is bool for lane in scene.lanes)
    speeds = {lane.id: lane.speed_limit for lane in scene.lanes}
    assert speeds[bad[0]] == speeds[bad[1]] == 0.0
    assert {k: v for k, v in _delta(scene).items() if v} == {"lane_bad_speed_limit": 2}


# ----------------------------------------------------------------------------------------
# What the loader does not read is counted; the scenes validate
# ----------------------------------------------------------------------------------------


def _expected_dropped_map(name: str) -> dict:
    scenario = _proto(name)
    counts = collections.Counter()
    lanes_kept = set()
    for feature in scenario.map_features:
        kind = feature.WhichOneof("feature_data")
        data = getattr(feature, kind)
        polygon = kind in ("crosswalk", "speed_bump", "driveway")
        if kind == "stop_sign":
            points = [data.position]
        else:
            points = data.polygon if polygon else data.polyline
        counts["unused_map_z"] += any(p.z != 0 for p in points)
        distinct = {(p.x, p.y) for p in points}
        if kind == "lane":
            if len(distinct) < 2:
                counts["lane_too_few_points"] += 1
            else:
                lanes_kept.add(feature.id)
        elif kind in ("road_line", "road_edge") and len(distinct) < 2:
            counts[f"{kind}_too_few_points"] += 1
        elif polygon and len(distinct) < 3:
            counts[f"{kind}_too_few_points"] += 1
    for fid in lanes_kept:
        lane = _raw(name)["lane"][fid]
        for n in list(lane.left_neighbors) + list(lane.right_neighbors):
            counts["unused_neighbor_boundaries"] += len(n.boundaries)
    for step, dynamic in enumerate(scenario.dynamic_map_states):
        for state in dynamic.lane_states:
            if step <= scenario.current_time_index:
                counts["unused_signal_stop_points"] += state.HasField("stop_point")
            else:
                counts["unused_future_signal_states"] += 1
    return dict(+counts)


@pytest.mark.parametrize("name", [*REAL, AV2])
def test_unused_map_attributes_are_counted(name):
    expected = _expected_dropped_map(name)
    assert _scene(name).meta["dropped_map"] == expected
    if name == REAL_A:
        assert expected == {
            "lane_too_few_points": 1,
            "road_line_too_few_points": 1,
            "unused_map_z": 301,
            "unused_neighbor_boundaries": 458,
            "unused_signal_stop_points": 132,
            "unused_future_signal_states": 960,
        }


@pytest.mark.parametrize("name", [*REAL, AV2])
def test_scenes_validate_with_the_map_attributes(name):
    scene = _scene(name)
    assert scene.validate() is scene
    lanes = scene.lanes
    assert sum(len(lane.neighbor_spans) for lane in lanes) == sum(
        len(lane.left) + len(lane.right) for lane in lanes
    )
    assert any(lane.left_boundary or lane.right_boundary for lane in lanes)
    assert sum(lane.speed_limit > 0 for lane in lanes) == {REAL_A: 197, REAL_B: 114, AV2: 0}[name]
    assert waymo.LOADER_VERSION == 3


# ----------------------------------------------------------------------------------------
# The graph: left / right lane-piece edges inside the stretch Waymo states
# ----------------------------------------------------------------------------------------


def _outside_m(name, scene, cfg) -> np.ndarray:
    """For every lane_left / lane_right edge of the scene's graph, how far (m) its
    destination piece lies outside the stretch of its lane that the proto's LaneNeighbor
    states for the source piece's lane, and the same for the source piece (the larger)."""
    import dataclasses

    from hdgt_jax.data import polylines as pl
    from hdgt_jax.data.graph import build_graph

    # Every lane fits the padding and every piece keeps its in-edges: piece i of the graph is
    # piece i of the split.
    cfg = dataclasses.replace(
        cfg, max_lanes=4096, max_in_edges={**cfg.max_in_edges, "lane_left": 64, "lane_right": 64}
    )
    g = build_graph(scene, cfg)
    pieces = pl.split_and_resample_many(
        pl.batch([lane.centerline for lane in scene.lanes]), cfg.lane_split_m, cfg.lane_points
    )
    assert int(g.lane_mask.sum()) == len(pieces.owner)
    lanes = scene.lanes
    raw = _raw(name)["lane"]
    out = []
    for edge, side, facing in (
        ("lane_left", "left_neighbors", "right_neighbors"),
        ("lane_right", "right_neighbors", "left_neighbors"),
    ):
        e = g.edges[edge]
        for v, k in zip(*np.nonzero(e.mask), strict=True):
            u = int(e.src[v, k])
            lane, other = lanes[pieces.owner[v]], lanes[pieces.owner[u]]
            s, t = _arc(raw[lane.id]), _arc(raw[other.id])
            stated = [n for n in getattr(raw[lane.id], side) if n.feature_id == other.id]
            if stated:
                (nbr,) = stated
                span = (s[nbr.self_start_index], s[nbr.self_end_index])
                nspan = (t[nbr.neighbor_start_index], t[nbr.neighbor_end_index])
            else:  # only the neighbour states the link (completed by the repair pass)
                (nbr,) = [n for n in getattr(raw[other.id], facing) if n.feature_id == lane.id]
                span = (s[nbr.neighbor_start_index], s[nbr.neighbor_end_index])
                nspan = (t[nbr.self_start_index], t[nbr.self_end_index])
            gap_v = max(span[0] - pieces.end[v], pieces.start[v] - span[1], 0.0)
            gap_u = max(nspan[0] - pieces.end[u], pieces.start[u] - nspan[1], 0.0)
            out.append(max(gap_v, gap_u))
    return np.array(out)


@pytest.mark.parametrize("name", REAL)
def test_left_right_piece_edges_stay_inside_the_stated_stretch(name):
    """Before the loader kept the spans, 11-23 % of these edges joined pieces more than 2 m
    outside the stretch; now none lies outside it (pieces are 20 m long: a piece that meets
    the stretch is 0 m outside)."""
    import dataclasses

    from hdgt_jax.data.graph_config import GraphConfig

    scene = _scene(name)
    cfg = GraphConfig(num_history=waymo.NUM_HISTORY, num_future=waymo.NUM_FUTURE)
    gaps = _outside_m(name, scene, cfg)
    assert len(gaps) > 20
    np.testing.assert_array_equal(gaps, 0.0)
    # The same scene without the spans: many edges land far outside (the test can fail).
    lanes = tuple(dataclasses.replace(lane, neighbor_spans={}) for lane in scene.lanes)
    loose = _outside_m(name, dataclasses.replace(scene, lanes=lanes), cfg)
    assert (loose > 2.0).mean() > 0.1
