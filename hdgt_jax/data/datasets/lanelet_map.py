"""Lanelet2 OSM maps (INTERACTION) to the Scene IR's lanes and signs.

The map is loaded with ``lanelet2`` exactly as the INTERACTION scripts do, with
``UtmProjector(Origin(0, 0))``: map x/y are then the track CSVs' x/y (checked on both fixture
pairs). Each map is parsed once per process (``load_map`` caches by path, size and mtime) and
only plain numpy / ``Lane`` / ``Sign`` objects leave this module: lanelet2 objects do not
pickle.

Lanes (``Lane``): one per lanelet, its lanelet2 ``centerline`` (2D) and the lanelet id.

* ``subtype`` -> ``LaneType``: ``highway`` FREEWAY; ``road``, ``bus_lane``, ``emergency_lane``,
  ``play_street`` SURFACE_STREET; ``bicycle_lane`` BIKE_LANE; anything else UNDEFINED.
* Pedestrian lanelets are not lanes: ``crosswalk`` lanelets become ``SignType.CROSSWALK``
  polygons (left bound, then the right bound reversed; id = lanelet id); ``walkway`` and
  ``stairs`` lanelets are dropped (counted as ``pedestrian_lanelet``).
* Topology: the union of the lanelet2 ``RoutingGraph`` relations of every participant class
  in ``ROUTING_PARTICIPANTS`` (German rules) that may use some lane of the map: vehicles,
  bicycles, buses, taxis, emergency vehicles, ... (pedestrians are left out: their lanelets
  are no lanes; lanelet2 has no rules for trains). ``following`` -> ``next``, ``previous``
  -> ``prev``; ``left`` / ``right`` = lanelet2's ``left`` (lane change allowed) or
  ``adjacentLeft`` (same direction, lane change not allowed), likewise right. So a
  ``bicycle_lane`` is related to the bike lanes and the roads (which bicycles may use) it
  follows or lies beside, and a ``bus_lane`` through the bus graph. Each relation is a sorted
  tuple of ids without repeats. Opposite-direction neighbours are no left/right relation
  (lanelet2 gives none). A two-way lanelet (``one_way=no``) appears once, in the direction of
  its bounds.
* ``left_boundary`` / ``right_boundary``: one stretch ``(0, centerline length,
  BoundaryType)`` from the tags of the lanelet's ``leftBound`` / ``rightBound`` (as lanelet2
  gives them for the lanelet's direction), mapped by ``BOUNDARY_TYPES``: ``line_thin`` /
  ``line_thick`` ``dashed`` BROKEN, ``solid`` SOLID, ``dashed_dashed`` DOUBLE_BROKEN,
  ``solid_solid`` DOUBLE_SOLID, ``solid_dashed`` / ``dashed_solid`` MIXED; ``virtual`` NONE;
  ``curbstone``, ``road_border``, ``guard_rail`` ROAD_EDGE; any other type or subtype UNKNOWN.
* ``stop_controlled``: the lanelet is governed by a stop (see regulatory elements below).
* ``speed_limit`` (m/s), only where the map states one: the lanelet's first ``SpeedLimit``
  regulatory element whose sign type reads as a speed (as lanelet2, elements before tags),
  else its ``speed_limit`` tag; else 0.
  Read are German signs ``de274-<N>`` (N km/h) and speeds ``"<number> [km/h|kmh|kph|mph|mps|
  m/s]"`` (no unit: km/h, as lanelet2 reads them). No default is taken from the traffic
  rules (lanelet2's city / highway limits are not stated by the map), and per-participant
  ``speed_limit:<participant>`` tags are not read. An unreadable tag is counted
  (``unreadable_speed_limit_tag``).
* ``is_intersection`` is always False: Lanelet2 / INTERACTION maps have no tag that says a
  lanelet lies in an intersection.

Regulatory elements (lanelet2's regulatory-element layer, by class), each counted once by
subtype, in ``MapData.used`` where it sets something, else in ``MapData.dropped``:

* Stops. A ``TrafficSign`` whose sign type (lanelet2's ``type()``: the ``subtype`` of its
  ``refers`` sign way, or its ``sign_type`` tag) is in ``STOP_SIGN_TYPES`` makes the
  lanelets that list it stop-controlled; an ``AllWayStop`` its lanelets (role ``yield``); a
  ``RightOfWay`` whose stop line (``ref_line``) is a ``type=stop_line`` way its ``yield``
  lanelets. Counted as used ``regulatory_element:traffic_sign:<sign type>``,
  ``regulatory_element:all_way_stop``, ``regulatory_element:right_of_way:stop``. A
  ``RightOfWay`` without a stop line (no ``ref_line``, or one that is no ``stop_line`` way:
  yield only, no stop required) sets nothing and is dropped as
  ``regulatory_element:right_of_way:yield``.
* Each stop adds a ``SignType.STOP_SIGN`` polygon, a square of side ``STOP_SIGN_SIZE_M``
  around the middle (half the arc length) of each of its stop lines (``ref_line`` /
  ``stopLines()``); an element without stop lines gets one at the middle of each of its sign
  ways (the vertex mean of a sign polygon) instead; one without either gets none (counted
  ``stop_sign_without_position``). One polygon per stop-line or sign way, however many
  elements name it; its id is the (first) element's id, or, where a sign already has that
  id (ways and relations have separate id spaces), a new id above every other sign id.
* ``SpeedLimit``: used (``regulatory_element:speed_limit``) when its sign type reads as a
  speed and some lanelet lists it; else dropped as ``regulatory_element:speed_limit:
  unreadable`` / ``:no_lanelet``.
* Dropped: ``TrafficSign`` of other sign types (``regulatory_element:traffic_sign:<type>``),
  ``TrafficLight`` (``regulatory_element:traffic_light``: INTERACTION has no light states),
  anything else (``regulatory_element:<subtype>``). lanelet2 itself refuses maps with an
  element of an unknown subtype.

Signs (``Sign``) from the linestring layer by ``type`` (id = way id):

* ``road_border``, ``curbstone``, ``guard_rail`` -> ROAD_EDGE; ``stop_line`` -> STOP_LINE;
  ``pedestrian_marking`` -> PEDESTRIAN_MARKING;
* ``line_thin`` / ``line_thick`` by ``subtype``: ``dashed`` -> LINE_BROKEN_*, ``solid`` ->
  LINE_SOLID_*, ``solid_solid`` -> LINE_DOUBLE_*, other subtypes -> LINE_OTHER; ``color=yellow``
  gives the yellow variant, any other or no colour the white one;
* ``virtual`` lines are skipped (counted as ``virtual``); other types (``bike_marking``,
  ``traffic_sign``, ``building``, ...) are dropped, counted as ``way_type:<type>`` (a stop
  sign's way too: the sign itself is the STOP_SIGN polygon above).
* Areas (area layer) of ``subtype=crosswalk``, or whose type or subtype names a pedestrian
  area (contains "pedestrian"), -> CROSSWALK polygons of their outer bound (id = area id).
  The polygon layer (``area=yes`` ways) is not read.

A linestring or polygon with < 2 points is dropped (``short_linestring``); a sign whose id is
already taken (ways and relations have separate OSM id spaces) is dropped (``duplicate_id``);
lane relations to lanelets that are not lanes are dropped (``dangling_lane_ref``). The counts
are ``MapData.dropped``. ``MapData.used`` counts what was read beyond lanes and signs: the
regulatory elements above, ``stop_controlled_lane``, ``speed_limit_lane``, ``stop_sign``
(polygons), and ``links:<participant>``: the lane relations (between lanes) that the routing
graph of that participant class gave first, taking the classes in ``ROUTING_PARTICIPANTS``
order (``links:vehicle`` = every vehicle relation; they sum to every relation of the lanes).
``MapData`` still unpacks as ``lanes, signs, dropped``.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import re
from collections.abc import Iterator

import numpy as np

from hdgt_jax.data.polylines import arc_length, interpolate_at
from hdgt_jax.enums import BoundaryType, LaneType, SignType
from hdgt_jax.scene import Lane, Sign, freeze_map

LANE_TYPES = {
    "highway": LaneType.FREEWAY,
    "road": LaneType.SURFACE_STREET,
    "bus_lane": LaneType.SURFACE_STREET,
    "emergency_lane": LaneType.SURFACE_STREET,
    "play_street": LaneType.SURFACE_STREET,
    "bicycle_lane": LaneType.BIKE_LANE,
}
PEDESTRIAN_LANELETS = ("crosswalk", "walkway", "stairs")

WAY_SIGNS = {
    "road_border": SignType.ROAD_EDGE,
    "curbstone": SignType.ROAD_EDGE,
    "guard_rail": SignType.ROAD_EDGE,
    "stop_line": SignType.STOP_LINE,
    "pedestrian_marking": SignType.PEDESTRIAN_MARKING,
}
PAINTED_LINES = ("line_thin", "line_thick")
# (subtype, is yellow) -> sign type of a painted line.
LINE_SIGNS = {
    ("dashed", False): SignType.LINE_BROKEN_WHITE,
    ("solid", False): SignType.LINE_SOLID_WHITE,
    ("solid_solid", False): SignType.LINE_DOUBLE_WHITE,
    ("dashed", True): SignType.LINE_BROKEN_YELLOW,
    ("solid", True): SignType.LINE_SOLID_YELLOW,
    ("solid_solid", True): SignType.LINE_DOUBLE_YELLOW,
}

# (type, subtype) of a lanelet bound -> its BoundaryType; subtype None: whatever the subtype.
# Anything not listed is BoundaryType.UNKNOWN.
BOUNDARY_TYPES: dict[tuple[str, str | None], BoundaryType] = {
    **{
        (line, subtype): boundary
        for line in PAINTED_LINES
        for subtype, boundary in (
            ("dashed", BoundaryType.BROKEN),
            ("solid", BoundaryType.SOLID),
            ("dashed_dashed", BoundaryType.DOUBLE_BROKEN),
            ("solid_solid", BoundaryType.DOUBLE_SOLID),
            ("solid_dashed", BoundaryType.MIXED),
            ("dashed_solid", BoundaryType.MIXED),
        )
    },
    ("virtual", None): BoundaryType.NONE,
    ("curbstone", None): BoundaryType.ROAD_EDGE,
    ("road_border", None): BoundaryType.ROAD_EDGE,
    ("guard_rail", None): BoundaryType.ROAD_EDGE,
}

# lanelet2 ``Participants`` whose routing graphs give the topology, in the order the links
# are credited (``links:<participant>``): vehicles first (the graph this module used alone
# before), then bicycles, then the vehicle kinds by name. Not here: Pedestrian (their
# lanelets are no lanes), Train (lanelet2 has no German rules for it).
ROUTING_PARTICIPANTS = (
    "Vehicle",
    "Bicycle",
    "VehicleBus",
    "VehicleCar",
    "VehicleCarCombustion",
    "VehicleCarElectric",
    "VehicleEmergency",
    "VehicleMotorcycle",
    "VehicleTaxi",
    "VehicleTruck",
)

# Sign types (lanelet2 ``TrafficSign.type()``, compared case-insensitively) of a stop sign:
# US MUTCD R1-1 and German StVO 206.
STOP_SIGN_TYPES = ("usr1-1", "de206")
STOP_SIGN_SIZE_M = 1.0  # side of the square polygon that stands for a stop sign

_KMH = 1.0 / 3.6
# Unit -> m/s per unit of a Lanelet2 speed; no unit is km/h.
_SPEED_UNITS = {
    "": _KMH,
    "km/h": _KMH,
    "kmh": _KMH,
    "kph": _KMH,
    "mph": 0.44704,
    "mps": 1.0,
    "m/s": 1.0,
}
_SPEED = re.compile(r"(\d+(?:\.\d*)?|\.\d+)\s*(km/h|kmh|kph|mph|mps|m/s)?")
_GERMAN_LIMIT_SIGN = re.compile(r"de274-(\d+)")


@dataclasses.dataclass(frozen=True)
class MapData:
    """A parsed map: lanes and signs sorted by id, what was dropped and what was read beyond
    lanes and signs ({reason: count} each, see the module docstring).

    Unpacks as ``lanes, signs, dropped = load_map(path)``."""

    lanes: tuple[Lane, ...]
    signs: tuple[Sign, ...]
    dropped: dict[str, int]
    used: dict[str, int] = dataclasses.field(default_factory=dict)

    def __iter__(self) -> Iterator:
        return iter((self.lanes, self.signs, self.dropped))


def load_map(path: str) -> MapData:
    """Parses a Lanelet2 OSM file once per process. Raises ValueError naming the file and
    lanelet2's first error when lanelet2 cannot load it."""
    try:
        st = os.stat(path)
    except OSError as e:
        raise ValueError(f"{path}: cannot read the map file ({e.strerror})") from None
    result = _load_map_cached(os.path.abspath(path), st.st_size, st.st_mtime_ns)
    if isinstance(result, str):  # errors are cached too, so a bad map is not re-parsed per scene
        raise ValueError(result)
    return result


