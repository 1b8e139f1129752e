"""Flat arrays of a padded graph, and one scene of them as one compact, self-checking byte
string (an ArrayRecord record of the cache).

``graph_to_arrays`` / ``arrays_to_graph`` give the flat layout, ``{"agent_hist": ...,
"edges/lane2agent/src": ..., "num_truncated/agents": ...}`` (also the inputs of an exported
program). A record holds those arrays of one unbatched scene in the order of a *schema*: the
``(key, dtype, shape)`` of every array, stored once in the cache manifest rather than in
every record. Nothing is pickled; a record reads as::

  b"HGR1" | crc32 (uint32, of everything after it) | one segment per schema entry

Each segment is ``encoding (uint8) | stored dtype (uint8) | count (uint32) | payload``:

* ``ROWS``: the leading ``count`` rows along axis 0, then one fill row that every later row
  repeats (padding: zeros, or -1 for ``agent_id``). Integers are stored in the narrowest
  type that holds their range, booleans as bits.
* ``EDGES`` (on an edge set's ``mask`` key; its ``src`` and ``pose`` keys then have no
  segment): the mask as bits, then ``src`` and ``pose`` of the ``count`` real slots only, and
  the one ``src`` / ``pose`` value of every padded slot. Decoding pads them back.

Decoding gives back arrays equal to the encoded ones, bit for bit (``decode(encode(x)) ==
x``); a record whose checksum does not match raises ``RecordError``.
"""

from __future__ import annotations

import dataclasses
import struct
import zlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from hdgt_jax.batch import EdgeSet, SceneGraph

MAGIC = b"HGR1"
ROWS, EDGES = 0, 1
_SEGMENT = struct.Struct("<BBI")
# Stored dtypes, by code (the position). Booleans are stored as packed bits (code 0).
_DTYPES = tuple(
    np.dtype(d)
    for d in (
        "bool",
        "uint8",
        "int8",
        "uint16",
        "int16",
        "uint32",
        "int32",
        "int64",
        "float16",
        "float32",
        "float64",
    )
)
_CODE = {d: i for i, d in enumerate(_DTYPES)}
_NARROW = tuple(np.dtype(d) for d in ("uint8", "int8", "uint16", "int16", "uint32", "int32"))

Schema = Sequence[tuple[str, str, tuple[int, ...]]]


def graph_to_arrays(graph: SceneGraph) -> dict[str, np.ndarray]:
    """Flattens a (batched) graph into ``{"agent_hist": ..., "edges/lane2agent/src": ...}``."""
    out: dict[str, np.ndarray] = {}
    for field in dataclasses.fields(SceneGraph):
        value = getattr(graph, field.name)
        if field.name == "edges":
            for name, es in value.items():
                for part in ("src", "mask", "pose"):
                    out[f"edges/{name}/{part}"] = np.asarray(getattr(es, part))
        elif field.name == "num_truncated":
            for name, count in value.items():
                out[f"num_truncated/{name}"] = np.asarray(count)
        else:
            out[field.name] = np.asarray(value)
    return out


def arrays_to_graph(arrays: Mapping[str, np.ndarray]) -> SceneGraph:
    """Inverse of ``graph_to_arrays``."""
    plain: dict[str, Any] = {}
    edges: dict[str, dict[str, np.ndarray]] = {}
    truncated: dict[str, np.ndarray] = {}
    for key, value in arrays.items():
        parts = key.split("/")
        if parts[0] == "edges":
            edges.setdefault(parts[1], {})[parts[2]] = value
        elif parts[0] == "num_truncated":
            truncated[parts[1]] = value
        else:
            plain[key] = value
    return SceneGraph(
        **plain,
        edges={name: EdgeSet(**parts) for name, parts in edges.items()},
        num_truncated=truncated,
    )


class RecordError(ValueError):
    """A record that does not decode: wrong magic, checksum mismatch, or a short payload."""


def schema_of(arrays: Mapping[str, np.ndarray]) -> list[tuple[str, str, tuple[int, ...]]]:
    """The ``(key, dtype, shape)`` of every array, in a fixed (sorted) order."""
    return [(k, arrays[k].dtype.str, tuple(arrays[k].shape)) for k in sorted(arrays)]


