"""INTERACTION track CSVs -> column arrays (``Tracks``), read with pyarrow.csv.

Columns are found by header name; columns not listed here are ignored. Required: ``track_id,
frame_id, timestamp_ms, agent_type, x, y, vx, vy, psi_rad, length, width`` (the first 8 for a
recording's ``pedestrian_tracks_NNN.csv``), ``case_id`` for challenge files (written ``1`` or
``1.0``); optional ``track_to_predict``, ``interesting_agent``. Empty cells read as NaN.

Track ids are ints; ``P<n>`` ids (pedestrian recordings) and every id of a
``pedestrian_tracks`` file become ``PEDESTRIAN_ID_OFFSET + n`` so they cannot collide with
vehicle ids. Errors name the file, the line (header = line 1), the column and the value. Each
file is parsed once; ``load_tracks`` keeps the last two in a per-process LRU.
"""

from __future__ import annotations

import csv
import functools
import os
import re
from typing import NamedTuple

import numpy as np

REQUIRED_COLUMNS = (
    "track_id",
    "frame_id",
    "timestamp_ms",
    "agent_type",
    "x",
    "y",
    "vx",
    "vy",
    "psi_rad",
    "length",
    "width",
)
PEDESTRIAN_FILE_COLUMNS = REQUIRED_COLUMNS[:8]
OPTIONAL_COLUMNS = ("case_id", "track_to_predict", "interesting_agent")
STRING_COLUMNS = ("track_id", "agent_type")
INT_COLUMNS = ("case_id", "frame_id")
# Float columns kept per row (NaN where empty or absent from the file).
VALUE_COLUMNS = tuple(
    n for n in REQUIRED_COLUMNS + OPTIONAL_COLUMNS if n not in STRING_COLUMNS + INT_COLUMNS
)
PEDESTRIAN_ID_OFFSET = 1_000_000_000


class Tracks(NamedTuple):
    """The rows of a track file (or of a recording's vehicle + pedestrian files), sorted by
    (case, track, frame). Arrays are [R].

    Attributes:
      files: the files read; ``file`` int32 indexes it and ``line`` is the row's line number.
      case: int64 case ids, or None without a ``case_id`` column.
      track, frame: int64 track ids and frame ids.
      type_names, type_code: the raw ``agent_type`` strings and int32 indices into them.
      values: float64 per ``VALUE_COLUMNS`` name (NaN = empty or no such column).
      present: the column names the header(s) hold.
    """

    files: tuple[str, ...]
    file: np.ndarray
    line: np.ndarray
    case: np.ndarray | None
    track: np.ndarray
    frame: np.ndarray
    type_names: tuple[str, ...]
    type_code: np.ndarray
    values: dict[str, np.ndarray]
    present: frozenset[str]

    def row_error(self, row: int, column: str, message: str) -> ValueError:
        """A ValueError naming the file, line and column of row ``row``."""
        path = self.files[int(self.file[row])]
        return ValueError(f"{path}: line {int(self.line[row])}: column {column!r}: {message}")


def read_header(path: str) -> list[str]:
    """The column names of a CSV file (stripped)."""
    try:
        with open(path, newline="") as f:
            header = next(csv.reader(f), None)
    except OSError as e:
        raise ValueError(f"{path}: cannot read the track file ({e.strerror})") from None
    if not header:
        raise ValueError(f"{path}: empty file, expected a CSV header line")
    return [name.strip() for name in header]


def check_columns(path: str, header: list[str], required: tuple[str, ...]) -> None:
    for name in required:
        if name not in header:
            raise ValueError(
                f"{path}: missing required column {name!r} (header: {','.join(header)}); "
                f"INTERACTION track files need {', '.join(required)}"
            )


