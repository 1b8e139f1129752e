"""``preprocess``: build (once) and open the cache of a split, on the local runner
(``shards.run_shards``) or on Apache Beam (``beam``)."""

from __future__ import annotations

import functools
import json
import os
import shutil
import socket
import tempfile
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import tqdm

from hdgt_jax.data.graph_config import GraphConfig

if TYPE_CHECKING:
    from hdgt_jax.data.datasets.base import SceneSource
from hdgt_jax.data.cache.shards import plan_shards, run_shards, write_manifest
from hdgt_jax.data.cache.store import (
    MANIFEST,
    CachedSplit,
    DamagedCacheError,
    cache_directory,
    load_cache,
)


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
    per scene, ``records``) plus a manifest; a later call with the same source and graph
    config opens them instead of rebuilding. A damaged cache (a torn manifest, a missing,
    truncated or altered shard: see ``load_cache``) is reported and rebuilt. Shards are
    written to a temporary directory renamed into place at the end, so an interrupted run
    never leaves a half-written cache behind (and concurrent writers do not clash).

    Shard k holds source scenes ``[k * shard_size, (k + 1) * shard_size)``; building it is
    one deterministic unit of work, run in this process (``num_workers`` 0), in a pool of
    ``num_workers`` spawned processes (the source must then be picklable) or, with
    ``runner="beam"``, as an Apache Beam pipeline (``beam``; ``beam_args`` are its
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
    _remove_stale_builds(directory, log)
    tmp = tempfile.mkdtemp(prefix=os.path.basename(directory) + ".tmp-", dir=parent)
    # mkdtemp makes it 0700; a cache shared with other users (NFS) follows the umask.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)
    owner = tmp + OWNER_SUFFIX  # who builds it: a later run removes it if that process died
    with open(owner, "w") as f:
        json.dump({"pid": os.getpid(), "host": socket.gethostname()}, f)
    try:
        if runner == "beam":
            from hdgt_jax.data.cache import beam

            summaries = beam.run(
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
        if os.path.exists(owner):
            os.remove(owner)


OWNER_SUFFIX = ".owner"


def _remove_stale_builds(directory: str, log: Callable[[str], None]) -> None:
    """Removes the temporary directories of builds of ``directory`` whose process ended
    without finishing (killed: no ``finally`` ran), as their owner files tell, on this host."""
    parent = os.path.dirname(os.path.abspath(directory))
    prefix = os.path.basename(directory) + ".tmp-"
    host = socket.gethostname()
    for name in os.listdir(parent):
        if not (name.startswith(prefix) and name.endswith(OWNER_SUFFIX)):
            continue
        owner = os.path.join(parent, name)
        try:
            with open(owner) as f:
                who = json.load(f)
        except (OSError, ValueError):
            continue
        if who.get("host") != host or _alive(int(who.get("pid", -1))):
            continue
        tmp = owner[: -len(OWNER_SUFFIX)]
        shutil.rmtree(tmp, ignore_errors=True)
        os.remove(owner)
        log(f"removed {tmp}: a build of this cache by process {who['pid']} ended unfinished")


def _alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True
