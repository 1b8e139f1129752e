"""Scene validation of dtypes and degenerate geometry, and the loaders' repair pass."""

import dataclasses

import numpy as np
import pytest

from hdgt_jax.data.graph import build_graph
from hdgt_jax.data.graph_config import GraphConfig
from hdgt_jax.data.repair import repair_scene
from hdgt_jax.enums import SignType
from hdgt_jax.scene import Lane, Sign, freeze_map
from tests.scene_factory import random_scene

CFG = GraphConfig(num_history=10, num_future=30)


def _with_agents(scene, **fields):
    return dataclasses.replace(scene, agents=dataclasses.replace(scene.agents, **fields))


@pytest.mark.parametrize(
    "field, value, expected",
    [
        (
            "is_target",
            lambda a: a.is_target.astype(np.int64),
            "expected a bool array, got dtype int64",
        ),
        ("valid", lambda a: a.valid.astype(np.int8), "expected a bool array, got dtype int8"),
        ("ids", lambda a: a.ids.astype(np.float64), "expected an integer array, got dtype float64"),
        (
            "xy",
            lambda a: np.round(np.nan_to_num(a.xy)).astype(np.int64),
            "expected a float array, got dtype int64",
        ),
    ],
)
def test_wrong_dtypes_are_rejected_naming_the_field(field, value, expected):
    scene = random_scene(0)
    bad = _with_agents(scene, **{field: value(scene.agents)})
    with pytest.raises(ValueError, match=f"field 'agents.{field}': {expected}"):
        bad.validate()


def test_a_0_1_integer_target_mask_is_not_read_as_row_numbers():
    scene = random_scene(1)
    # Indexing with 0/1 integers picks rows 0 and 1, whatever the mask says: refused.
    bad = _with_agents(scene, is_target=scene.agents.is_target.astype(int))
    with pytest.raises(ValueError, match=r"\.astype\(bool\)"):
        build_graph(bad, CFG)


def _degenerate(scene):
    """The scene with one case of each kind of degenerate geometry."""
    lanes = list(scene.lanes)
    zero = Lane(id=900, centerline=np.tile(lanes[0].centerline[:1], (3, 1)), prev=(lanes[0].id,))
    lanes[0] = dataclasses.replace(lanes[0], next=(*lanes[0].next, 900, lanes[0].id))
    polygon = Sign(id=901, points=np.array([[0.0, 0.0], [1.0, 1.0]]), sign_type=SignType.CROSSWALK)
    width = np.array(scene.agents.width)
    width[0, 0] = -1.5
    assert scene.agents.valid[0, 0]
    scene = _with_agents(scene, width=width)
    return dataclasses.replace(scene, lanes=(*lanes, zero), signs=(*scene.signs, polygon))


@pytest.mark.parametrize(
    "case, message",
    [
        ("zero_length_lane", r"lanes\[900\].centerline': the lane has zero length"),
        ("self_relation", r"lanes\[\d+\].next': the lane names itself"),
        ("degenerate_polygon", r"signs\[901\].points': a polygon needs at least 3 distinct"),
        ("negative_size", r"agents.width': negative value -1.5 in a valid state"),
    ],
)
def test_degenerate_geometry_is_rejected_by_validate(case, message):
    scene = random_scene(2)
    bad = _degenerate(scene)
    # Repair everything but the case under test, so validate stops at that one.
    repaired = repair_scene(bad)
    lanes, signs, agents = repaired.lanes, repaired.signs, repaired.agents
    if case == "zero_length_lane":
        lanes = (*lanes, bad.lanes[-1])
    elif case == "self_relation":
        first = bad.lanes[0]
        lanes = (dataclasses.replace(lanes[0], next=(*lanes[0].next, first.id)), *lanes[1:])
    elif case == "degenerate_polygon":
        signs = bad.signs
    else:
        agents = bad.agents
    partial = dataclasses.replace(repaired, lanes=lanes, signs=signs, agents=agents)
    with pytest.raises(ValueError, match=message) as error:
        partial.validate()
    assert "repair_scene" in str(error.value)