def read_columns(path: str, names: list[str]) -> dict:
    """pyarrow ChunkedArrays of the named columns: strings for track_id / agent_type, float64
    otherwise (ints are checked by ``as_int``)."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    types = {n: (pa.string() if n in STRING_COLUMNS else pa.float64()) for n in names}
    options = pacsv.ConvertOptions(column_types=types, include_columns=names)
    try:
        table = pacsv.read_csv(path, convert_options=options)
    except (pa.ArrowInvalid, OSError) as e:
        raise ValueError(f"{path}: cannot parse the CSV: {e}") from None
    return {n: table.column(n) for n in names}


def as_int(path: str, name: str, values: np.ndarray) -> np.ndarray:
    """int64 of a float column whose every value must be an integer (``1`` or ``1.0``)."""
    bad = ~np.isfinite(values) | (values != np.round(values))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{path}: line {i + 2}: column {name!r}: expected an integer, got {values[i]!r}"
        )
    return values.astype(np.int64)


def _encoded(column) -> tuple[np.ndarray, list[str]]:
    import pyarrow.compute as pc

    encoded = pc.dictionary_encode(column).combine_chunks()
    return encoded.indices.to_numpy(zero_copy_only=False), encoded.dictionary.to_pylist()


def _track_ids(path: str, column, pedestrian_file: bool) -> np.ndarray:
    codes, texts = _encoded(column)
    ids = []
    for code, text in enumerate(texts):
        match = re.fullmatch(r"\s*(P?)(\d+)(?:\.0*)?\s*", text or "")
        if match is None:
            line = int(np.flatnonzero(codes == code)[0]) + 2
            raise ValueError(
                f"{path}: line {line}: column 'track_id': expected an integer (or P<n> for a "
                f"pedestrian), got {text!r}"
            )
        offset = PEDESTRIAN_ID_OFFSET if (match[1] or pedestrian_file) else 0
        ids.append(offset + int(match[2]))
    return np.asarray(ids, np.int64)[codes]


def parse_file(path: str, *, pedestrian_file: bool = False, need_case: bool = False) -> Tracks:
    """Reads and sorts one track file. Raises ValueError naming the file and column."""
    header = read_header(path)
    required = PEDESTRIAN_FILE_COLUMNS if pedestrian_file else REQUIRED_COLUMNS
    check_columns(path, header, required + (("case_id",) if need_case else ()))
    present = [n for n in REQUIRED_COLUMNS + OPTIONAL_COLUMNS if n in header]
    table = read_columns(path, present)
    rows = len(table["frame_id"])
    floats = {n: table[n].to_numpy().astype(np.float64) for n in present if n not in STRING_COLUMNS}
    type_code, type_names = _encoded(table["agent_type"])
    tracks = Tracks(
        files=(path,),
        file=np.zeros(rows, np.int32),
        line=np.arange(rows, dtype=np.int64) + 2,
        case=as_int(path, "case_id", floats["case_id"]) if "case_id" in floats else None,
        track=_track_ids(path, table["track_id"], pedestrian_file),
        frame=as_int(path, "frame_id", floats["frame_id"]),
        type_names=tuple(str(t) for t in type_names),
        type_code=type_code.astype(np.int32),
        values={n: floats.get(n, np.full(rows, np.nan)) for n in VALUE_COLUMNS},
        present=frozenset(present),
    )
    return _sorted(tracks)


def _sorted(t: Tracks) -> Tracks:
    case = t.case if t.case is not None else np.zeros_like(t.track)
    rows = np.lexsort((t.frame, t.track, case))
    return t._replace(
        file=t.file[rows],
        line=t.line[rows],
        case=None if t.case is None else t.case[rows],
        track=t.track[rows],
        frame=t.frame[rows],
        type_code=t.type_code[rows],
        values={k: v[rows] for k, v in t.values.items()},
    )


def _concat(a: Tracks, b: Tracks) -> Tracks:
    """The rows of two case-less files (b's file and type indices shifted), re-sorted."""
    merged = Tracks(
        files=a.files + b.files,
        file=np.concatenate([a.file, b.file + len(a.files)]),
        line=np.concatenate([a.line, b.line]),
        case=None,
        track=np.concatenate([a.track, b.track]),
        frame=np.concatenate([a.frame, b.frame]),
        type_names=a.type_names + b.type_names,
        type_code=np.concatenate([a.type_code, b.type_code + len(a.type_names)]),
        values={k: np.concatenate([a.values[k], b.values[k]]) for k in a.values},
        present=a.present | b.present,
    )
    return _sorted(merged)


def stat_key(path: str) -> tuple[str, int, int]:
    """(absolute path, size, mtime_ns): identifies a file version for caches."""
    st = os.stat(path)
    return os.path.abspath(path), st.st_size, st.st_mtime_ns


def load_tracks(path: str, layout: str) -> Tracks:
    """The rows of a challenge case file (``layout="case"``) or of a recording with its
    pedestrian file (``layout="window"``; case ids ignored)."""
    try:
        key = stat_key(path)
    except OSError as e:
        raise ValueError(f"{path}: cannot read the track file ({e.strerror})") from None
    return _load_tracks_cached(*key, layout)


@functools.lru_cache(maxsize=2)
def _load_tracks_cached(path: str, size: int, mtime_ns: int, layout: str) -> Tracks:
    del size, mtime_ns  # cache key only
    if layout == "case":
        return parse_file(path, need_case=True)
    tracks = _sorted(parse_file(path)._replace(case=None))  # by (track, frame)
    pedestrians = pedestrian_file_of(path)
    if pedestrians and os.path.exists(pedestrians):
        tracks = _concat(tracks, parse_file(pedestrians, pedestrian_file=True))
    return tracks


def pedestrian_file_of(path: str) -> str:
    """The ``pedestrian_tracks_NNN.csv`` beside a ``vehicle_tracks_NNN.csv`` ("" if none)."""
    folder, name = os.path.split(path)
    if "vehicle_tracks_" not in name:
        return ""
    return os.path.join(folder, name.replace("vehicle_tracks_", "pedestrian_tracks_"))
