"""What lanelet_map reads beyond lanes and signs: regulatory elements (stops, speed limits),
the topology of every participant's routing graph (bike and bus lanes), lane boundary types.

A small Lanelet2 map written in tmp_path carries what the fixture maps lack (regulatory
elements, bike / bus lanelets beside and after roads, every boundary line type); the fixture
maps check the boundary types against their OSM tags."""

from __future__ import annotations

import dataclasses
import pathlib
import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from hdgt_jax.data.datasets import interaction, lanelet_map
from hdgt_jax.data.polylines import arc_length
from hdgt_jax.enums import BoundaryType, LaneType, SignType
from tests.scene_factory import random_scene

lanelet2 = pytest.importorskip("lanelet2")

FIXTURES = pathlib.Path(__file__).resolve().parents[3] / ".." / "shared" / "fixtures"
DIR = FIXTURES / "interaction"
TEST_CSV = DIR / "TestScenarioForScripts_vehicle_tracks_000.csv"
TEST_OSM = DIR / "TestScenarioForScripts.osm"
AV2_OSM = DIR / "av2_0a1e6f0a.osm"

B = BoundaryType
MPH = 0.44704
KMH = 1 / 3.6

# ----------------------------------------------------------------------------------------
# A map with regulatory elements, bike and bus lanelets (x east, y north, metres)
#
#   y=9  ----217 road_border-----
#         F 106 bus_lane
#   y=6  ----203 solid_solid-----|----207 dashed_dashed----
#         C 102 road             |  G 105 road             |212 stop_line
#   y=3  ----202 dashed----------|----206 dashed_solid-----+--209 virtual--
#         A 100 road  ->         |  B 101 road  ->         |211  H 107 road
#   y=0  ----201 solid-----------|----205 curbstone--------+--210 line_thin--
#         D 103 bicycle_lane     |  E 104 bicycle_lane     |
#   y=-2 ----204 road_border-----|----208 guard_rail-------+--301 road_border--
#        x=0                    x=20                      x=40            x=50
# ----------------------------------------------------------------------------------------