def test_repair_fixes_and_counts_each_case_and_the_graph_builds():
    scene = random_scene(2)
    repaired = repair_scene(_degenerate(scene))
    assert repaired.meta["repaired"] == {
        "zero_length_lane": 1,
        "self_relation": 1,
        "degenerate_polygon": 1,
        "negative_size": 1,
    }
    repaired.validate()
    ids = {lane.id for lane in repaired.lanes}
    assert 900 not in ids and ids == {lane.id for lane in scene.lanes}
    assert all(lane.id not in lane.next and 900 not in lane.next for lane in repaired.lanes)
    assert 901 not in {s.id for s in repaired.signs}
    assert repaired.agents.width[0, 0] == 0.0
    # A clean scene comes back as it was, without a "repaired" entry.
    assert repair_scene(scene) is scene
    build_graph(repaired, CFG).validate()


def test_topology_is_completed_both_ways_and_counted():
    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    lanes = (
        Lane(id=1, centerline=line, next=(2,), left=(3,), neighbor_spans={3: (1.0, 4.0, 2.0, 5.0)}),
        Lane(id=2, centerline=line + [10, 0], prev=(1,)),  # already consistent
        Lane(id=3, centerline=line + [0, 3.5], prev=(4,)),
        Lane(id=4, centerline=line + [-10, 3.5]),
        Lane(id=5, centerline=line + [0, 7.0], right=(3,)),
    )
    scene = dataclasses.replace(random_scene(0, num_lanes=0, num_signs=0), lanes=lanes)
    fixed = repair_scene(scene).validate()
    by_id = {lane.id: lane for lane in fixed.lanes}
    assert by_id[2].prev == (1,)  # nothing added twice
    assert by_id[4].next == (3,)
    assert by_id[3].right == (1,) and by_id[3].left == (5,)
    # The span is mirrored: along lane 3 first, then along lane 1.
    assert by_id[3].neighbor_spans == {1: (2.0, 5.0, 1.0, 4.0)}
    assert by_id[1].neighbor_spans == {3: (1.0, 4.0, 2.0, 5.0)}
    assert fixed.meta["added"] == {"lane_next": 1, "lane_right": 1, "lane_left": 1}
    assert "repaired" not in fixed.meta
    # A consistent map is left as it is.
    assert repair_scene(fixed) is fixed


def test_dropped_lanes_leave_no_neighbour_span():
    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    lanes = (
        Lane(id=1, centerline=line, left=(2,), neighbor_spans={2: (0.0, 10.0, 0.0, 10.0)}),
        Lane(id=2, centerline=np.zeros((3, 2)) + 5.0),  # zero length: dropped
    )
    scene = dataclasses.replace(random_scene(0, num_lanes=0, num_signs=0), lanes=lanes)
    fixed = repair_scene(scene).validate()
    assert [lane.id for lane in fixed.lanes] == [1]
    assert fixed.lanes[0].left == () and dict(fixed.lanes[0].neighbor_spans) == {}


def _shared_map(scene):
    """The scene with its map as an INTERACTION scenario's: tuples of read-only arrays."""
    lanes, signs = tuple(scene.lanes), tuple(scene.signs)
    freeze_map(lanes, signs)
    return dataclasses.replace(scene, lanes=lanes, signs=signs)


def test_a_read_only_map_shared_by_scenes_is_checked_and_repaired_once(monkeypatch):
    """An INTERACTION scenario's cases carry one map object (``lanelet_map.load_map``):
    its validation and repair run once, and every case gets the same repaired objects and
    the same counts. A map whose arrays may change is checked every time."""
    import hdgt_jax.scene as scene_lib

    calls = []
    check = scene_lib._validate_lanes
    monkeypatch.setattr(scene_lib, "_validate_lanes", lambda s: (calls.append(1), check(s)))
    shared = _shared_map(_degenerate(random_scene(2)))
    first = repair_scene(shared)
    # Another case of the scenario: other agents, the same map objects.
    other = dataclasses.replace(random_scene(3), lanes=shared.lanes, signs=shared.signs)
    second = repair_scene(other)
    assert second.lanes is first.lanes and second.signs is first.signs
    assert second.meta["repaired"] == {k: v for k, v in first.meta["repaired"].items()
                                       if k != "negative_size"}  # fmt: skip
    for case in (first, second, first):
        case.validate()
    assert len(calls) == 1
    # Writable arrays: nothing is remembered.
    plain = dataclasses.replace(first, lanes=list(first.lanes))
    plain.validate()
    plain.validate()
    assert len(calls) == 3
    # A map that fails is never remembered: every scene with it fails.
    bad = _shared_map(random_scene(4))
    lane = bad.lanes[0]
    looped = dataclasses.replace(lane, next=(lane.id,))
    bad = dataclasses.replace(bad, lanes=(looped, *bad.lanes[1:]))
    for _ in range(2):
        with pytest.raises(ValueError, match="the lane names itself"):
            bad.validate()


