"""INTERACTION v1.2 (INTERPRET challenge) scenes: track CSVs + Lanelet2 maps -> ``Scene``.

Layouts (``shared/docs/DATA_FORMATS.md`` §1):

* **Challenge layout** (``open_split``): ``DIR/maps/<Scenario>.osm``,
  ``DIR/train/<Scenario>_train.csv``, ``DIR/val/<Scenario>_val.csv`` and test folders with
  ``<Scenario>_obs.csv``. One scene per (scenario, case_id), ``scene_id =
  f"{scenario}/{case_id}"``, ordered by scenario name, then case id. Split ``"test"`` reads
  the first folder of ``TEST_FOLDERS`` that exists (``test/``, ``test_single-agent/``,
  ``test_multi-agent/``, ``test_conditional-single-agent/``); name another one as the split
  (e.g. ``open_split(DIR, "test_multi-agent", 0)``) to read it instead. Test files hold the
  10 observed frames only: the future steps are invalid.
* **Recording layout** (``scenes_from_path(csv, map_path=osm)``): the original
  ``vehicle_tracks_NNN.csv`` (no ``case_id``), plus ``pedestrian_tracks_NNN.csv`` from the
  same folder when it exists (same name with ``vehicle`` -> ``pedestrian``). The recording is
  cut into consecutive non-overlapping windows of 40 frames from its first frame; window k
  (k = 1, 2, ...) is ``case_id`` k, ``scene_id = f"{scenario}/{recording}/{k}"``. A window
  without a target (no vehicle observed in all 40 frames) is skipped and counted in
  ``InteractionSource.skipped_windows``.

Per case, 40 steps of ``DT`` = 0.1 s (``NUM_HISTORY`` 10 observed, current step 9,
``NUM_FUTURE`` 30): a row goes to step ``frame_id - first frame of the case``; a missing frame
leaves an invalid step; ``timestamp_ms`` must equal ``100 * frame_id`` plus a constant.

Track CSVs are read by ``hdgt_jax.data.datasets.interaction_csv`` (columns by header name: see
there;
``case_id`` is required in the challenge layout, written ``1`` or ``1.0``). Agents:

* ``car`` -> VEHICLE: heading ``psi_rad``, size ``length`` x ``width`` from the columns.
* ``pedestrian/bicycle`` -> PEDESTRIAN: heading from motion (``heading_from_motion``: the
  velocity direction where its speed is >= ``MIN_HEADING_SPEED``, else the direction of the
  displacement from the previous observed step where that is fast enough, else the last such
  heading is held; steps before the first moving one take its heading; never moving: 0);
  size from the columns where given, else ``PEDESTRIAN_SIZE``.
* Track ids are ints (``P<n>`` pedestrian ids: ``interaction_csv.PEDESTRIAN_ID_OFFSET + n``).
* Targets: ``track_to_predict == 1`` where that column exists, else every vehicle observed in
  all 40 frames. ``is_ego``: ``interesting_agent == 1`` where that column exists, else None.

Maps: ``hdgt_jax.data.datasets.lanelet_map`` (lanes, topology and signs; what is kept is documented
there); every scene carries its scenario's whole map (graph building keeps the nearest).

``scene.meta``: ``num_dropped_agents`` (0: every track becomes an agent) and ``dropped``
({}), ``scenario``, ``case_id`` (int), ``frame_ids`` and ``timestamps_ms`` (the 40 steps'
frame ids / times, ints), ``track_to_predict`` (whether the file has that column),
``interesting_agent`` (its track id or None), ``csv_file`` and ``map_file`` (base names),
``map_dropped`` (map elements dropped, {reason: count}); recordings add ``recording``.

Errors are ``ValueError``s naming the file, row (line number) or column and the value. A file
that cannot be parsed fails every scene of that file, a bad case only its own scene, and a
missing or broken map the scenes of its scenario; opening a split never fails because of one
file. ``write_submission`` writes the challenge's single-/multi-agent submission CSVs.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import os
import re
import tempfile
from collections.abc import Iterator, Mapping
from typing import Any, NamedTuple

import numpy as np

from hdgt_jax import files
from hdgt_jax.data.datasets import lanelet_map
from hdgt_jax.data.datasets.interaction_csv import (
    Tracks,
    as_int,
    check_columns,
    load_tracks,
    pedestrian_file_of,
    read_columns,
    read_header,
    stat_key,
)
from hdgt_jax.data.repair import repair_scene
from hdgt_jax.enums import AgentType
from hdgt_jax.ops.geometry import wrap_angle
from hdgt_jax.scene import Agents, Scene

DT = 0.1
NUM_HISTORY = 10
NUM_FUTURE = 30
LEADERBOARD = "interaction"  # hdgt_jax.leaderboard.interaction
# A track CSV names no map: ``--map FILE.osm`` (else the challenge layout's maps/ folder).
PATH_OPTIONS = {"map": ("map_path", "interaction: the .osm map of a track CSV")}
NUM_STEPS = NUM_HISTORY + NUM_FUTURE
FRAME_MS = 100

TEST_FOLDERS = ("test", "test_single-agent", "test_multi-agent", "test_conditional-single-agent")
SPLIT_SUFFIXES = ("train", "val", "obs")

AGENT_TYPES = {"car": AgentType.VEHICLE, "pedestrian/bicycle": AgentType.PEDESTRIAN}
PEDESTRIAN_SIZE = (1.0, 1.0)  # length, width (m): the data has no size for pedestrians
MIN_HEADING_SPEED = 0.2  # m/s: slower motion gives no heading (tracking noise dominates)
MAX_MODES = 6
INDEX_VERSION = 1


# ----------------------------------------------------------------------------------------
# Scenes
# ----------------------------------------------------------------------------------------


def heading_from_motion(
    xy: np.ndarray,
    valid: np.ndarray,
    dt: float,
    vel: np.ndarray | None = None,
    min_speed: float = MIN_HEADING_SPEED,
) -> np.ndarray:
    """Heading [T] (rad, wrapped to [-pi, pi)) of a track from its motion.

    Args:
      xy: [T, 2] positions (m); valid: bool [T]; dt: step (s); vel: optional [T, 2] (m/s).

    Per valid step: the velocity's direction where ``|vel| >= min_speed``; else the direction
    of the displacement from the previous valid step (the first valid step: to the next)
    where that speed is >= ``min_speed``; else the last heading is held (steps before the
    first heading take it; no heading at all: 0). Invalid steps: 0.
    """
    num = len(xy)
    heading = np.full(num, np.nan)
    if vel is not None:
        fast = valid & (np.linalg.norm(vel, axis=-1) >= min_speed)
        heading[fast] = np.arctan2(vel[fast, 1], vel[fast, 0])
    steps = np.flatnonzero(valid)
    if len(steps) >= 2:
        d = np.diff(xy[steps], axis=0)
        speed = np.linalg.norm(d, axis=-1) / (np.diff(steps) * dt)
        angle = np.arctan2(d[:, 1], d[:, 0])
        # The step after each displacement gets it; the first valid step takes the first.
        angle, speed = np.concatenate([angle[:1], angle]), np.concatenate([speed[:1], speed])
        fill = np.isnan(heading[steps]) & (speed >= min_speed)
        heading[steps[fill]] = angle[fill]
    known = valid & ~np.isnan(heading)
    if not known.any():
        return np.zeros(num)
    source = np.where(known, np.arange(num), -1)
    source = np.maximum.accumulate(source)
    source[source < 0] = np.flatnonzero(known)[0]
    return np.where(valid, wrap_angle(heading[source]), 0.0)


class Entry(NamedTuple):
    """One scene of a source: its files and which case / window of the track file."""

    csv: str
    map: str
    scenario: str
    layout: str  # "case" (challenge layout) or "window" (recording)
    key: int  # case_id, or window index (1-based)
    error: str = ""  # set when the file could not be indexed: the scene raises it


def _entry_rows(t: Tracks, entry: Entry) -> tuple[np.ndarray, int]:
    """Row indices of the entry's case / window and its first frame."""
    if entry.layout == "case":
        lo, hi = np.searchsorted(t.case, [entry.key, entry.key + 1])
        rows = np.arange(lo, hi)
        if not len(rows):
            raise ValueError(f"{entry.csv}: case_id {entry.key} has no rows")
        return rows, int(t.frame[rows].min())
    first = int(t.frame.min()) + (entry.key - 1) * NUM_STEPS
    rows = np.flatnonzero((t.frame >= first) & (t.frame < first + NUM_STEPS))
    return rows, first


