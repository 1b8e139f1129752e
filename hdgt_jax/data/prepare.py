r"""Preprocesses dataset splits into the graph cache ahead of training.

  python -m hdgt_jax.data.prepare --config configs/waymo.py --config.data.data_dir=DIR \
      [--split train] [--workdir W]

The cache goes where training will look for it: ``config.data.cache_dir``, else
``WORKDIR/cache``. Without ``--split`` every split of the dataset is prepared (train, val,
test). Prints, per split, the scenes kept and skipped, the agents and targets in the graphs,
the tracks the loader dropped, the degenerate geometry it repaired (``data/repair.py``),
and what the padding truncated per kind.
"""

from __future__ import annotations

import json

import numpy as np
from absl import app, flags
from ml_collections import config_flags

from hdgt_jax import cli, run_config

_CONFIG = config_flags.DEFINE_config_file("config", None, "Configuration file.", lock_config=True)
_SPLIT = flags.DEFINE_multi_enum(
    "split", None, ["train", "val", "test"], "Split(s) to prepare (default: all three)."
)
_WORKDIR = flags.DEFINE_string("workdir", "", "Run directory (cache in WORKDIR/cache).")
flags.mark_flags_as_required(["config"])


def prepare(config, workdir: str, splits: list[str], *, progress: bool = True) -> list[dict]:
    """Builds (or reuses) the cache of each split; returns one summary dict per split."""
    if not (config.data.cache_dir or workdir):
        raise ValueError("set --workdir or --config.data.cache_dir: where should the cache go?")
    summaries = []
    for split in splits:
        _, cached = run_config.load_split(config, workdir, split, progress=progress)
        arrays = cached.arrays
        summary = {
            "split": split,
            "cache": cached.directory,
            "scenes": len(cached),
            "skipped_scenes": len(cached.failed),
            "agents": int(np.sum(arrays["agent_mask"])),
            "targets": int(np.sum(arrays["agent_is_target"])),
            "dropped_agents": int(
                sum(int(m.get("num_dropped_agents", 0)) for m in cached.scene_meta)
            ),
            "repaired": _totals(m.get("repaired", {}) for m in cached.scene_meta),
            "truncated": {k: int(v) for k, v in sorted(cached.truncation.items())},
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


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
    with cli.one_line_errors(flags.FLAGS.verbosity >= 1):
        run_config.setup_process(False, flags.FLAGS["verbosity"].present)
        prepare(_CONFIG.value, _WORKDIR.value, _SPLIT.value or ["train", "val", "test"])


if __name__ == "__main__":
    app.run(main, flags_parser=cli.parse_flags)
