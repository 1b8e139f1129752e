"""Synthetic scenes written in a real dataset's file layout, for loader round trips and for
recipes that must work on data read from files.

  python -m hdgt_jax.commands.export_dataset --format interaction --out DIR [--num-scenes N]
      [--num-val-scenes M] [--num-scenarios S] [--seed SEED] [--preset interaction]
      [--simulator synthetic|kinematic] [--track-to-predict]

``--format interaction`` writes the INTERACTION challenge layout that
``hdgt_jax.data.datasets.interaction.open_split`` reads (``shared/docs/DATA_FORMATS.md`` §1):
``DIR/maps/<Scenario>.osm``, ``DIR/train/<Scenario>_train.csv``, ``DIR/val/<Scenario>_val.csv``
and ``DIR/export.json`` (what was written and how; see ``export_interaction``).

Scenes are scenes ``0 .. N-1`` of the synthetic stream ``(split, seed)`` of a generator preset,
exactly as a synthetic training run sees them (``datasets.synthetic.SyntheticSource``), or with
``--simulator kinematic`` of the independent simulator ``hdgt_jax.data.simulators.kinematic`` (other
roads, driver models and noise: for checking that a recipe is not tuned to one generator).
The k-th scene written in a split becomes case ``k // S + 1`` of scenario
``SCENARIO_NAME.format(k % S)``.

* **Maps**: a scenario has one map, as in the real data, so each of its cases (train and val)
  gets a tile of its own: the case's scene is translated (not rotated) so that the centre of
  its map lies at ``TILE_SPACING_M * (t % TILES_PER_ROW, t // TILES_PER_ROW)`` for tile t.
  Lanes become ``lanelet`` relations (id ``tile_ids(t) + lane id``) whose left / right bounds
  lie half a lane width from the centerline (width: the median spacing of the tile's
  same-direction neighbours, else ``DEFAULT_LANE_WIDTH_M``; bike lanes
  ``BIKE_LANE_WIDTH_M``), written as ``virtual`` linestrings. lanelet2 relates lanelets by
  shared primitives only, so the bounds are shared where the source map relates lanes: a
  lane's right bound and its right neighbour's left bound are one linestring when they run
  within ``SHARE_M`` of each other (lanelet2 ``left`` / ``right``), and the bound ends of a lane
  and of its successors within ``JOIN_M`` are one node each (lanelet2 ``following``), at the
  mean of the ends joined. A bound written once for two lanes takes the first lane's points,
  so the other lane's centerline moves by half their disagreement (millimetres on the
  synthetic maps). lanelet2 derives the centerline from the bounds: through every source
  vertex, plus one point between each pair. A relation the geometry cannot carry (bounds
  apart, ends apart) is listed in ``export.json`` (``lost_relations``), never invented: bounds
  of lanes the source does not relate are never shared.
  Lane types: FREEWAY ``highway``, BIKE_LANE ``bicycle_lane``, others ``road``.
* **Signs** become linestrings (id ``tile_ids(t) + SIGN_ID_OFFSET + sign index``): ROAD_EDGE
  and ROAD_EDGE_MEDIAN ``road_border``; painted lines ``line_thin`` with subtype ``dashed`` /
  ``solid`` / ``solid_solid`` (``color=yellow`` for yellow ones; LINE_OTHER without subtype);
  STOP_LINE ``stop_line``; PEDESTRIAN_MARKING ``pedestrian_marking``; CROSSWALK polygons are
  ``crosswalk`` lanelets (left bound: the first half of the vertices, right bound: the rest
  reversed, so the loader gets the polygon back vertex for vertex).
* **Not in the format** (counted in ``export.json`` ``not_written``): traffic-light states,
  stop-sign control, sign types without a Lanelet2 way type, agents of type OTHER.
* **Tracks**: one row per valid step, frames 1..40, ``timestamp_ms = 100 * frame_id``;
  x, y, vx, vy, psi_rad, length, width with 3 decimals (the official files' precision);
  vehicles are ``car``; pedestrians and cyclists ``pedestrian/bicycle`` with psi_rad, length
  and width empty, as in the real data. Train / val files have no target columns (as in the
  challenge), so the loader predicts every vehicle observed in all 40 frames; a scene without
  one is not written (``skipped`` in ``export.json``). ``--track-to-predict`` adds a
  ``track_to_predict`` column holding the generator's targets instead.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import tqdm

from hdgt_jax.data.datasets import interaction, interaction_csv
from hdgt_jax.data.datasets import synthetic as synthetic_dataset
from hdgt_jax.enums import AgentType, LaneType, SignType
from hdgt_jax.scene import Lane, Scene, Sign

FORMATS = ("interaction",)
SIMULATORS = ("synthetic", "kinematic")
SPLITS = ("train", "val")
SCENARIO_NAME = "SYN_Scenario{}"
TILE_SPACING_M = 1000.0
TILES_PER_ROW = 16
TILE_ID_BLOCK = 100_000  # lanelet / sign ids of a tile: tile_ids(t) + [0, TILE_ID_BLOCK)
SIGN_ID_OFFSET = 50_000  # sign ids of a tile follow its lane ids
DEFAULT_LANE_WIDTH_M = 3.5
BIKE_LANE_WIDTH_M = 1.5
SHARE_M = 0.1  # a neighbour's facing bound within this is shared (one linestring)
JOIN_M = 0.05  # a lane end and its successor's start closer than this are joined
# The challenge files' columns: the case, then what the loader requires, in the real order.
CSV_COLUMNS = ("case_id", *interaction_csv.REQUIRED_COLUMNS)
LANELET_SUBTYPES = {
    int(LaneType.FREEWAY): "highway",
    int(LaneType.BIKE_LANE): "bicycle_lane",
}
# SignType -> tags of its OSM way (crosswalks are lanelets, see the module docstring).
WAY_TAGS: dict[int, dict[str, str]] = {
    int(SignType.ROAD_EDGE): {"type": "road_border"},
    int(SignType.ROAD_EDGE_MEDIAN): {"type": "road_border"},
    int(SignType.LINE_BROKEN_WHITE): {"type": "line_thin", "subtype": "dashed"},
    int(SignType.LINE_SOLID_WHITE): {"type": "line_thin", "subtype": "solid"},
    int(SignType.LINE_DOUBLE_WHITE): {"type": "line_thin", "subtype": "solid_solid"},
    int(SignType.LINE_BROKEN_YELLOW): {"type": "line_thin", "subtype": "dashed", "color": "yellow"},
    int(SignType.LINE_SOLID_YELLOW): {"type": "line_thin", "subtype": "solid", "color": "yellow"},
    int(SignType.LINE_DOUBLE_YELLOW): {
        "type": "line_thin",
        "subtype": "solid_solid",
        "color": "yellow",
    },
    int(SignType.LINE_OTHER): {"type": "line_thin"},
    int(SignType.STOP_LINE): {"type": "stop_line"},
    int(SignType.PEDESTRIAN_MARKING): {"type": "pedestrian_marking"},
}
CSV_TYPES = {
    int(AgentType.VEHICLE): "car",
    int(AgentType.PEDESTRIAN): "pedestrian/bicycle",
    int(AgentType.CYCLIST): "pedestrian/bicycle",
}


def tile_ids(tile: int) -> int:
    """The first lanelet / sign id of tile ``tile`` (0-based)."""
    return (tile + 1) * TILE_ID_BLOCK


def tile_centre(tile: int) -> np.ndarray:
    return TILE_SPACING_M * np.array([tile % TILES_PER_ROW, tile // TILES_PER_ROW], np.float64)


@dataclasses.dataclass(frozen=True)
class Case:
    """One written case: where its scene came from and how it was moved."""

    split: str
    scenario: str
    case_id: int
    tile: int
    scene_index: int
    scene_id: str
    offset: tuple[float, float]  # added to every scene coordinate, m


# ----------------------------------------------------------------------------------------
# Scenes -> cases
# ----------------------------------------------------------------------------------------


def translated(scene: Scene, offset: np.ndarray) -> Scene:
    """``scene`` with every position (agents, lanes, signs) moved by ``offset`` [2] m."""
    lanes = tuple(dataclasses.replace(x, centerline=x.centerline + offset) for x in scene.lanes)
    signs = tuple(dataclasses.replace(x, points=x.points + offset) for x in scene.signs)
    agents = dataclasses.replace(scene.agents, xy=scene.agents.xy + offset)
    return dataclasses.replace(scene, agents=agents, lanes=lanes, signs=signs)


def map_centre(scene: Scene) -> np.ndarray:
    """Centre of the bounding box of the scene's lanes and signs [2]."""
    points = np.concatenate([x.centerline for x in scene.lanes] + [x.points for x in scene.signs])
    return (points.min(axis=0) + points.max(axis=0)) / 2


