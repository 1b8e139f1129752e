"""The preprocessing cache on disk: padded scene graphs as ArrayRecord shards plus a manifest,
and reading it back. ``load_cache`` opens a built split: ``CachedSplit`` reads scenes on demand
by index (``SceneReader``), nothing is loaded whole. A record is one scene (``records``); the
manifest holds the cache key, the scene ids and loader meta, skipped scenes, truncation
totals, padding coverage and each shard's size and SHA-256. Building: ``build.preprocess``."""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import json
import os
import threading
from collections.abc import Iterator, Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from hdgt_jax.batch import Batch
from hdgt_jax.data.cache import records
from hdgt_jax.data.datasets.base import jsonable
from hdgt_jax.data.graph_config import GraphConfig

if TYPE_CHECKING:
    from hdgt_jax.data.datasets.base import SceneSource


# Bump when the cached arrays change meaning (graph building, layout), so old caches are not
# read as new ones. 8: lanes carry boundary types, speed limit and intersection flag; left /
# right lane edges stay inside the stretch the map states; topology completed both ways.
# 9: agent_id is int64 (track ids beyond int32 stay exact). 10: the manifest counts the
# scenes whose map seems not to be theirs (``map_problems``); caches built before did not check.
# 11: lane and sign nodes are built in a frame of the map's own and then translated into the
# scene's (``graph._map_nodes``: once per shared map). Floats differ in the last bits, and
# on the exported INTERACTION-format sets about 2e-4 of the lane_left / lane_right slots
# differ: overlap tests of a piece end that projects onto a neighbour piece's boundary,
# which any frame rounds its own way (moving a frame's origin by 1.4 km changes one of
# 1,300 such pairs of a map).
CACHE_FORMAT_VERSION = 11
MANIFEST = "manifest.json"


class DamagedCacheError(ValueError):
    """A cache directory whose manifest or shards cannot be read as written."""


@dataclasses.dataclass(frozen=True)
class SceneReader:
    """Random access to the scenes of a cache directory, one ArrayRecord read per scene.

    Holds paths and counts only (cheap to pickle into loader processes); every thread opens
    its own readers on first use and keeps at most ``_OPEN_PER_THREAD`` of them open.
    """

    directory: str
    files: tuple[str, ...]
    counts: tuple[int, ...]
    schema: tuple[tuple[str, str, tuple[int, ...]], ...]

    def __post_init__(self):
        object.__setattr__(self, "_ends", np.cumsum(self.counts))
        object.__setattr__(self, "_local", threading.local())

    def __getstate__(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def __setstate__(self, state: dict[str, Any]) -> None:
        for name, value in state.items():
            object.__setattr__(self, name, value)
        self.__post_init__()

    def __len__(self) -> int:
        return int(self._ends[-1]) if len(self._ends) else 0

    def read(self, index: int) -> dict[str, np.ndarray]:
        """The flat arrays of scene ``index`` (its ``scene_index`` is ``index``)."""
        if not 0 <= index < len(self):
            raise IndexError(f"scene {index} outside the {len(self)} scenes of {self.directory}")
        shard = int(np.searchsorted(self._ends, index, side="right"))
        local = index - (int(self._ends[shard - 1]) if shard else 0)
        path = os.path.join(self.directory, self.files[shard])
        try:
            (record,) = self._reader(shard, path).read([local])
            arrays = records.decode(record, self.schema)
        except DamagedCacheError:
            raise
        except Exception as e:  # noqa: BLE001 - riegeli raises RuntimeError, decode ValueError
            raise DamagedCacheError(
                f"cache shard {path}: record {local} cannot be read ({_first_line(e)})"
            ) from None
        arrays["scene_index"] = np.int32(index)
        return arrays

    def batch(self, indices: np.ndarray) -> Batch:
        """Reads scenes into a numpy ``Batch``; index -1 gives a padding scene.

        A padding scene is a copy of scene 0 with no prediction targets and no future labels
        (``scene_index`` -1): it runs through the model like any scene but adds nothing to a
        loss or a metric, which keeps every batch the same shape.
        """
        indices = [int(i) for i in np.asarray(indices).reshape(-1)]
        if not indices:
            raise ValueError("a batch needs at least one scene index")
        read = {i: self.read(max(i, 0)) for i in dict.fromkeys(indices)}
        rows = []
        for i in indices:
            arrays = read[i]
            if i < 0:
                arrays = {
                    **arrays,
                    "agent_is_target": np.zeros_like(arrays["agent_is_target"]),
                    "agent_future_mask": np.zeros_like(arrays["agent_future_mask"]),
                    "scene_index": np.int32(-1),
                }
            rows.append(arrays)
        return records.arrays_to_graph({k: np.stack([r[k] for r in rows]) for k in rows[0]})

    def _reader(self, shard: int, path: str) -> Any:
        from array_record.python.array_record_module import ArrayRecordReader

        readers = self._local.__dict__.setdefault("readers", collections.OrderedDict())
        if shard in readers:
            readers.move_to_end(shard)
            return readers[shard]
        try:
            reader = ArrayRecordReader(path, _READER_OPTIONS)
        except Exception as e:  # noqa: BLE001 - riegeli raises RuntimeError
            raise DamagedCacheError(
                f"cache shard {path} cannot be opened ({_first_line(e)})"
            ) from None
        if reader.num_records() != self.counts[shard]:
            raise DamagedCacheError(
                f"cache shard {path} holds {reader.num_records()} scenes, the manifest says "
                f"{self.counts[shard]}"
            )
        readers[shard] = reader
        while len(readers) > _OPEN_PER_THREAD:
            readers.popitem(last=False)[1].close()
        return reader


_OPEN_PER_THREAD = 32
# One record per chunk: a random read decompresses one scene, not a group of them.
_WRITER_OPTIONS = "group_size:1"
_READER_OPTIONS = "readahead_buffer_size:0"


@dataclasses.dataclass(frozen=True)
class CachedSplit:
    """A preprocessed split on disk: scenes are read on demand, never all at once.

    Attributes:
      reader: random access to the scenes (``SceneReader``).
      scene_ids: the N dataset scene ids, in split order.
      truncation: total of ``SceneGraph.num_truncated`` per kind over the split.
      directory: where the shards live.
      scene_meta: the loader's ``Scene.meta`` of each scene (submissions, reports).
      failed: scenes of the source that could not be read or built and were skipped:
        ``{"index", "error"}`` each.
      map_problems: scenes kept although their map seems not to be theirs
        (``hdgt_jax.scene.map_problem``): ``{"index", "problem"}`` each.
      coverage: per node / edge kind, how much of the padding the split uses: ``capacity``
        (slots per scene), ``total`` (real slots over the split), ``max`` (most in one
        scene); edge kinds also ``max_in`` (most in-edges of one node) and ``cap_in``.
    """

    reader: SceneReader
    scene_ids: tuple[str, ...]
    truncation: Mapping[str, int]
    directory: str
    scene_meta: tuple[Mapping[str, Any], ...] = ()
    failed: tuple[Mapping[str, Any], ...] = ()
    map_problems: tuple[Mapping[str, Any], ...] = ()
    coverage: Mapping[str, Mapping[str, int]] = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.scene_ids)

    def scene(self, index: int) -> dict[str, np.ndarray]:
        """The flat arrays of one scene (``graph_to_arrays`` layout, no batch axis)."""
        return self.reader.read(int(index))

    def batch(self, indices: np.ndarray) -> Batch:
        """Reads scenes into a numpy ``Batch``; index -1 gives a padding scene (see
        ``SceneReader.batch``)."""
        return self.reader.batch(indices)

    @property
    def arrays(self) -> Mapping[str, np.ndarray]:
        """Columns ``{key: [N, ...]}``, each read from every scene when asked for (a pass over
        the whole split per key: for small splits and checks, not for training)."""
        return _Columns(self)


