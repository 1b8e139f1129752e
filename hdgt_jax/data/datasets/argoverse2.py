"""Argoverse 2 motion forecasting: scenario parquet + local map JSON -> ``Scene``.

Format: DATA_FORMATS.md section 3. One scenario = one directory
``<split>/<scenario_id>/`` holding ``scenario_<id>.parquet`` (one row per observed
(track, timestep)) and ``log_map_archive_<id>.json`` (the local vector map). 10 Hz,
50 observed + 60 future steps; the test split's parquet files hold only the 50 observed
steps (every future state is then invalid and no target has labels).

Agents (one per track, ordered by id):
  * ``object_type`` vehicle, bus -> VEHICLE; pedestrian -> PEDESTRIAN; cyclist,
    motorcyclist -> CYCLIST; static, background, construction, riderless_bicycle, unknown
    -> OTHER. The context objects are kept (as QCNet does on AV2: they occupy space that
    the others avoid); ``meta["object_types"]`` counts every type. Nothing is dropped, so
    ``num_dropped_agents`` is 0; tracks never observed in the history stay in the scene and
    the graph builder leaves them out (``num_truncated["agents_unobserved"]``).
  * Track ids: numeric strings -> int; ``AV`` -> largest numeric id + 1 (the rule of the
    Waymo / INTERACTION conversions of the AV2 fixture, so one scene has the same ids in
    every format); other non-numeric strings (none in the release) follow in name order.
    ``is_ego`` marks ``AV`` (when it is valid at the current step). The rule is per file:
    a test-split file lacks the future-only tracks, so its AV id can be smaller than the
    full file's; submissions go through ``meta["track_names"]`` back to ``AV``.
  * Box sizes: AV2 has none, so per ``object_type`` constants (``BOX_SIZE_M``: the values
    the Waymo conversion of the fixture used for vehicle 4.7 x 2.0, pedestrian 0.7 x 0.7,
    riderless_bicycle 1.7 x 0.6 and static / background 1 x 1 m; a 12 x 2.55 m city bus,
    bicycle and motorcycle sizes for the types the fixture lacks).
  * Targets: the focal track (``focal_track_id``, category 3; it must be valid at the
    current step 49) and the scored tracks (category 2) valid at step 49 (those that are
    not are counted in ``meta["dropped_targets"]``). Training uses both; the single-agent
    benchmark metrics and the submission take the focal track alone.
  * Heading wrapped to [-pi, pi); velocities from the file (m/s).

Map (``read_map``; parsed once per process and path):
  * Lane segments -> ``Lane`` (id = AV2 id). Centerline: av2's rule
    (``get_lane_segment_centerline``): both boundaries resampled to the same number of
    points equally spaced in 3-D chordal arc length, averaged, z dropped. av2 uses 10
    points; lanes longer than 18 m get one point per 2 m instead (``CENTERLINE_SPACING_M``)
    so that long curved lanes keep their shape when the graph builder cuts them at 20 m.
    A one-point boundary pivots as in av2 (midpoints of that point and the other boundary).
  * lane_type VEHICLE, BUS -> SURFACE_STREET; BIKE -> BIKE_LANE. ``is_intersection`` ->
    ``Lane.is_intersection``; ``left/right_lane_mark_type`` -> ``left/right_boundary`` over
    the whole lane (``BOUNDARY_TYPES``). AV2 has no speed limits. successors -> next,
    predecessors -> prev; the predecessors that only the successors state (av2's map API
    treats predecessors as implicit) are added by ``repair_scene`` and counted in
    ``meta["added"]["lane_prev"]``. left/right_neighbor_id -> left/right only for same-direction
    neighbours: the shared boundary appears in the same order in both lanes (an
    opposite-direction neighbour shares it reversed, DATA_FORMATS 3.3); when the two lanes
    share no boundary exactly, the sign of the dot product of their start-to-end
    directions decides. References to lanes absent from the local map are dropped.
Signs:
  * pedestrian crossings -> CROSSWALK polygon edge1 + edge2 (reversed when both edges run
    the same way, so the 4 points go round the crossing); id = AV2 crossing id.
  * painted lane boundaries -> LINE_* polylines from the mark type (``MARK_TYPES``; NONE
    and UNKNOWN are not painted and give nothing); a boundary shared by two lanes (same
    points, either order, to 1 mm) is emitted once, in the driving direction of the
    lowest lane id holding it; ids = largest AV2 id of the map + 1, + 2, ... in lane-id
    order, left before right (the Waymo conversion's rule).
  * drivable-area outlines -> ROAD_EDGE polylines through every vertex and back to the
    first (a closed outline as an open polyline); id = AV2 area id.

``scene.meta`` keys beyond ``num_dropped_agents`` / ``dropped``:
  dropped_targets ({"scored_not_observed_at_current_step": scored tracks that cannot be
  targets}), added / repaired (``repair_scene``'s counts), scenario_id (str), city (str),
  focal_track_id (int id), scored_track_ids (int ids of
  every category-2 track, valid or not), track_names ({str(int id): original track_id}
  for every agent whose id is not its own string, at least ``AV``; the submission needs
  the original), object_types ({object_type: tracks}), track_categories ({"fragment",
  "unscored", "scored", "focal": tracks}), has_future (bool: any state after step 49),
  map_file (name of the map JSON), map_dropped ({"successors", "predecessors",
  "left_neighbours", "right_neighbours": references to lanes outside the local map}),
  opposite_neighbours (neighbour links left out because the neighbour drives the other way),
  shared_boundaries (painted boundaries not emitted again because a lane emitted them).

Split listing: ``open_split`` lists ``<data_dir>/<split>`` with one ``os.scandir`` (names
sorted, no per-file stat). ``describe()`` identifies the split by the sorted scenario
names (a hash), their count and the split directory's mtime instead of per-file sizes and
mtimes: a 250,000-scene split is described in milliseconds, but a file rewritten in place
inside a scenario directory goes unnoticed (replace the scenario directory, or clear the
cache). ``cache_dir`` is accepted and unused (the listing is the index).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import json
import math
import os
from collections import Counter
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from hdgt_jax import files
from hdgt_jax.data import polylines as pl
from hdgt_jax.data.repair import repair_scene
from hdgt_jax.enums import AgentType, BoundaryType, LaneType, SignType
from hdgt_jax.ops import geometry
from hdgt_jax.scene import Agents, Lane, Scene, Sign

DT = 0.1
NUM_HISTORY = 50
NUM_FUTURE = 60
LEADERBOARD = "argoverse2"  # hdgt_jax.leaderboard.argoverse2
PATH_OPTIONS: dict[str, tuple[str, str]] = {}
NUM_STEPS = NUM_HISTORY + NUM_FUTURE
CURRENT_STEP = NUM_HISTORY - 1
SPLITS = ("train", "val", "test")
# Bump when the scenes built from the same files change (describe() feeds the cache key).
LOADER_VERSION = 2  # 2: is_intersection, mark types as boundaries, dropped_targets

AGENT_TYPES: Mapping[str, AgentType] = {
    "vehicle": AgentType.VEHICLE,
    "bus": AgentType.VEHICLE,
    "pedestrian": AgentType.PEDESTRIAN,
    "cyclist": AgentType.CYCLIST,
    "motorcyclist": AgentType.CYCLIST,
    "static": AgentType.OTHER,
    "background": AgentType.OTHER,
    "construction": AgentType.OTHER,
    "riderless_bicycle": AgentType.OTHER,
    "unknown": AgentType.OTHER,
}
# (length, width) in metres per object_type; AV2 has no box sizes.
BOX_SIZE_M: Mapping[str, tuple[float, float]] = {
    "vehicle": (4.7, 2.0),
    "bus": (12.0, 2.55),
    "pedestrian": (0.7, 0.7),
    "cyclist": (1.7, 0.6),
    "motorcyclist": (2.2, 0.8),
    "riderless_bicycle": (1.7, 0.6),
    "static": (1.0, 1.0),
    "background": (1.0, 1.0),
    "construction": (1.0, 1.0),
    "unknown": (1.0, 1.0),
}
TRACK_CATEGORIES: Mapping[int, str] = {0: "fragment", 1: "unscored", 2: "scored", 3: "focal"}
EGO_TRACK_ID = "AV"

LANE_TYPES: Mapping[str, LaneType] = {
    "VEHICLE": LaneType.SURFACE_STREET,
    "BUS": LaneType.SURFACE_STREET,
    "BIKE": LaneType.BIKE_LANE,
}
# Painted lane-boundary mark types; None: not painted, no sign.
MARK_TYPES: Mapping[str, SignType | None] = {
    "DASHED_WHITE": SignType.LINE_BROKEN_WHITE,
    "SOLID_WHITE": SignType.LINE_SOLID_WHITE,
    "DOUBLE_SOLID_WHITE": SignType.LINE_DOUBLE_WHITE,
    "DASHED_YELLOW": SignType.LINE_BROKEN_YELLOW,
    "SOLID_YELLOW": SignType.LINE_SOLID_YELLOW,
    "DOUBLE_SOLID_YELLOW": SignType.LINE_DOUBLE_YELLOW,
    "DASH_SOLID_YELLOW": SignType.LINE_OTHER,
    "DASH_SOLID_WHITE": SignType.LINE_OTHER,
    "DOUBLE_DASH_YELLOW": SignType.LINE_OTHER,
    "DOUBLE_DASH_WHITE": SignType.LINE_OTHER,
    "SOLID_DASH_WHITE": SignType.LINE_OTHER,
    "SOLID_DASH_YELLOW": SignType.LINE_OTHER,
    "SOLID_BLUE": SignType.LINE_OTHER,
    "NONE": None,
    "UNKNOWN": None,
}
# Mark type -> the lane side's ``BoundaryType`` (SOLID_DASH: solid on the lane's own side,
# DASH_SOLID the reverse; both MIXED). NONE: AV2 states that no line is painted.
BOUNDARY_TYPES: Mapping[str, BoundaryType] = {
    "DASHED_WHITE": BoundaryType.BROKEN,
    "DASHED_YELLOW": BoundaryType.BROKEN,
    "SOLID_WHITE": BoundaryType.SOLID,
    "SOLID_YELLOW": BoundaryType.SOLID,
    "SOLID_BLUE": BoundaryType.SOLID,
    "DOUBLE_SOLID_WHITE": BoundaryType.DOUBLE_SOLID,
    "DOUBLE_SOLID_YELLOW": BoundaryType.DOUBLE_SOLID,
    "DOUBLE_DASH_WHITE": BoundaryType.DOUBLE_BROKEN,
    "DOUBLE_DASH_YELLOW": BoundaryType.DOUBLE_BROKEN,
    "DASH_SOLID_WHITE": BoundaryType.MIXED,
    "DASH_SOLID_YELLOW": BoundaryType.MIXED,
    "SOLID_DASH_WHITE": BoundaryType.MIXED,
    "SOLID_DASH_YELLOW": BoundaryType.MIXED,
    "NONE": BoundaryType.NONE,
    "UNKNOWN": BoundaryType.UNKNOWN,
}
assert set(BOUNDARY_TYPES) == set(MARK_TYPES)
CENTERLINE_MIN_POINTS = 10  # av2's NUM_CENTERLINE_INTERP_PTS
CENTERLINE_SPACING_M = 2.0
# Boundaries count as the same line when their points agree to this many decimals (1 mm).
_SHARED_DECIMALS = 3
_SHARED_TOL_M = 1e-3


# ----------------------------------------------------------------------------------------
# Scenario parquet
# ----------------------------------------------------------------------------------------


def _is_string(t: pa.DataType) -> bool:
    if pa.types.is_dictionary(t):
        return _is_string(t.value_type)
    return pa.types.is_string(t) or pa.types.is_large_string(t)


# Column -> (accepts the Arrow type, the type the release uses).
_COLUMNS: Mapping[str, tuple[Any, str]] = {
    "track_id": (_is_string, "string"),
    "object_type": (_is_string, "string"),
    "object_category": (pa.types.is_integer, "int64"),
    "timestep": (pa.types.is_integer, "int64"),
    "position_x": (pa.types.is_floating, "double"),
    "position_y": (pa.types.is_floating, "double"),
    "heading": (pa.types.is_floating, "double"),
    "velocity_x": (pa.types.is_floating, "double"),
    "velocity_y": (pa.types.is_floating, "double"),
    "scenario_id": (_is_string, "string"),
    "focal_track_id": (_is_string, "string"),
    "city": (_is_string, "string"),
}


def _read_columns(path: str) -> dict[str, np.ndarray]:
    """The needed columns of a scenario parquet as numpy arrays (strings as object arrays),
    after checking that each exists with the right Arrow type and has no nulls."""
    try:
        pf = pq.ParquetFile(path)
        schema = pf.schema_arrow
    except FileNotFoundError:
        raise ValueError(f"{path}: scenario parquet file does not exist") from None
    except (OSError, pa.ArrowException) as e:
        raise ValueError(
            f"{path}: cannot read the scenario parquet file ({e}); is it an AV2 scenario file?"
        ) from None
    for name, (accepts, expected) in _COLUMNS.items():
        if name not in schema.names:
            raise ValueError(
                f"{path}: column {name!r} is missing (expected Arrow type {expected}); an AV2 "
                f"scenario file has the columns {sorted(_COLUMNS)}"
            )
        found = schema.field(name).type
        if not accepts(found):
            raise ValueError(f"{path}: column {name!r} has Arrow type {found}, expected {expected}")
    try:
        table = pf.read(columns=list(_COLUMNS))
    except (OSError, pa.ArrowException) as e:
        raise ValueError(f"{path}: cannot read the scenario parquet file ({e})") from None
    if table.num_rows == 0:
        raise ValueError(f"{path}: the scenario parquet file has no rows")
    out = {}
    for name, (_, expected) in _COLUMNS.items():
        column = table.column(name)
        if column.null_count:
            raise ValueError(
                f"{path}: column {name!r} has {column.null_count} null values; every row of "
                "an AV2 scenario file sets it"
            )
        if expected == "string":
            column = pc.cast(column, pa.string())
        out[name] = column.to_numpy(zero_copy_only=False)
    return out


def _scenario_value(path: str, cols: Mapping[str, np.ndarray], name: str) -> str:
    values = np.unique(cols[name])
    if len(values) != 1:
        raise ValueError(
            f"{path}: column {name!r} must hold one value per scenario, got {values[:5].tolist()}"
        )
    return str(values[0])


def _track_ids(path: str, names: np.ndarray) -> tuple[np.ndarray, dict[str, str]]:
    """int64 ids for the unique track names ``names [N]`` and the {str(id): name} entries of
    the names that are not their id's string."""
    numeric = [n.isascii() and n.isdigit() and int(n) < 2**62 for n in names]
    ints = [int(n) for n, ok in zip(names, numeric, strict=True) if ok]
    next_id = max(ints, default=-1) + 1
    others = [n for n, ok in zip(names, numeric, strict=True) if not ok]
    # AV first, so that it gets largest + 1 as in the fixture conversions.
    others.sort(key=lambda n: (n != EGO_TRACK_ID, n))
    assigned = {n: next_id + k for k, n in enumerate(others)}
    ids = np.array([int(n) if ok else assigned[n] for n, ok in zip(names, numeric, strict=True)])
    unique, counts = np.unique(ids, return_counts=True)
    if (counts > 1).any():
        same = [n for n, i in zip(names, ids, strict=True) if i == unique[counts > 1][0]]
        raise ValueError(f"{path}: column 'track_id': {same} give the same integer id")
    return ids.astype(np.int64), {str(i): n for i, n in zip(ids, names, strict=True) if str(i) != n}


