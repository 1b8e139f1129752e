"""Waymo Open Motion Dataset loader: ``Scenario`` TFRecords -> ``Scene`` (DATA_FORMATS.md §2).

Layout: ``DATA_DIR/{training,validation,testing}/*.tfrecord*`` (also accepted:
``DATA_DIR/uncompressed/scenario/<split dir>/`` as downloaded, and ``DATA_DIR/{train,val,test}/``).
Each record is one scenario: 91 steps at 10 Hz, ``current_time_index`` 10 (11 observed steps,
80 future steps). Test-split records that carry only the 11 observed steps are padded with
invalid future steps (targets then have no future labels).

Random access: every file gets an offset index (``tfrecord.build_index``: headers only), kept
under ``cache_dir/waymo_index/`` when a cache directory is given, so a split of thousands of
files opens in seconds once the indexes exist; ``__getitem__`` reads and parses one record.

Scene conventions (beyond ``hdgt_jax.scene``):

* Agents: one per track of type vehicle / pedestrian / cyclist / other, observed at least once
  in the history. States are gated on ``valid`` (Waymo's invalid states may hold plausible
  values): position, velocity, heading, length and width are 0 at invalid steps. Headings are
  wrapped to [-pi, pi). ``is_target`` = ``tracks_to_predict``, ``is_ego`` = ``sdc_track_index``
  (False everywhere if the SDC is not valid at the current step).
* Lanes: ``LaneCenter`` polylines (x, y of every polyline point, in order: point i of the
  centerline is ``polyline[i]``, which the index fields below refer to); prev / next = entry /
  exit lanes, left / right = the same-direction neighbours' feature ids; ``light`` = the lane's
  state in ``dynamic_map_states[0..current]`` (UNKNOWN when absent); ``stop_controlled`` =
  named by a ``StopSign``; ``speed_limit`` = ``speed_limit_mph`` * 0.44704 (m/s, 0 when unset);
  ``is_intersection`` = ``interpolating`` (Waymo: the lane interpolates between two other
  lanes, i.e. a connecting lane such as those inside an intersection; the closest the format
  comes to an intersection flag). ``neighbor_spans[n]`` = the ``LaneNeighbor``'s
  ``self_start/end_index`` and ``neighbor_start/end_index`` as arc length (m, from the first
  point) along this lane's and the neighbour's centerline; a neighbour listed twice (disjoint
  stretches) gets the span that covers both. ``left_boundary`` / ``right_boundary`` = the
  ``left/right_boundaries`` segments (``lane_start/end_index`` as arc length), typed by
  ``_BOUNDARY_TYPES``, or ``ROAD_EDGE`` where ``boundary_feature_id`` is a ``RoadEdge``
  (LaneCenter has no separate road-edge field: Waymo points the same segments at road lines or
  road edges and sets ``TYPE_UNKNOWN`` for the latter). Indices outside a polyline are
  clipped to its ends and counted. Dangling references are dropped and counted.
* Signs: crosswalk, speed bump and driveway polygons (a repeated closing point dropped); a stop
  sign becomes a ``STOP_SIGN_SIZE_M`` square around its position; road lines -> ``LINE_*``;
  road edges -> ``ROAD_EDGE`` (boundary, unknown) / ``ROAD_EDGE_MEDIAN``. Polylines with fewer
  than 2 distinct points and polygons with fewer than 3 are dropped and counted.
  Ids are the map feature ids (unique in a scenario).

Map attributes (map.proto, scenario.proto ``DynamicMapState``) read: ``MapFeature.id``;
``LaneCenter`` speed_limit_mph, type, interpolating, polyline, entry_lanes, exit_lanes,
left/right_neighbors (feature_id and the four indices), left/right_boundaries (all four
fields); ``RoadLine`` / ``RoadEdge`` type, polyline; ``StopSign`` lane, position;
``Crosswalk`` / ``SpeedBump`` / ``Driveway`` polygon; ``MapPoint`` x, y;
``TrafficSignalLaneState`` lane, state (steps 0..current). Not read, counted in
``dropped_map``: ``MapPoint.z`` (the Scene is 2-D), ``LaneNeighbor.boundaries`` (the lines
between a lane and that neighbour; mostly the lane's own left/right_boundaries again, else
``boundary_feature_id 0`` / ``TYPE_UNKNOWN``), ``TrafficSignalLaneState.stop_point``, and the
lane states after the current step (the future).

``Scene.meta`` keys:
  scenario_id (str), num_dropped_agents (int), dropped ({reason: count}; reasons
  ``type_unset``, ``not_observed_in_history``), file (basename), record (record number in the
  file), sdc_id (track id of the SDC or None), tracks_to_predict (the track ids of
  ``Scenario.tracks_to_predict``, in its order: the objects a challenge submission must
  predict, ``waymo_submission.py``), difficulty ({str(track id): DifficultyLevel} of the
  tracks to predict), objects_of_interest (track ids), has_future (False for history-only test
  records), dropped_map ({reason: count}, only reasons that occur), dropped_references
  ({relation: count} of references to absent lanes: prev, next, left, right, light,
  stop_sign).

  ``dropped_map`` reasons: map features not turned into lanes / signs
  (``<kind>_too_few_points``, ``stop_sign_without_position``, ``feature_without_data``);
  map attributes not read (``unused_map_z``: features with a point of nonzero z;
  ``unused_neighbor_boundaries``: ``LaneNeighbor.boundaries`` segments of the kept lanes;
  ``unused_signal_stop_points``: lane states of steps 0..current with a ``stop_point``;
  ``unused_future_signal_states``: lane states after the current step); and values the
  conversion had to fix (``neighbor_index_clipped`` / ``boundary_index_clipped``: polyline
  indices outside the polyline, clipped; ``neighbor_span_reversed`` / ``boundary_reversed``:
  a start index after the end index, swapped; ``neighbor_span_merged``: a neighbour listed
  again by the same lane, spans merged; ``boundary_feature_unknown``: a boundary segment whose
  ``boundary_feature_id`` is neither a road line nor a road edge, typed by its
  ``boundary_type``; ``lane_bad_speed_limit``: a negative or non-finite speed limit, read as
  0).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import glob
import operator
import os
from collections.abc import Iterator
from typing import Any

import numpy as np

from hdgt_jax.data.datasets import tfrecord
from hdgt_jax.data.datasets import waymo_proto as wp
from hdgt_jax.data.polylines import arc_length
from hdgt_jax.data.repair import repair_scene
from hdgt_jax.enums import AgentType, BoundaryType, LaneType, LightState, SignType
from hdgt_jax.ops import geometry
from hdgt_jax.scene import Agents, Lane, Scene, Sign

DT = 0.1
NUM_HISTORY = 11
NUM_FUTURE = 80
LEADERBOARD = "waymo"  # hdgt_jax.leaderboard.waymo: the metrics op and the challenge file
PATH_OPTIONS: dict[str, tuple[str, str]] = {}
CURRENT_STEP = NUM_HISTORY - 1
NUM_STEPS = NUM_HISTORY + NUM_FUTURE
STOP_SIGN_SIZE_M = 1.0  # side of the square polygon that stands for a stop sign
# Bump when the conversion changes, so preprocessing caches of older scenes are not reused.
# 2: meta gained scenario_id and tracks_to_predict (read by the challenge submission).
# 3: lanes gained speed_limit, is_intersection, left/right_boundary and neighbor_spans;
#    dropped_map counts the map attributes not read.
LOADER_VERSION = 3
MPH_TO_MPS = 0.44704  # exact: 1 mile = 1609.344 m, 1 h = 3600 s

SPLIT_DIRS = {"train": "training", "val": "validation", "test": "testing"}
FILE_PATTERN = "*.tfrecord*"
INDEX_SUBDIR = "waymo_index"

_AGENT_TYPES = {
    wp.Track.TYPE_VEHICLE: AgentType.VEHICLE,
    wp.Track.TYPE_PEDESTRIAN: AgentType.PEDESTRIAN,
    wp.Track.TYPE_CYCLIST: AgentType.CYCLIST,
    wp.Track.TYPE_OTHER: AgentType.OTHER,
}
_ROAD_LINE_TYPES = {
    wp.RoadLine.TYPE_UNKNOWN: SignType.LINE_OTHER,
    wp.RoadLine.TYPE_BROKEN_SINGLE_WHITE: SignType.LINE_BROKEN_WHITE,
    wp.RoadLine.TYPE_SOLID_SINGLE_WHITE: SignType.LINE_SOLID_WHITE,
    wp.RoadLine.TYPE_SOLID_DOUBLE_WHITE: SignType.LINE_DOUBLE_WHITE,
    wp.RoadLine.TYPE_BROKEN_SINGLE_YELLOW: SignType.LINE_BROKEN_YELLOW,
    wp.RoadLine.TYPE_BROKEN_DOUBLE_YELLOW: SignType.LINE_BROKEN_YELLOW,
    wp.RoadLine.TYPE_SOLID_SINGLE_YELLOW: SignType.LINE_SOLID_YELLOW,
    wp.RoadLine.TYPE_SOLID_DOUBLE_YELLOW: SignType.LINE_DOUBLE_YELLOW,
    wp.RoadLine.TYPE_PASSING_DOUBLE_YELLOW: SignType.LINE_DOUBLE_YELLOW,
}
# The RoadLine.RoadLineType of a lane's BoundarySegment -> the BoundaryType of its stretch.
# White and yellow are not told apart (the colour stays on the road-line sign); a passing
# double yellow is a solid and a broken line side by side. A segment whose
# boundary_feature_id names a RoadEdge is BoundaryType.ROAD_EDGE instead, whatever its type
# (Waymo gives TYPE_UNKNOWN there).
_BOUNDARY_TYPES = {
    wp.RoadLine.TYPE_UNKNOWN: BoundaryType.UNKNOWN,
    wp.RoadLine.TYPE_BROKEN_SINGLE_WHITE: BoundaryType.BROKEN,
    wp.RoadLine.TYPE_BROKEN_SINGLE_YELLOW: BoundaryType.BROKEN,
    wp.RoadLine.TYPE_SOLID_SINGLE_WHITE: BoundaryType.SOLID,
    wp.RoadLine.TYPE_SOLID_SINGLE_YELLOW: BoundaryType.SOLID,
    wp.RoadLine.TYPE_SOLID_DOUBLE_WHITE: BoundaryType.DOUBLE_SOLID,
    wp.RoadLine.TYPE_SOLID_DOUBLE_YELLOW: BoundaryType.DOUBLE_SOLID,
    wp.RoadLine.TYPE_BROKEN_DOUBLE_YELLOW: BoundaryType.DOUBLE_BROKEN,
    wp.RoadLine.TYPE_PASSING_DOUBLE_YELLOW: BoundaryType.MIXED,
}
_ROAD_EDGE_TYPES = {
    wp.RoadEdge.TYPE_UNKNOWN: SignType.ROAD_EDGE,
    wp.RoadEdge.TYPE_ROAD_EDGE_BOUNDARY: SignType.ROAD_EDGE,
    wp.RoadEdge.TYPE_ROAD_EDGE_MEDIAN: SignType.ROAD_EDGE_MEDIAN,
}
_POLYGON_FEATURES = {
    "crosswalk": SignType.CROSSWALK,
    "speed_bump": SignType.SPEED_BUMP,
    "driveway": SignType.DRIVEWAY,
}
_LANE_TYPES = {int(v) for v in LaneType}
# ObjectState fields read in one pass, as the columns of a [T, 8] array.
_STATE = operator.attrgetter(
    "center_x", "center_y", "velocity_x", "velocity_y", "heading", "length", "width", "valid"
)


def _error(path: str, record: int, field: str, message: str) -> ValueError:
    return ValueError(f"{path}: record {record}: {field}: {message}")


# ----------------------------------------------------------------------------------------
# Scenario -> Scene
# ----------------------------------------------------------------------------------------


def parse_scenario(data: bytes, *, path: str, record: int) -> Scene:
    """The validated ``Scene`` of one serialized ``Scenario`` (``path``/``record`` for errors)."""
    scenario = wp.Scenario()
    try:
        scenario.ParseFromString(data)
    except Exception as e:  # the protobuf runtime's DecodeError type differs between backends
        raise _error(
            path,
            record,
            "Scenario",
            f"{len(data)} bytes do not parse as a waymo.open_dataset.Scenario ({e}); the file "
            "is not a Waymo Open Motion scenario file",
        ) from e
    return scene_from_proto(scenario, path=path, record=record)


def scene_from_proto(scenario: Any, *, path: str = "<memory>", record: int = 0) -> Scene:
    """Converts a parsed ``waymo_proto.Scenario`` into a validated ``Scene``."""
    num_steps = _check_layout(scenario, path, record)
    agents, agent_meta = _agents(scenario, num_steps, path, record)
    lanes, signs, map_meta = _map(scenario, path, record)
    meta = {
        "scenario_id": str(scenario.scenario_id),
        **agent_meta,
        "file": os.path.basename(path),
        "record": int(record),
        "objects_of_interest": [int(i) for i in scenario.objects_of_interest],
        "has_future": num_steps == NUM_STEPS,
        **map_meta,
    }
    scene = Scene(
        scene_id=str(scenario.scenario_id),
        dt=DT,
        current_step=CURRENT_STEP,
        agents=agents,
        lanes=tuple(lanes),
        signs=tuple(signs),
        meta=meta,
    )
    try:
        return repair_scene(scene).validate()
    except ValueError as e:
        raise _error(path, record, "Scenario", f"{e}; the scenario is not usable") from e


def _check_layout(scenario: Any, path: str, record: int) -> int:
    """Checks steps and current index; returns the number of stored steps (91, or 11 for
    history-only test records)."""
    if not scenario.tracks:
        raise _error(
            path,
            record,
            "Scenario.tracks",
            f"no tracks (scenario_id {scenario.scenario_id!r}); the record is not a Waymo "
            "Open Motion scenario",
        )
    num_steps = len(scenario.timestamps_seconds)
    if num_steps not in (NUM_STEPS, NUM_HISTORY):
        raise _error(
            path,
            record,
            "Scenario.timestamps_seconds",
            f"{num_steps} steps; expected {NUM_STEPS} (or {NUM_HISTORY} for history-only test "
            "records) at 10 Hz: not a Waymo Open Motion scenario",
        )
    if scenario.current_time_index != CURRENT_STEP:
        raise _error(
            path,
            record,
            "Scenario.current_time_index",
            f"{scenario.current_time_index}; expected {CURRENT_STEP} (11 observed steps)",
        )
    for track in scenario.tracks:
        if len(track.states) != num_steps:
            raise _error(
                path,
                record,
                f"Track {track.id}.states",
                f"{len(track.states)} states for {num_steps} timestamps",
            )
    return num_steps


def _agents(scenario: Any, num_steps: int, path: str, record: int) -> tuple[Agents, dict]:
    dropped: collections.Counter = collections.Counter()
    rows, kept = [], {}  # kept: track index -> agent row
    for index, track in enumerate(scenario.tracks):
        if track.object_type not in _AGENT_TYPES:
            dropped["type_unset"] += 1
            continue
        states = np.array([_STATE(s) for s in track.states], np.float64).reshape(num_steps, 8)
        if not states[:NUM_HISTORY, 7].any():
            dropped["not_observed_in_history"] += 1
            continue
        kept[index] = len(rows)
        rows.append((track, states))
    if not rows:
        raise _error(
            path,
            record,
            "Scenario.tracks",
            f"none of the {len(scenario.tracks)} tracks is an agent observed in the history",
        )
    n = len(rows)
    states = np.zeros((n, NUM_STEPS, 8))
    states[:, :num_steps] = np.stack([s for _, s in rows])
    valid = states[..., 7] > 0
    states[~valid] = 0.0
    ids = np.array([t.id for t, _ in rows], np.int64)

    def target_row(track_index: int, field: str) -> int:
        if not 0 <= track_index < len(scenario.tracks):
            raise _error(
                path,
                record,
                field,
                f"track index {track_index} outside the {len(scenario.tracks)} tracks",
            )
        if track_index not in kept:
            raise _error(
                path,
                record,
                field,
                f"track {scenario.tracks[track_index].id} (index {track_index}) has no type or "
                "is never observed in the history; the scenario cannot be used",
            )
        return kept[track_index]

    is_target = np.zeros(n, bool)
    to_predict, difficulty = [], {}
    for pred in scenario.tracks_to_predict:
        row = target_row(pred.track_index, "Scenario.tracks_to_predict")
        is_target[row] = True
        to_predict.append(int(ids[row]))
        difficulty[str(ids[row])] = int(pred.difficulty)
    is_ego = np.zeros(n, bool)
    sdc_id = None
    if scenario.HasField("sdc_track_index"):
        sdc = scenario.sdc_track_index
        if not 0 <= sdc < len(scenario.tracks):
            raise _error(
                path,
                record,
                "Scenario.sdc_track_index",
                f"{sdc} outside the {len(scenario.tracks)} tracks",
            )
        sdc_id = int(scenario.tracks[sdc].id)
        if sdc in kept and valid[kept[sdc], CURRENT_STEP]:
            is_ego[kept[sdc]] = True
    agents = Agents(
        ids=ids,
        types=np.array([_AGENT_TYPES[t.object_type] for t, _ in rows], np.int32),
        xy=states[..., 0:2].copy(),
        vel=states[..., 2:4].copy(),
        heading=np.where(valid, geometry.wrap_angle(states[..., 4]), 0.0),
        length=states[..., 5].copy(),
        width=states[..., 6].copy(),
        valid=valid,
        is_target=is_target,
        is_ego=is_ego,
    )
    meta = {
        "num_dropped_agents": int(sum(dropped.values())),
        "dropped": dict(dropped),
        "sdc_id": sdc_id,
        "tracks_to_predict": to_predict,
        "difficulty": difficulty,
    }
    return agents, meta


def _points(points: Any) -> np.ndarray:
    """x, y of every ``MapPoint``, in order (none dropped or merged, so point i is the proto's
    point i, which the lane index fields refer to)."""
    return np.array([(p.x, p.y) for p in points], np.float64).reshape(-1, 2)


def _has_z(points: Any) -> bool:
    return any(p.z for p in points)


def _num_distinct(points: np.ndarray) -> int:
    return len(np.unique(points, axis=0)) if len(points) else 0


def _open_polygon(points: np.ndarray) -> np.ndarray:
    """Drops repeated closing points (polygons are implicitly closed)."""
    while len(points) > 1 and np.array_equal(points[0], points[-1]):
        points = points[:-1]
    return points


def _lights(scenario: Any, dropped: collections.Counter) -> dict[int, np.ndarray]:
    """lane id -> int32 [NUM_HISTORY] ``LightState`` over the observed steps; counts the stop
    points and the future lane states (not read) in ``dropped``."""
    lights: dict[int, np.ndarray] = {}
    for step, dynamic in enumerate(scenario.dynamic_map_states[:NUM_HISTORY]):
        for state in dynamic.lane_states:
            light = lights.setdefault(int(state.lane), np.zeros(NUM_HISTORY, np.int32))
            light[step] = int(state.state)
            dropped["unused_signal_stop_points"] += state.HasField("stop_point")
    for dynamic in scenario.dynamic_map_states[NUM_HISTORY:]:
        dropped["unused_future_signal_states"] += len(dynamic.lane_states)
    return lights


def _map(scenario: Any, path: str, record: int) -> tuple[list[Lane], list[Sign], dict]:
    dropped: collections.Counter = collections.Counter()
    raw_lanes, signs, stop_lanes = [], [], set()
    sign_ids: set[int] = set()
    line_ids: set[int] = set()  # every road line / road edge feature, kept as a sign or not
    edge_ids: set[int] = set()

    def add_sign(feature_id: int, points: np.ndarray, sign_type: SignType, kind: str) -> None:
        if _num_distinct(points) < (3 if sign_type.is_polygon else 2):
            dropped[f"{kind}_too_few_points"] += 1
            return
        if feature_id in sign_ids:
            raise _error(path, record, "MapFeature.id", f"duplicate map feature id {feature_id}")
        sign_ids.add(feature_id)
        signs.append(Sign(id=feature_id, points=points, sign_type=int(sign_type)))

    for feature in scenario.map_features:
        kind = feature.WhichOneof("feature_data")
        fid = int(feature.id)
        if kind == "lane":
            points = _points(feature.lane.polyline)
            dropped["unused_map_z"] += _has_z(feature.lane.polyline)
            if _num_distinct(points) < 2:
                dropped["lane_too_few_points"] += 1
            else:
                raw_lanes.append((fid, feature.lane, points))
        elif kind == "road_line":
            line = feature.road_line
            line_ids.add(fid)
            dropped["unused_map_z"] += _has_z(line.polyline)
            add_sign(fid, _points(line.polyline), _ROAD_LINE_TYPES[line.type], kind)
        elif kind == "road_edge":
            edge = feature.road_edge
            edge_ids.add(fid)
            dropped["unused_map_z"] += _has_z(edge.polyline)
            add_sign(fid, _points(edge.polyline), _ROAD_EDGE_TYPES[edge.type], kind)
        elif kind in _POLYGON_FEATURES:
            raw = getattr(feature, kind).polygon
            dropped["unused_map_z"] += _has_z(raw)
            add_sign(fid, _open_polygon(_points(raw)), _POLYGON_FEATURES[kind], kind)
        elif kind == "stop_sign":
            stop = feature.stop_sign
            stop_lanes.update(int(i) for i in stop.lane)
            if not stop.HasField("position"):
                dropped["stop_sign_without_position"] += 1
                continue
            dropped["unused_map_z"] += bool(stop.position.z)
            half = STOP_SIGN_SIZE_M / 2
            square = np.array([(-half, -half), (half, -half), (half, half), (-half, half)])
            add_sign(fid, square + (stop.position.x, stop.position.y), SignType.STOP_SIGN, kind)
        else:
            dropped["feature_without_data"] += 1

    lane_ids = [fid for fid, _, _ in raw_lanes]
    if len(set(lane_ids)) != len(lane_ids):
        dup = collections.Counter(lane_ids).most_common(1)[0][0]
        raise _error(path, record, "MapFeature.id", f"duplicate lane feature id {dup}")
    present = set(lane_ids)
    references: collections.Counter = collections.Counter()
    # Cumulative arc length at each centerline point (= proto polyline point) of each lane.
    arcs = {fid: arc_length(points) for fid, _, points in raw_lanes}

    def keep(relation: str, ids: Any) -> tuple[int, ...]:
        ids = tuple(dict.fromkeys(int(i) for i in ids))  # unique, in order
        kept = tuple(i for i in ids if i in present)
        references[relation] += len(ids) - len(kept)
        return kept

    def metres(lane_id: int, start: int, end: int, kind: str) -> tuple[float, float]:
        """Arc lengths along ``lane_id`` at polyline indices ``start`` <= ``end``; indices
        outside the polyline are clipped to its ends, a reversed pair is swapped (counted)."""
        arc = arcs[lane_id]
        last = len(arc) - 1
        start, end = int(start), int(end)
        lo, hi = min(max(start, 0), last), min(max(end, 0), last)
        dropped[f"{kind}_index_clipped"] += (lo != start) + (hi != end)
        if lo > hi:
            dropped["neighbor_span_reversed" if kind == "neighbor" else "boundary_reversed"] += 1
            lo, hi = hi, lo
        return float(arc[lo]), float(arc[hi])

    def neighbor_spans(fid: int, lane: Any) -> dict[int, tuple[float, float, float, float]]:
        spans: dict[int, tuple[float, float, float, float]] = {}
        for neighbor in (*lane.left_neighbors, *lane.right_neighbors):
            dropped["unused_neighbor_boundaries"] += len(neighbor.boundaries)
            other = int(neighbor.feature_id)
            if other not in present:
                continue  # counted as a dangling left / right reference
            indices = ("self_start_index", "self_end_index")
            indices += ("neighbor_start_index", "neighbor_end_index")
            if not any(neighbor.HasField(name) for name in indices):
                continue  # no stretch stated: adjacent wherever the lanes lie side by side
            span = metres(fid, neighbor.self_start_index, neighbor.self_end_index, "neighbor")
            span += metres(
                other, neighbor.neighbor_start_index, neighbor.neighbor_end_index, "neighbor"
            )
            if other in spans:  # disjoint stretches of the same neighbour: the span over all
                dropped["neighbor_span_merged"] += 1
                old = spans[other]
                span = (
                    min(old[0], span[0]),
                    max(old[1], span[1]),
                    min(old[2], span[2]),
                    max(old[3], span[3]),
                )
            spans[other] = span
        return spans

    def boundary(fid: int, segments: Any) -> tuple[tuple[float, float, int], ...]:
        stretches = []
        for segment in segments:
            start, end = metres(fid, segment.lane_start_index, segment.lane_end_index, "boundary")
            feature = int(segment.boundary_feature_id)
            if feature in edge_ids:
                kind = BoundaryType.ROAD_EDGE
            else:
                kind = _BOUNDARY_TYPES.get(int(segment.boundary_type), BoundaryType.UNKNOWN)
                dropped["boundary_feature_unknown"] += feature not in line_ids
            stretches.append((start, end, int(kind)))
        return tuple(stretches)

    def speed_limit(lane: Any) -> float:
        mph = float(lane.speed_limit_mph)
        if not (np.isfinite(mph) and mph >= 0):
            dropped["lane_bad_speed_limit"] += 1
            return 0.0
        return mph * MPH_TO_MPS

    lights = _lights(scenario, dropped)
    references["light"] = len(set(lights) - present)
    references["stop_sign"] = len(stop_lanes - present)
    lanes = []
    for fid, lane, points in raw_lanes:
        lanes.append(
            Lane(
                id=fid,
                centerline=points,
                lane_type=int(lane.type) if int(lane.type) in _LANE_TYPES else 0,
                left=keep("left", (n.feature_id for n in lane.left_neighbors)),
                right=keep("right", (n.feature_id for n in lane.right_neighbors)),
                prev=keep("prev", lane.entry_lanes),
                next=keep("next", lane.exit_lanes),
                light=lights.get(fid, np.full(NUM_HISTORY, int(LightState.UNKNOWN), np.int32)),
                stop_controlled=fid in stop_lanes,
                speed_limit=speed_limit(lane),
                is_intersection=bool(lane.interpolating),
                left_boundary=boundary(fid, lane.left_boundaries),
                right_boundary=boundary(fid, lane.right_boundaries),
                neighbor_spans=neighbor_spans(fid, lane),
            )
        )
    for relation in ("prev", "next", "left", "right"):
        references.setdefault(relation, 0)
    meta = {
        "dropped_map": {reason: int(n) for reason, n in dropped.items() if n},
        "dropped_references": dict(references),
    }
    return lanes, signs, meta


# ----------------------------------------------------------------------------------------
# Files and splits
# ----------------------------------------------------------------------------------------


def _tfrecord_files(directory: str) -> list[str]:
    return sorted(p for p in glob.glob(os.path.join(directory, FILE_PATTERN)) if os.path.isfile(p))


def split_directory(data_dir: str, split: str) -> str:
    """The directory holding the TFRecord files of ``split`` ("train" | "val" | "test")."""
    if split not in SPLIT_DIRS:
        raise ValueError(f"Waymo split {split!r}: expected one of {sorted(SPLIT_DIRS)}")
    name = SPLIT_DIRS[split]
    candidates = [
        os.path.join(data_dir, name),
        os.path.join(data_dir, "uncompressed", "scenario", name),
        os.path.join(data_dir, split),
    ]
    for candidate in candidates:
        if os.path.isdir(candidate) and _tfrecord_files(candidate):
            return candidate
    raise ValueError(
        f"{data_dir}: no Waymo {split} files ({FILE_PATTERN}) in any of {candidates}; point "
        "data.data_dir at the folder that holds training/, validation/ and testing/"
    )


@dataclasses.dataclass(frozen=True, eq=False)
class WaymoSource:
    """The scenarios of one split, one per TFRecord record, in file-name then record order.

    Attributes:
      split: "train" | "val" | "test".
      directory: the split's directory.
      files: file names (relative to ``directory``) that hold the scenes.
      stats: (size in bytes, mtime in ns) of each file when the split was opened.
      offsets: int64 [R_f] byte offset of each used record of each file.
    """

    split: str
    directory: str
    files: tuple[str, ...]
    stats: tuple[tuple[int, int], ...]
    offsets: tuple[np.ndarray, ...]

    dt = DT
    num_history = NUM_HISTORY
    num_future = NUM_FUTURE

    @functools.cached_property
    def _starts(self) -> np.ndarray:
        """int64 [num files + 1]: global index of each file's first scene, then the total."""
        return np.concatenate([[0], np.cumsum([len(o) for o in self.offsets])]).astype(np.int64)

    def __len__(self) -> int:
        return int(self._starts[-1])

    def locate(self, index: int) -> tuple[str, int, int]:
        """(file path, record number, byte offset) of scene ``index``."""
        if not 0 <= index < len(self):
            raise IndexError(f"scene {index} outside the {len(self)} Waymo {self.split} scenes")
        f = int(np.searchsorted(self._starts, index, side="right")) - 1
        record = int(index - self._starts[f])
        return os.path.join(self.directory, self.files[f]), record, int(self.offsets[f][record])

    def __getitem__(self, index: int) -> Scene:
        path, record, offset = self.locate(int(index))
        return parse_scenario(tfrecord.read_record(path, offset, record), path=path, record=record)

    def agents_only(self, index: int) -> Scene:
        """Scene ``index`` with its agents only (no map): what the benchmark metrics read
        again at evaluation (Waymo's overlap rate tests every object, not only those the
        graph's padding keeps), at about half the cost of the whole scene."""
        path, record, offset = self.locate(int(index))
        scenario = wp.Scenario()
        scenario.ParseFromString(tfrecord.read_record(path, offset, record))
        num_steps = _check_layout(scenario, path, record)
        agents, _ = _agents(scenario, num_steps, path, record)
        return Scene(str(scenario.scenario_id), DT, CURRENT_STEP, agents)

    def describe(self) -> dict[str, Any]:
        return {
            "dataset": "waymo",
            "loader_version": LOADER_VERSION,
            "split": self.split,
            "num_scenes": len(self),
            "files": [
                [name, size, mtime, len(o)]
                for name, (size, mtime), o in zip(self.files, self.stats, self.offsets, strict=True)
            ],
        }