@functools.lru_cache(maxsize=32)
def _load_map_cached(path: str, size: int, mtime_ns: int) -> MapData | str:
    del size, mtime_ns  # part of the cache key only
    import lanelet2
    from lanelet2.projection import UtmProjector

    bad = _bad_coordinate(path)
    if bad is not None:
        return bad
    try:
        lmap, errors = lanelet2.io.loadRobust(path, UtmProjector(lanelet2.io.Origin(0.0, 0.0)))
    except RuntimeError as e:
        first = (str(e).strip().splitlines() or ["unknown error"])[0]
        return f"{path}: lanelet2 cannot load the map: {first}; fix or replace the OSM file"
    # lanelet2 starts its list with a header line ("Errors ocurred while parsing ...").
    errors = [e.strip().lstrip("- ").strip() for e in errors if not e.startswith("Errors oc")]
    if errors:
        return (
            f"{path}: lanelet2 reported {len(errors)} error(s) loading the map, the first: "
            f"{errors[0]}; fix the OSM file"
        )
    dropped: dict[str, int] = {}
    used: dict[str, int] = {}
    rules = _regulatory_elements(lmap, dropped, used)
    lanes, crosswalks = _lanes(lmap, rules, dropped, used)
    signs = _signs(lmap, crosswalks, rules.stops, dropped, used)
    # Every case of the scenario shares these objects: read-only, so that their repair and
    # validation are done once (``scene.freeze_map``).
    freeze_map(lanes, signs)
    return MapData(lanes=lanes, signs=signs, dropped=dropped, used=used)