def _per_track(path: str, name: str, values: np.ndarray, inverse, first, track_names) -> np.ndarray:
    """The value of a per-track column for each track; it must not change along a track."""
    per_track = values[first]
    changed = np.flatnonzero(values != per_track[inverse])
    if len(changed):
        row = int(changed[0])
        raise ValueError(
            f"{path}: column {name!r} changes along track {track_names[inverse[row]]!r} "
            f"({per_track[inverse[row]]!r} -> {values[row]!r} at row {row})"
        )
    return per_track


def read_scenario(parquet_path: str, map_path: str) -> Scene:
    """Reads one scenario (parquet + its map JSON) into a validated ``Scene``.

    Raises ValueError naming the file, the column / record and the bad value.
    """
    cols = _read_columns(parquet_path)
    scenario_id = _scenario_value(parquet_path, cols, "scenario_id")
    focal_name = _scenario_value(parquet_path, cols, "focal_track_id")
    city = _scenario_value(parquet_path, cols, "city")

    for name, known in (("object_type", AGENT_TYPES), ("object_category", TRACK_CATEGORIES)):
        bad = [v for v in np.unique(cols[name]) if v not in known]
        if bad:
            raise ValueError(
                f"{parquet_path}: column {name!r}: unknown value {bad[0]!r}; known: {sorted(known)}"
            )
    names, first, inverse = np.unique(cols["track_id"], return_index=True, return_inverse=True)
    object_types = _per_track(
        parquet_path, "object_type", cols["object_type"], inverse, first, names
    )
    categories = _per_track(
        parquet_path, "object_category", cols["object_category"], inverse, first, names
    )

    steps = cols["timestep"].astype(np.int64)
    outside = np.flatnonzero((steps < 0) | (steps >= NUM_STEPS))
    if len(outside):
        raise ValueError(
            f"{parquet_path}: column 'timestep': value {int(steps[outside[0]])} outside "
            f"0..{NUM_STEPS - 1} (AV2 has {NUM_HISTORY} observed + {NUM_FUTURE} future steps)"
        )
    n = len(names)
    valid = np.zeros((n, NUM_STEPS), bool)
    np.add.at(valid, (inverse, steps), True)
    if valid.sum() != len(steps):
        counts = np.zeros((n, NUM_STEPS), np.int64)
        np.add.at(counts, (inverse, steps), 1)
        i, s = np.argwhere(counts > 1)[0]
        raise ValueError(
            f"{parquet_path}: track {names[i]!r} has {counts[i, s]} rows at timestep {int(s)}"
        )

    def grid(*columns: str) -> np.ndarray:
        out = np.zeros((n, NUM_STEPS, len(columns)))
        out[inverse, steps] = np.stack([cols[c].astype(np.float64) for c in columns], axis=-1)
        return out

    xy = grid("position_x", "position_y")
    vel = grid("velocity_x", "velocity_y")
    heading = np.where(valid, geometry.wrap_angle(grid("heading")[..., 0]), 0.0)
    size = np.array([BOX_SIZE_M[t] for t in object_types]).reshape(n, 2)
    length = np.where(valid, size[:, :1], 0.0)
    width = np.where(valid, size[:, 1:], 0.0)

    ids, track_names = _track_ids(parquet_path, names)
    if focal_name not in set(names):
        raise ValueError(
            f"{parquet_path}: column 'focal_track_id': track {focal_name!r} has no rows"
        )
    focal = names == focal_name
    if not valid[focal, CURRENT_STEP].all():
        raise ValueError(
            f"{parquet_path}: focal track {focal_name!r} is not observed at the current step "
            f"{CURRENT_STEP}"
        )
    scored = categories == 2
    is_target = focal | (scored & valid[:, CURRENT_STEP])
    # Scored tracks that are not observed at step 49 cannot be targets (no reference pose).
    unscorable = int((scored & ~valid[:, CURRENT_STEP]).sum())
    is_ego = (names == EGO_TRACK_ID) & valid[:, CURRENT_STEP]

    order = np.argsort(ids, kind="stable")
    agents = Agents(
        ids=ids[order],
        types=np.array([int(AGENT_TYPES[t]) for t in object_types], np.int32)[order],
        xy=xy[order],
        vel=vel[order],
        heading=heading[order],
        length=length[order],
        width=width[order],
        valid=valid[order],
        is_target=is_target[order],
        is_ego=is_ego[order],
    )
    local_map = read_map(map_path)
    meta = {
        "num_dropped_agents": 0,
        "dropped": {},
        "dropped_targets": {"scored_not_observed_at_current_step": unscorable},
        "scenario_id": scenario_id,
        "city": city,
        "focal_track_id": int(ids[focal][0]),
        "scored_track_ids": sorted(int(i) for i in ids[scored]),
        "track_names": dict(sorted(track_names.items(), key=lambda kv: int(kv[0]))),
        "object_types": dict(sorted(Counter(str(t) for t in object_types).items())),
        "track_categories": {
            name: int((categories == c).sum()) for c, name in TRACK_CATEGORIES.items()
        },
        "has_future": bool(valid[:, NUM_HISTORY:].any()),
        "map_file": os.path.basename(map_path),
        **copy.deepcopy(dict(local_map.meta)),  # the map is cached: scenes get their own
    }
    scene = Scene(
        scene_id=scenario_id,
        dt=DT,
        current_step=CURRENT_STEP,
        agents=agents,
        lanes=local_map.lanes,
        signs=local_map.signs,
        meta=meta,
    )
    try:
        return repair_scene(scene).validate()
    except ValueError as e:  # e.g. a NaN position: say which file holds it
        raise ValueError(f"{parquet_path} (map {map_path}): {e}") from None


