"""The preprocessing cache: padded scene graphs as ArrayRecord shards plus a manifest.

``preprocess`` builds a split once (shard k from source scenes ``[k * shard_size, (k + 1) *
shard_size)``, one deterministic unit of work each: ``build_shard``), here, in a process pool
(``run_shards``) or on Apache Beam (``beam_prepare``), and ``load_cache`` opens it:
``CachedSplit`` reads scenes on demand by index (``SceneReader``), nothing is loaded whole.
A record is one scene (``cache_format``); the manifest holds the cache key, the scene ids
and loader meta, skipped scenes, truncation totals, padding coverage and each shard's size
and SHA-256.
"""

from __future__ import annotations

import collections
import concurrent.futures
import concurrent.futures.process
import dataclasses
import functools
import hashlib
import json
import multiprocessing
import os
import shutil
import tempfile
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import tqdm

from hdgt_jax.data import cache_format
from hdgt_jax.data.graph_config import GraphConfig
from hdgt_jax.types import Batch, SceneGraph

if TYPE_CHECKING:
    from hdgt_jax.data.pipeline import SceneSource

# Bump when the cached arrays change meaning (graph building, layout), so old caches are not
# read as new ones. 8: lanes carry boundary types, speed limit and intersection flag; left /
# right lane edges stay inside the stretch the map states; topology completed both ways.
CACHE_FORMAT_VERSION = 8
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
            arrays = cache_format.decode(record, self.schema)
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
        return cache_format.arrays_to_graph({k: np.stack([r[k] for r in rows]) for k in rows[0]})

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


def preprocess(
    source: SceneSource,
    graph_cfg: GraphConfig,
    cache_dir: str,
    *,
    split: str,
    shard_size: int = 256,
    num_workers: int = 0,
    strict: bool = False,
    log: Callable[[str], None] = print,
    progress: bool = True,
    runner: str = "local",
    beam_args: Sequence[str] = (),
    retries: int = 2,
    verify: bool = True,
) -> CachedSplit:
    """Builds (once) and opens the padded graphs of a split.

    The graphs go to ``cache_dir/<split>-<cache_key>/shard_XXXXX.array_record`` (one record
    per scene, ``cache_format``) plus a manifest; a later call with the same source and graph
    config opens them instead of rebuilding. A damaged cache (a torn manifest, a missing,
    truncated or altered shard: see ``load_cache``) is reported and rebuilt. Shards are
    written to a temporary directory renamed into place at the end, so an interrupted run
    never leaves a half-written cache behind (and concurrent writers do not clash).

    Shard k holds source scenes ``[k * shard_size, (k + 1) * shard_size)``; building it is
    one deterministic unit of work, run in this process (``num_workers`` 0), in a pool of
    ``num_workers`` spawned processes (the source must then be picklable) or, with
    ``runner="beam"``, as an Apache Beam pipeline (``beam_prepare``; ``beam_args`` are its
    pipeline options). A unit that fails for another reason than its data (a lost worker,
    an I/O error) is retried ``retries`` times, then the build stops naming it.

    A scene whose loading or graph building raises ``ValueError`` (a bad file, an invalid
    scene) is reported, counted in the manifest and skipped, so one bad record does not end
    a long preprocessing run; ``strict`` makes it an error instead.

    Returns:
      The split (read on demand); its truncation totals and skipped scenes are printed with
      ``log``.
    """
    if runner not in ("local", "beam"):
        raise ValueError(f"preprocessing runner {runner!r}: expected 'local' or 'beam'")
    directory = cache_directory(source, graph_cfg, cache_dir, split)
    build = functools.partial(
        _build_cache,
        source,
        graph_cfg,
        directory,
        shard_size=shard_size,
        num_workers=num_workers,
        strict=strict,
        progress=progress,
        desc=f"preprocess {split}",
        log=log,
        runner=runner,
        beam_args=tuple(beam_args),
        retries=retries,
    )
    action = "reused"
    if not os.path.exists(directory):
        build()
        action = "built"
    try:
        cached = load_cache(directory, verify=verify)
    except DamagedCacheError as e:
        # Derived data: rebuild it from the source (the damaged copy is of no use).
        log(f"{e}; rebuilding the {split} cache")
        shutil.rmtree(directory)
        build()
        cached, action = load_cache(directory, verify=verify), "rebuilt"
    cut = {k: v for k, v in cached.truncation.items() if v}
    log(
        f"{split}: {action} cache {directory} ({len(cached)} scenes"
        + (f", {len(cached.failed)} skipped" if cached.failed else "")
        + "); padding truncated "
        + (", ".join(f"{k}={v}" for k, v in sorted(cut.items())) if cut else "nothing")
    )
    return cached