# A ``lat`` / ``lon`` attribute (not ``minlat``) whose value, in either quotes, is a plain
# decimal number (finite: at most a two-digit exponent); patterns that start with a literal,
# which ``re`` finds by a fast scan.
_NUMBER = rb"-?[0-9]+(?:\.[0-9]+)?(?:[eE][-+]?[0-9]{1,2})?"
_COORDINATE = {
    field: tuple(
        re.compile(b" " + field.encode() + b"=" + quote + _NUMBER + quote) for quote in (b'"', b"'")
    )
    for field in ("lat", "lon")
}


def _bad_coordinate(path: str) -> str | None:
    """The error of the first node whose ``lat`` / ``lon`` is not a finite number (lanelet2
    reads such a value as 0: the node would jump to the projection's origin), else None.
    A file that is not XML is left to lanelet2's own error.

    First a scan of the raw bytes (``_all_coordinates_finite``, about 8x faster than a
    parse); a file it cannot clear (a bad or unusual value, a comment, a node without
    both attributes) gets the exact check, expat's start-tag callbacks, which names the
    node (a third of the time of ``ElementTree.iterparse``, which builds every element)."""
    with open(path, "rb") as f:
        data = f.read()
    if _all_coordinates_finite(data):
        return None
    return _bad_coordinate_parsed(path)