# ----------------------------------------------------------------------------------------
# Map JSON
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LocalMap:
    """One parsed AV2 map archive.

    Attributes:
      lanes: the lane segments, ordered by id.
      signs: crosswalks, painted lane boundaries, then road edges.
      meta: "map_dropped", "opposite_neighbours", "shared_boundaries" (see the module
        docstring).
    """

    lanes: tuple[Lane, ...]
    signs: tuple[Sign, ...]
    meta: Mapping[str, Any]


def _load_json(path: str) -> dict:
    try:
        with open(path, encoding="utf-8") as f:
            raw = json.load(f)
    except FileNotFoundError:
        raise ValueError(f"{path}: map JSON file does not exist") from None
    except json.JSONDecodeError as e:
        raise ValueError(
            f"{path}: not valid JSON ({e.msg} at line {e.lineno} column {e.colno}); expected an "
            "AV2 log_map_archive file"
        ) from None
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read the map JSON file ({e})") from None
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a JSON object at the top, got {type(raw).__name__}")
    for key in ("lane_segments", "pedestrian_crossings", "drivable_areas"):
        if not isinstance(raw.get(key), dict):
            raise ValueError(
                f"{path}: top-level key {key!r} is missing or not an object; an AV2 map archive "
                "has lane_segments, pedestrian_crossings and drivable_areas"
            )
    return raw