def _check_timing(t: Tracks, rows: np.ndarray, first_frame: int) -> int:
    """Checks steps and timestamps; returns the timestamp (ms) of the first frame."""
    step = t.frame[rows] - first_frame
    late = np.flatnonzero(step >= NUM_STEPS)
    if len(late):
        r = rows[late[0]]
        raise t.row_error(
            r,
            "frame_id",
            f"frame {int(t.frame[r])} is more than {NUM_STEPS} frames after the case's first "
            f"frame {first_frame}",
        )
    offset = t.values["timestamp_ms"][rows] - FRAME_MS * t.frame[rows]
    bad = np.flatnonzero(~(np.abs(offset - offset[0]) < 0.5))
    if len(bad):
        r = rows[bad[0]]
        expected = offset[0] + FRAME_MS * t.frame[r]
        raise t.row_error(
            r,
            "timestamp_ms",
            f"{t.values['timestamp_ms'][r]!r} at frame {int(t.frame[r])}, expected {expected:.0f} "
            f"({FRAME_MS} ms per frame)",
        )
    return int(round(offset[0] + FRAME_MS * first_frame))


def _agent_types(t: Tracks, rows: np.ndarray) -> np.ndarray:
    """AgentType per row; raises naming the file, row and value of an unknown type."""
    per_name = np.array([int(AGENT_TYPES.get(n.strip(), -1)) for n in t.type_names], np.int32)
    types = per_name[t.type_code[rows]] if len(per_name) else np.zeros(0, np.int32)
    bad = np.flatnonzero(types < 0)
    if len(bad):
        r = rows[bad[0]]
        raise t.row_error(
            r,
            "agent_type",
            f"unknown agent type {t.type_names[t.type_code[r]]!r}; known: {sorted(AGENT_TYPES)}",
        )
    return types


