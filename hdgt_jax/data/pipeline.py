"""From scenes to device batches: dataset dispatch, the preprocessing cache, batch iterators.

* ``load_scenes`` picks the scene source of a dataset (synthetic today; the file-based loaders
  are listed in ``DATASET_MODULES``) and checks its data directory.
* ``preprocess`` turns every scene of a split into a padded ``SceneGraph`` once and caches the
  result on disk as ``.npz`` shards keyed by a hash of everything that decides the graphs.
* ``train_batches`` / ``eval_batches`` cut a cached split into fixed-size batches. The order is
  a pure function of ``(seed, epoch)``, so the position of a training run is its step alone.
  ``Prefetcher`` runs any of them in a background thread.
* ``make_mesh`` / ``shard_batch`` / ``replicate`` place batches and state on a 1-D data mesh.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import hashlib
import importlib
import json
import math
import multiprocessing
import os
import queue
import shutil
import tempfile
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any, Protocol

import jax
import numpy as np
import tqdm
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from hdgt_jax.data.graph_config import GraphConfig
from hdgt_jax.types import Batch, EdgeSet, Scene, SceneGraph, collate

# Bump when the cached arrays change meaning (graph building, layout), so old caches are not
# read as new ones.
CACHE_FORMAT_VERSION = 6
MANIFEST = "manifest.json"


# ----------------------------------------------------------------------------------------
# Scene sources and dataset dispatch
# ----------------------------------------------------------------------------------------


class SceneSource(Protocol):
    """The scenes of one split, by index; ``describe`` identifies them for the cache key."""

    dt: float
    num_history: int
    num_future: int

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Scene: ...

    def describe(self) -> dict[str, Any]: ...


@dataclasses.dataclass(frozen=True)
class SyntheticSource:
    """Procedurally generated scenes (``hdgt_jax.data.synthetic``); scene i is a pure function
    of (split, seed, i), so nothing is stored and every split is reproducible.

    ``overrides`` replaces fields of the preset's ``SyntheticConfig`` (e.g. ``max_agents``).
    """

    split: str
    num_scenes: int
    seed: int
    preset: str
    overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if self.num_scenes < 1:
            raise ValueError(f"data.num_{self.split}_scenes must be >= 1, got {self.num_scenes}")
        self.synthetic_config()  # fail early on an unknown preset

    def synthetic_config(self):
        from hdgt_jax.data import synthetic

        presets = {"interaction": synthetic.INTERACTION_LIKE, "waymo": synthetic.WAYMO_LIKE}
        if self.preset not in presets:
            raise ValueError(
                f"data.preset: unknown synthetic preset {self.preset!r}; known: {sorted(presets)}"
            )
        known = {f.name for f in dataclasses.fields(synthetic.SyntheticConfig)}
        unknown = sorted(set(self.overrides) - known)
        if unknown:
            raise ValueError(
                f"data.synthetic.{unknown[0]}: not a SyntheticConfig field; known: {sorted(known)}"
            )
        return dataclasses.replace(presets[self.preset], **self.overrides)

    @property
    def dt(self) -> float:
        return float(self.synthetic_config().dt)

    @property
    def num_history(self) -> int:
        return int(self.synthetic_config().num_history)

    @property
    def num_future(self) -> int:
        return int(self.synthetic_config().num_future)

    def __len__(self) -> int:
        return self.num_scenes

    def __getitem__(self, index: int) -> Scene:
        from hdgt_jax.data import synthetic

        if not 0 <= index < self.num_scenes:
            raise IndexError(f"scene {index} outside the {self.num_scenes} {self.split} scenes")
        return synthetic.make_scene(
            index, split=self.split, seed=self.seed, cfg=self.synthetic_config()
        )

    def describe(self) -> dict[str, Any]:
        return {
            "dataset": "synthetic",
            "split": self.split,
            "num_scenes": self.num_scenes,
            "seed": self.seed,
            "generator": _jsonable(dataclasses.asdict(self.synthetic_config())),
        }


# Loader modules of the file-based datasets. Each has ``open_split(data_dir, split, num_scenes,
# *, cache_dir)`` -> SceneSource and ``scenes_from_path(path, ...)``; imported on first use, so
# that a synthetic run never loads lanelet2, pyarrow or protobuf.
DATASET_MODULES: dict[str, str] = {
    "interaction": "hdgt_jax.data.interaction",
    "waymo": "hdgt_jax.data.waymo",
    "argoverse2": "hdgt_jax.data.argoverse2",
}


def dataset_module(dataset: str) -> Any:
    """The loader module of a file-based dataset."""
    if dataset not in DATASET_MODULES:
        known = ["synthetic", *sorted(DATASET_MODULES)]
        raise ValueError(f"data.dataset: no loader for dataset {dataset!r}; known: {known}")
    return importlib.import_module(DATASET_MODULES[dataset])


def load_scenes(
    dataset: str,
    split: str,
    *,
    data_dir: str = "",
    num_scenes: int = 0,
    preset: str = "",
    seed: int = 0,
    synthetic_overrides: Mapping[str, Any] | None = None,
    cache_dir: str = "",
) -> SceneSource:
    """Returns the scene source of ``split`` of ``dataset``.

    Args:
      dataset: "synthetic" or a name in ``DATASET_MODULES``.
      split: "train", "val" or "test".
      data_dir: root of the dataset files (file-based datasets only); it must exist and hold
        at least one entry.
      num_scenes: how many scenes (synthetic: required; file-based: <= 0 for all).
      preset: synthetic generator preset ("interaction" or "waymo").
      seed: synthetic generator seed.
      synthetic_overrides: ``SyntheticConfig`` fields replacing the preset's values.
      cache_dir: where file-based loaders keep their indexes (next to the graph cache).
    """
    if dataset == "synthetic":
        return SyntheticSource(
            split=split,
            num_scenes=num_scenes,
            seed=seed,
            preset=preset,
            overrides=dict(synthetic_overrides or {}),
        )
    check_data_dir(data_dir, dataset)
    return dataset_module(dataset).open_split(data_dir, split, num_scenes, cache_dir=cache_dir)


def check_data_dir(data_dir: str, dataset: str) -> None:
    """Raises a ValueError naming the path when a dataset's directory is missing or empty."""
    if not data_dir:
        raise ValueError(
            f"data.data_dir is not set: dataset {dataset!r} is read from files; pass "
            f"--config.data.data_dir=/path/to/{dataset}"
        )
    if not os.path.isdir(data_dir):
        raise ValueError(f"data.data_dir {data_dir!r} (dataset {dataset!r}) does not exist")
    if not os.listdir(data_dir):
        raise ValueError(f"data.data_dir {data_dir!r} (dataset {dataset!r}) is empty")