NODES = {
    1: (0, -2), 2: (20, -2), 3: (40, -2), 4: (0, 0), 5: (20, 0), 6: (40, 0), 7: (0, 3),
    8: (20, 3), 9: (40, 3), 10: (0, 6), 11: (20, 6), 12: (40, 6), 13: (41, -1), 14: (41, -0.5),
    15: (50, 3), 16: (50, 0), 17: (51, 1), 18: (51, 1.5), 19: (19, 7), 20: (19, 7.5),
    21: (39, 7), 22: (39, 7.5), 23: (0, 9), 24: (20, 9), 25: (50, -2),
}  # fmt: skip
WAYS = {
    201: ([4, 5], {"type": "line_thin", "subtype": "solid"}),
    202: ([7, 8], {"type": "line_thin", "subtype": "dashed"}),
    203: ([10, 11], {"type": "line_thick", "subtype": "solid_solid"}),
    204: ([1, 2], {"type": "road_border"}),
    205: ([5, 6], {"type": "curbstone", "subtype": "high"}),
    206: ([8, 9], {"type": "line_thin", "subtype": "dashed_solid"}),
    207: ([11, 12], {"type": "line_thin", "subtype": "dashed_dashed"}),
    208: ([2, 3], {"type": "guard_rail"}),
    209: ([9, 15], {"type": "virtual"}),
    210: ([6, 16], {"type": "line_thin"}),  # no subtype: UNKNOWN
    211: ([6, 9], {"type": "stop_line"}),  # B's stop line, middle (40, 1.5)
    212: ([9, 12], {"type": "stop_line"}),  # G's stop line, middle (40, 4.5)
    213: ([13, 14], {"type": "traffic_sign", "subtype": "usR1-1"}),
    214: ([17, 18], {"type": "traffic_sign", "subtype": "usR1-1"}),  # middle (51, 1.25)
    215: ([19, 20], {"type": "traffic_sign", "subtype": "de274-60"}),
    216: ([21, 22], {"type": "traffic_sign", "subtype": "de205"}),
    217: ([23, 24], {"type": "road_border"}),
    301: ([3, 25], {"type": "road_border"}),  # a way with the id of stop element 301
}
# id: (left, right, subtype, regulatory elements, extra tags)
LANELETS = {
    100: (202, 201, "road", [306], {}),
    101: (206, 205, "road", [301, 306], {}),
    102: (203, 202, "road", [303], {"speed_limit": "50"}),
    103: (201, 204, "bicycle_lane", [], {"speed_limit": "20 km/h"}),
    104: (205, 208, "bicycle_lane", [310], {"speed_limit": "fast"}),
    105: (207, 206, "road", [302, 307, 308], {}),
    106: (217, 203, "bus_lane", [311], {}),
    107: (209, 210, "road", [302, 303, 305, 309], {}),
}
# id: (subtype, [(member type, ref, role)], extra tags)
ELEMENTS = {
    # A stop sign with its stop line: B stops.
    301: ("traffic_sign", [("way", 213, "refers"), ("way", 211, "ref_line")], {}),
    # G yields to H at a stop line: G stops.
    302: (
        "right_of_way",
        [("relation", 105, "yield"), ("relation", 107, "right_of_way"), ("way", 212, "ref_line")],
        {},
    ),
    # C yields to H, no stop line: not stop-controlled.
    303: ("right_of_way", [("relation", 102, "yield"), ("relation", 107, "right_of_way")], {}),
    # An all-way stop without stop lines: the polygon at its sign.
    305: ("all_way_stop", [("relation", 107, "yield"), ("way", 214, "refers")], {}),
    306: ("speed_limit", [], {"sign_type": "30 mph"}),
    307: ("speed_limit", [("way", 215, "refers")], {}),  # German sign 274 "60"
    308: ("traffic_sign", [("way", 216, "refers")], {}),  # a yield sign
    309: ("traffic_light", [("way", 216, "refers")], {}),
    310: ("traffic_sign", [], {"sign_type": "usR1-1"}),  # a stop sign without position
    311: ("speed_limit", [], {"sign_type": "fast"}),
    312: ("speed_limit", [], {"sign_type": "40 km/h"}),  # listed by no lanelet
}


def _tags(tags: dict[str, str]) -> str:
    return "".join(f'<tag k="{k}" v="{v}"/>' for k, v in tags.items())


def _relation(relation_id: int, members, tags: dict[str, str]) -> str:
    body = "".join(f'<member type="{t}" ref="{r}" role="{role}"/>' for t, r, role in members)
    return f'<relation id="{relation_id}">{body}{_tags(tags)}</relation>'


def write_map(path: pathlib.Path) -> pathlib.Path:
    """NODES / WAYS / LANELETS / ELEMENTS as Lanelet2 OSM; node lat/lon by the projection
    the loader uses, so map x/y are NODES' x/y."""
    projector = lanelet2.projection.UtmProjector(lanelet2.io.Origin(0.0, 0.0))
    parts = []
    for node_id, (x, y) in NODES.items():
        gps = projector.reverse(lanelet2.core.BasicPoint3d(x, y, 0.0))
        parts.append(f'<node id="{node_id}" lat="{gps.lat!r}" lon="{gps.lon!r}"/>')
    for way_id, (nodes, tags) in WAYS.items():
        refs = "".join(f'<nd ref="{n}"/>' for n in nodes)
        parts.append(f'<way id="{way_id}">{refs}{_tags(tags)}</way>')
    for lanelet_id, (left, right, subtype, elements, extra) in LANELETS.items():
        members = [("way", left, "left"), ("way", right, "right")]
        members += [("relation", e, "regulatory_element") for e in elements]
        tags = {"type": "lanelet", "subtype": subtype, "location": "urban", "one_way": "yes"}
        parts.append(_relation(lanelet_id, members, {**tags, **extra}))
    for element_id, (subtype, members, extra) in ELEMENTS.items():
        tags = {"type": "regulatory_element", "subtype": subtype, **extra}
        parts.append(_relation(element_id, members, tags))
    path.write_text(
        '<?xml version="1.0"?>\n<osm version="0.6">\n' + "\n".join(parts) + "\n</osm>\n"
    )
    return path