def _check_finite(t: Tracks, rows: np.ndarray, names: tuple[str, ...]) -> None:
    for name in names:
        values = t.values[name][rows]
        bad = np.flatnonzero(~np.isfinite(values))
        if len(bad):
            raise t.row_error(rows[bad[0]], name, f"missing or non-finite value {values[bad[0]]!r}")


def build_agents(t: Tracks, rows: np.ndarray, first_frame: int) -> Agents:
    """The agents of one case / window (rows sorted by track, then frame)."""
    types = _agent_types(t, rows)
    vehicle = types == AgentType.VEHICLE
    _check_finite(t, rows, ("x", "y", "vx", "vy"))
    _check_finite(t, rows[vehicle], ("psi_rad", "length", "width"))
    ids, agent = np.unique(t.track[rows], return_inverse=True)
    step = t.frame[rows] - first_frame
    flat = agent * NUM_STEPS + step
    dup = np.flatnonzero(np.diff(flat) == 0)  # rows are sorted by (track, frame)
    if len(dup):
        r = rows[dup[0] + 1]
        raise t.row_error(
            r, "frame_id", f"track {int(t.track[r])} has frame {int(t.frame[r])} twice"
        )
    n = len(ids)
    agent_type = np.zeros(n, np.int32)
    agent_type[agent] = types
    mixed = np.flatnonzero(agent_type[agent] != types)
    if len(mixed):
        raise t.row_error(rows[mixed[0]], "agent_type", "the track changes its agent type")

    def grid(values, fill=0.0):
        out = np.full((n, NUM_STEPS), fill, np.float64)
        out[agent, step] = values
        return out

    col = t.values
    valid = grid(1.0).astype(bool)
    xy = np.stack([grid(col["x"][rows]), grid(col["y"][rows])], axis=-1)
    vel = np.stack([grid(col["vx"][rows]), grid(col["vy"][rows])], axis=-1)
    heading = grid(np.where(vehicle, wrap_angle(np.nan_to_num(col["psi_rad"][rows])), 0.0))
    length = grid(np.nan_to_num(col["length"][rows], nan=PEDESTRIAN_SIZE[0]))
    width = grid(np.nan_to_num(col["width"][rows], nan=PEDESTRIAN_SIZE[1]))
    for i in np.flatnonzero(agent_type != AgentType.VEHICLE):
        heading[i] = heading_from_motion(xy[i], valid[i], DT, vel[i])
    xy[~valid] = 0.0
    vel[~valid] = 0.0

    def flag(column):
        if column not in t.present:
            return None
        values = t.values[column][rows]
        bad = np.flatnonzero(~np.isnan(values) & (values != 0) & (values != 1))
        if len(bad):  # a flag is 0 or 1 (an empty cell reads as 0)
            raise t.row_error(
                rows[bad[0]], column, f"expected 0 or 1, got {float(values[bad[0]]):g}"
            )
        out = np.zeros(n, bool)
        np.logical_or.at(out, agent, values == 1)
        return out

    is_target = flag("track_to_predict")
    if is_target is None:
        is_target = (agent_type == AgentType.VEHICLE) & valid.all(axis=1)
    return Agents(
        ids=ids.astype(np.int64),
        types=agent_type,
        xy=xy,
        vel=vel,
        heading=heading,
        length=length,
        width=width,
        valid=valid,
        is_target=is_target,
        is_ego=flag("interesting_agent"),
    )