def _field(path: str, kind: str, record: Mapping, key: str) -> Any:
    if not isinstance(record, Mapping) or key not in record:
        rid = record.get("id") if isinstance(record, Mapping) else None
        raise ValueError(f"{path}: {kind} {rid!r}: field {key!r} is missing")
    return record[key]


def _points(path: str, kind: str, rid: Any, key: str, raw: Any, min_points: int) -> np.ndarray:
    """float64 [P, 3] from a list of {x, y, z} (z defaults to 0)."""
    try:
        pts = np.array([[p["x"], p["y"], p.get("z", 0.0)] for p in raw], np.float64)
    except (TypeError, KeyError, ValueError) as e:
        raise ValueError(
            f"{path}: {kind} {rid!r}: field {key!r} must be a list of {{x, y, z}} points ({e!r})"
        ) from None
    pts = pts.reshape(-1, 3)
    if len(pts) < min_points or not np.isfinite(pts).all():
        raise ValueError(
            f"{path}: {kind} {rid!r}: field {key!r} needs >= {min_points} finite points, got "
            f"{pts.tolist()[:4]}"
        )
    return pts


def centerline_num_points(left: np.ndarray, right: np.ndarray) -> int:
    """Points of the centerline of a lane with boundaries ``left, right [P, 3]``: av2's 10,
    or one per ``CENTERLINE_SPACING_M`` of the longer boundary (3-D) when that is more."""
    longest = max(float(np.linalg.norm(np.diff(b, axis=0), axis=-1).sum()) for b in (left, right))
    return max(CENTERLINE_MIN_POINTS, math.ceil(longest / CENTERLINE_SPACING_M - 1e-9) + 1)