@pytest.fixture(scope="module")
def rules_map(tmp_path_factory):
    path = write_map(tmp_path_factory.mktemp("rules") / "rules.osm")
    return lanelet_map.load_map(str(path))


@pytest.fixture(scope="module")
def lanes(rules_map):
    return {lane.id: lane for lane in rules_map.lanes}


def test_stop_controlled_lanes_and_stop_sign_polygons(rules_map, lanes):
    # B (stop sign), G (right of way with a stop line), H (all-way stop), E (a stop sign
    # without position); C only yields.
    assert {i for i, lane in lanes.items() if lane.stop_controlled} == {101, 104, 105, 107}
    stops = {s.id: s.points for s in rules_map.signs if s.sign_type == SignType.STOP_SIGN}
    # Element 301's id is way 301's (a road border): its polygon takes the next free id.
    assert sorted(stops) == [302, 305, 306]
    centres = {i: points.mean(axis=0) for i, points in stops.items()}
    np.testing.assert_allclose(centres[306], [40.0, 1.5], atol=1e-6)  # stop line 211
    np.testing.assert_allclose(centres[302], [40.0, 4.5], atol=1e-6)  # stop line 212
    np.testing.assert_allclose(centres[305], [51.0, 1.25], atol=1e-6)  # sign way 214
    for points in stops.values():
        assert points.shape == (4, 2)
        side = points.max(axis=0) - points.min(axis=0)
        np.testing.assert_allclose(side, lanelet_map.STOP_SIGN_SIZE_M)
    signs = {s.id: SignType(s.sign_type) for s in rules_map.signs}
    assert signs[301] == SignType.ROAD_EDGE and signs[211] == SignType.STOP_LINE


def test_every_regulatory_element_is_used_or_counted(rules_map):
    assert rules_map.used == {
        "regulatory_element:traffic_sign:usR1-1": 2,
        "regulatory_element:right_of_way:stop": 1,
        "regulatory_element:all_way_stop": 1,
        "regulatory_element:speed_limit": 2,
        "links:vehicle": 10,
        "links:bicycle": 6,
        "links:vehicle:bus": 2,
        "stop_controlled_lane": 4,
        "speed_limit_lane": 5,
        "stop_sign": 3,
    }
    assert rules_map.dropped == {
        "regulatory_element:right_of_way:yield": 1,
        "regulatory_element:traffic_sign:de205": 1,
        "regulatory_element:traffic_light": 1,
        "regulatory_element:speed_limit:unreadable": 1,
        "regulatory_element:speed_limit:no_lanelet": 1,
        "stop_sign_without_position": 1,
        "unreadable_speed_limit_tag": 1,
        "virtual": 1,
        "way_type:traffic_sign": 4,
    }
    counted = [
        n
        for counts in (rules_map.used, rules_map.dropped)
        for key, n in counts.items()
        if key.startswith("regulatory_element:")
    ]
    assert sum(counted) == len(ELEMENTS)


def test_bike_and_bus_lanelets_get_topology(rules_map, lanes):
    relations = {
        i: {name: getattr(lane, name) for name in ("left", "right", "prev", "next")}
        for i, lane in lanes.items()
    }
    assert relations == {
        100: {"left": (102,), "right": (103,), "prev": (), "next": (101,)},
        101: {"left": (105,), "right": (104,), "prev": (100,), "next": (107,)},
        102: {"left": (106,), "right": (100,), "prev": (), "next": (105,)},
        103: {"left": (100,), "right": (), "prev": (), "next": (104,)},
        104: {"left": (101,), "right": (), "prev": (103,), "next": ()},
        105: {"left": (), "right": (101,), "prev": (102,), "next": ()},
        106: {"left": (), "right": (102,), "prev": (), "next": ()},
        107: {"left": (), "right": (), "prev": (101,), "next": ()},
    }
    assert lanes[103].lane_type == lanes[104].lane_type == LaneType.BIKE_LANE
    links = sum(len(r) for rel in relations.values() for r in rel.values())
    assert links == sum(n for k, n in rules_map.used.items() if k.startswith("links:"))


