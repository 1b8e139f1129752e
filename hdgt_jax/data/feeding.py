"""Batches of a cached split: the evaluation order, the per-process slice of a global batch,
and ``Prefetcher`` (any iterator in a background thread). Training batches come from
``train_input`` (grain)."""

from __future__ import annotations

import math
import queue
import threading
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from hdgt_jax.batch import Batch
from hdgt_jax.data.cache.store import CachedSplit
from hdgt_jax.sharding import check_divisible

# ----------------------------------------------------------------------------------------
# Batch order (training: ``train_input``)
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