def build_scene(entry: Entry) -> Scene:
    """The validated scene of one entry. Raises ValueError naming the file and value."""
    if entry.error:
        raise ValueError(entry.error)
    tracks = load_tracks(entry.csv, entry.layout)
    rows, first_frame = _entry_rows(tracks, entry)
    first_ms = _check_timing(tracks, rows, first_frame)
    agents = build_agents(tracks, rows, first_frame)
    if not os.path.exists(entry.map):
        raise ValueError(
            f"scenario {entry.scenario!r} ({entry.csv}): no map file: expected {entry.map}; "
            "put its Lanelet2 .osm there (or pass map_path=)"
        )
    map_data = lanelet_map.load_map(entry.map)
    lanes, signs, map_dropped = map_data
    ego = None if agents.is_ego is None or not agents.is_ego.any() else agents.is_ego
    meta = {
        "num_dropped_agents": 0,
        "dropped": {},
        "scenario": entry.scenario,
        "case_id": int(entry.key),
        "frame_ids": [first_frame + k for k in range(NUM_STEPS)],
        "timestamps_ms": [first_ms + FRAME_MS * k for k in range(NUM_STEPS)],
        "track_to_predict": "track_to_predict" in tracks.present,
        "interesting_agent": None if ego is None else int(agents.ids[ego][0]),
        "csv_file": os.path.basename(entry.csv),
        "map_file": os.path.basename(entry.map),
        "map_dropped": dict(map_dropped),
        "map_used": dict(map_data.used),
    }
    if entry.layout == "case":
        scene_id = f"{entry.scenario}/{entry.key}"
    else:
        meta["recording"] = _recording_name(entry.csv)
        scene_id = f"{entry.scenario}/{meta['recording']}/{entry.key}"
    if not agents.is_target.any():
        raise ValueError(
            f"{entry.csv}: scene {scene_id!r}: no prediction target "
            + (
                "(no track_to_predict == 1)"
                if meta["track_to_predict"]
                else "(no vehicle observed in all 40 frames)"
            )
        )
    scene = Scene(
        scene_id=scene_id,
        dt=DT,
        current_step=NUM_HISTORY - 1,
        agents=agents,
        lanes=lanes,
        signs=signs,
        meta=meta,
    )
    return repair_scene(scene).validate()


