"""Preprocessing as an Apache Beam pipeline: the shards of ``shards.build_shard``, one
element of work each, on any Beam runner (DirectRunner locally; Dataflow, Flink or Spark on a
cluster). Needs the ``beam`` extra (``pip install -e ".[beam]"``).

The pipeline is ``Create(tasks) | Reshuffle | FlatMap(build)``: every task builds its scenes and
writes its ArrayRecord shard and a small JSON summary next to it in the (temporary) cache
directory, which every worker must be able to write (a shared file system or a mounted
bucket). The driver then reads the summaries back and writes the manifest
(``shards.write_manifest``), exactly as the local runner does, so both give the same cache.
A task that fails for another reason than its data is retried in the worker; the runner's own
retries (a lost worker) repeat the same deterministic task.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from hdgt_jax.data.cache import shards as cache_shards
from hdgt_jax.data.graph_config import GraphConfig

if TYPE_CHECKING:
    from hdgt_jax.data.datasets.base import SceneSource


def run(
    source: SceneSource,
    graph_cfg: GraphConfig,
    directory: str,
    tasks: Sequence[cache_shards.ShardTask],
    *,
    strict: bool,
    retries: int,
    beam_args: Sequence[str] = (),
) -> list[dict[str, Any]]:
    """Builds the shards of ``tasks`` into ``directory`` on the Beam runner that
    ``beam_args`` selects (e.g. ``--runner=DataflowRunner --project=...``; default the
    DirectRunner); returns their summaries in task order.

    Raises:
      ImportError: apache-beam is not installed (the message says how to install it).
      RuntimeError: a task left no summary (the runner lost it without failing).
    """
    try:
        import apache_beam as beam
        from apache_beam.options.pipeline_options import PipelineOptions
    except ImportError as e:
        raise ImportError(
            f"--runner beam needs Apache Beam: pip install -e '.[beam]' ({e})"
        ) from None
    options = PipelineOptions(list(beam_args))
    with beam.Pipeline(options=options) as p:
        _ = (
            p
            | "tasks" >> beam.Create([(t.index, t.start, t.stop) for t in tasks])
            | "spread" >> beam.Reshuffle()
            | "build" >> beam.FlatMap(_BuildShard(source, graph_cfg, directory, strict, retries))
        )
    summaries = []
    for task in tasks:
        path = _summary_path(directory, task)
        if not os.path.exists(path):
            raise RuntimeError(
                f"the Beam pipeline ended without shard {task.index} (scenes {task.start}-"
                f"{task.stop - 1}): no {path}"
            )
        with open(path) as f:
            summaries.append(json.load(f))
        os.remove(path)
    return summaries


def _summary_path(directory: str, task: cache_shards.ShardTask) -> str:
    return os.path.join(directory, task.file + ".json")


class _BuildShard:
    """The Beam step (a plain callable: ``FlatMap`` wraps it, so importing this module needs
    no Beam): builds one shard, writes its summary file, yields the shard's name."""

    def __init__(self, source, graph_cfg, directory, strict, retries):
        self.source, self.graph_cfg, self.directory = source, graph_cfg, directory
        self.strict, self.retries = strict, retries

    def __call__(self, element):
        index, start, stop = element
        task = cache_shards.ShardTask(index, start, stop)
        (summary,) = cache_shards.run_shards(
            self.source,
            self.graph_cfg,
            self.directory,
            [task],
            num_workers=0,
            strict=self.strict,
            retries=self.retries,
        )
        path = _summary_path(self.directory, task)
        with open(path + ".partial", "w") as f:
            json.dump(summary, f)
        os.replace(path + ".partial", path)
        yield task.file