def lane_centerline(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Centerline [P, 2] from the boundaries ``left, right [P_l, 3], [P_r, 3]`` (av2's rule,
    see the module docstring)."""
    if len(left) == 1 or len(right) == 1:  # av2's cul-de-sac pivot
        single, arc = (left, right) if len(left) == 1 else (right, left)
        return ((arc + single) / 2.0)[:, :2]
    num = centerline_num_points(left, right)
    return ((pl.resample_polyline(left, num) + pl.resample_polyline(right, num)) / 2.0)[:, :2]


def _same_line(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and bool(np.all(np.abs(a - b) <= _SHARED_TOL_M))


def _same_direction(seg: Mapping, side: str, other: Mapping, bounds, centerlines) -> bool:
    """Whether neighbour ``other`` on ``side`` of ``seg`` drives the same way."""
    mine = bounds[seg["id"]][side][:, :2]
    theirs = bounds[other["id"]]
    facing = "right" if side == "left" else "left"
    if _same_line(mine, theirs[facing][:, :2]):
        return True
    if _same_line(mine, theirs[side][::-1, :2]):
        return False
    a, b = centerlines[seg["id"]], centerlines[other["id"]]
    return float(np.dot(a[-1] - a[0], b[-1] - b[0])) > 0


def _line_key(points: np.ndarray) -> bytes:
    """Orientation-free key of a polyline's points (to 1 mm)."""
    fwd = np.round(points, _SHARED_DECIMALS) + 0.0  # + 0.0 turns -0.0 into 0.0
    rev = fwd[::-1]
    return min(fwd.tobytes(), rev.tobytes())


def _int_id(path: str, kind: str, record: Any) -> int:
    rid = _field(path, kind, record, "id")
    if isinstance(rid, bool) or not isinstance(rid, int):
        raise ValueError(f"{path}: {kind} id {rid!r} is not an integer")
    return rid


def _id_list(path: str, kind: str, rid: int, key: str, value: Any) -> list[int]:
    if not isinstance(value, list) or not all(
        isinstance(v, int) and not isinstance(v, bool) for v in value
    ):
        raise ValueError(
            f"{path}: {kind} {rid}: field {key!r} must be a list of ids, got {value!r}"
        )
    return list(dict.fromkeys(value))


def _parse_lanes(path: str, raw: Mapping) -> tuple[list[dict], dict[str, int]]:
    """Lane segments sorted by id, with boundaries, centerline and filtered topology."""
    kind = "lane segment"
    segs = sorted(raw["lane_segments"].values(), key=lambda s: _int_id(path, kind, s))
    bounds, centerlines, parsed = {}, {}, []
    for seg in segs:
        rid = seg["id"]
        b = {
            side: _points(
                path, kind, rid, f"{side}_lane_boundary",
                _field(path, kind, seg, f"{side}_lane_boundary"), 1,
            )
            for side in ("left", "right")
        }  # fmt: skip
        bounds[rid] = b
        centerlines[rid] = lane_centerline(b["left"], b["right"])
    by_id = {seg["id"]: seg for seg in segs}
    if len(by_id) != len(segs):
        dup = Counter(seg["id"] for seg in segs).most_common(1)[0][0]
        raise ValueError(f"{path}: lane segment id {dup} appears twice")
    dropped = Counter({"successors": 0, "predecessors": 0})
    dropped.update({"left_neighbours": 0, "right_neighbours": 0})
    opposite = 0
    for seg in segs:
        rid = seg["id"]
        lane_type = _field(path, kind, seg, "lane_type")
        if lane_type not in LANE_TYPES:
            raise ValueError(
                f"{path}: lane segment {rid}: field 'lane_type': unknown value {lane_type!r}; "
                f"known: {sorted(LANE_TYPES)}"
            )
        topo = {}
        for key, rel in (("successors", "next"), ("predecessors", "prev")):
            refs = _id_list(path, kind, rid, key, _field(path, kind, seg, key))
            topo[rel] = tuple(r for r in refs if r in by_id)
            dropped[key] += len(refs) - len(topo[rel])
        for side in ("left", "right"):
            other = seg.get(f"{side}_neighbor_id")
            topo[side] = ()
            if other is None:
                continue
            if other not in by_id:
                dropped[f"{side}_neighbours"] += 1
            elif _same_direction(seg, side, by_id[other], bounds, centerlines):
                topo[side] = (other,)
            else:
                opposite += 1
        is_intersection = _field(path, kind, seg, "is_intersection")
        if not isinstance(is_intersection, bool):
            raise ValueError(
                f"{path}: lane segment {rid}: field 'is_intersection': expected true or false, "
                f"got {is_intersection!r}"
            )
        length = float(pl.arc_length(centerlines[rid])[-1])
        sides = {}
        for side in ("left", "right"):
            key = f"{side}_lane_mark_type"
            mark = _field(path, kind, seg, key)
            if mark not in BOUNDARY_TYPES:
                raise ValueError(
                    f"{path}: lane segment {rid}: field {key!r}: unknown value {mark!r}; "
                    f"known: {sorted(BOUNDARY_TYPES)}"
                )
            sides[f"{side}_boundary"] = ((0.0, length, int(BOUNDARY_TYPES[mark])),)
        parsed.append(
            {
                "seg": seg,
                "bounds": bounds[rid],
                "lane": Lane(
                    id=rid,
                    centerline=centerlines[rid],
                    lane_type=int(LANE_TYPES[lane_type]),
                    is_intersection=is_intersection,
                    **sides,
                    **topo,
                ),
            }
        )
    return parsed, {"map_dropped": dict(dropped), "opposite_neighbours": opposite}


def _painted_lines(path: str, parsed: list[dict], first_id: int) -> tuple[list[Sign], int]:
    signs, seen, shared = [], set(), 0
    for item in parsed:
        seg = item["seg"]
        for side in ("left", "right"):
            key = f"{side}_lane_mark_type"
            mark = _field(path, "lane segment", seg, key)
            if mark not in MARK_TYPES:
                raise ValueError(
                    f"{path}: lane segment {seg['id']}: field {key!r}: unknown value {mark!r}; "
                    f"known: {sorted(MARK_TYPES)}"
                )
            points = item["bounds"][side][:, :2]
            if MARK_TYPES[mark] is None or len(points) < 2:
                continue
            line = _line_key(points)
            if line in seen:
                shared += 1
                continue
            seen.add(line)
            signs.append(Sign(first_id + len(signs), points, int(MARK_TYPES[mark])))
    return signs, shared


def _crosswalk(path: str, record: Mapping) -> Sign:
    rid = record["id"]
    e1, e2 = (
        _points(
            path, "pedestrian crossing", rid, k, _field(path, "pedestrian crossing", record, k), 2
        )[:, :2]
        for k in ("edge1", "edge2")
    )
    if np.dot(e1[-1] - e1[0], e2[-1] - e2[0]) > 0:
        e2 = e2[::-1]  # both edges run the same way: go back along the second
    return Sign(rid, np.concatenate([e1, e2]), int(SignType.CROSSWALK))


def _road_edge(path: str, record: Mapping) -> Sign:
    rid = record["id"]
    key = "area_boundary"
    pts = _points(path, "drivable area", rid, key, _field(path, "drivable area", record, key), 2)
    pts = pts[:, :2]
    if not np.array_equal(pts[0], pts[-1]):
        pts = np.concatenate([pts, pts[:1]])
    return Sign(rid, pts, int(SignType.ROAD_EDGE))


@functools.lru_cache(maxsize=64)
def read_map(path: str) -> LocalMap:
    """Parses an AV2 map archive JSON (``log_map_archive_*.json``) into lanes and signs.

    Cached per path (parse each map once per process). Raises ValueError naming the file,
    the record (kind and id), the field and the bad value.
    """
    raw = _load_json(path)
    parsed, meta = _parse_lanes(path, raw)
    crossings = sorted(
        raw["pedestrian_crossings"].values(), key=lambda r: _int_id(path, "crossing", r)
    )
    areas = sorted(raw["drivable_areas"].values(), key=lambda r: _int_id(path, "drivable area", r))
    crosswalks = [_crosswalk(path, r) for r in crossings]
    edges = [_road_edge(path, r) for r in areas]
    ids = Counter(s.id for s in crosswalks + edges)
    if ids and ids.most_common(1)[0][1] > 1:
        raise ValueError(
            f"{path}: id {ids.most_common(1)[0][0]} names two pedestrian crossings / drivable "
            "areas; AV2 map ids are unique"
        )
    all_ids = [item["lane"].id for item in parsed] + list(ids)
    lines, shared = _painted_lines(path, parsed, max(all_ids, default=0) + 1)
    lanes = tuple(item["lane"] for item in parsed)
    signs = tuple(crosswalks + lines + edges)
    # Every scene of this map shares these arrays (cache): make accidental edits fail.
    for array in [lane.centerline for lane in lanes] + [sign.points for sign in signs]:
        array.setflags(write=False)
    return LocalMap(lanes=lanes, signs=signs, meta={**meta, "shared_boundaries": shared})


# ----------------------------------------------------------------------------------------
# Scenario directories, splits
# ----------------------------------------------------------------------------------------


def _find_one(directory: str, exact: str, prefix: str, suffix: str, what: str) -> str:
    """``directory/exact`` or else the only ``prefix*suffix`` file there."""
    path = os.path.join(directory, exact)
    if os.path.isfile(path):
        return path
    try:
        names = sorted(
            e.name
            for e in os.scandir(directory)
            if e.name.startswith(prefix) and e.name.endswith(suffix)
        )
    except OSError as e:
        raise ValueError(f"{directory}: cannot list the scenario directory ({e})") from None
    if len(names) != 1:
        found = f"found {names}" if names else "found none"
        raise ValueError(
            f"{directory}: expected the {what} {exact!r} (or exactly one {prefix}*{suffix}), "
            f"{found}"
        )
    return os.path.join(directory, names[0])


def map_path_for(parquet_path: str) -> str:
    """The map JSON next to a scenario parquet: ``log_map_archive_<id>.json``."""
    directory, name = os.path.split(parquet_path)
    sid = name.removeprefix("scenario_").removesuffix(".parquet")
    return _find_one(
        directory or ".", f"log_map_archive_{sid}.json", "log_map_archive_", ".json", "map JSON"
    )


def read_scenario_dir(directory: str) -> Scene:
    """The scene of one AV2 scenario directory (``scenario_<id>.parquet`` + its map)."""
    sid = os.path.basename(os.path.normpath(directory))
    parquet = _find_one(
        directory, f"scenario_{sid}.parquet", "scenario_", ".parquet", "scenario parquet"
    )
    return read_scenario(parquet, map_path_for(parquet))


@dataclasses.dataclass(frozen=True)
class Argoverse2Source:
    """The scenes of one split: scene i is ``root/scenario_ids[i]`` (parsed on access).

    Attributes:
      root: the split directory, ``<data_dir>/<split>``.
      split: "train", "val" or "test".
      scenario_ids: scenario directory names, sorted.
    """

    root: str
    split: str
    scenario_ids: tuple[str, ...]

    @property
    def dt(self) -> float:
        return DT

    @property
    def num_history(self) -> int:
        return NUM_HISTORY

    @property
    def num_future(self) -> int:
        return NUM_FUTURE

    def __len__(self) -> int:
        return len(self.scenario_ids)

    def __getitem__(self, index: int) -> Scene:
        if not 0 <= index < len(self.scenario_ids):
            raise IndexError(f"scene {index} outside the {len(self)} {self.split} scenes")
        return read_scenario_dir(os.path.join(self.root, self.scenario_ids[index]))

    def describe(self) -> dict[str, Any]:
        """Split identity for the cache key: names, count and directory mtime, no per-file
        stat (see the module docstring for what that misses)."""
        names = "\n".join(self.scenario_ids).encode()
        return {
            "dataset": "argoverse2",
            "loader_version": LOADER_VERSION,
            "split": self.split,
            "directory": os.path.abspath(self.root),
            "directory_mtime_ns": os.stat(self.root).st_mtime_ns,
            "num_scenes": len(self.scenario_ids),
            "scenario_ids_sha256": hashlib.sha256(names).hexdigest(),
            "first": self.scenario_ids[0] if self.scenario_ids else "",
            "last": self.scenario_ids[-1] if self.scenario_ids else "",
        }


def open_split(
    data_dir: str, split: str, num_scenes: int, *, cache_dir: str = ""
) -> Argoverse2Source:
    """The scenes of ``<data_dir>/<split>/<scenario_id>/`` (AV2 release layout), sorted by
    scenario id; the first ``num_scenes`` (<= 0: all). ``cache_dir`` is unused."""
    del cache_dir  # one scandir is the index
    if split not in SPLITS:
        raise ValueError(f"split {split!r}: expected one of {list(SPLITS)}")
    root = os.path.join(data_dir, split)
    try:
        with os.scandir(root) as entries:
            names = sorted(e.name for e in entries if not e.name.startswith(".") and e.is_dir())
    except OSError as e:
        raise ValueError(
            f"{root}: cannot list the {split} split ({e}); expected <data_dir>/{split}/"
            "<scenario_id>/scenario_<scenario_id>.parquet"
        ) from None
    if not names:
        raise ValueError(
            f"{root}: no scenario directories; expected {split}/<scenario_id>/"
            "scenario_<scenario_id>.parquet"
        )
    if num_scenes > 0:
        names = names[:num_scenes]
    return Argoverse2Source(root=root, split=split, scenario_ids=tuple(names))


def scenes_from_path(path: str, **kwargs: Any) -> Iterator[Scene]:
    """Scenes of a user-given path: a scenario directory, a scenario parquet (its map JSON
    next to it) or a split directory of scenario directories."""
    if kwargs:
        raise TypeError(f"argoverse2.scenes_from_path: unknown options {sorted(kwargs)}")
    if os.path.isfile(path):
        if not path.endswith(".parquet"):
            raise ValueError(f"{path}: expected a scenario_<id>.parquet file or a directory")
        yield read_scenario(path, map_path_for(path))
        return
    if not os.path.isdir(path):
        raise ValueError(f"{path}: no such file or directory")
    with os.scandir(path) as entries:
        entries = sorted((e.name, e.is_dir()) for e in entries if not e.name.startswith("."))
    if any(name.startswith("scenario_") and name.endswith(".parquet") for name, _ in entries):
        yield read_scenario_dir(path)
        return
    subdirs = [name for name, is_dir in entries if is_dir]
    if not subdirs:
        raise ValueError(f"{path}: no scenario_<id>.parquet and no scenario directories here")
    for name in subdirs:
        yield read_scenario_dir(os.path.join(path, name))


# ----------------------------------------------------------------------------------------
# Submission
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SubmissionRows:
    """Forecasts for an AV2 submission, one entry per (scenario, track): for the
    single-agent leaderboard one entry per scenario, its focal track.

    Attributes (N forecast tracks, K modes):
      scenario_ids: str [N].
      track_names: str [N]  original AV2 track ids (``track_name`` maps agent ids back).
      trajectories: float [N, K, 60, 2]  global x, y per future step, m.
      probabilities: float [N, K]  mode weights >= 0 (renormalised to sum 1 per row);
        the tracks of one scenario must share them (av2 keeps one vector per scenario).
    """

    scenario_ids: np.ndarray
    track_names: np.ndarray
    trajectories: np.ndarray
    probabilities: np.ndarray


def track_name(meta: Mapping[str, Any], agent_id: int) -> str:
    """The original AV2 track id of agent ``agent_id`` of a scene with ``meta``."""
    return meta.get("track_names", {}).get(str(int(agent_id)), str(int(agent_id)))


def _check_rows(path: str, rows: SubmissionRows | Mapping[str, Any]) -> tuple[np.ndarray, ...]:
    if isinstance(rows, Mapping):
        keys = [f.name for f in dataclasses.fields(SubmissionRows)]
        missing = [k for k in keys if k not in rows]
        if missing:
            raise ValueError(f"{path}: submission rows lack {missing}; needed: {keys}")
        rows = SubmissionRows(**{k: rows[k] for k in keys})
    sids = np.asarray(rows.scenario_ids).astype(str)
    tracks = np.asarray(rows.track_names).astype(str)
    traj = np.asarray(rows.trajectories, np.float64)
    prob = np.asarray(rows.probabilities, np.float64)
    n = len(sids)
    if sids.shape != (n,) or n == 0:
        raise ValueError(f"{path}: scenario_ids must be a non-empty [N] array, got {sids.shape}")
    if tracks.shape != (n,):
        raise ValueError(f"{path}: track_names must have shape ({n},), got {tracks.shape}")
    if (
        traj.ndim != 4
        or traj.shape[0] != n
        or traj.shape[2:] != (NUM_FUTURE, 2)
        or not traj.shape[1]
    ):
        raise ValueError(
            f"{path}: trajectories must have shape ({n}, K, {NUM_FUTURE}, 2), got {traj.shape}"
        )
    if prob.shape != traj.shape[:2]:
        raise ValueError(
            f"{path}: probabilities must have shape {traj.shape[:2]}, got {prob.shape}"
        )
    if not np.isfinite(traj).all():
        raise ValueError(f"{path}: trajectories hold non-finite values")
    if not np.isfinite(prob).all() or (prob < 0).any() or (prob.sum(1) <= 0).any():
        raise ValueError(
            f"{path}: probabilities must be finite, >= 0 and not all 0 per track, got "
            f"{prob[~np.isfinite(prob).all(1) | (prob < 0).any(1) | (prob.sum(1) <= 0)][0]}"
        )
    pairs = Counter(zip(sids.tolist(), tracks.tolist(), strict=True))
    dup = [p for p, c in pairs.items() if c > 1]
    if dup:
        raise ValueError(f"{path}: (scenario_id, track_id) {dup[0]} appears more than once")
    prob = prob / prob.sum(1, keepdims=True)
    if ((prob < 0) | (prob > 1)).any():  # cannot happen after the checks; the format demands it
        raise ValueError(f"{path}: probabilities outside [0, 1] after renormalising")
    # av2's reader keeps one probability vector per scenario (its last track's): a second
    # track with other probabilities would be read back with the wrong ones.
    _, first, inverse = np.unique(sids, return_index=True, return_inverse=True)
    differ = np.flatnonzero(~np.isclose(prob, prob[first][inverse], rtol=0, atol=1e-9).all(1))
    if len(differ):
        i = differ[0]
        raise ValueError(
            f"{path}: scenario {sids[i]!r}: tracks {tracks[first[inverse[i]]]!r} and "
            f"{tracks[i]!r} have different probabilities, but av2 reads one probability "
            "vector per scenario (the single-agent benchmark takes the focal track alone)"
        )
    return sids, tracks, traj, prob


def write_submission(path: str, rows: SubmissionRows | Mapping[str, Any]) -> pa.Table:
    """Writes the AV2 motion-forecasting submission parquet and returns its table.

    ``rows``: a ``SubmissionRows`` or a mapping with its four field names as keys.

    Columns (av2 ``ChallengeSubmission.to_parquet``): scenario_id string, track_id string,
    probability double, predicted_trajectory_x / _y list<double> (60 values); one row per
    (scenario, track, mode), probabilities renormalised to sum 1 per (scenario, track).
    av2's ``ChallengeSubmission.from_parquet`` groups by scenario and keeps one probability
    vector per scenario, so the tracks of a scenario must share it (single-agent: write
    the focal track alone, as ``evaluation.write_submission`` does). Raises ValueError
    naming the path and the bad input.
    """
    sids, tracks, traj, prob = _check_rows(path, rows)
    k = traj.shape[1]
    flat = traj.reshape(-1, NUM_FUTURE, 2)

    def lists(values: np.ndarray) -> pa.Array:
        return pa.ListArray.from_arrays(
            pa.array(np.arange(len(values) + 1) * NUM_FUTURE, pa.int32()),
            pa.array(values.reshape(-1), pa.float64()),
        )

    table = pa.table(
        {
            "scenario_id": pa.array(np.repeat(sids, k).tolist(), pa.string()),
            "track_id": pa.array(np.repeat(tracks, k).tolist(), pa.string()),
            "probability": pa.array(prob.reshape(-1), pa.float64()),
            "predicted_trajectory_x": lists(flat[..., 0]),
            "predicted_trajectory_y": lists(flat[..., 1]),
        }
    )
    try:
        with files.atomic_file(path, "wb") as f:
            pq.write_table(table, f)
    except OSError as e:
        raise ValueError(f"{path}: cannot write the submission ({e})") from None
    return table