# ----------------------------------------------------------------------------------------
# Indexing files into entries
# ----------------------------------------------------------------------------------------


def _scenario_name(path: str) -> str:
    """``DR_USA_Roundabout_FT_train.csv`` -> ``DR_USA_Roundabout_FT``; recordings: the name
    before ``_vehicle_tracks_NNN`` or, for ``vehicle_tracks_NNN.csv``, the folder name."""
    stem = os.path.splitext(os.path.basename(path))[0]
    match = re.fullmatch(r"(.*?)_?(?:vehicle|pedestrian)_tracks_\d+", stem)
    if match:
        return match[1] or os.path.basename(os.path.dirname(os.path.abspath(path)))
    match = re.fullmatch(r"(.+)_(?:{})".format("|".join(SPLIT_SUFFIXES)), stem)
    return match[1] if match else stem


def _recording_name(path: str) -> str:
    stem = os.path.splitext(os.path.basename(path))[0]
    match = re.search(r"vehicle_tracks_\d+$", stem)
    return match[0] if match else stem


def _case_ids(path: str, cache_dir: str) -> list[int]:
    """The sorted case ids of a challenge file (only the case_id column is read); kept in
    ``cache_dir`` keyed by path, size and mtime when given."""
    key = stat_key(path)
    index_file = ""
    if cache_dir:
        digest = hashlib.sha256(repr((INDEX_VERSION, *key)).encode()).hexdigest()[:20]
        index_file = os.path.join(cache_dir, "interaction_index", f"{digest}.json")
        if os.path.exists(index_file):
            with open(index_file) as f:
                return json.load(f)["case_ids"]
    check_columns(path, read_header(path), ("case_id",))
    values = read_columns(path, ["case_id"])["case_id"].to_numpy().astype(np.float64)
    case_ids = sorted(int(c) for c in np.unique(as_int(path, "case_id", values)))
    if index_file:
        os.makedirs(os.path.dirname(index_file), exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=os.path.dirname(index_file), suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump({"file": key[0], "size": key[1], "case_ids": case_ids}, f)
        os.replace(tmp, index_file)
    return case_ids


def _windows(path: str) -> tuple[list[int], int]:
    """Window indices (1-based) of a recording that hold a target, and how many do not."""
    t = load_tracks(path, "window")
    if not len(t.frame):
        return [], 0
    window = (t.frame - t.frame.min()) // NUM_STEPS
    is_car = np.array([n.strip() == "car" for n in t.type_names], bool)[t.type_code]
    # Rows are sorted by (track, frame): a repeated frame of a track follows its first copy.
    first_copy = np.concatenate([[True], (np.diff(t.track) != 0) | (np.diff(t.frame) != 0)])
    pick = is_car & first_copy
    pairs, counts = np.unique(
        np.stack([window[pick], t.track[pick]], axis=1), axis=0, return_counts=True
    )
    keep = sorted({int(w) + 1 for w in pairs[counts == NUM_STEPS, 0]})
    return keep, int(window.max()) + 1 - len(keep)


def file_entries(
    csv_path: str, map_path: str, *, layout: str, cache_dir: str = ""
) -> tuple[list[Entry], int]:
    """The entries of one track file (``layout`` "case" / "window") and the skipped windows.

    A file that cannot be indexed gives a single entry that raises its error."""
    scenario = _scenario_name(csv_path)
    try:
        if layout == "case":
            keys, skipped = _case_ids(csv_path, cache_dir), 0
        else:
            keys, skipped = _windows(csv_path)
    except ValueError as e:
        return [Entry(csv_path, map_path, scenario, layout, 0, error=str(e))], 0
    return [Entry(csv_path, map_path, scenario, layout, k) for k in keys], skipped


# ----------------------------------------------------------------------------------------
# Sources
# ----------------------------------------------------------------------------------------


def _file_info(path: str, root: str) -> tuple[str, int, int]:
    name = os.path.relpath(path, root) if root else os.path.basename(path)
    try:
        st = os.stat(path)
    except OSError:
        return name, -1, 0
    return name, st.st_size, st.st_mtime_ns


@dataclasses.dataclass(frozen=True)
class InteractionSource:
    """INTERACTION scenes by index (``datasets.base.SceneSource``); picklable: it holds paths only
    and parses track files and maps lazily (small per-process LRUs).

    Attributes:
      split: split name.
      entries: one ``Entry`` per scene, in split order.
      files: (name relative to ``root``, size, mtime_ns) of every track file and map used.
      root: the dataset directory the names are relative to.
      skipped_windows: recording windows without a target (recordings only).
    """

    split: str
    entries: tuple[Entry, ...]
    files: tuple[tuple[str, int, int], ...]
    root: str = ""
    skipped_windows: int = 0

    dt: float = DT
    num_history: int = NUM_HISTORY
    num_future: int = NUM_FUTURE

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, index: int) -> Scene:
        if not 0 <= index < len(self.entries):
            raise IndexError(f"scene {index} outside the {len(self.entries)} {self.split} scenes")
        return build_scene(self.entries[index])

    def describe(self) -> dict[str, Any]:
        return {
            "dataset": "interaction",
            "split": self.split,
            "num_scenes": len(self.entries),
            "layouts": sorted({e.layout for e in self.entries}),
            "files": [list(f) for f in self.files],
            "index_version": INDEX_VERSION,
        }