@dataclasses.dataclass(frozen=True)
class ShardTask:
    """One unit of preprocessing work: source scenes ``[start, stop)`` into shard ``index``."""

    index: int
    start: int
    stop: int

    @property
    def file(self) -> str:
        return f"shard_{self.index:05d}.array_record"


def plan_shards(num_scenes: int, shard_size: int) -> list[ShardTask]:
    if shard_size < 1:
        raise ValueError(f"data.shard_size must be >= 1, got {shard_size}")
    return [
        ShardTask(i, start, min(start + shard_size, num_scenes))
        for i, start in enumerate(range(0, num_scenes, shard_size))
    ]


def build_shard(
    source: SceneSource, graph_cfg: GraphConfig, directory: str, task: ShardTask, *, strict: bool
) -> dict[str, Any]:
    """Builds the graphs of ``task`` and writes its shard into ``directory``.

    The same task gives the same file, wherever and however often it runs (the file appears
    by an atomic rename, so a retried or duplicated attempt leaves one whole copy).

    Returns:
      The shard's part of the manifest (file, size, SHA-256, scene ids and meta, skipped
      scenes, truncation and padding coverage, array schema).
    """
    from array_record.python.array_record_module import ArrayRecordWriter

    path = os.path.join(directory, task.file)
    partial = f"{path}.partial-{os.getpid()}-{threading.get_ident()}"
    writer = ArrayRecordWriter(partial, _WRITER_OPTIONS)
    summary: dict[str, Any] = {
        "index": task.index,
        "file": task.file,
        "scene_ids": [],
        "scene_meta": [],
        "failed": [],
        "truncation": {},
        "coverage": {},
        "schema": None,
    }
    try:
        for index in range(task.start, task.stop):
            result = _build_one(source, graph_cfg, index)
            if isinstance(result, str):
                if strict:
                    raise ValueError(f"scene {index} of the split: {result}")
                summary["failed"].append({"index": index, "error": result})
                continue
            scene_id, graph, meta = result
            arrays = cache_format.graph_to_arrays(graph)
            del arrays["scene_index"]  # the position in the cached split, set when read
            if summary["schema"] is None:
                summary["schema"] = cache_format.schema_of(arrays)
            writer.write(cache_format.encode(arrays, summary["schema"]))
            summary["scene_ids"].append(str(scene_id))
            summary["scene_meta"].append(jsonable(meta))
            for name, count in graph.num_truncated.items():
                summary["truncation"][name] = summary["truncation"].get(name, 0) + int(count)
            _merge_coverage(summary["coverage"], _scene_coverage(arrays))
        writer.close()
        os.replace(partial, path)
    finally:
        if writer.is_open():
            writer.close()
        if os.path.exists(partial):
            os.remove(partial)
    summary["num_scenes"] = len(summary["scene_ids"])
    summary["bytes"] = os.path.getsize(path)
    summary["sha256"] = _file_sha256(path)
    return summary


def _scene_coverage(arrays: Mapping[str, np.ndarray]) -> dict[str, dict[str, int]]:
    out = {}
    for kind, key in (
        ("agents", "agent_mask"),
        ("targets", "agent_is_target"),
        ("lanes", "lane_mask"),
        ("signs", "sign_mask"),
    ):
        used = int(np.sum(arrays[key]))
        out[kind] = {"capacity": int(arrays[key].size), "total": used, "max": used}
    for key, mask in arrays.items():
        if key.startswith("edges/") and key.endswith("/mask"):
            used, per_node = int(mask.sum()), mask.sum(-1)
            out[key.split("/")[1]] = {
                "capacity": int(mask.size),
                "total": used,
                "max": used,
                "max_in": int(per_node.max(initial=0)),
                "cap_in": int(mask.shape[-1]),
            }
    return out