def fully_observed_vehicles(scene: Scene) -> np.ndarray:
    """bool [N]: the INTERACTION loader's train / val targets (vehicles valid at every step)."""
    agents = scene.agents
    return (agents.types == AgentType.VEHICLE) & agents.valid.all(axis=1)


def track_rows(scene: Scene, case_id: int, track_to_predict: bool) -> list[list[str]]:
    """The CSV rows of one case, sorted by track id then frame (see the module docstring)."""
    a = scene.agents
    targets = a.is_target if track_to_predict else None
    rows = []
    for i in np.argsort(a.ids, kind="stable"):
        agent_type = CSV_TYPES.get(int(a.types[i]))
        if agent_type is None:
            continue  # counted by the caller (not_written)
        vehicle = agent_type == "car"
        for t in np.flatnonzero(a.valid[i]):
            frame = int(t) + 1
            ms = interaction.FRAME_MS * frame
            row = [f"{case_id}.0", str(int(a.ids[i])), str(frame), str(ms), agent_type]
            row += [f"{v:.3f}" for v in (*a.xy[i, t], *a.vel[i, t])]
            if vehicle:
                heading = math.remainder(float(a.heading[i, t]), 2 * math.pi)
                row += [f"{heading:.3f}", f"{a.length[i, t]:.3f}", f"{a.width[i, t]:.3f}"]
            else:
                row += ["", "", ""]
            if targets is not None:
                row.append("1" if targets[i] else "0")
            rows.append(row)
    return rows