def _all_coordinates_finite(data: bytes) -> bool:
    """True when the file has no comment or CDATA section and as many ``lat`` and as many
    ``lon`` attributes (after a space) holding a plain decimal number as ``<node`` tags (with
    a space). False means "not cleared", not "bad"."""
    if b"<!--" in data or b"<![CDATA[" in data:
        return False
    nodes = data.count(b"<node ")
    return all(
        len(double.findall(data)) + len(single.findall(data)) == nodes
        for double, single in _COORDINATE.values()
    )


def _bad_coordinate_parsed(path: str) -> str | None:
    """``_bad_coordinate`` by a parse of the file."""
    import math
    import xml.parsers.expat

    class Found(Exception):
        pass

    def start(tag: str, attributes: dict[str, str]) -> None:
        if tag != "node":
            return
        for field in ("lat", "lon"):
            value = attributes.get(field)
            try:
                ok = value is not None and math.isfinite(float(value))
            except ValueError:
                ok = False
            if not ok:
                raise Found(
                    f"{path}: node {attributes.get('id')}: field {field!r}: {value!r} is "
                    "not a number; fix the OSM file"
                )

    parser = xml.parsers.expat.ParserCreate()
    parser.StartElementHandler = start
    try:
        with open(path, "rb") as f:
            parser.ParseFile(f)
    except Found as e:
        return str(e)
    except xml.parsers.expat.ExpatError:
        return None
    return None