def _merge_coverage(into: dict[str, dict[str, int]], part: Mapping[str, Mapping[str, int]]):
    for kind, values in part.items():
        if kind not in into:
            into[kind] = dict(values)
            continue
        into[kind]["total"] += values["total"]
        for name in ("max", "max_in"):
            if name in values:
                into[kind][name] = max(into[kind][name], values[name])


def _build_cache(
    source: SceneSource,
    graph_cfg: GraphConfig,
    directory: str,
    *,
    shard_size: int,
    num_workers: int,
    strict: bool,
    progress: bool,
    desc: str,
    log: Callable[[str], None] = print,
    runner: str = "local",
    beam_args: tuple[str, ...] = (),
    retries: int = 2,
) -> None:
    tasks = plan_shards(len(source), shard_size)
    parent = os.path.dirname(os.path.abspath(directory))
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=os.path.basename(directory) + ".tmp-", dir=parent)
    try:
        if runner == "beam":
            from hdgt_jax.data import beam_prepare

            summaries = beam_prepare.run(
                source, graph_cfg, tmp, tasks, strict=strict, retries=retries, beam_args=beam_args
            )
        else:
            with tqdm.tqdm(total=len(source), desc=desc, disable=not progress, unit="scene") as bar:
                summaries = run_shards(
                    source,
                    graph_cfg,
                    tmp,
                    tasks,
                    num_workers=num_workers,
                    strict=strict,
                    retries=retries,
                    log=log,
                    done=lambda task: bar.update(task.stop - task.start),
                )
        write_manifest(tmp, summaries, source, graph_cfg, log=log)
        try:
            os.rename(tmp, directory)
        except OSError:
            # Another process finished the same cache first; its copy is identical.
            if not os.path.exists(os.path.join(directory, MANIFEST)):
                raise
    finally:
        if os.path.exists(tmp):
            shutil.rmtree(tmp)


def run_shards(
    source: SceneSource,
    graph_cfg: GraphConfig,
    directory: str,
    tasks: Sequence[ShardTask],
    *,
    num_workers: int,
    strict: bool,
    retries: int,
    log: Callable[[str], None] = print,
    done: Callable[[ShardTask], None] = lambda task: None,
) -> list[dict[str, Any]]:
    """Runs ``build_shard`` for every task, here (``num_workers`` 0) or in a process pool.

    A task that raises anything but ``ValueError`` (the data's own errors, which a retry
    would repeat) is retried up to ``retries`` times, each failure logged; then a
    RuntimeError names the shard, its scenes and the last error.
    """
    attempts: dict[int, int] = collections.Counter()

    def failed(task: ShardTask, error: BaseException) -> None:
        if isinstance(error, ValueError):
            raise error
        attempts[task.index] += 1
        what = f"shard {task.index} (scenes {task.start}-{task.stop - 1})"
        if attempts[task.index] > retries:
            raise RuntimeError(
                f"preprocessing {what} failed {attempts[task.index]} times; last error: "
                f"{type(error).__name__}: {_first_line(error)}"
            ) from error
        log(f"{what} failed ({type(error).__name__}: {_first_line(error)}); retrying")

    summaries = {}
    if num_workers <= 0:
        for task in tasks:
            while task.index not in summaries:
                try:
                    summaries[task.index] = build_shard(
                        source, graph_cfg, directory, task, strict=strict
                    )
                except Exception as e:  # noqa: BLE001 - decided by `failed`
                    failed(task, e)
            done(task)
        return [summaries[t.index] for t in tasks]
    # Spawned, not forked: the parent runs JAX's threads, which a fork would copy mid-flight.
    make_pool = functools.partial(
        concurrent.futures.ProcessPoolExecutor,
        num_workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init_worker,
        initargs=(source, graph_cfg, directory, strict),
    )
    pool = make_pool()
    futures: dict[concurrent.futures.Future, ShardTask] = {}

    def submit(task: ShardTask) -> None:
        nonlocal pool
        try:
            futures[pool.submit(_build_shard_in_worker, task)] = task
        except concurrent.futures.process.BrokenProcessPool:  # a worker died: a new pool
            pool.shutdown(wait=False, cancel_futures=True)
            pool = make_pool()
            futures[pool.submit(_build_shard_in_worker, task)] = task

    try:
        for task in tasks:
            submit(task)
        while futures:
            finished, _ = concurrent.futures.wait(
                futures, return_when=concurrent.futures.FIRST_COMPLETED
            )
            for future in finished:
                task = futures.pop(future)
                try:
                    summaries[task.index] = future.result()
                except Exception as e:  # noqa: BLE001 - decided by `failed`
                    failed(task, e)
                    submit(task)
                    continue
                done(task)
    finally:
        pool.shutdown(cancel_futures=True)
    return [summaries[t.index] for t in tasks]