def _make_source(split: str, entries: list[Entry], root: str, skipped: int) -> InteractionSource:
    paths = {p for e in entries for p in (e.csv, e.map)}
    paths |= {pedestrian_file_of(e.csv) for e in entries if e.layout == "window"}
    paths = sorted(p for p in paths if p.endswith(".osm") or os.path.exists(p))
    return InteractionSource(
        split=split,
        entries=tuple(entries),
        files=tuple(_file_info(p, root) for p in paths),
        root=root,
        skipped_windows=skipped,
    )


def split_folder(data_dir: str, split: str) -> str:
    """The folder a split reads: ``train/``, ``val/``; "test": the first of ``TEST_FOLDERS``
    that exists; any other ``test_*`` name: that folder."""
    if split == "test":
        for name in TEST_FOLDERS:
            if os.path.isdir(os.path.join(data_dir, name)):
                return os.path.join(data_dir, name)
        raise ValueError(f"{data_dir}: no test folder: expected one of {', '.join(TEST_FOLDERS)}")
    if split not in ("train", "val") and not split.startswith("test_"):
        raise ValueError(
            f"split {split!r}: expected train, val, test or a test folder name ({TEST_FOLDERS})"
        )
    folder = os.path.join(data_dir, split)
    if not os.path.isdir(folder):
        raise ValueError(f"{folder}: split folder {split!r} does not exist in {data_dir}")
    return folder


def _csv_files(folder: str) -> list[str]:
    names = [n for n in os.listdir(folder) if n.endswith(".csv")]
    paths = [os.path.join(folder, n) for n in names]
    return sorted(paths, key=lambda p: (_scenario_name(p), p))


def open_split(
    data_dir: str, split: str, num_scenes: int, *, cache_dir: str = ""
) -> InteractionSource:
    """The scenes of a split of a dataset in the challenge layout.

    Args:
      data_dir: dataset root (holding ``maps/`` and the split folders).
      split: "train", "val", "test" (see ``split_folder``) or a test folder name.
      num_scenes: <= 0: all; else the first ``num_scenes`` (scenario name, case id order).
      cache_dir: where the case-id index of each track file is kept ("" = nowhere).
    """
    data_dir = os.path.abspath(data_dir)  # entries must not depend on a worker's cwd
    folder = split_folder(data_dir, split)
    entries: list[Entry] = []
    for path in _csv_files(folder):
        if 0 < num_scenes <= len(entries):
            break
        map_path = os.path.join(data_dir, "maps", _scenario_name(path) + ".osm")
        entries += file_entries(path, map_path, layout="case", cache_dir=cache_dir)[0]
    if num_scenes > 0:
        entries = entries[:num_scenes]
    return _make_source(split, entries, data_dir, 0)