# ----------------------------------------------------------------------------------------
# Graph <-> flat arrays
# ----------------------------------------------------------------------------------------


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


# ----------------------------------------------------------------------------------------
# The preprocessing cache
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CachedSplit:
    """A preprocessed split held in memory as stacked arrays (leading axis: scene).

    Attributes:
      arrays: flat ``graph_to_arrays`` layout, every array ``[N, ...]``.
      scene_ids: the N dataset scene ids, in split order.
      truncation: total of ``SceneGraph.num_truncated`` per kind over the split.
      directory: where the shards live.
      scene_meta: the loader's ``Scene.meta`` of each scene (submissions, reports).
      failed: scenes of the source that could not be read or built and were skipped:
        ``{"index", "error"}`` each.
    """

    arrays: Mapping[str, np.ndarray]
    scene_ids: tuple[str, ...]
    truncation: Mapping[str, int]
    directory: str
    scene_meta: tuple[Mapping[str, Any], ...] = ()
    failed: tuple[Mapping[str, Any], ...] = ()

    def __len__(self) -> int:
        return len(self.scene_ids)

    def batch(self, indices: np.ndarray) -> Batch:
        """Gathers scenes into a numpy ``Batch``; index -1 gives a padding scene.

        A padding scene is a copy of scene 0 with no prediction targets and no future labels
        (``scene_index`` -1): it runs through the model like any scene but adds nothing to a
        loss or a metric, which keeps every batch the same shape.
        """
        indices = np.asarray(indices)
        pad = indices < 0
        arrays = {k: v[np.where(pad, 0, indices)] for k, v in self.arrays.items()}
        if pad.any():
            for key in ("agent_is_target", "agent_future_mask"):
                arrays[key] = np.where(_expand(pad, arrays[key]), False, arrays[key])
            arrays["scene_index"] = np.where(pad, -1, arrays["scene_index"]).astype(np.int32)
        return arrays_to_graph(arrays)


def _expand(mask: np.ndarray, like: np.ndarray) -> np.ndarray:
    return mask.reshape(mask.shape + (1,) * (like.ndim - mask.ndim))