def _count(counts: dict[str, int], reason: str, n: int = 1) -> None:
    if n:
        counts[reason] = counts.get(reason, 0) + n


def _attr(primitive, key: str) -> str:
    return primitive.attributes[key] if key in primitive.attributes else ""


def _xy(points) -> np.ndarray:
    return np.array([[p.x, p.y] for p in points], np.float64).reshape(-1, 2)


def _open(polygon: np.ndarray) -> np.ndarray:
    """Drops a repeated first vertex at the end: polygons are implicitly closed."""
    if len(polygon) > 1 and np.array_equal(polygon[0], polygon[-1]):
        return polygon[:-1]
    return polygon


# ----------------------------------------------------------------------------------------
# Regulatory elements
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Rules:
    """What the regulatory elements say: lanelet ids that must stop, speed limits (m/s) by
    lanelet id, and the stop positions as {way id: (element id, xy [2])}."""

    stop_lanelets: set[int]
    speed_limits: dict[int, float]
    stops: dict[int, tuple[int, np.ndarray]]


def speed_mps(text: str) -> float | None:
    """A Lanelet2 speed (``"50"``, ``"30 mph"``, ``"13.9 m/s"``, German sign ``"de274-60"``)
    in m/s; None when it does not read as a positive speed."""
    text = text.strip().lower()
    sign = _GERMAN_LIMIT_SIGN.fullmatch(text)
    if sign:
        value = float(sign[1]) * _KMH
    else:
        speed = _SPEED.fullmatch(text)
        if not speed:
            return None
        value = float(speed[1]) * _SPEED_UNITS[speed[2] or ""]
    return value if 0 < value < float("inf") else None


def _middle(primitive) -> np.ndarray:
    """The middle of a linestring (half its arc length) or of a polygon (vertex mean)."""
    import lanelet2

    points = _xy(primitive)
    if isinstance(primitive, lanelet2.core.ConstPolygon3d):
        return _open(points).mean(axis=0)
    return interpolate_at(points, np.array([arc_length(points)[-1] / 2]))[0]