def encode(arrays: Mapping[str, np.ndarray], schema: Schema) -> bytes:
    """One scene's arrays as a record; ValueError naming the key if they do not fit ``schema``
    (a ``schema_of`` order: an edge set's mask before its pose and src)."""
    if set(arrays) != {k for k, _, _ in schema}:
        extra = sorted(set(arrays) - {k for k, _, _ in schema})
        missing = sorted({k for k, _, _ in schema} - set(arrays))
        raise ValueError(f"arrays do not fit the cache schema: extra {extra}, missing {missing}")
    parts: list[bytes] = []
    skip: set[str] = set()
    for key, dtype, shape in schema:
        value = np.asarray(arrays[key])
        if value.dtype.str != dtype or value.shape != tuple(shape):
            raise ValueError(
                f"cache record: {key} is {value.dtype.str}{list(value.shape)}, the schema "
                f"says {dtype}{list(shape)}"
            )
        if key in skip:
            continue
        edge = _edge_parts(key, arrays)
        if edge is not None:
            parts.append(edge)
            skip.update(_siblings(key))
        else:
            parts.append(_encode_rows(value))
    body = b"".join(parts)
    return MAGIC + struct.pack("<I", zlib.crc32(body)) + body


def decode(record: bytes, schema: Schema) -> dict[str, np.ndarray]:
    """The arrays of a record written by ``encode`` with the same schema."""
    if record[:4] != MAGIC:
        raise RecordError(f"not a scene record (starts with {bytes(record[:4])!r})")
    body = memoryview(record)[8:]
    if struct.unpack("<I", record[4:8])[0] != zlib.crc32(body):
        raise RecordError("checksum mismatch: the record is damaged")
    shapes = {k: (np.dtype(d), tuple(s)) for k, d, s in schema}
    out: dict[str, np.ndarray] = {}
    pos = 0
    try:
        for key, _, _ in schema:
            if key in out:
                continue
            encoding, code, count = _SEGMENT.unpack_from(body, pos)
            pos += _SEGMENT.size
            if encoding == EDGES:
                pos = _decode_edges(body, pos, key, _DTYPES[code], count, shapes, out)
            else:
                dtype, shape = shapes[key]
                out[key], pos = _decode_rows(body, pos, dtype, shape, _DTYPES[code], count)
    except (struct.error, ValueError, IndexError) as e:
        raise RecordError(f"record payload ends early or does not fit the schema: {e}") from None
    if pos != len(body):
        raise RecordError(f"{len(body) - pos} bytes left after the last array")
    return out


# ----------------------------------------------------------------------------------------
# Dense arrays: leading rows + one fill row
# ----------------------------------------------------------------------------------------


def _encode_rows(value: np.ndarray) -> bytes:
    rows = value.reshape((1, -1)) if value.ndim == 0 else value.reshape(len(value), -1)
    count = len(rows)
    if count:
        fill = rows[-1]
        same = np.all(rows == fill, axis=1)
        # The trailing run of rows equal to the last one is stored once.
        while count > 0 and same[count - 1]:
            count -= 1
        kept = np.concatenate([rows[:count], fill[None]])
    else:
        kept = rows
    stored = _storage_dtype(kept)
    return _SEGMENT.pack(ROWS, _CODE[stored], count) + _to_bytes(kept, stored)


def _decode_rows(body, pos, dtype, shape, stored, count):
    total_rows = 1 if not shape else shape[0]
    row = int(np.prod(shape[1:], dtype=np.int64)) if shape else 1
    num = (min(count, total_rows) + 1) * row if total_rows else 0
    kept, pos = _from_bytes(body, pos, stored, num)
    if not total_rows:
        return np.zeros(shape, dtype), pos
    kept = kept.astype(dtype, copy=False).reshape(-1, row)
    rows = np.empty((total_rows, row), dtype)
    rows[:count] = kept[:count]
    rows[count:] = kept[count]
    return rows.reshape(shape), pos


# ----------------------------------------------------------------------------------------
# Edge sets: real slots only
# ----------------------------------------------------------------------------------------


def _siblings(mask_key: str) -> tuple[str, str]:
    stem = mask_key[: -len("mask")]
    return stem + "src", stem + "pose"


