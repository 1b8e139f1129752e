"""TFRecord framing: an offset index, random reads, iteration, and a small writer (no TensorFlow).

A TFRecord file is a concatenation of records, each (integers little-endian)::

    uint64 length | uint32 masked_crc32c(length bytes) | data[length] | uint32 masked_crc32c(data)

with CRC-32C (Castagnoli) and ``masked = ((crc >> 15) | (crc << 17)) + 0xA282EAD8 mod 2**32``
(DATA_FORMATS.md section 2.1). Every read checks both CRCs; a bad file raises ``ValueError``
naming the file, the record number and the byte offset of the record.

Random access goes through an offset index (``build_index``: the byte offset of every record),
built by reading only the 12-byte headers and seeking over the data, so a file is never read
whole. ``cached_index`` keeps the index as a small ``.npy`` file keyed by the file's path, size
and modification time. Only uncompressed files are read (Waymo ships its data uncompressed).
"""

from __future__ import annotations

import hashlib
import os
import struct
import tempfile
from collections.abc import Iterable, Iterator

import crc32c as _crc32c
import numpy as np

_HEADER = struct.Struct("<QI")  # length, masked crc of the 8 length bytes
_FOOTER = struct.Struct("<I")  # masked crc of the data
_MASK_DELTA = 0xA282EAD8
_GZIP_MAGIC = b"\x1f\x8b"


def crc32c(data: bytes) -> int:
    """Plain (unmasked) CRC-32C of ``data``."""
    return _crc32c.crc32c(data)


def mask_crc(crc: int) -> int:
    """TFRecord's masked form of a CRC (rotate right by 15 bits, add a constant)."""
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def unmask_crc(masked: int) -> int:
    """Inverse of ``mask_crc``."""
    rot = (masked - _MASK_DELTA) & 0xFFFFFFFF
    return ((rot >> 17) | (rot << 15)) & 0xFFFFFFFF


def masked_crc32c(data: bytes) -> int:
    return mask_crc(crc32c(data))


def _error(path: str, record: int | None, offset: int, message: str) -> ValueError:
    where = f"record {record}" if record is not None else "record"
    return ValueError(f"{path}: TFRecord {where} at byte offset {offset}: {message}")


def _read_header(f, path: str, record: int | None, offset: int, size: int) -> int:
    """Reads and checks the 12-byte header at the current position; returns the data length."""
    header = f.read(_HEADER.size)
    if len(header) < _HEADER.size:
        raise _error(
            path,
            record,
            offset,
            f"truncated file: {len(header)} of {_HEADER.size} header bytes before the end of "
            f"the file ({size} bytes); the file was cut short, download it again",
        )
    length, length_crc = _HEADER.unpack(header)
    if masked_crc32c(header[:8]) != length_crc:
        hint = (
            " (the file is gzip-compressed: decompress it first)"
            if offset == 0 and header[:2] == _GZIP_MAGIC
            else "; the file is corrupt or not a TFRecord file"
        )
        raise _error(
            path,
            record,
            offset,
            f"length CRC mismatch (length field {length}, stored masked CRC {length_crc:#010x}, "
            f"computed {masked_crc32c(header[:8]):#010x}){hint}",
        )
    end = offset + _HEADER.size + length + _FOOTER.size
    if end > size:
        raise _error(
            path,
            record,
            offset,
            f"truncated file: the record needs bytes up to {end} but the file has {size}; "
            "the file was cut short, download it again",
        )
    return length


def build_index(path: str, *, stop_at_error: bool = False) -> np.ndarray:
    """Byte offsets ``int64 [R]`` of the R records of a file (headers read, data skipped).

    Checks every length CRC and that each record fits in the file; data CRCs are checked by
    the reads. A framing error raises ValueError naming the file, record and offset, unless
    ``stop_at_error``: then the bad record's offset ends the index, so that reading that record
    raises the error again (and only that record fails).
    """
    offsets = []
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        offset = 0
        while offset < size:
            try:
                length = _read_header(f, path, len(offsets), offset, size)
            except ValueError:
                if not stop_at_error:
                    raise
                offsets.append(offset)
                break
            offsets.append(offset)
            offset += _HEADER.size + length + _FOOTER.size
            f.seek(offset)
    return np.asarray(offsets, np.int64)


def _read_at(f, path: str, offset: int, record: int | None, size: int) -> bytes:
    f.seek(offset)
    length = _read_header(f, path, record, offset, size)
    data = f.read(length)
    (data_crc,) = _FOOTER.unpack(f.read(_FOOTER.size))
    if masked_crc32c(data) != data_crc:
        raise _error(
            path,
            record,
            offset,
            f"data CRC mismatch over {length} bytes (stored masked CRC {data_crc:#010x}, "
            f"computed {masked_crc32c(data):#010x}); the file is corrupt, download it again",
        )
    return data


def read_record(path: str, offset: int, record: int | None = None) -> bytes:
    """The data of the record starting at byte ``offset`` (``record``: its number, for errors)."""
    with open(path, "rb") as f:
        return _read_at(f, path, int(offset), record, os.fstat(f.fileno()).st_size)


def iter_records(path: str) -> Iterator[bytes]:
    """The data of every record of a file, in order, both CRCs checked."""
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        offset, record = 0, 0
        while offset < size:
            data = _read_at(f, path, offset, record, size)
            offset += _HEADER.size + len(data) + _FOOTER.size
            record += 1
            yield data


def encode_record(data: bytes) -> bytes:
    """One framed record."""
    length = struct.pack("<Q", len(data))
    return (
        length
        + struct.pack("<I", masked_crc32c(length))
        + data
        + struct.pack("<I", masked_crc32c(data))
    )


def write_records(path: str, records: Iterable[bytes]) -> None:
    """Writes a TFRecord file holding ``records`` in order."""
    with open(path, "wb") as f:
        for data in records:
            f.write(encode_record(data))


def cached_index(path: str, cache_dir: str) -> np.ndarray:
    """``build_index(path, stop_at_error=True)``, kept in ``cache_dir`` ("" = no cache).

    The cache file is named by a hash of the absolute path, size and modification time, so a
    changed file gets a new index; it is written atomically (concurrent builders do not clash).
    """
    if not cache_dir:
        return build_index(path, stop_at_error=True)
    st = os.stat(path)
    key = f"{os.path.abspath(path)}|{st.st_size}|{st.st_mtime_ns}"
    name = hashlib.sha256(key.encode()).hexdigest()[:24] + ".npy"
    cache_path = os.path.join(cache_dir, name)
    try:
        return np.load(cache_path)
    except (OSError, ValueError):
        pass  # absent (or unreadable): build it
    offsets = build_index(path, stop_at_error=True)
    os.makedirs(cache_dir, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=name, suffix=".tmp", dir=cache_dir)
    try:
        with os.fdopen(fd, "wb") as f:
            np.save(f, offsets)
        os.replace(tmp, cache_path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return offsets