def _add_stops(rules: _Rules, element_id: int, lines, signs, dropped: dict[str, int]) -> None:
    """A stop position at each stop line, else at each sign; the first element naming a way
    gives its id."""
    places = [x for x in lines if len(x)] or [x for x in signs if len(x)]
    if not places:
        _count(dropped, "stop_sign_without_position")
    for place in places:
        rules.stops.setdefault(int(place.id), (element_id, _middle(place)))


def _regulatory_elements(lmap, dropped: dict[str, int], used: dict[str, int]) -> _Rules:
    from lanelet2.core import AllWayStop, RightOfWay, SpeedLimit, TrafficSign

    rules = _Rules(set(), {}, {})
    listed_by: dict[int, list[int]] = {}  # element id -> ids of the lanelets that list it
    for ll in sorted(lmap.laneletLayer, key=lambda x: x.id):
        first_limit = None
        for element in ll.regulatoryElements:
            listed_by.setdefault(int(element.id), []).append(int(ll.id))
            if first_limit is None and isinstance(element, SpeedLimit):
                first_limit = speed_mps(_sign_type(element))
        if first_limit is not None:
            rules.speed_limits[int(ll.id)] = first_limit
    for element in sorted(lmap.regulatoryElementLayer, key=lambda x: x.id):
        element_id = int(element.id)
        key = f"regulatory_element:{_attr(element, 'subtype') or 'none'}"
        if isinstance(element, SpeedLimit):  # before TrafficSign: a SpeedLimit is one
            if speed_mps(_sign_type(element)) is None:
                _count(dropped, f"{key}:unreadable")
            elif element_id not in listed_by:
                _count(dropped, f"{key}:no_lanelet")
            else:
                _count(used, key)
        elif isinstance(element, TrafficSign):
            sign = _sign_type(element)
            if sign.lower() not in STOP_SIGN_TYPES:
                _count(dropped, f"{key}:{sign or 'none'}")
                continue
            _count(used, f"{key}:{sign}")
            rules.stop_lanelets.update(listed_by.get(element_id, ()))
            _add_stops(rules, element_id, element.refLines(), element.trafficSigns(), dropped)
        elif isinstance(element, AllWayStop):
            _count(used, key)
            rules.stop_lanelets.update(int(x.id) for x in element.lanelets())
            _add_stops(rules, element_id, element.stopLines(), element.trafficSigns(), dropped)
        elif isinstance(element, RightOfWay):
            line = element.stopLine
            if line is None or _attr(line, "type") != "stop_line":
                _count(dropped, f"{key}:yield")
                continue
            _count(used, f"{key}:stop")
            rules.stop_lanelets.update(int(x.id) for x in element.yieldLanelets())
            _add_stops(rules, element_id, [line], [], dropped)
        else:  # TrafficLight and any other class
            _count(dropped, key)
    return rules


def _sign_type(element) -> str:
    """lanelet2's sign type of a TrafficSign / SpeedLimit ("" where it has none)."""
    try:
        return str(element.type())
    except RuntimeError:
        return ""


# ----------------------------------------------------------------------------------------
# Lanes
# ----------------------------------------------------------------------------------------


def boundary_type(bound) -> BoundaryType:
    """The BoundaryType of a lanelet bound from its ``type`` / ``subtype`` tags."""
    kind, subtype = _attr(bound, "type"), _attr(bound, "subtype")
    return BOUNDARY_TYPES.get(
        (kind, subtype), BOUNDARY_TYPES.get((kind, None), BoundaryType.UNKNOWN)
    )


def _graph_relations(graph, ll) -> dict[str, list[int]]:
    left = [x for x in (graph.left(ll), graph.adjacentLeft(ll)) if x is not None]
    right = [x for x in (graph.right(ll), graph.adjacentRight(ll)) if x is not None]
    relations = {
        "next": graph.following(ll, False),
        "prev": graph.previous(ll, False),
        "left": left,
        "right": right,
    }
    return {k: [int(x.id) for x in v] for k, v in relations.items()}


