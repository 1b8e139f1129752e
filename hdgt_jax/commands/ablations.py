"""The paper's ablations as one sweep (``hdgt_jax.experiments.sweep``).

  hdgt-ablations --workdir DIR [--budget-minutes M] [--seeds N]
      [--variants full,gcn,...] [--config configs/X.py] [--config.a.b=v]
  hdgt-ablations --workdir OUT --merge DIR1,DIR2,...

(also ``python -m hdgt_jax.commands.ablations``). Re-running the command resumes the sweep.
``--merge`` trains nothing: it writes the reports of several sweeps of one base config that
differ in their seeds (e.g. run on different machines) into ``OUT``."""

from __future__ import annotations

import os
import sys

from hdgt_jax import run_config
from hdgt_jax.experiments.ablation_reports import write_merged
from hdgt_jax.experiments.sweep import REPO, SWEEP_MINUTES, run_one, run_sweep
from hdgt_jax.experiments.variants import VARIANTS_BY_NAME

# ----------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------


def main() -> None:
    from absl import app, flags
    from ml_collections import config_flags

    from hdgt_jax.commands import common

    workdir = flags.DEFINE_string("workdir", None, "Directory of the sweep.")
    budget = flags.DEFINE_float(
        "budget-minutes",
        None,
        "Wall-clock per training run, start-up and compilation included (default: the "
        f"budget that fits every variant at --seeds seeds into {SWEEP_MINUTES:g} min; 0: no "
        "budget, every run trains its whole schedule and an interrupted one resumes).",
    )
    merge = flags.DEFINE_list(
        "merge",
        [],
        "Sweep directories (same budget and base config, other seeds) whose reports are "
        "merged into --workdir; nothing is trained.",
    )
    seeds = flags.DEFINE_integer("seeds", 2, "Runs per variant (seeds config.seed, +1, ...).")
    variants = flags.DEFINE_list(
        "variants", [], f"Variants to run (default: all): {', '.join(VARIANTS_BY_NAME)}."
    )
    config = config_flags.DEFINE_config_file(
        "config",
        os.path.join(REPO, "configs", "default.py"),
        "Base configuration file.",
        lock_config=True,
    )
    run = flags.DEFINE_string(
        "run", None, "Internal: train and evaluate the run in this directory."
    )
    launched_at = flags.DEFINE_float(
        "launched_at", None, "Internal: the run's start (time.time())."
    )
    budget_s = flags.DEFINE_float("budget_s", None, "Internal: the run's budget, s.")

    def entry(argv):
        if len(argv) > 1:
            raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
        verbose = flags.FLAGS.verbosity >= 1
        with common.one_line_errors(verbose):
            run_config.setup_process(False, flags.FLAGS["verbosity"].present)
            if run.value:
                sys.exit(run_one(run.value, launched_at.value, budget_s.value))
            if not workdir.value:
                raise ValueError("--workdir is required: the directory of the sweep")
            if merge.value:
                write_merged(workdir.value, merge.value)
                return
            try:
                run_sweep(
                    workdir.value,
                    config.value,
                    seeds=seeds.value,
                    budget_minutes=budget.value,
                    variants=variants.value,
                )
            except KeyboardInterrupt as e:  # Ctrl-C, SIGTERM, SIGHUP: no traceback
                why = f" ({e})" if str(e) else ""
                print(
                    f"sweep interrupted{why}: its run in progress stopped with a checkpoint; "
                    "the same command goes on from there",
                    file=sys.stderr,
                )
                sys.exit(130)

    common.run_absl(entry)


if __name__ == "__main__":
    main()
