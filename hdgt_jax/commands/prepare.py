r"""Preprocesses dataset splits into the graph cache ahead of training.

  python -m hdgt_jax.commands.prepare --config configs/waymo.py --config.data.data_dir=DIR \
      [--split train] [--workdir W] [--num-workers N] [--runner beam --beam-args "..."]

The cache goes where training will look for it: ``config.data.cache_dir``, else
``WORKDIR/cache``. Without ``--split`` every split of the dataset is prepared (train, val,
test). The shards are built by a pool of ``--num-workers`` processes (default
``config.data.num_workers``: one per core on a machine with several), or with ``--runner
beam`` as an Apache Beam pipeline whose options are ``--beam-args`` (one string, e.g.
``"--runner=DataflowRunner --project=P --region=R --temp_location=gs://B/tmp"``; default the
DirectRunner); both write the same shards and manifest. Prints, per split, the scenes kept
and skipped, the agents and targets in the graphs, the tracks the loader dropped, the
degenerate geometry it repaired (``data/repair.py``), what the padding truncated per kind and
how much of it the split uses.
"""

from __future__ import annotations

import json
import shlex
from collections.abc import Sequence

from absl import app, flags
from ml_collections import config_flags

from hdgt_jax import run_config
from hdgt_jax.commands import common

_CONFIG = config_flags.DEFINE_config_file("config", None, "Configuration file.", lock_config=True)
_SPLIT = flags.DEFINE_multi_enum(
    "split", None, ["train", "val", "test"], "Split(s) to prepare (default: all three)."
)
_WORKDIR = flags.DEFINE_string("workdir", "", "Run directory (cache in WORKDIR/cache).")
_NUM_WORKERS = flags.DEFINE_integer(
    "num-workers",
    None,
    "Processes that build the shards (default: config.data.num_workers; -1: one per core "
    "where there are several, 0: this process).",
)
_RUNNER = flags.DEFINE_enum(
    "runner", "local", ["local", "beam"], "local: this machine; beam: an Apache Beam pipeline."
)
_BEAM_ARGS = flags.DEFINE_string(
    "beam-args", "", "Beam pipeline options, one string (e.g. '--runner=DataflowRunner ...')."
)
flags.mark_flags_as_required(["config"])


def prepare(
    config,
    workdir: str,
    splits: list[str],
    *,
    progress: bool = True,
    num_workers: int | None = None,
    runner: str = "local",
    beam_args: Sequence[str] = (),
) -> list[dict]:
    """Builds (or reuses) the cache of each split; returns one summary dict per split.

    ``num_workers`` None takes ``config.data.num_workers`` (-1: one process per core where
    there are several, ``cache.shards.worker_count``); ``runner`` / ``beam_args`` as in
    ``cache.build.preprocess``. The summary comes from the manifest (no scene is read).
    """
    if not (config.data.cache_dir or workdir):
        raise ValueError("set --workdir or --config.data.cache_dir: where should the cache go?")
    summaries = []
    for split in splits:
        _, cached = run_config.load_split(
            config,
            workdir,
            split,
            progress=progress,
            num_workers=num_workers,
            runner=runner,
            beam_args=beam_args,
        )
        summary = {
            "split": split,
            "cache": cached.directory,
            "scenes": len(cached),
            "skipped_scenes": len(cached.failed),
            "agents": cached.coverage["agents"]["total"],
            "targets": cached.coverage["targets"]["total"],
            "dropped_agents": int(
                sum(int(m.get("num_dropped_agents", 0)) for m in cached.scene_meta)
            ),
            "repaired": _totals(m.get("repaired", {}) for m in cached.scene_meta),
            "truncated": {k: int(v) for k, v in sorted(cached.truncation.items())},
            # Per kind: slots per scene, the most one scene uses, the mean used.
            "padding": {
                kind: {
                    "capacity": c["capacity"],
                    "max": c["max"],
                    "mean": round(c["total"] / len(cached), 2),
                }
                for kind, c in sorted(cached.coverage.items())
            },
        }
        print(json.dumps(summary))
        summaries.append(summary)
    return summaries


def _totals(counts) -> dict[str, int]:
    out: dict[str, int] = {}
    for c in counts:
        for k, v in c.items():
            out[k] = out.get(k, 0) + int(v)
    return dict(sorted(out.items()))


def _main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
    with common.one_line_errors(flags.FLAGS.verbosity >= 1):
        run_config.setup_process(False, flags.FLAGS["verbosity"].present)
        prepare(
            _CONFIG.value,
            _WORKDIR.value,
            _SPLIT.value or ["train", "val", "test"],
            num_workers=_NUM_WORKERS.value,
            runner=_RUNNER.value,
            beam_args=shlex.split(_BEAM_ARGS.value),
        )


def main() -> None:
    """The console script ``hdgt-prepare``."""
    common.run_absl(_main)


if __name__ == "__main__":
    main()