def _edge_parts(key: str, arrays: Mapping[str, np.ndarray]) -> bytes | None:
    """The EDGES segment of an edge set (on its mask key), or None when the set's padded
    slots are not all alike (it is then stored densely, losing nothing)."""
    if not (key.startswith("edges/") and key.endswith("/mask")):
        return None
    src_key, pose_key = _siblings(key)
    if src_key not in arrays or pose_key not in arrays:
        return None
    mask = np.asarray(arrays[key])
    src, pose = np.asarray(arrays[src_key]), np.asarray(arrays[pose_key])
    if mask.dtype != np.bool_ or src.shape != mask.shape or pose.shape[:-1] != mask.shape:
        return None
    pad_src, pad_pose = src[~mask], pose[~mask]
    src_fill = pad_src[0] if len(pad_src) else np.zeros((), src.dtype)
    pose_fill = pad_pose[0] if len(pad_pose) else np.zeros(pose.shape[-1], pose.dtype)
    if not (np.all(pad_src == src_fill) and np.all(pad_pose == pose_fill)):
        return None
    real_src, real_pose = src[mask], pose[mask]
    stored = _storage_dtype(np.append(real_src, src_fill))
    return b"".join(
        (
            _SEGMENT.pack(EDGES, _CODE[stored], int(mask.sum())),
            np.packbits(mask.reshape(-1)).tobytes(),
            _to_bytes(np.append(real_src, src_fill), stored),
            np.concatenate([real_pose.reshape(-1), pose_fill.reshape(-1)]).tobytes(),
        )
    )


def _decode_edges(body, pos, key, stored, count, shapes, out) -> int:
    src_key, pose_key = _siblings(key)
    mask_shape = shapes[key][1]
    (src_dtype, _), (pose_dtype, pose_shape) = shapes[src_key], shapes[pose_key]
    num = int(np.prod(mask_shape, dtype=np.int64))
    bits = np.frombuffer(body, np.uint8, (num + 7) // 8, pos)
    pos += len(bits)
    mask = np.unpackbits(bits, count=num).astype(bool).reshape(mask_shape)
    if int(mask.sum()) != count:
        raise RecordError(f"{key}: {int(mask.sum())} real slots, the record says {count}")
    src_values, pos = _from_bytes(body, pos, stored, count + 1)
    width = pose_shape[-1]
    pose_values = np.frombuffer(body, pose_dtype, (count + 1) * width, pos).reshape(-1, width)
    pos += pose_values.nbytes
    src = np.full(mask_shape, src_values[-1], src_dtype)
    src[mask] = src_values[:-1]
    pose = np.empty(pose_shape, pose_dtype)
    pose[...] = pose_values[-1]
    pose[mask] = pose_values[:-1]
    out[key], out[src_key], out[pose_key] = mask, src, pose
    return pos


# ----------------------------------------------------------------------------------------
# Stored dtypes
# ----------------------------------------------------------------------------------------


def _storage_dtype(values: np.ndarray) -> np.dtype:
    """Booleans as bits; integers in the narrowest type holding their range."""
    if values.dtype == np.bool_ or not np.issubdtype(values.dtype, np.integer) or not values.size:
        return values.dtype
    low, high = int(values.min()), int(values.max())
    for dtype in _NARROW:
        info = np.iinfo(dtype)
        if info.min <= low and high <= info.max and dtype.itemsize <= values.dtype.itemsize:
            return dtype
    return values.dtype


def _to_bytes(values: np.ndarray, stored: np.dtype) -> bytes:
    if stored == np.bool_:
        return np.packbits(values.reshape(-1)).tobytes()
    return values.astype(stored.newbyteorder("<"), copy=False).tobytes()


def _from_bytes(body, pos: int, stored: np.dtype, num: int) -> tuple[np.ndarray, int]:
    if stored == np.bool_:
        bits = np.frombuffer(body, np.uint8, (num + 7) // 8, pos)
        return np.unpackbits(bits, count=num).astype(bool), pos + len(bits)
    values = np.frombuffer(body, stored.newbyteorder("<"), num, pos)
    return values, pos + values.nbytes