def _default_map(csv_path: str) -> str:
    """``<folder>/../maps/<Scenario>.osm`` (or two levels up for recorded_trackfiles/S/)."""
    scenario = _scenario_name(csv_path)
    folder = os.path.dirname(os.path.abspath(csv_path))
    candidates = [
        os.path.join(folder, "..", "maps", scenario + ".osm"),
        os.path.join(folder, "..", "..", "maps", scenario + ".osm"),
        os.path.join(folder, scenario + ".osm"),
    ]
    found = [c for c in candidates if os.path.exists(c)]
    return os.path.normpath(found[0] if found else candidates[0])


def path_source(path: str, map_path: str | None = None) -> InteractionSource:
    """The source of a user-given path (see ``scenes_from_path``)."""
    entries, skipped, root = [], 0, path
    if os.path.isdir(path):
        names = sorted(n for n in os.listdir(path) if os.path.isdir(os.path.join(path, n)))
        splits = [n for n in ("train", "val") if n in names]
        splits += [n for n in names if n.startswith("test")]
        if splits:
            entries = [e for n in splits for e in open_split(path, n, 0).entries]
        csvs = [] if splits else _csv_files(path)
    elif os.path.isfile(path):
        csvs, root = [path], os.path.dirname(os.path.abspath(path))
    else:
        raise ValueError(f"{path}: no such file or directory")
    for csv_path in csvs:
        if "pedestrian_tracks_" in os.path.basename(csv_path) and os.path.isdir(path):
            continue  # read together with its vehicle_tracks file
        layout = "case" if "case_id" in read_header(csv_path) else "window"
        found, n = file_entries(csv_path, _default_map(csv_path), layout=layout)
        entries, skipped = entries + found, skipped + n
    if map_path:
        entries = [e._replace(map=map_path) for e in entries]
    return _make_source("path", entries, root, skipped)


def scenes_from_path(path: str, map_path: str | None = None) -> Iterator[Scene]:
    """Scenes of a dataset directory in the challenge layout (all split folders present, or
    one split folder, maps from ``../maps``), or of one CSV file with its ``map_path`` (a
    challenge case file, or a recording's ``vehicle_tracks_NNN.csv``; default map:
    ``../maps/<Scenario>.osm``). Raises the first bad scene's ValueError."""
    source = path_source(path, map_path)
    for i in range(len(source)):
        yield source[i]


# ----------------------------------------------------------------------------------------
# Submission files
# ----------------------------------------------------------------------------------------

SUBMISSION_KEYS = ("scenario", "case_id", "track_id", "frame_ids", "timestamps_ms", "trajectories")


def _submission_arrays(rows: Mapping[str, Any], multi_agent: bool) -> dict[str, np.ndarray]:
    keys = SUBMISSION_KEYS + (("interesting_agent", "yaws") if multi_agent else ())
    missing = [k for k in keys if k not in rows]
    if missing:
        raise ValueError(f"write_submission: rows lack {missing}; needed: {list(keys)}")
    out = {k: np.asarray(rows[k]) for k in keys}
    n = len(out["scenario"])
    traj = out["trajectories"]
    if traj.ndim != 4 or traj.shape[0] != n or traj.shape[2:] != (NUM_FUTURE, 2):
        raise ValueError(
            f"write_submission: trajectories must be [N={n}, K, {NUM_FUTURE}, 2], got {traj.shape}"
        )
    if not 1 <= traj.shape[1] <= MAX_MODES:
        raise ValueError(f"write_submission: 1 to {MAX_MODES} modes, got {traj.shape[1]}")
    if not np.isfinite(traj).all():
        raise ValueError("write_submission: trajectories hold non-finite values")
    shapes = {
        "case_id": (n,),
        "track_id": (n,),
        "frame_ids": (n, NUM_FUTURE),
        "timestamps_ms": (n, NUM_FUTURE),
        "interesting_agent": (n,),
        "yaws": traj.shape[:3],
    }
    for k, shape in shapes.items():
        if k in out and out[k].shape != shape:
            raise ValueError(f"write_submission: {k} must have shape {shape}, got {out[k].shape}")
    if multi_agent and not np.isfinite(out["yaws"]).all():
        raise ValueError("write_submission: yaws hold non-finite values")
    for name in np.unique(out["scenario"]):
        if not name or "/" in str(name) or os.sep in str(name):
            raise ValueError(f"write_submission: bad scenario name {str(name)!r}")
    return out