def test_boundary_types_follow_the_bound_tags(lanes):
    expected = {
        100: (B.BROKEN, B.SOLID),
        101: (B.MIXED, B.ROAD_EDGE),
        102: (B.DOUBLE_SOLID, B.BROKEN),
        103: (B.SOLID, B.ROAD_EDGE),
        104: (B.ROAD_EDGE, B.ROAD_EDGE),
        105: (B.DOUBLE_BROKEN, B.MIXED),
        106: (B.ROAD_EDGE, B.DOUBLE_SOLID),
        107: (B.NONE, B.UNKNOWN),
    }
    assert {i: _boundaries(lane) for i, lane in lanes.items()} == expected


def test_speed_limits_in_mps(lanes):
    speeds = {i: lane.speed_limit for i, lane in lanes.items()}
    expected = {
        100: 30 * MPH,  # SpeedLimit sign_type "30 mph"
        101: 30 * MPH,
        102: 50 * KMH,  # tag "50": km/h
        103: 20 * KMH,  # tag "20 km/h"
        104: 0.0,  # tag "fast": unreadable
        105: 60 * KMH,  # SpeedLimit referring to a de274-60 sign
        106: 0.0,  # SpeedLimit "fast": unreadable
        107: 0.0,  # nothing stated: no default from the traffic rules
    }
    assert speeds == pytest.approx(expected)
    assert not any(lane.is_intersection for lane in lanes.values())


@pytest.mark.parametrize(
    "text, mps",
    [
        ("50", 50 * KMH),
        ("50 km/h", 50 * KMH),
        ("30mph", 30 * MPH),
        ("13.5 m/s", 13.5),
        ("12 mps", 12.0),
        ("de274-80", 80 * KMH),
        ("0", None),
        ("fast", None),
        ("de274", None),
    ],
)
def test_speed_mps(text, mps):
    assert lanelet_map.speed_mps(text) == (None if mps is None else pytest.approx(mps))


def test_the_map_makes_a_valid_scene(rules_map):
    scene = dataclasses.replace(random_scene(0), lanes=rules_map.lanes, signs=rules_map.signs)
    scene.validate()


# ----------------------------------------------------------------------------------------
# The fixture maps
# ----------------------------------------------------------------------------------------

fixtures = pytest.mark.skipif(not DIR.is_dir(), reason=f"fixtures missing: {DIR}")


def _boundaries(lane) -> tuple[BoundaryType, BoundaryType]:
    """The boundary type of each side, checking that it is one stretch over the lane."""
    length = arc_length(lane.centerline)[-1]
    sides = []
    for stretches in (lane.left_boundary, lane.right_boundary):
        ((start, end, boundary),) = stretches
        assert (start, end) == (0.0, pytest.approx(length, abs=1e-9))
        sides.append(BoundaryType(boundary))
    return tuple(sides)


# The bound tags of the fixture maps, and the boundary type each stands for.
TAG_BOUNDARIES = {
    ("line_thin", "dashed"): B.BROKEN,
    ("line_thin", "solid"): B.SOLID,
    ("line_thin", "solid_solid"): B.DOUBLE_SOLID,
    ("virtual", ""): B.NONE,
    ("road_border", ""): B.ROAD_EDGE,
}


def _bounds_from_osm(path: pathlib.Path) -> dict[int, tuple[BoundaryType, BoundaryType]]:
    """Lanelet id -> boundary types of its left / right member ways, read from the XML."""
    root = ET.parse(path).getroot()

    def tags(element) -> dict[str, str]:
        return {t.get("k"): t.get("v") for t in element.findall("tag")}

    ways = {int(w.get("id")): tags(w) for w in root.findall("way")}
    bounds = {}
    for relation in root.findall("relation"):
        if tags(relation).get("type") != "lanelet":
            continue
        roles = {m.get("role"): int(m.get("ref")) for m in relation.findall("member")}
        sides = [ways[roles[side]] for side in ("left", "right")]
        bounds[int(relation.get("id"))] = tuple(
            TAG_BOUNDARIES[(t["type"], t.get("subtype", ""))] for t in sides
        )
    return bounds