def _topology(
    lmap, lane_lanelets: list, used: dict[str, int], every_graph: bool = False
) -> dict[int, dict[str, set]]:
    """{lanelet id: {relation: ids}}: the union over the ROUTING_PARTICIPANTS graphs. Counts
    per participant the links between lanes that its graph gave first.

    Among the vehicle kinds (``Vehicle...``) lanelet2's rules differ only in which lanelets
    and areas, in either direction, a kind may pass (lane changes follow the boundary
    lines alike for every vehicle): a kind that may pass exactly what an earlier kind
    passes has that kind's routing graph, which adds no link, so it is not built (a graph
    takes about 0.3 s for 1,000 lanelets). ``every_graph`` builds them all (tests)."""
    import lanelet2
    from lanelet2.traffic_rules import Locations, Participants

    lane_ids = {int(ll.id) for ll in lane_lanelets}
    links = {i: {"next": set(), "prev": set(), "left": set(), "right": set()} for i in lane_ids}
    passable: set[tuple[bool, ...]] = set()  # of the vehicle kinds whose graph was built
    for name in ROUTING_PARTICIPANTS:
        participant = getattr(Participants, name)
        rules = lanelet2.traffic_rules.create(Locations.Germany, participant)
        if not any(rules.canPass(ll) for ll in lane_lanelets):
            continue
        if name.startswith("Vehicle") and not every_graph:
            signature = (
                *(rules.canPass(ll) for ll in lmap.laneletLayer),
                *(rules.canPass(ll.invert()) for ll in lmap.laneletLayer),
                *(rules.canPass(area) for area in lmap.areaLayer),
            )
            if signature in passable:
                continue
            passable.add(signature)
        graph = lanelet2.routing.RoutingGraph(lmap, rules)
        new = 0
        for ll in lane_lanelets:
            for relation, others in _graph_relations(graph, ll).items():
                known = links[int(ll.id)][relation]
                fresh = set(others) - known
                known |= fresh
                new += len(fresh & lane_ids)
        _count(used, f"links:{participant}", new)
    return links


def _lanes(
    lmap, rules: _Rules, dropped: dict[str, int], used: dict[str, int]
) -> tuple[tuple[Lane, ...], list[Sign]]:
    """Lanes with their topology, boundaries, stop control and speed limits, and crosswalk
    lanelets as polygons."""
    lane_lanelets, crosswalks = [], []
    for ll in sorted(lmap.laneletLayer, key=lambda x: x.id):
        subtype = _attr(ll, "subtype")
        if subtype in PEDESTRIAN_LANELETS:
            if subtype == "crosswalk":
                points = np.concatenate([_xy(ll.leftBound), _xy(ll.rightBound)[::-1]])
                crosswalks.append(Sign(int(ll.id), _open(points), int(SignType.CROSSWALK)))
            else:
                _count(dropped, "pedestrian_lanelet")
        elif len(ll.centerline) < 2:
            _count(dropped, "short_linestring")
        else:
            lane_lanelets.append(ll)
    links = _topology(lmap, lane_lanelets, used)
    lanes = []
    for ll in lane_lanelets:
        kept = {}
        for name, others in links[int(ll.id)].items():
            kept[name] = tuple(sorted(o for o in others if o in links))
            _count(dropped, "dangling_lane_ref", len(others) - len(kept[name]))
        centerline = _xy(ll.centerline)
        length = float(arc_length(centerline)[-1])
        lanes.append(
            Lane(
                id=int(ll.id),
                centerline=centerline,
                lane_type=int(LANE_TYPES.get(_attr(ll, "subtype"), LaneType.UNDEFINED)),
                stop_controlled=int(ll.id) in rules.stop_lanelets,
                speed_limit=_speed_limit(ll, rules, dropped),
                left_boundary=((0.0, length, int(boundary_type(ll.leftBound))),),
                right_boundary=((0.0, length, int(boundary_type(ll.rightBound))),),
                **kept,
            )
        )
    _count(used, "stop_controlled_lane", sum(lane.stop_controlled for lane in lanes))
    _count(used, "speed_limit_lane", sum(lane.speed_limit > 0 for lane in lanes))
    return tuple(lanes), crosswalks


