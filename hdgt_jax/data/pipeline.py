"""From scenes to device batches: dataset dispatch, the preprocessing cache, batch helpers.

* ``load_scenes`` picks the scene source of a dataset (synthetic today; the file-based loaders
  are listed in ``DATASET_MODULES``) and checks its data directory.
* ``preprocess`` turns every scene of a split into a padded ``SceneGraph`` once and caches the
  result on disk as ArrayRecord shards keyed by a hash of everything that decides the graphs;
  ``CachedSplit`` reads scenes on demand by index (both in ``cache``, their names also here,
  where callers have always found them; the record layout is ``cache_format``).
* ``eval_batches`` cuts a cached split into fixed-size batches in order; training batches
  (seeded per-epoch shuffle, per-process sharding, worker processes, checkpointable state)
  come from ``input_pipeline`` on grain. ``Prefetcher`` runs any iterator in a background
  thread.
* ``make_mesh`` / ``shard_batch`` / ``replicate`` place batches and state on a 1-D data mesh.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import os
import queue
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any, Protocol

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from hdgt_jax.data.cache import (  # noqa: F401 - the cache's names, where callers find them
    CACHE_FORMAT_VERSION,
    MANIFEST,
    CachedSplit,
    DamagedCacheError,
    cache_key,
    jsonable,
    load_cache,
    preprocess,
)
from hdgt_jax.data.cache_format import arrays_to_graph, graph_to_arrays  # noqa: F401
from hdgt_jax.types import Batch, Scene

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
            "generator": jsonable(dataclasses.asdict(self.synthetic_config())),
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
# Batch order (training: ``input_pipeline``)
# ----------------------------------------------------------------------------------------


def steps_per_epoch(num_scenes: int, batch_size: int) -> int:
    """Batches per epoch: every scene once, the last batch padded (``CachedSplit.batch``)."""
    return math.ceil(num_scenes / batch_size)


def process_slice(indices: np.ndarray, process_index: int, process_count: int) -> np.ndarray:
    """This process's contiguous part of the global batch ``indices [..., B]`` (multi-host
    data loading: process p feeds the p-th block of devices)."""
    per_process = indices.shape[-1] // process_count
    return indices[..., process_index * per_process : (process_index + 1) * per_process]


def eval_batches(
    split: CachedSplit,
    batch_size: int,
    *,
    process_index: int = 0,
    process_count: int = 1,
    limit: int | None = None,
) -> Iterator[Batch]:
    """One pass over the split in order (the last batch padded); at most ``limit`` batches."""
    check_divisible(batch_size, process_count, "processes")
    total = steps_per_epoch(len(split), batch_size) * batch_size
    order = np.arange(total).reshape(-1, batch_size)
    order[order >= len(split)] = -1
    for row in order[:limit]:
        yield split.batch(process_slice(row, process_index, process_count))


def check_divisible(batch_size: int, count: int, what: str) -> None:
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
    check_divisible(int(batch.scene_index.shape[0]), local_devices, "local devices")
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