@fixtures
def test_fixture_boundaries_match_the_osm_tags():
    # TestScenarioForScripts through the loader (validated scenes); way 11 is a dashed
    # line_thin, ways 10 and 12 road borders.
    (scene, *_) = interaction.scenes_from_path(str(TEST_CSV), map_path=str(TEST_OSM))
    got = {lane.id: _boundaries(lane) for lane in scene.lanes}
    assert got == {20: (B.BROKEN, B.ROAD_EDGE), 21: (B.BROKEN, B.ROAD_EDGE)}
    assert got == _bounds_from_osm(TEST_OSM)
    assert lanelet_map.load_map(str(TEST_OSM)).used == {}
    av2 = lanelet_map.load_map(str(AV2_OSM))
    assert {lane.id: _boundaries(lane) for lane in av2.lanes} == _bounds_from_osm(AV2_OSM)


@fixtures
def test_fixture_bike_lanes_are_linked():
    av2 = lanelet_map.load_map(str(AV2_OSM))
    by_id = {lane.id: lane for lane in av2.lanes}
    bike = [lane for lane in av2.lanes if lane.lane_type == LaneType.BIKE_LANE]
    assert len(bike) == 37 and all(lane.next or lane.prev for lane in bike)
    # Roads lead into bike lanes and back (bicycles may use roads).
    assert any(by_id[n].lane_type != LaneType.BIKE_LANE for lane in bike for n in lane.next)
    for lane in av2.lanes:
        assert all(lane.id in by_id[n].prev for n in lane.next)
        assert all(lane.id in by_id[n].right for n in lane.left)
    relations = sum(len(x.next) + len(x.prev) + len(x.left) + len(x.right) for x in av2.lanes)
    assert av2.used == {"links:vehicle": 80, "links:bicycle": 92}
    assert relations == 80 + 92
    scene = dataclasses.replace(random_scene(0), lanes=av2.lanes, signs=av2.signs)
    scene.validate()


@pytest.mark.parametrize("emergency_lane", [False, True])
def test_vehicle_kinds_that_pass_the_same_lanelets_share_one_routing_graph(
    tmp_path, monkeypatch, emergency_lane
):
    """The topology from one routing graph per distinct set of passable lanelets equals the
    union over every participant's graph, and so do the per-participant link counts. With
    one lanelet made an emergency lane, the emergency vehicles pass what the others do not:
    their graph is built too."""
    from lanelet2.projection import UtmProjector

    text = TEST_OSM.read_text()
    if emergency_lane:
        text, n = re.subn(r'(<tag k="subtype" v=")road(")', r"\1emergency_lane\2", text, count=1)
        assert n == 1
    path = tmp_path / "map.osm"
    path.write_text(text)
    lmap, _ = lanelet2.io.loadRobust(str(path), UtmProjector(lanelet2.io.Origin(0.0, 0.0)))
    lanes = [ll for ll in lmap.laneletLayer if ll.attributes["subtype"] != "crosswalk"]
    built = []
    graph = lanelet2.routing.RoutingGraph
    monkeypatch.setattr(
        lanelet2.routing, "RoutingGraph", lambda *a: (built.append(1), graph(*a))[1]
    )
    used, used_all = {}, {}
    links = lanelet_map._topology(lmap, lanes, used)
    shared = len(built)
    assert links == lanelet_map._topology(lmap, lanes, used_all, every_graph=True)
    assert used == used_all
    assert shared == (3 if emergency_lane else 2)  # vehicles (and emergency ones), bicycles
    assert len(built) - shared == len(lanelet_map.ROUTING_PARTICIPANTS)