def open_split(data_dir: str, split: str, num_scenes: int, *, cache_dir: str = "") -> WaymoSource:
    """The scenes of ``split`` (all if ``num_scenes`` <= 0, else the first ``num_scenes``).

    Files are indexed in name order (only as many as ``num_scenes`` needs); with ``cache_dir``
    the indexes are kept in ``cache_dir/waymo_index/`` and reused while a file is unchanged.
    A file with a framing error keeps its records up to the bad one, which raises from
    ``__getitem__``.
    """
    directory = split_directory(data_dir, split)
    index_dir = os.path.join(cache_dir, INDEX_SUBDIR) if cache_dir else ""
    files, stats, offsets = [], [], []
    total = 0
    for path in _tfrecord_files(directory):
        if 0 < num_scenes <= total:
            break
        try:
            st = os.stat(path)
            index = tfrecord.cached_index(path, index_dir)
        except OSError as e:
            raise ValueError(f"{path}: cannot read the file ({e}); check its permissions") from e
        if num_scenes > 0:
            index = index[: num_scenes - total]
        files.append(os.path.relpath(path, directory))
        stats.append((int(st.st_size), int(st.st_mtime_ns)))
        offsets.append(index)
        total += len(index)
    if total == 0:
        raise ValueError(f"{directory}: the Waymo {split} files hold no records")
    return WaymoSource(
        split=split,
        directory=directory,
        files=tuple(files),
        stats=tuple(stats),
        offsets=tuple(offsets),
    )


def scenes_from_path(path: str, **kwargs: Any) -> Iterator[Scene]:
    """The scenes of one TFRecord file (every record, in order), or of every ``*.tfrecord*``
    file of a directory. No keyword arguments are used."""
    if kwargs:
        raise ValueError(f"waymo.scenes_from_path: unexpected arguments {sorted(kwargs)}")
    paths = _tfrecord_files(path) if os.path.isdir(path) else [path]
    if not paths:
        raise ValueError(f"{path}: no {FILE_PATTERN} files in this directory")
    for file in paths:
        for record, data in enumerate(tfrecord.iter_records(file)):
            yield parse_scenario(data, path=file, record=record)