# ----------------------------------------------------------------------------------------
# Maps
# ----------------------------------------------------------------------------------------


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _segment_distance(p: np.ndarray, line: np.ndarray) -> float:
    """Distance from point p [2] to the polyline ``line`` [P, 2]."""
    a, b = line[:-1], line[1:]
    ab = b - a
    u = np.clip(np.sum((p - a) * ab, axis=1) / np.maximum(np.sum(ab * ab, axis=1), 1e-12), 0, 1)
    return float(np.min(np.linalg.norm(a + u[:, None] * ab - p, axis=1)))


def _close(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two polylines [P, 2] run within ``SHARE_M`` of each other, end to end."""
    if max(np.linalg.norm(a[0] - b[0]), np.linalg.norm(a[-1] - b[-1])) >= SHARE_M:
        return False
    return (
        max(max(_segment_distance(p, b) for p in a), max(_segment_distance(p, a) for p in b))
        < SHARE_M
    )


def lane_width(lanes: Sequence[Lane]) -> float:
    """Median centerline spacing of same-direction neighbours (``DEFAULT_LANE_WIDTH_M`` when
    the lanes have none)."""
    by_id = {x.id: x for x in lanes}
    spacings = []
    for lane in lanes:
        middle = lane.centerline[len(lane.centerline) // 2]
        spacings += [
            _segment_distance(middle, by_id[o].centerline) for o in lane.right if o in by_id
        ]
    return float(np.median(spacings)) if spacings else DEFAULT_LANE_WIDTH_M


class _Groups:
    """Union-find over hashable keys."""

    def __init__(self):
        self.parent: dict = {}

    def find(self, key):
        while self.parent.setdefault(key, key) != key:
            key = self.parent[key]
        return key

    def union(self, a, b) -> None:
        self.parent[self.find(b)] = self.find(a)


def _joined(lanes: Sequence[Lane]) -> list[tuple[int, int]]:
    """(lane id, successor id) pairs whose end and start lie within ``JOIN_M``."""
    by_id = {x.id: x for x in lanes}
    return [
        (lane.id, other)
        for lane in lanes
        for other in lane.next
        if other in by_id
        and np.linalg.norm(lane.centerline[-1] - by_id[other].centerline[0]) < JOIN_M
    ]


def _lane_ends(lanes: Sequence[Lane]) -> dict[tuple[str, int], tuple[np.ndarray, np.ndarray]]:
    """(point [2], unit normal [2]) of every lane end, keyed ("start" | "end", lane id): the
    ends of joined successors (``_joined``) share one (mean position, mean direction), so
    their bounds end at the same points."""
    groups = _Groups()
    for lane_id, other in _joined(lanes):
        groups.union(("end", lane_id), ("start", other))
    members: dict[tuple[str, int], list[tuple[np.ndarray, np.ndarray]]] = {}
    for lane in lanes:
        c = lane.centerline
        members.setdefault(groups.find(("start", lane.id)), []).append((c[0], _unit(c[1] - c[0])))
        members.setdefault(groups.find(("end", lane.id)), []).append((c[-1], _unit(c[-1] - c[-2])))
    shared = {}
    for root, ends in members.items():
        direction = np.sum([m[1] for m in ends], axis=0)
        direction = ends[0][1] if np.linalg.norm(direction) < 0.5 else _unit(direction)
        point = np.mean([m[0] for m in ends], axis=0)
        shared[root] = (point, np.array([-direction[1], direction[0]]))
    return {
        (end, lane.id): shared[groups.find((end, lane.id))]
        for lane in lanes
        for end in ("start", "end")
    }


def lane_bounds(
    lane: Lane, half_width: float, ends: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]]
) -> tuple[np.ndarray, np.ndarray]:
    """(left, right) bounds [P, 2] of a lane: its centerline vertices moved ``half_width`` along
    the normal (at the ends: the shared end point and normal of ``_lane_ends``)."""
    c = np.array(lane.centerline, np.float64)
    tangent = _unit(np.gradient(c, axis=0))
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    c[0], normal[0] = ends[("start", lane.id)]
    c[-1], normal[-1] = ends[("end", lane.id)]
    return c + half_width * normal, c - half_width * normal


@dataclasses.dataclass
class _MapWriter:
    """The lanelet2 map of one scenario, built tile by tile."""

    ids: Iterator[int]  # ids of nodes and bound linestrings
    lanelets: list[Any] = dataclasses.field(default_factory=list)
    ways: list[Any] = dataclasses.field(default_factory=list)

    def node(self, xy: np.ndarray):
        from lanelet2.core import Point3d

        return Point3d(next(self.ids), float(xy[0]), float(xy[1]), 0.0)

    def linestring(self, nodes: Sequence[Any], tags: dict[str, str], way_id: int | None = None):
        """A linestring through ``nodes`` (lanelet2 points; a new id unless ``way_id``)."""
        from lanelet2.core import AttributeMap, LineString3d

        way_id = next(self.ids) if way_id is None else way_id
        return LineString3d(way_id, list(nodes), AttributeMap(tags))

    def lanelet(self, lanelet_id: int, left, right, subtype: str) -> None:
        from lanelet2.core import AttributeMap, Lanelet

        tags = {"type": "lanelet", "subtype": subtype, "location": "urban", "one_way": "yes"}
        self.lanelets.append(Lanelet(lanelet_id, left, right, AttributeMap(tags)))

    def write(self, path: str) -> None:
        import lanelet2
        from lanelet2.core import LaneletMap
        from lanelet2.projection import UtmProjector

        lmap = LaneletMap()
        for lanelet in self.lanelets:
            lmap.add(lanelet)
        for way in self.ways:
            lmap.add(way)
        lanelet2.io.write(path, lmap, UtmProjector(lanelet2.io.Origin(0.0, 0.0)))


def _bound_groups(lanes: Sequence[Lane], bounds: dict) -> tuple[_Groups, _Groups]:
    """Which bounds are one linestring and which bound ends are one node.

    ``bounds``: (lane id, 0 left | 1 right) -> [P, 2]. A lane's right bound and its right
    neighbour's left bound are one linestring when they run within ``SHARE_M`` (``_close``);
    bound ends are one node when their lanes are joined successors (``JOIN_M``) or their
    bounds one linestring. Keys: (lane id, side) and (lane id, side, 0 | -1)."""
    by_id = {x.id: x for x in lanes}
    lines, ends = _Groups(), _Groups()
    for lane in lanes:
        for other in (o for o in lane.right if o in by_id):
            if _close(bounds[(lane.id, 1)], bounds[(other, 0)]):
                lines.union((lane.id, 1), (other, 0))
                for end in (0, -1):
                    ends.union((lane.id, 1, end), (other, 0, end))
    for lane_id, other in _joined(lanes):
        for side in (0, 1):
            ends.union((lane_id, side, -1), (other, side, 0))
    return lines, ends


def add_tile(writer: _MapWriter, scene: Scene, tile: int, counts: dict[str, int]) -> list:
    """Writes the (translated) map of one case as tile ``tile``; returns the lane relations
    the geometry cannot carry, as [lane id, relation, other lane id] (source ids)."""
    base = tile_ids(tile)
    width = lane_width(scene.lanes)
    ends = _lane_ends(scene.lanes)
    bounds = {}
    for lane in scene.lanes:
        if not 0 <= lane.id < SIGN_ID_OFFSET:
            raise ValueError(
                f"{scene.scene_id}: lane id {lane.id} outside [0, {SIGN_ID_OFFSET}): it cannot "
                "get a unique lanelet id in the tile's id block"
            )
        bike = lane.lane_type == LaneType.BIKE_LANE
        pair = lane_bounds(lane, (BIKE_LANE_WIDTH_M if bike else width) / 2, ends)
        bounds[(lane.id, 0)], bounds[(lane.id, 1)] = pair
    line_groups, end_groups = _bound_groups(scene.lanes, bounds)
    members: dict = {}
    for lane_id, side in bounds:
        for end in (0, -1):
            key = end_groups.find((lane_id, side, end))
            members.setdefault(key, []).append(bounds[(lane_id, side)][end])
    end_nodes = {key: writer.node(np.mean(points, axis=0)) for key, points in members.items()}
    lines: dict = {}
    for key in bounds:  # the first bound of a group gives the shared linestring its points
        root = line_groups.find(key)
        if root not in lines:
            points = bounds[key]
            nodes = [end_nodes[end_groups.find((*key, 0))]]
            nodes += [writer.node(p) for p in points[1:-1]]
            nodes.append(end_nodes[end_groups.find((*key, -1))])
            lines[root] = writer.linestring(nodes, {"type": "virtual"})
    for lane in scene.lanes:
        left, right = (lines[line_groups.find((lane.id, side))] for side in (0, 1))
        writer.lanelet(base + lane.id, left, right, LANELET_SUBTYPES.get(lane.lane_type, "road"))
        counts["lane_light_states"] += int(lane.light is not None and np.any(lane.light != 0))
        counts["stop_controlled_lanes"] += int(lane.stop_controlled)
    for index, sign in enumerate(scene.signs):
        add_sign(writer, sign, base + SIGN_ID_OFFSET + index, counts)
    return _lost_relations(scene.lanes, line_groups, end_groups)


def _lost_relations(lanes: Sequence[Lane], line_groups: _Groups, end_groups: _Groups) -> list:
    """[lane id, relation, other] of the source relations the written bounds do not carry:
    lanelet2 follows a lanelet whose bounds start where this one's end, and makes left /
    right neighbours of lanelets with a common bound."""
    ids = {x.id for x in lanes}

    def joined(a: int, b: int) -> bool:  # b starts where a ends
        return all(
            end_groups.find((a, side, -1)) == end_groups.find((b, side, 0)) for side in (0, 1)
        )

    def shared(a: int, b: int) -> bool:  # a's right bound is b's left bound
        return line_groups.find((a, 1)) == line_groups.find((b, 0))

    tests = {
        "next": lambda a, b: joined(a, b),
        "prev": lambda a, b: joined(b, a),
        "left": lambda a, b: shared(b, a),
        "right": lambda a, b: shared(a, b),
    }
    return [
        [lane.id, name, other]
        for lane in lanes
        for name, test in tests.items()
        for other in getattr(lane, name)
        if other not in ids or not test(lane.id, other)
    ]


def add_sign(writer: _MapWriter, sign: Sign, sign_id: int, counts: dict[str, int]) -> None:
    points = np.asarray(sign.points, np.float64)
    if sign.sign_type == SignType.CROSSWALK and len(points) >= 4:
        half = (len(points) + 1) // 2
        left = writer.linestring([writer.node(p) for p in points[:half]], {"type": "virtual"})
        right = writer.linestring(
            [writer.node(p) for p in points[half:][::-1]], {"type": "virtual"}
        )
        writer.lanelet(sign_id, left, right, "crosswalk")
        return
    tags = WAY_TAGS.get(int(sign.sign_type))
    if tags is None:
        name = f"sign:{SignType(sign.sign_type).name}"
        counts[name] = counts.get(name, 0) + 1
        return
    writer.ways.append(writer.linestring([writer.node(p) for p in points], tags, way_id=sign_id))


# ----------------------------------------------------------------------------------------
# The dataset
# ----------------------------------------------------------------------------------------


def scene_source(simulator: str, split: str, num_scenes: int, seed: int, preset: str):
    """The scenes ``0 .. num_scenes - 1`` of a simulator's ``(split, seed)`` stream:
    ``synthetic`` (the generator a synthetic training run sees, with ``preset``) or
    ``kinematic`` (``hdgt_jax.data.simulators.kinematic``, an independent simulator; no presets)."""
    if simulator == "kinematic":
        from hdgt_jax.data.simulators import kinematic

        if preset != "interaction":
            raise ValueError(f"--preset={preset!r}: the kinematic simulator has no presets")
        return kinematic.KinematicSource(split, num_scenes, seed)
    if simulator != "synthetic":
        raise ValueError(f"--simulator={simulator!r}: unknown; known: {list(SIMULATORS)}")
    return synthetic_source(split, num_scenes, seed, preset)


def synthetic_source(split: str, num_scenes: int, seed: int, preset: str):
    """The synthetic scenes a training run with this preset and seed sees; checks that they
    have the INTERACTION case's steps."""

    source = synthetic_dataset.SyntheticSource(split, num_scenes, seed, preset)
    cfg = source.synthetic_config()
    case = (interaction.NUM_HISTORY, interaction.NUM_FUTURE, interaction.DT)
    if (cfg.num_history, cfg.num_future, cfg.dt) != case:
        raise ValueError(
            f"--preset={preset!r}: its scenes have {cfg.num_history} + {cfg.num_future} steps "
            f"of {cfg.dt} s; INTERACTION cases have {case[0]} + {case[1]} of {case[2]} s "
            "(use --preset=interaction)"
        )
    return source


def export_interaction(
    out_dir: str,
    *,
    num_scenes: int,
    num_val_scenes: int,
    num_scenarios: int = 4,
    seed: int = 0,
    preset: str = "interaction",
    track_to_predict: bool = False,
    progress: bool = True,
    simulator: str = "synthetic",
) -> dict[str, Any]:
    """Writes the INTERACTION layout into ``out_dir`` (module docstring) and returns the
    content of its ``export.json``: the arguments, ``cases`` (split, scenario, case_id, tile,
    scene_index, scene_id, offset per case), ``skipped`` (scene ids per split without a
    fully observed vehicle), ``lost_relations`` ({"<scenario>/<tile>": [[lane id, relation,
    other]]}) and ``not_written`` ({what: count})."""
    if num_scenes < 1 or num_val_scenes < 1 or num_scenarios < 1:
        raise ValueError(
            "--num-scenes, --num-val-scenes and --num-scenarios must be >= 1, got "
            f"{num_scenes}, {num_val_scenes} and {num_scenarios}"
        )
    if os.path.exists(os.path.join(out_dir, "export.json")) or any(
        os.path.exists(os.path.join(out_dir, d)) for d in ("maps", *SPLITS)
    ):
        raise ValueError(
            f"{out_dir}: already holds an export (maps/, train/, val/ or export.json); "
            "give an empty or new directory"
        )
    sources = {
        "train": scene_source(simulator, "train", num_scenes, seed, preset),
        "val": scene_source(simulator, "val", num_val_scenes, seed, preset),
    }
    names = [SCENARIO_NAME.format(j) for j in range(num_scenarios)]
    # Nodes and bound linestrings are numbered after the last tile's id block.
    max_tiles = -(-num_scenes // num_scenarios) + -(-num_val_scenes // num_scenarios)
    writers = {n: _MapWriter(itertools.count(tile_ids(max_tiles))) for n in names}
    rows: dict[tuple[str, str], list[list[str]]] = {}
    tiles = dict.fromkeys(names, 0)
    counts = {"lane_light_states": 0, "stop_controlled_lanes": 0, "agents:OTHER": 0}
    cases, skipped, lost = [], {s: [] for s in SPLITS}, {}
    total = sum(len(s) for s in sources.values())
    bar = tqdm.tqdm(total=total, desc="export", disable=not progress)
    for split, source in sources.items():
        first = len(cases)
        for index in range(len(source)):
            scene = source[index]
            bar.update()
            targets = scene.agents.is_target if track_to_predict else fully_observed_vehicles(scene)
            if not targets.any():
                skipped[split].append(scene.scene_id)
                continue
            k = len(cases) - first  # the scene's position among the split's written ones
            scenario, tile = names[k % num_scenarios], tiles[names[k % num_scenarios]]
            tiles[scenario] += 1
            offset = tile_centre(tile) - map_centre(scene)
            moved = translated(scene, offset)
            case = Case(
                split=split,
                scenario=scenario,
                case_id=k // num_scenarios + 1,
                tile=tile,
                scene_index=index,
                scene_id=scene.scene_id,
                offset=(float(offset[0]), float(offset[1])),
            )
            cases.append(case)
            rows.setdefault((split, scenario), []).extend(
                track_rows(moved, case.case_id, track_to_predict)
            )
            counts["agents:OTHER"] += int(np.sum(scene.agents.types == AgentType.OTHER))
            lost_here = add_tile(writers[scenario], moved, tile, counts)
            if lost_here:
                lost[f"{scenario}/{tile}"] = lost_here
    bar.close()
    header = list(CSV_COLUMNS) + (["track_to_predict"] if track_to_predict else [])
    for split in SPLITS:
        os.makedirs(os.path.join(out_dir, split), exist_ok=True)
    for (split, scenario), lines in rows.items():
        path = os.path.join(out_dir, split, f"{scenario}_{split}.csv")
        with open(path, "w") as f:
            f.write(",".join(header) + "\n")
            f.writelines(",".join(r) + "\n" for r in lines)
    os.makedirs(os.path.join(out_dir, "maps"), exist_ok=True)
    for scenario, writer in writers.items():
        if tiles[scenario]:
            writer.write(os.path.join(out_dir, "maps", f"{scenario}.osm"))
    manifest = {
        "format": "interaction",
        "simulator": simulator,
        "preset": preset,
        "seed": seed,
        "num_scenes": {"train": num_scenes, "val": num_val_scenes},
        "num_scenarios": num_scenarios,
        "track_to_predict": track_to_predict,
        "tile_spacing_m": TILE_SPACING_M,
        "cases": [dataclasses.asdict(c) for c in cases],
        "skipped": skipped,
        "lost_relations": lost,
        "not_written": {k: v for k, v in counts.items() if v},
    }
    with open(os.path.join(out_dir, "export.json"), "w") as f:
        json.dump(manifest, f, indent=1)
    return manifest
