"""Scene validation of dtypes and degenerate geometry, and the loaders' repair pass."""

import dataclasses

import numpy as np
import pytest

from hdgt_jax.data.graph import build_graph
from hdgt_jax.data.graph_config import GraphConfig
from hdgt_jax.data.repair import repair_scene
from hdgt_jax.enums import SignType
from hdgt_jax.scene import Lane, Sign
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