def write_submission(out_dir: str, rows: Mapping[str, Any], *, multi_agent: bool) -> list[str]:
    """Writes one ``<Scenario>_sub.csv`` per scenario (INTERPRET challenge, DATA_FORMATS §1.4).

    Args:
      out_dir: folder to write to (created).
      rows: numpy-like arrays, one row per predicted track: ``scenario`` [N] str,
        ``case_id`` [N] int, ``track_id`` [N] int, ``frame_ids`` [N, 30] int,
        ``timestamps_ms`` [N, 30] int, ``trajectories`` [N, K, 30, 2] (m, K <= 6, most likely
        first), and for ``multi_agent`` ``interesting_agent`` [N] bool and ``yaws``
        [N, K, 30] rad (the predicted yaws the collision metrics score: evaluation passes
        ``leaderboard.interaction.motion_heading``'s, the local metrics' own).
      multi_agent: the multi-agent columns (``interesting_agent``, ``psi_radK`` = ``yaws``
        after each mode's x, y) instead of the single-agent ones.

    Returns:
      The paths written, sorted. Rows are ordered by case id, track id, frame.
    """
    a = _submission_arrays(rows, multi_agent)
    k = a["trajectories"].shape[1]
    header = ["case_id", "track_id", "frame_id", "timestamp_ms"]
    header += ["interesting_agent"] if multi_agent else []
    for m in range(1, k + 1):
        header += [f"x{m}", f"y{m}"] + ([f"psi_rad{m}"] if multi_agent else [])
    os.makedirs(out_dir, exist_ok=True)
    scenario = a["scenario"].astype(str)
    written = []
    for name in sorted(set(scenario.tolist())):
        index = np.flatnonzero(scenario == name)
        index = index[np.lexsort((a["track_id"][index], a["case_id"][index]))]
        path = os.path.join(out_dir, f"{name}_sub.csv")
        with files.atomic_file(path, newline="") as f:
            writer = csv.writer(f)
            writer.writerow(header)
            for i in index:
                writer.writerows(_submission_rows(a, int(i), multi_agent))
        written.append(path)
    return written


def _submission_rows(a: Mapping[str, np.ndarray], i: int, multi_agent: bool) -> list[list]:
    """The 30 CSV rows of track row ``i``: ids, frame, time, then x, y (, psi) per mode."""
    traj = a["trajectories"][i].astype(np.float64)  # [K, 30, 2]
    channels = [traj[..., 0], traj[..., 1]]
    if multi_agent:
        channels.append(a["yaws"][i].astype(np.float64))
    # [K, 30, C] -> [30, K * C]: x1, y1, (psi_rad1,) x2, ...
    values = np.stack(channels, -1).transpose(1, 0, 2).reshape(NUM_FUTURE, -1)
    ids = [int(a["case_id"][i]), int(a["track_id"][i])]
    flag = [int(bool(a["interesting_agent"][i]))] if multi_agent else []
    return [
        ids
        + [int(a["frame_ids"][i, t]), int(a["timestamps_ms"][i, t])]
        + flag
        + [f"{v:.4f}" for v in values[t]]
        for t in range(NUM_FUTURE)
    ]