def cache_key(source: SceneSource, graph_cfg: GraphConfig) -> str:
    """A hash of everything that decides the cached graphs (source and graph config)."""
    spec = {
        "format": CACHE_FORMAT_VERSION,
        "source": source.describe(),
        "graph": _jsonable(dataclasses.asdict(graph_cfg)),
    }
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]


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
) -> CachedSplit:
    """Builds (once) and loads the padded graphs of a split.

    The graphs go to ``cache_dir/<split>-<cache_key>/shard_XXXXX.npz`` plus a manifest; a later
    call with the same source and graph config loads them instead of rebuilding. A damaged
    cache (a torn manifest, a truncated or altered shard: see ``load_cache``) is reported and
    rebuilt. Shards are
    written to a temporary directory and renamed into place at the end, so an interrupted
    run never leaves a half-written cache behind (and concurrent writers do not clash).
    With ``num_workers`` > 0 the graphs are built in that many spawned processes (the source
    must then be picklable).

    A scene whose loading or graph building raises ``ValueError`` (a bad file, an invalid
    scene) is reported, counted in the manifest and skipped, so one bad record does not end
    a long preprocessing run; ``strict`` makes it an error instead.

    Returns:
      The split in memory; its truncation totals and skipped scenes are printed with ``log``.
    """
    key = cache_key(source, graph_cfg)
    directory = os.path.join(cache_dir, f"{split}-{key}")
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
    )
    action = "reused"
    if not os.path.exists(directory):
        build()
        action = "built"
    try:
        cached = load_cache(directory)
    except DamagedCacheError as e:
        # Derived data: rebuild it from the source (the damaged copy is of no use).
        log(f"{e}; rebuilding the {split} cache")
        shutil.rmtree(directory)
        build()
        cached, action = load_cache(directory), "rebuilt"
    cut = {k: v for k, v in cached.truncation.items() if v}
    log(
        f"{split}: {action} cache {directory} ({len(cached)} scenes"
        + (f", {len(cached.failed)} skipped" if cached.failed else "")
        + "); padding truncated "
        + (", ".join(f"{k}={v}" for k, v in sorted(cut.items())) if cut else "nothing")
    )
    return cached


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
) -> None:
    if shard_size < 1:
        raise ValueError(f"data.shard_size must be >= 1, got {shard_size}")
    parent = os.path.dirname(os.path.abspath(directory))
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=os.path.basename(directory) + ".tmp-", dir=parent)
    try:
        shards, scene_ids, metas, failed, pending = [], [], [], [], []
        truncation: dict[str, int] = {}

        def flush():
            name = f"shard_{len(shards):05d}.npz"
            np.savez(os.path.join(tmp, name), **graph_to_arrays(collate(pending)))
            shards.append(
                {
                    "file": name,
                    "num_scenes": len(pending),
                    "sha256": _file_sha256(os.path.join(tmp, name)),
                }
            )
            pending.clear()

        built = _scene_graphs(source, graph_cfg, num_workers)
        bar = tqdm.tqdm(built, total=len(source), desc=desc, disable=not progress, unit="scene")
        for index, result in enumerate(bar):
            if isinstance(result, str):
                if strict:
                    raise ValueError(f"scene {index} of the split: {result}")
                if len(failed) < 10:
                    log(f"skipping scene {index}: {result}")
                failed.append({"index": index, "error": result})
                bar.set_postfix(skipped=len(failed))
                continue
            scene_id, graph, meta = result
            # Positions in the cached split (not the source): skipped scenes leave no gap.
            pending.append(graph.replace(scene_index=np.int32(len(scene_ids))))
            scene_ids.append(scene_id)
            metas.append(_jsonable(meta))
            for name, count in graph.num_truncated.items():
                truncation[name] = truncation.get(name, 0) + int(count)
            if len(pending) == shard_size:
                flush()
        if pending:
            flush()
        if failed:
            log(f"skipped {len(failed)} of {len(source)} scenes (set data.strict to stop instead)")
        if not scene_ids:
            raise ValueError(
                f"no scene of the split could be built ({len(failed)} failed); first error: "
                + (failed[0]["error"] if failed else "the split is empty")
            )
        manifest = {
            "format": CACHE_FORMAT_VERSION,
            "num_scenes": len(scene_ids),
            "shards": shards,
            "scene_ids": scene_ids,
            "scene_meta": metas,
            "failed": failed,
            "truncation": truncation,
            "source": source.describe(),
            "graph": _jsonable(dataclasses.asdict(graph_cfg)),
        }
        with open(os.path.join(tmp, MANIFEST), "w") as f:
            json.dump(manifest, f, indent=1)
        try:
            os.rename(tmp, directory)
        except OSError:
            # Another process finished the same cache first; its copy is identical.
            if not os.path.exists(os.path.join(directory, MANIFEST)):
                raise
    finally:
        if os.path.exists(tmp):
            shutil.rmtree(tmp)


