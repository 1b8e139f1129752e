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
* Topology from a lanelet2 ``RoutingGraph`` with German vehicle rules: ``following`` ->
  ``next``, ``previous`` -> ``prev``; ``left`` / ``right`` = lanelet2's ``left`` (lane change
  allowed) or ``adjacentLeft`` (same direction, lane change not allowed), likewise right. A
  lanelet a vehicle may not use (``bicycle_lane``) is not in that graph and has no relations.
  Opposite-direction neighbours are no left/right relation (lanelet2 gives none). A two-way
  lanelet (``one_way=no``) appears once, in the direction of its bounds.

Signs (``Sign``) from the linestring layer by ``type`` (id = way id):

* ``road_border``, ``curbstone``, ``guard_rail`` -> ROAD_EDGE; ``stop_line`` -> STOP_LINE;
  ``pedestrian_marking`` -> PEDESTRIAN_MARKING;
* ``line_thin`` / ``line_thick`` by ``subtype``: ``dashed`` -> LINE_BROKEN_*, ``solid`` ->
  LINE_SOLID_*, ``solid_solid`` -> LINE_DOUBLE_*, other subtypes -> LINE_OTHER; ``color=yellow``
  gives the yellow variant, any other or no colour the white one;
* ``virtual`` lines are skipped (counted as ``virtual``); other types (``bike_marking``,
  ``traffic_sign``, ``building``, ...) are dropped, counted as ``way_type:<type>``.
* Areas (area layer) of ``subtype=crosswalk``, or whose type or subtype names a pedestrian
  area (contains "pedestrian"), -> CROSSWALK polygons of their outer bound (id = area id).
  The polygon layer (``area=yes`` ways) is not read.

A linestring or polygon with < 2 points is dropped (``short_linestring``); a sign whose id is
already taken (ways and relations have separate OSM id spaces) is dropped (``duplicate_id``);
lane relations to lanelets that are not lanes are dropped (``dangling_lane_ref``). The counts
are ``MapData.dropped``.
"""

from __future__ import annotations

import functools
import os
from typing import NamedTuple

import numpy as np

from hdgt_jax.types import Lane, LaneType, Sign, SignType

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


class MapData(NamedTuple):
    """A parsed map: lanes and signs sorted by id, and what was dropped ({reason: count})."""

    lanes: tuple[Lane, ...]
    signs: tuple[Sign, ...]
    dropped: dict[str, int]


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
    lanes, crosswalks = _lanes(lmap, dropped)
    signs = _signs(lmap, crosswalks, dropped)
    return MapData(lanes=lanes, signs=signs, dropped=dropped)


def _count(dropped: dict[str, int], reason: str, n: int = 1) -> None:
    if n:
        dropped[reason] = dropped.get(reason, 0) + n


def _attr(primitive, key: str) -> str:
    return primitive.attributes[key] if key in primitive.attributes else ""


def _xy(points) -> np.ndarray:
    return np.array([[p.x, p.y] for p in points], np.float64).reshape(-1, 2)


def _open(polygon: np.ndarray) -> np.ndarray:
    """Drops a repeated first vertex at the end: polygons are implicitly closed."""
    if len(polygon) > 1 and np.array_equal(polygon[0], polygon[-1]):
        return polygon[:-1]
    return polygon


def _lanes(lmap, dropped: dict[str, int]) -> tuple[tuple[Lane, ...], list[Sign]]:
    """Lanes with their RoutingGraph topology, and crosswalk lanelets as polygons."""
    import lanelet2
    from lanelet2.traffic_rules import Locations, Participants

    rules = lanelet2.traffic_rules.create(Locations.Germany, Participants.Vehicle)
    graph = lanelet2.routing.RoutingGraph(lmap, rules)
    raw, crosswalks = [], []
    for ll in sorted(lmap.laneletLayer, key=lambda x: x.id):
        subtype = _attr(ll, "subtype")
        if subtype in PEDESTRIAN_LANELETS:
            if subtype == "crosswalk":
                points = np.concatenate([_xy(ll.leftBound), _xy(ll.rightBound)[::-1]])
                crosswalks.append(Sign(int(ll.id), _open(points), int(SignType.CROSSWALK)))
            else:
                _count(dropped, "pedestrian_lanelet")
            continue
        centerline = _xy(ll.centerline)
        if len(centerline) < 2:
            _count(dropped, "short_linestring")
            continue
        left = [x for x in (graph.left(ll), graph.adjacentLeft(ll)) if x is not None]
        right = [x for x in (graph.right(ll), graph.adjacentRight(ll)) if x is not None]
        relations = {
            "next": graph.following(ll, False),
            "prev": graph.previous(ll, False),
            "left": left,
            "right": right,
        }
        relations = {k: sorted({int(x.id) for x in v}) for k, v in relations.items()}
        raw.append(
            (int(ll.id), centerline, int(LANE_TYPES.get(subtype, LaneType.UNDEFINED)), relations)
        )
    ids = {r[0] for r in raw}
    lanes = []
    for lane_id, centerline, lane_type, relations in raw:
        kept = {}
        for name, others in relations.items():
            kept[name] = tuple(o for o in others if o in ids)
            _count(dropped, "dangling_lane_ref", len(others) - len(kept[name]))
        lanes.append(Lane(id=lane_id, centerline=centerline, lane_type=lane_type, **kept))
    return tuple(lanes), crosswalks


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


def _signs(lmap, crosswalks: list[Sign], dropped: dict[str, int]) -> tuple[Sign, ...]:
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
    return tuple(sorted(signs, key=lambda s: s.id))