class _Columns(Mapping):
    def __init__(self, split: CachedSplit):
        self._split = split
        self._keys = [k for k, _, _ in split.reader.schema] + ["scene_index"]

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self._keys:
            raise KeyError(key)
        return np.stack([self._split.scene(i)[key] for i in range(len(self._split))])

    def __iter__(self) -> Iterator[str]:
        return iter(self._keys)

    def __len__(self) -> int:
        return len(self._keys)


def cache_key(source: SceneSource, graph_cfg: GraphConfig) -> str:
    """A hash of everything that decides the cached graphs (source and graph config)."""
    graph = dataclasses.asdict(graph_cfg)
    if not graph.get("max_targets"):
        graph.pop("max_targets", None)  # the keys of caches from before the field
    spec = {"format": CACHE_FORMAT_VERSION, "source": source.describe(), "graph": jsonable(graph)}
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]


def cache_directory(source: SceneSource, graph_cfg: GraphConfig, cache_dir: str, split: str):
    """Where ``preprocess`` keeps a split: ``cache_dir/<split>-<cache_key>``."""
    return os.path.join(cache_dir, f"{split}-{cache_key(source, graph_cfg)}")


def load_cache(directory: str, *, verify: bool = True) -> CachedSplit:
    """Opens a cache directory written by ``preprocess``; reads no scene.

    Raises DamagedCacheError naming the file when the manifest does not parse or a shard is
    missing or of another size than written; with ``verify`` (the default) also when its
    SHA-256 differs from the manifest's (one streaming pass over the shards). Without it a
    damaged record is still caught when read (every record carries a checksum).
    """
    path = os.path.join(directory, MANIFEST)
    try:
        with open(path) as f:
            manifest = json.load(f)
    except (OSError, ValueError) as e:
        raise DamagedCacheError(f"cache manifest {path} cannot be read: {e}") from None
    if manifest.get("format") != CACHE_FORMAT_VERSION:
        raise ValueError(
            f"{directory}: cache format {manifest.get('format')} != "
            f"{CACHE_FORMAT_VERSION}; delete the directory to rebuild it"
        )
    for shard in manifest["shards"]:
        file = os.path.join(directory, shard["file"])
        try:
            size = os.path.getsize(file)
            digest = _file_sha256(file) if verify else shard["sha256"]
        except OSError as e:
            raise DamagedCacheError(f"cache shard {file} cannot be read: {e}") from None
        if size != shard["bytes"]:
            raise DamagedCacheError(
                f"cache shard {file} is damaged (truncated or altered): {size} bytes, the "
                f"manifest says {shard['bytes']}"
            )
        if digest != shard["sha256"]:
            raise DamagedCacheError(
                f"cache shard {file} is damaged (truncated or altered): its SHA-256 differs "
                "from the one in the manifest"
            )
    kept = [s for s in manifest["shards"] if s["num_scenes"]]
    reader = SceneReader(
        directory=directory,
        files=tuple(s["file"] for s in kept),
        counts=tuple(s["num_scenes"] for s in kept),
        schema=tuple((k, d, tuple(s)) for k, d, s in manifest["schema"]),
    )
    return CachedSplit(
        reader=reader,
        scene_ids=tuple(manifest["scene_ids"]),
        truncation=manifest["truncation"],
        directory=directory,
        scene_meta=tuple(manifest["scene_meta"]),
        failed=tuple(manifest["failed"]),
        map_problems=tuple(manifest.get("map_problems", ())),
        coverage=manifest["coverage"],
    )


def _file_sha256(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0][:500] if text else type(error).__name__