BuildResult = tuple[str, SceneGraph, Mapping[str, Any]] | str


def _scene_graphs(
    source: SceneSource, graph_cfg: GraphConfig, num_workers: int
) -> Iterator[BuildResult]:
    """(scene id, graph, meta) of every scene in order, or the error message of a scene that
    failed; built by ``num_workers`` processes if > 0."""
    if num_workers <= 0:
        for index in range(len(source)):
            yield _build_one(source, graph_cfg, index)
        return
    # Spawned, not forked: the parent runs JAX's threads, which a fork would copy mid-flight.
    pool = concurrent.futures.ProcessPoolExecutor(
        num_workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init_worker,
        initargs=(source, graph_cfg),
    )
    try:
        yield from pool.map(_build_in_worker, range(len(source)), chunksize=16)
    finally:
        pool.shutdown(cancel_futures=True)


_WORKER: dict[str, Any] = {}


def _init_worker(source: SceneSource, graph_cfg: GraphConfig) -> None:
    _WORKER.update(source=source, graph_cfg=graph_cfg)


def _build_in_worker(index: int) -> BuildResult:
    return _build_one(_WORKER["source"], _WORKER["graph_cfg"], index)


def _build_one(source: SceneSource, graph_cfg: GraphConfig, index: int) -> BuildResult:
    from hdgt_jax.data import graph as graph_lib

    try:
        scene = source[index]
        graph = graph_lib.build_graph(scene, graph_cfg, scene_index=index)
    except ValueError as e:  # loaders and validate() name the file, field and value
        return str(e)
    return str(scene.scene_id), graph, dict(scene.meta)


class DamagedCacheError(ValueError):
    """A cache directory whose manifest or shards cannot be read as written."""


def load_cache(directory: str) -> CachedSplit:
    """Loads the shards of a cache directory written by ``preprocess``.

    Raises DamagedCacheError naming the file when the manifest does not parse or a shard is
    missing, truncated or altered (each shard's SHA-256 is in the manifest).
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
    parts: list[dict[str, np.ndarray]] = []
    for shard in manifest["shards"]:
        file = os.path.join(directory, shard["file"])
        try:
            digest = _file_sha256(file)
        except OSError as e:
            raise DamagedCacheError(f"cache shard {file} cannot be read: {e}") from None
        if digest != shard["sha256"]:
            raise DamagedCacheError(
                f"cache shard {file} is damaged (truncated or altered): its SHA-256 differs "
                "from the one in the manifest"
            )
        with np.load(file) as data:
            parts.append({k: data[k] for k in data.files})
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return CachedSplit(
        arrays=arrays,
        scene_ids=tuple(manifest["scene_ids"]),
        truncation=manifest["truncation"],
        directory=directory,
        scene_meta=tuple(manifest["scene_meta"]),
        failed=tuple(manifest["failed"]),
    )


def _file_sha256(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _jsonable(value: Any) -> Any:
    """Makes dataclass dicts JSON-stable (int keys -> str, tuples -> lists, numpy -> python)."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


# ----------------------------------------------------------------------------------------
# Batch order
# ----------------------------------------------------------------------------------------


def steps_per_epoch(num_scenes: int, batch_size: int) -> int:
    """Batches per epoch: every scene once, the last batch padded (``CachedSplit.batch``)."""
    return math.ceil(num_scenes / batch_size)


def epoch_order(
    num_scenes: int, batch_size: int, *, epoch: int, seed: int, shuffle: bool = True
) -> np.ndarray:
    """The scene indices of one epoch as ``[steps_per_epoch, batch_size]``, -1 = padding.

    The permutation is drawn from ``np.random.default_rng((seed, epoch))``: the same for every
    run and process, independent of how many epochs came before.
    """
    order = np.arange(num_scenes)
    if shuffle:
        order = np.random.default_rng((seed, epoch)).permutation(num_scenes)
    total = steps_per_epoch(num_scenes, batch_size) * batch_size
    return np.concatenate([order, np.full(total - num_scenes, -1)]).reshape(-1, batch_size)