def test_the_map_check_names_the_nearest_lane_whichever_target_is_near():
    """``map_problem`` stops at the first target near a lane; with none near it reports
    the nearest distance over all targets and lanes."""
    from hdgt_jax.scene import map_problem

    scene = _shared_map(random_scene(5))
    scene = dataclasses.replace(scene, meta={**scene.meta, "map_file": "m.osm"})
    a, now = scene.agents, scene.current_step
    targets = np.flatnonzero(a.is_target & a.valid[:, now])
    assert len(targets) >= 2

    def with_xy(xy):
        return dataclasses.replace(scene, agents=dataclasses.replace(a, xy=xy))

    far = np.asarray(a.xy).copy()
    far[targets] += 1e4
    # Only the last target is on a lane: no problem.
    one_near = far.copy()
    one_near[targets[-1], now] = scene.lanes[0].centerline[1]
    assert map_problem(with_xy(one_near)) is None
    problem = map_problem(with_xy(far))
    assert problem and "no target lies within 20 m of a lane" in problem

    def to_segments(p, line):  # the distance to a polyline, segment by segment
        best = np.inf
        for start, end in zip(line[:-1], line[1:], strict=True):
            d = end - start
            t = np.clip(np.dot(p - start, d) / max(np.dot(d, d), 1e-12), 0.0, 1.0)
            best = min(best, float(np.linalg.norm(p - start - t * d)))
        return best

    want = min(to_segments(far[i, now], lane.centerline) for i in targets for lane in scene.lanes)
    assert f"(nearest {want:.0f} m;" in problem


def test_a_shared_map_is_split_into_nodes_once_and_every_scene_gets_its_own_frame(monkeypatch):
    """Graphs of scenes that share one read-only map equal those built from a private copy
    of it, array for array, while the map's lanes are split and resampled once."""
    from hdgt_jax.data import graph as graph_lib

    calls = []
    build = graph_lib._lane_nodes
    monkeypatch.setattr(graph_lib, "_lane_nodes", lambda *a: (calls.append(1), build(*a))[1])
    shared = _shared_map(random_scene(6))
    scenes = [shared] + [
        dataclasses.replace(random_scene(seed), lanes=shared.lanes, signs=shared.signs)
        for seed in (7, 8)
    ]
    graphs = [build_graph(s, CFG) for s in scenes]
    assert len(calls) == 1
    for scene, graph in zip(scenes, graphs, strict=True):
        private = dataclasses.replace(
            scene,
            lanes=[dataclasses.replace(x, centerline=x.centerline.copy()) for x in scene.lanes],
            signs=[dataclasses.replace(x, points=x.points.copy()) for x in scene.signs],
        )
        want = build_graph(private, CFG)
        for name, got in graph_lib.graph_summary(graph).items():
            assert got == graph_lib.graph_summary(want)[name], name
        for field in ("lane_points", "lane_ref", "sign_points", "sign_ref", "lane_type"):
            np.testing.assert_array_equal(getattr(graph, field), getattr(want, field), field)
        for name, es in graph.edges.items():
            np.testing.assert_array_equal(es.src, want.edges[name].src, name)
            np.testing.assert_array_equal(es.pose, want.edges[name].pose, name)
    assert len(calls) == 1 + len(scenes)  # the private copies are never remembered
    # Each scene is centred on its own origin, so the shared lane nodes move with it.
    assert not np.array_equal(graphs[0].lane_ref, graphs[1].lane_ref)
