"""One unit of preprocessing work: shard k from source scenes ``[k * shard_size, (k + 1) *
shard_size)`` (``build_shard``), the local process pool that runs them (``run_shards``),
and the manifest written from their summaries. The Beam runner (``beam``) runs the same
units."""

from __future__ import annotations

import collections
import concurrent.futures
import concurrent.futures.process
import dataclasses
import functools
import json
import multiprocessing
import os
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from hdgt_jax.batch import SceneGraph
from hdgt_jax.data.cache import records
from hdgt_jax.data.datasets.base import jsonable
from hdgt_jax.data.graph_config import GraphConfig

if TYPE_CHECKING:
    from hdgt_jax.data.datasets.base import SceneSource
from hdgt_jax.data.cache.store import (
    _WRITER_OPTIONS,
    CACHE_FORMAT_VERSION,
    MANIFEST,
    _file_sha256,
    _first_line,
    cache_key,
)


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
        "map_problems": [],
        "truncation": {},
        "coverage": {},
        "schema": None,
    }
    try:
        for index in range(task.start, task.stop):
            result = _build_one(source, graph_cfg, index, strict=strict)
            if isinstance(result, str):
                if strict:
                    raise ValueError(f"scene {index} of the split: {result}")
                summary["failed"].append({"index": index, "error": result})
                continue
            scene_id, graph, meta, map_problem = result
            if map_problem:  # kept, warned about and counted (data.strict: a failure)
                summary["map_problems"].append({"index": index, "problem": map_problem})
            arrays = records.graph_to_arrays(graph)
            del arrays["scene_index"]  # the position in the cached split, set when read
            if summary["schema"] is None:
                summary["schema"] = records.schema_of(arrays)
            writer.write(records.encode(arrays, summary["schema"]))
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


AUTO_WORKERS = -1  # ``data.num_workers``'s default: one process per core, when there are several


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity, where the OS reports one)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def worker_count(requested: int, num_tasks: int | None = None) -> int:
    """The worker processes to build ``num_tasks`` units of work with (0: this process).

    ``requested`` >= 0 is taken as it is (capped at ``num_tasks``: an idle worker costs its
    start); ``AUTO_WORKERS`` (-1) is one process per available core on a machine with more
    than one, and this process where a single unit or a single core leaves nothing to run
    beside it (a pool would only add the workers' start-up).
    """
    if requested < AUTO_WORKERS:
        raise ValueError(f"num_workers must be >= -1 (-1: one per core), got {requested}")
    if requested == AUTO_WORKERS:
        cores = available_cores()
        count = cores if cores > 1 else 0
        if num_tasks is not None:
            count = min(count, num_tasks)
        return 0 if count == 1 else count
    return requested if num_tasks is None else min(requested, num_tasks)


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
    """Runs ``build_shard`` for every task, here (``num_workers`` 0) or in a process pool
    (``num_workers`` as ``worker_count`` resolves it: -1 is one worker per core).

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
    num_workers = worker_count(num_workers, len(tasks))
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
    log(f"building {len(tasks)} shards in {num_workers} worker processes")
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
    _die_with_parent()
    _WORKER.update(source=source, graph_cfg=graph_cfg, directory=directory, strict=strict)


def _die_with_parent() -> None:
    """A pool worker ends when its parent does, however the parent ended (``kill -9``
    included): Linux's parent-death signal; elsewhere nothing."""
    import ctypes
    import signal
    import sys

    spawner = multiprocessing.parent_process()
    if not sys.platform.startswith("linux") or spawner is None:
        return
    parent = spawner.pid
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(1)


def _build_shard_in_worker(task: ShardTask) -> dict[str, Any]:
    w = _WORKER
    return build_shard(w["source"], w["graph_cfg"], w["directory"], task, strict=w["strict"])


BuildResult = tuple[str, SceneGraph, Mapping[str, Any], str | None] | str


def _build_one(
    source: SceneSource, graph_cfg: GraphConfig, index: int, *, strict: bool = False
) -> BuildResult:
    """(scene id, graph, meta, map problem or None), or the error that stopped the scene
    (a map that seems not to be the scene's is one under ``strict``)."""
    from hdgt_jax.data import graph as graph_lib
    from hdgt_jax.scene import map_problem

    try:
        scene = source[index]
        problem = map_problem(scene)
        if problem and strict:
            return f"{problem} (data.strict)"
        graph = graph_lib.build_graph(scene, graph_cfg, scene_index=index)
    except ValueError as e:  # loaders and validate() name the file, field and value
        return str(e)
    return str(scene.scene_id), graph, dict(scene.meta), problem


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
    map_problems = [p for s in summaries for p in s.get("map_problems", [])]
    for p in map_problems[:10]:
        log(f"warning: scene {p['index']}: {p['problem']}")
    if map_problems:
        log(
            f"warning: {len(map_problems)} of {len(source)} scenes have a map that seems not to "
            "be theirs (kept; data.strict refuses them)"
        )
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
        "map_problems": map_problems,
        "truncation": truncation,
        "coverage": coverage,
        "source": source.describe(),
        "graph": jsonable(dataclasses.asdict(graph_cfg)),
    }
    with open(os.path.join(directory, MANIFEST), "w") as f:
        json.dump(manifest, f, indent=1)
    return manifest