def process_slice(indices: np.ndarray, process_index: int, process_count: int) -> np.ndarray:
    """This process's contiguous part of the global batch ``indices [..., B]`` (multi-host
    data loading: process p feeds the p-th block of devices)."""
    per_process = indices.shape[-1] // process_count
    return indices[..., process_index * per_process : (process_index + 1) * per_process]


def train_batches(
    split: CachedSplit,
    batch_size: int,
    *,
    seed: int,
    start_step: int = 0,
    process_index: int = 0,
    process_count: int = 1,
) -> Iterator[tuple[int, Batch]]:
    """Endless shuffled epochs from global step ``start_step`` on: yields ``(step, batch)``.

    Step s is batch ``s % steps_per_epoch`` of epoch ``s // steps_per_epoch``, so resuming at
    a step reproduces the data an uninterrupted run would have seen. ``batch_size`` is the
    global batch; each process gets its ``batch_size / process_count`` slice.
    """
    _check_divisible(batch_size, process_count, "processes")
    per_epoch = steps_per_epoch(len(split), batch_size)
    step = start_step
    while True:
        epoch, first = divmod(step, per_epoch)
        order = epoch_order(len(split), batch_size, epoch=epoch, seed=seed)
        for row in order[first:]:
            yield step, split.batch(process_slice(row, process_index, process_count))
            step += 1


def eval_batches(
    split: CachedSplit,
    batch_size: int,
    *,
    process_index: int = 0,
    process_count: int = 1,
    limit: int | None = None,
) -> Iterator[Batch]:
    """One pass over the split in order (the last batch padded); at most ``limit`` batches."""
    _check_divisible(batch_size, process_count, "processes")
    order = epoch_order(len(split), batch_size, epoch=0, seed=0, shuffle=False)
    for row in order[:limit]:
        yield split.batch(process_slice(row, process_index, process_count))


def _check_divisible(batch_size: int, count: int, what: str) -> None:
    if batch_size < 1 or batch_size % count:
        raise ValueError(
            f"batch size {batch_size} must be a positive multiple of the {count} {what}"
        )


class Prefetcher:
    """Runs an iterator in a background thread, ``size`` items ahead of the consumer.

    ``transform`` (e.g. ``shard_batch``) also runs in the thread, so host-to-device copies
    overlap with the training step. Exceptions of the producer are re-raised on ``next``.
    Use as a context manager (or call ``close``) to stop the thread.
    """

    _DONE = object()

    def __init__(
        self, iterator: Iterator[Any], size: int = 2, transform: Callable[[Any], Any] | None = None
    ):
        if size < 1:
            raise ValueError(f"train.prefetch must be >= 1, got {size}")
        self._queue: queue.Queue = queue.Queue(maxsize=size)
        self._stop = threading.Event()
        self._iterator = iterator
        self._transform = transform or (lambda x: x)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            for item in self._iterator:
                if not self._put(self._transform(item)):
                    return
            self._put(self._DONE)
        except BaseException as e:  # handed to the consumer, which re-raises it
            self._put(e)

    def _put(self, item: Any) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def __iter__(self) -> Prefetcher:
        return self

    def __next__(self) -> Any:
        item = self._queue.get()
        if item is self._DONE:
            self._queue.put(item)  # later calls keep raising StopIteration
            raise StopIteration
        if isinstance(item, BaseException):
            raise item
        return item

    def close(self) -> None:
        self._stop.set()
        self._thread.join()

    def __enter__(self) -> Prefetcher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ----------------------------------------------------------------------------------------
# Placement on devices
# ----------------------------------------------------------------------------------------


def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh with axis "data" over ``devices`` (default: all devices of all processes)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), ("data",))


def shard_batch(batch: Batch, mesh: Mesh) -> Batch:
    """Places this process's part of a global batch on the mesh, split on the batch axis.

    Every leaf of ``batch`` holds this process's rows; the result is one global array per leaf
    (rows of all processes), sharded ``PartitionSpec("data")``.
    """
    local_devices = mesh.local_mesh.devices.size
    _check_divisible(int(batch.scene_index.shape[0]), local_devices, "local devices")
    sharding = NamedSharding(mesh, PartitionSpec("data"))
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, x), batch)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Places a pytree of arrays (train state, parameters) fully replicated on the mesh.

    Built from a host copy on every process, so it also works when the mesh spans hosts
    (each process must pass the same values, e.g. an initialisation from the same key).
    """
    sharding = NamedSharding(mesh, PartitionSpec())

    def place(x):
        host = np.asarray(jax.device_get(x))
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree.map(place, tree)