def _speed_limit(ll, rules: _Rules, dropped: dict[str, int]) -> float:
    """m/s from the lanelet's SpeedLimit element, else its ``speed_limit`` tag, else 0."""
    if int(ll.id) in rules.speed_limits:
        return rules.speed_limits[int(ll.id)]
    tag = _attr(ll, "speed_limit")
    if not tag:
        return 0.0
    speed = speed_mps(tag)
    if speed is None:
        _count(dropped, "unreadable_speed_limit_tag")
        return 0.0
    return speed


# ----------------------------------------------------------------------------------------
# Signs
# ----------------------------------------------------------------------------------------


def _way_sign_type(way) -> SignType | str:
    """The sign type of a linestring, or the reason it is not a sign."""
    kind = _attr(way, "type")
    if kind in WAY_SIGNS:
        return WAY_SIGNS[kind]
    if kind in PAINTED_LINES:
        yellow = _attr(way, "color") == "yellow"
        return LINE_SIGNS.get((_attr(way, "subtype"), yellow), SignType.LINE_OTHER)
    if kind == "virtual":
        return "virtual"
    return f"way_type:{kind or 'none'}"


def _is_crosswalk_area(area) -> bool:
    kind, subtype = _attr(area, "type"), _attr(area, "subtype")
    return subtype == "crosswalk" or "pedestrian" in kind or "pedestrian" in subtype


def _stop_square(center: np.ndarray) -> np.ndarray:
    half = STOP_SIGN_SIZE_M / 2
    return np.array([(-half, -half), (half, -half), (half, half), (-half, half)]) + center


def _signs(
    lmap,
    crosswalks: list[Sign],
    stops: dict[int, tuple[int, np.ndarray]],
    dropped: dict[str, int],
    used: dict[str, int],
) -> tuple[Sign, ...]:
    candidates: list[tuple[int, np.ndarray, SignType]] = []
    for way in sorted(lmap.lineStringLayer, key=lambda x: x.id):
        sign_type = _way_sign_type(way)
        if isinstance(sign_type, str):
            _count(dropped, sign_type)
            continue
        candidates.append((int(way.id), _xy(way), sign_type))
    for area in sorted(lmap.areaLayer, key=lambda x: x.id):
        if _is_crosswalk_area(area):
            points = _open(_xy(area.outerBoundPolygon()))
            candidates.append((int(area.id), points, SignType.CROSSWALK))
    candidates += [(s.id, s.points, SignType(s.sign_type)) for s in crosswalks]
    signs, taken = [], set()
    for sign_id, points, sign_type in candidates:
        if len(points) < 2:
            _count(dropped, "short_linestring")
        elif sign_id in taken:
            _count(dropped, "duplicate_id")
        else:
            taken.add(sign_id)
            signs.append(Sign(id=sign_id, points=points, sign_type=int(sign_type)))
    # Stop signs: the element's id unless a sign has it, else a new id above all others.
    fresh = max([*taken, *(element_id for element_id, _ in stops.values()), 0]) + 1
    for _, (element_id, center) in sorted(stops.items(), key=lambda kv: (kv[1][0], kv[0])):
        if element_id in taken:
            element_id, fresh = fresh, fresh + 1
        taken.add(element_id)
        signs.append(Sign(element_id, _stop_square(center), int(SignType.STOP_SIGN)))
    _count(used, "stop_sign", len(stops))
    return tuple(sorted(signs, key=lambda s: s.id))