_WORKER: dict[str, Any] = {}


def _init_worker(source: SceneSource, graph_cfg: GraphConfig, directory: str, strict: bool):
    _WORKER.update(source=source, graph_cfg=graph_cfg, directory=directory, strict=strict)


def _build_shard_in_worker(task: ShardTask) -> dict[str, Any]:
    w = _WORKER
    return build_shard(w["source"], w["graph_cfg"], w["directory"], task, strict=w["strict"])


BuildResult = tuple[str, SceneGraph, Mapping[str, Any]] | str


def _build_one(source: SceneSource, graph_cfg: GraphConfig, index: int) -> BuildResult:
    from hdgt_jax.data import graph as graph_lib

    try:
        scene = source[index]
        graph = graph_lib.build_graph(scene, graph_cfg, scene_index=index)
    except ValueError as e:  # loaders and validate() name the file, field and value
        return str(e)
    return str(scene.scene_id), graph, dict(scene.meta)


def write_manifest(
    directory: str,
    summaries: Sequence[Mapping[str, Any]],
    source: SceneSource,
    graph_cfg: GraphConfig,
    *,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Combines the shard summaries of ``build_shard`` (any order) into the manifest of
    ``directory``; ValueError when no scene was built or the shards disagree on the arrays."""
    summaries = sorted(summaries, key=lambda s: s["index"])
    failed = [f for s in summaries for f in s["failed"]]
    for f in failed[:10]:
        log(f"skipping scene {f['index']}: {f['error']}")
    if failed:
        log(f"skipped {len(failed)} of {len(source)} scenes (set data.strict to stop instead)")
    kept = [s for s in summaries if s["num_scenes"]]
    if not kept:
        raise ValueError(
            f"no scene of the split could be built ({len(failed)} failed); first error: "
            + (failed[0]["error"] if failed else "the split is empty")
        )
    schema = kept[0]["schema"]
    for s in kept[1:]:
        if s["schema"] != schema:
            raise ValueError(f"{s['file']}: its arrays differ from those of {kept[0]['file']}")
    truncation: dict[str, int] = {}
    coverage: dict[str, dict[str, int]] = {}
    for s in kept:
        for name, count in s["truncation"].items():
            truncation[name] = truncation.get(name, 0) + count
        _merge_coverage(coverage, s["coverage"])
    manifest = {
        "format": CACHE_FORMAT_VERSION,
        "key": cache_key(source, graph_cfg),
        "num_scenes": sum(s["num_scenes"] for s in kept),
        "shards": [{k: s[k] for k in ("file", "num_scenes", "bytes", "sha256")} for s in summaries],
        "schema": jsonable(schema),
        "scene_ids": [i for s in kept for i in s["scene_ids"]],
        "scene_meta": [m for s in kept for m in s["scene_meta"]],
        "failed": failed,
        "truncation": truncation,
        "coverage": coverage,
        "source": source.describe(),
        "graph": jsonable(dataclasses.asdict(graph_cfg)),
    }
    with open(os.path.join(directory, MANIFEST), "w") as f:
        json.dump(manifest, f, indent=1)
    return manifest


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


def jsonable(value: Any) -> Any:
    """Makes dataclass dicts JSON-stable (int keys -> str, tuples -> lists, numpy -> python)."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value
