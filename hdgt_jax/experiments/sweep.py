"""The paper's ablations as one sweep: every variant trained with the same wall-clock budget
and seeds on the config's train split, evaluated on its val split.

  hdgt-ablations --workdir DIR [--budget-minutes M] [--seeds N]
      [--variants full,gcn,...] [--config configs/X.py] [--config.a.b=v]

Each run is ``train_loop.train_and_evaluate`` with the variant's config overrides (``VARIANTS``)
in a process of its own, with the budget as its ``train.time_limit_minutes`` (counted from the
process start, so start-up and compilation count against it): every run's learning-rate
schedule follows the clock and decays to 0 when its budget is spent, whatever its speed; the
process also sends itself SIGTERM at that moment as a backstop. The training loop stops with a
checkpoint of that step and returns, and the same process scores the latest checkpoint with
``evaluation.evaluate`` (for the MLP baseline the same numbers as ``evaluate.py --baseline
mlp``). The constant-velocity baseline needs no training and is scored in the sweep's own
process. The train and val graphs are built once per seed before any budget starts. A
variant whose switch the config does not have yet is reported as unavailable, never run under
another name.

``DIR`` holds ``sweep.json`` (the budget and base config every run of ``DIR`` shares, up to
``OUTCOME_NEUTRAL_FIELDS``),
``cache/`` (the graphs, shared by every run on the same data; the base config's
``data.cache_dir`` instead where it names one, so that several sweeps of one dataset build
its graphs once), ``runs/<variant>/seed_<s>/``
(a training workdir plus ``train.log`` and ``run.json``, its record, written last) and the
reports ``results.json`` (every run), ``results.md`` (mean and spread per variant) and
``val_curves.png`` (``ablation_reports``), rewritten after every run. Re-running the command
skips the runs that have a ``run.json`` of a finished run; an unfinished run (the sweep was
interrupted) is started afresh, since a resumed run would get more than the budget; a
crashed run is recorded with its exit status and the end of its log, shown in the reports,
and retried by the next invocation. Ctrl-C, SIGTERM (``kill``) and SIGHUP stop the sweep and
its run in progress together (the run checkpoints first), leaving that run unfinished.

``--budget-minutes=0`` compares at equal steps instead: no run has a time budget, every run
trains its config's whole schedule (``train.num_steps`` or ``train.num_epochs``, with
``train.time_limit_minutes`` off), and an unfinished run is resumed from its last checkpoint
(equal steps do not depend on how long they took), so such a sweep may span many
invocations.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import ml_collections
import numpy as np

from hdgt_jax import evaluation, run_config, train_loop
from hdgt_jax.experiments.ablation_reports import summarise, write_reports
from hdgt_jax.experiments.variants import (
    VARIANTS,
    VARIANTS_BY_NAME,
    Unavailable,
    Variant,
    variant_config,
)
from hdgt_jax.logging_utils import read_metrics
from hdgt_jax.metrics import GROUPS, METRICS, TRAJECTORY_GROUPS, TRAJECTORY_TYPES
from hdgt_jax.workdir_lock import WorkdirLock

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SWEEP_FILE = "sweep.json"
# Fields that change where or how fast a run works, not what it computes: a finished run
# recorded with other values of these (its graphs in another cache, say) is still this run.
OUTCOME_NEUTRAL_FIELDS = (
    "data.cache_dir",
    "data.num_workers",
    "train.prefetch",
    "train.log_every",
    "train.num_eval_plot_scenes",
)
RUN_FILE = "run.json"  # a run's record; its presence marks the run as done (ok or crashed)
SPEC_FILE = "spec.json"  # what the run's process trains (its config)
OUTCOME_FILE = "outcome.json"  # what the run's process reports back
LOG_FILE = "train.log"
# The default budget shares this much wall-clock among all runs of the full variant table.
SWEEP_MINUTES = 90.0
# Costs outside the per-run budget on 2 CPU cores with configs/default.py, rounded up from
# a measurement on a loaded machine (52 s, 34 s, 3 s): building the train and val graphs of
# one seed; after the budget, the last step, the final checkpoint and the evaluation (its
# compilation included); the constant-velocity evaluation of one seed.
PREPARE_S_PER_SEED = 75.0
AFTER_BUDGET_S = 45.0
CONSTANT_VELOCITY_S = 10.0
# The budget signal waits at least this long after training starts: the training loop
# installs its signal handler within milliseconds of being called.
_MIN_SIGNAL_DELAY_S = 1.0
_RUN_EXIT_INTERRUPTED = 3  # the run was stopped by a signal that was not its budget
NO_BUDGET = 0.0  # ``budget_s`` of an equal-steps sweep: every run trains its whole schedule


# ----------------------------------------------------------------------------------------
# The plan: which runs a sweep has
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Planned:
    """A variant of the sweep: its runs (one config per seed), or why it has none.

    ``same_as`` names an earlier variant whose configs are identical (e.g. ``layers_3`` when
    the base config has 3 layers): its runs are that variant's.
    """

    variant: Variant
    configs: Mapping[int, ml_collections.ConfigDict]
    unavailable: str = ""
    same_as: str = ""

    @property
    def run_name(self) -> str:
        return self.same_as or self.variant.name


def plan(base: ml_collections.ConfigDict, seeds: Sequence[int], cache_dir: str) -> list[Planned]:
    """Every variant of ``VARIANTS`` with its run configs (table order)."""
    out: list[Planned] = []
    seen: dict[str, str] = {}  # config JSON at the first seed -> variant name
    for variant in VARIANTS:
        try:
            configs = {s: variant_config(base, variant, s, cache_dir) for s in seeds}
        except Unavailable as e:
            out.append(Planned(variant, {}, unavailable=str(e)))
            continue
        key = json.dumps([variant.kind, configs[seeds[0]].to_dict()], sort_keys=True)
        out.append(Planned(variant, configs, same_as=seen.get(key, "")))
        seen.setdefault(key, variant.name)
    return out


def select(planned: Sequence[Planned], names: Sequence[str]) -> list[Planned]:
    """The planned variants named in ``names`` (all for an empty list), in table order."""
    unknown = [n for n in names if n not in VARIANTS_BY_NAME]
    if unknown:
        raise ValueError(
            f"--variants: unknown variant(s) {unknown}; the variants are {list(VARIANTS_BY_NAME)}"
        )
    return [p for p in planned if not names or p.variant.name in names]


def trained(planned: Sequence[Planned]) -> set[str]:
    """The variants whose runs train, by the name their runs go under (an alias runs its
    original's)."""
    return {
        p.run_name for p in planned if not p.unavailable and p.variant.kind != "constant_velocity"
    }


def data_sections(planned: Sequence[Planned]) -> int:
    """How many distinct data sections the trained runs of one seed use: graphs are built
    once per seed and data section (``_prepare``), e.g. twice when ``fully_connected`` builds
    its own graphs."""
    sections = {
        json.dumps(config.data.to_dict(), sort_keys=True)
        for p in planned
        if not p.unavailable and p.variant.kind != "constant_velocity"
        for config in list(p.configs.values())[:1]
    }
    return max(len(sections), 1)


def default_budget_s(planned: Sequence[Planned], num_seeds: int) -> float:
    """The per-run budget that fits the whole table (every available variant at
    ``num_seeds`` seeds) into ``SWEEP_MINUTES``, the costs outside the budgets included; a
    ``--variants`` subset runs at the same budget, so its runs compare with a full sweep."""
    num_runs = len(trained(planned)) * num_seeds
    prepare = PREPARE_S_PER_SEED * data_sections(planned)
    fixed = num_seeds * (prepare + CONSTANT_VELOCITY_S) + num_runs * AFTER_BUDGET_S
    budget = (60.0 * SWEEP_MINUTES - fixed) / max(num_runs, 1)
    if budget < 30.0:
        raise ValueError(
            f"--seeds={num_seeds}: {num_runs} runs leave {budget:.0f} s each within "
            f"{SWEEP_MINUTES:.0f} min; give --budget-minutes or fewer seeds"
        )
    return 6.0 * math.floor(budget / 6.0)  # whole tenths of a minute


def estimate_minutes(planned: Sequence[Planned], num_seeds: int, budget_s: float) -> float:
    """Wall-clock of the sweep with per-run budget ``budget_s`` (> 0)."""
    num_runs = len(trained(planned)) * num_seeds
    cv = any(p.variant.kind == "constant_velocity" for p in planned)
    prepare = PREPARE_S_PER_SEED * data_sections(planned)
    return (
        num_seeds * (prepare + (CONSTANT_VELOCITY_S if cv else 0.0))
        + num_runs * (budget_s + AFTER_BUDGET_S)
    ) / 60.0


# ----------------------------------------------------------------------------------------
# The sweep
# ----------------------------------------------------------------------------------------


def outcome_differences(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """``run_config.config_differences`` outside ``OUTCOME_NEUTRAL_FIELDS``."""
    return [
        d
        for d in run_config.config_differences(old, new)
        if d.split(":", 1)[0] not in OUTCOME_NEUTRAL_FIELDS
    ]


def check_sweep_file(workdir: str, budget_s: float, base: ml_collections.ConfigDict) -> None:
    """Writes ``sweep.json`` on the first invocation; later ones must use the same budget and
    base config (runs of one ``DIR`` are compared with each other)."""
    path = os.path.join(workdir, SWEEP_FILE)
    settings = {"budget_s": budget_s, "config": base.to_dict()}
    if not os.path.exists(path):
        os.makedirs(workdir, exist_ok=True)
        _write_json(path, settings)
        return
    with open(path) as f:
        saved = json.load(f)
    diffs = outcome_differences(saved["config"], settings["config"])
    if saved["budget_s"] != budget_s:
        diffs.insert(0, f"budget: {saved['budget_s'] / 60:g} min -> {budget_s / 60:g} min")
    if diffs:
        raise ValueError(
            f"{path}: the sweep in {workdir!r} was started with other settings: "
            f"{'; '.join(diffs)}. Use its settings (--budget-minutes={saved['budget_s'] / 60:g}) "
            "or another --workdir"
        )


def run_sweep(
    workdir: str,
    base: ml_collections.ConfigDict,
    *,
    seeds: int = 2,
    budget_minutes: float | None = None,
    variants: Sequence[str] = (),
    env: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """Runs (or completes) the sweep in ``workdir`` and writes its reports.

    Args:
      workdir: the sweep's directory (layout in the module docstring).
      base: the base config (``configs/default.py`` or another); its ``seed`` is the first
        seed, the others follow it.
      seeds: runs per variant (the spread needs 2 or more).
      budget_minutes: wall-clock per training run, start-up and compilation included; None:
        ``default_budget_s``; 0: no budget (equal steps, see the module docstring).
      variants: names from ``VARIANTS`` (empty: all).
      env: environment of the run processes (default: this process's).

    Returns:
      The content of ``results.json``.
    """
    workdir = run_config.check_workdir(workdir)
    if seeds < 1:
        raise ValueError(f"--seeds must be >= 1, got {seeds}")
    run_config.validate_config(base)
    seed_list = [int(base.seed) + i for i in range(seeds)]
    planned = plan(base, seed_list, run_config.cache_dir(base, workdir))
    budget_s = default_budget_s(planned, seeds) if budget_minutes is None else 60.0 * budget_minutes
    if budget_s < 0:
        raise ValueError(
            f"--budget-minutes must be > 0, or 0 for equal steps (every run trains its whole "
            f"schedule), got {budget_minutes}"
        )
    chosen = select(planned, variants)
    for p in chosen:  # a variant's config is checked before anything runs
        for config in p.configs.values():
            try:
                run_config.validate_config(config)
            except ValueError as e:
                raise ValueError(f"variant {p.variant.name}: {e}") from None
    check_sweep_file(workdir, budget_s, base)
    order = [p.variant.name for p in planned]
    runs = sorted(
        {(p.run_name, s) for p in chosen if p.configs for s in seed_list},
        key=lambda r: (order.index(r[0]), r[1]),
    )
    by_name = {p.variant.name: p for p in planned}
    _announce(workdir, chosen, runs, seeds, budget_s, budget_minutes is None, env)
    with WorkdirLock(workdir), _interrupted_by_termination():  # one sweep per directory
        _prepare([by_name[n].configs[s] for n, s in runs], workdir)
        start = time.monotonic()
        for k, (name, seed) in enumerate(runs, start=1):
            tag = f"[{k}/{len(runs)}] {name} seed {seed}"
            record = _run(by_name[name], seed, workdir, budget_s, env, tag)
            left = sum(
                CONSTANT_VELOCITY_S
                if by_name[n].variant.kind == "constant_velocity"
                else budget_s + AFTER_BUDGET_S
                for n, _ in runs[k:]
            )
            so_far = f"{(time.monotonic() - start) / 60:.1f} min so far"
            if budget_s != NO_BUDGET:
                so_far += f", at most ~{left / 60:.0f} min left"
            print(f"{tag}: {_summary(record)} ({so_far})", flush=True)
            # The reports after every run: an interrupted sweep has the rows it finished.
            results = collect(workdir, chosen, seed_list, budget_s)
            write_reports(workdir, results, quiet=k < len(runs))
        if not runs:
            results = collect(workdir, chosen, seed_list, budget_s)
            write_reports(workdir, results)
    return results


@contextlib.contextmanager
def _interrupted_by_termination() -> Iterator[None]:
    """SIGTERM and SIGHUP interrupt the sweep as Ctrl-C does (``KeyboardInterrupt``): the run
    in progress is stopped with a checkpoint (``_stop``) and left unfinished, to be resumed
    by the next sweep. Without this, ``kill`` of the sweep (or a closed terminal) ends it at
    once and leaves its run training on alone, holding the run's directory. Only in the main
    thread (where Python runs signal handlers); the previous handlers come back after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = {s: signal.signal(s, interrupt) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _announce(workdir, chosen, runs, seeds, budget_s, default_budget, env) -> None:
    head = (
        f"sweep in {workdir}: {len(runs)} runs ({len(trained(chosen))} trained variants x "
        f"{seeds} seed(s) + baselines), "
    )
    if budget_s == NO_BUDGET:
        head += (
            "equal steps: every run trains its whole schedule, an interrupted one resumes from "
            "its last checkpoint"
        )
    else:
        head += (
            f"{budget_s / 60:g} min per training run, estimated "
            f"{estimate_minutes(chosen, seeds, budget_s):.0f} min"
        )
        if default_budget:
            head += f" (the default: the whole table in {SWEEP_MINUTES:g} min)"
    print(head, flush=True)
    for p in chosen:
        if p.unavailable:
            print(f"  {p.variant.name}: unavailable: {p.unavailable}", flush=True)
        elif p.same_as:
            print(f"  {p.variant.name}: the same config as {p.same_as}; its runs count", flush=True)
    if seeds < 2:
        print("  one seed: no spread in the table", flush=True)
    if budget_s != NO_BUDGET and (os.environ if env is None else env).get(
        "JAX_COMPILATION_CACHE_DIR"
    ):
        print(
            "  JAX_COMPILATION_CACHE_DIR is set: a run that finds its programs compiled gets "
            "more training steps within its budget",
            flush=True,
        )


def _run(
    planned: Planned,
    seed: int,
    workdir: str,
    budget_s: float,
    env: Mapping[str, str] | None,
    tag: str,
) -> dict[str, Any]:
    """The record of one run: the one in ``workdir`` if it finished, else a new one."""
    run_dir = os.path.join(workdir, "runs", planned.variant.name, f"seed_{seed}")
    config = planned.configs[seed]
    record = _finished(run_dir, config, tag, resume=budget_s == NO_BUDGET)
    if record is not None:
        return record
    if planned.variant.kind == "constant_velocity":
        print(f"{tag}: evaluating", flush=True)
        record = _constant_velocity_run(config, run_dir)
    else:
        what = "its whole schedule" if budget_s == NO_BUDGET else f"for {budget_s / 60:g} min"
        print(f"{tag}: training {what}", flush=True)
        record = _train_run(config, run_dir, budget_s, env)
    record.update(variant=planned.variant.name, seed=seed, budget_s=budget_s)
    record["config"] = config.to_dict()
    _write_json(os.path.join(run_dir, RUN_FILE), evaluation.json_safe(record))
    return record


def _finished(
    run_dir: str, config: ml_collections.ConfigDict, tag: str, resume: bool = False
) -> dict | None:
    """The record of a finished run of this config, or None after clearing an unfinished or
    crashed one (with ``resume``, an unfinished run's directory is kept: its training
    resumes from its last checkpoint)."""
    record_path = os.path.join(run_dir, RUN_FILE)
    if os.path.exists(record_path):
        with open(record_path) as f:
            record = json.load(f)
        diffs = outcome_differences(record["config"], config.to_dict())
        if diffs:
            raise ValueError(
                f"{record_path}: the run was made with another config than the sweep now "
                f"gives it: {'; '.join(diffs)}. Delete {run_dir} to run it again"
            )
        if record["status"] == "ok":
            print(f"{tag}: done before, skipped", flush=True)
            return record
        print(f"{tag}: crashed before ({record['error'][:200]}); running it again", flush=True)
    elif os.path.exists(run_dir) and resume:
        print(f"{tag}: unfinished run (the sweep was interrupted): resuming it", flush=True)
        return None
    elif os.path.exists(run_dir):
        print(f"{tag}: unfinished run (the sweep was interrupted): starting it afresh", flush=True)
    if os.path.exists(run_dir):
        shutil.rmtree(run_dir)
    return None


CONSTANT_VELOCITY_FILE = os.path.join("eval", "val_baseline_constant_velocity.json")


def _evaluation_of(run_dir: str) -> dict[str, Any] | None:
    """The val evaluation JSON of a finished run (a trained run's, named in its outcome, or
    the constant-velocity baseline's), or None where there is none."""
    path = os.path.join(run_dir, CONSTANT_VELOCITY_FILE)
    outcome = os.path.join(run_dir, OUTCOME_FILE)
    if os.path.exists(outcome):
        with open(outcome) as f:
            path = os.path.join(run_dir, json.load(f).get("eval_file", ""))
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        return json.load(f)


def _summary(record: Mapping[str, Any]) -> str:
    if record["status"] != "ok":
        return f"{record['status']}: {record.get('error', '')[:300]}"
    m = record["metrics"]["overall"]
    steps = f"{record['steps']} steps ({record['stop_reason']}), " if record["steps"] else ""
    return (
        f"{steps}{record['wall_clock_s']:.0f} s + eval {record['eval_s']:.0f} s; val minADE "
        f"{m['minADE']:.3f}, minFDE {m['minFDE']:.3f}, MR {m['MR']:.3f} "
        f"({m['num_targets']} targets)"
    )


def _prepare(configs: Sequence[ml_collections.ConfigDict], workdir: str) -> None:
    """Builds the train and val graphs of every seed (and data section) once, before any
    budget starts; the runs then read them from the shared cache."""
    done = set()
    for config in configs:
        key = json.dumps([config.seed, config.data.to_dict()], sort_keys=True)
        if key not in done:
            done.add(key)
            for split in ("train", "val"):
                run_config.load_split(config, workdir, split, progress=False)


def _train_run(
    config: ml_collections.ConfigDict,
    run_dir: str,
    budget_s: float,
    env: Mapping[str, str] | None,
) -> dict[str, Any]:
    """Trains and evaluates one run in a process of its own; its record."""
    os.makedirs(run_dir, exist_ok=True)
    _write_json(os.path.join(run_dir, SPEC_FILE), {"config": config.to_dict()})
    launched = time.time()
    cmd = [
        sys.executable,
        "-m",
        "hdgt_jax.commands.ablations",
        f"--run={run_dir}",
        f"--launched_at={launched!r}",
        f"--budget_s={budget_s!r}",
    ]
    child_env = {**(os.environ if env is None else env), "TQDM_MININTERVAL": "10"}
    # Generous: the budget plus the evaluation of a large val split (none without a budget).
    limit = None if budget_s == NO_BUDGET else budget_s + max(600.0, budget_s)
    # A resumed run's log goes on after the previous process's.
    with open(os.path.join(run_dir, LOG_FILE), "a") as log:
        proc = subprocess.Popen(cmd, cwd=REPO, env=child_env, stdout=log, stderr=subprocess.STDOUT)
        try:
            rc = proc.wait(timeout=limit)
        except subprocess.TimeoutExpired:
            _stop(proc)
            return _crashed(run_dir, f"did not finish within {limit:.0f} s (budget + evaluation)")
        except BaseException:  # the sweep itself is interrupted: leave the run unfinished
            _stop(proc)
            raise
    if rc != 0:
        what = "interrupted by a signal" if rc == _RUN_EXIT_INTERRUPTED else f"exit status {rc}"
        return _crashed(run_dir, what)
    try:
        with open(os.path.join(run_dir, OUTCOME_FILE)) as f:
            outcome = json.load(f)
        with open(os.path.join(run_dir, outcome["eval_file"])) as f:
            result = json.load(f)
    except (OSError, ValueError, KeyError) as e:
        return _crashed(run_dir, f"exit status 0 but no outcome ({type(e).__name__}: {e})")
    return {
        "status": "ok",
        **{
            k: outcome[k] for k in ("steps", "total_steps", "stop_reason", "wall_clock_s", "eval_s")
        },
        "metrics": metrics_of(result),
        "curve": val_curve(run_dir, outcome["steps"], result["minADE"]),
    }


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()  # the run checkpoints and exits
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _crashed(run_dir: str, what: str) -> dict[str, Any]:
    log = os.path.join(run_dir, LOG_FILE)
    return {"status": "crashed", "error": f"{what}; log {log}: {log_tail(log)}"}


def log_tail(path: str, lines: int = 8) -> str:
    """The last lines of a log, progress-bar redraws collapsed to their last state."""
    if not os.path.exists(path):
        return "(no log)"
    with open(path, errors="replace") as f:
        text = [line.rsplit("\r", 1)[-1].rstrip() for line in f.read().split("\n")]
    text = [line for line in text if line][-lines:]
    return " | ".join(text)[-2000:] if text else "(empty log)"


def _constant_velocity_run(config: ml_collections.ConfigDict, run_dir: str) -> dict[str, Any]:
    os.makedirs(run_dir, exist_ok=True)
    tic = time.monotonic()
    try:
        result = evaluation.evaluate(config, run_dir, baseline="constant_velocity", progress=False)
    except Exception:  # recorded and shown in the reports, like a crashed training run
        return {"status": "crashed", "error": traceback.format_exc()[-1500:]}
    return {
        "status": "ok",
        "steps": 0,
        "total_steps": 0,
        "stop_reason": "no training",
        "wall_clock_s": 0.0,
        "eval_s": time.monotonic() - tic,
        "metrics": metrics_of(result),
        "curve": [],
    }


def metrics_of(result: Mapping[str, Any]) -> dict[str, dict[str, float]]:
    """The generic metrics of an evaluation JSON: overall, every agent type with targets and
    every trajectory type with targets (``trajectory/<type>``)."""
    keys = (*METRICS, "num_targets")
    out = {"overall": {k: result[k] for k in keys}}
    for group in GROUPS[1:]:
        values = result.get(group)
        if values and values.get("num_targets", 0) > 0:
            out[group] = {k: values[k] for k in keys}
    by_type = result.get("trajectory_types", {})
    for name, group in zip(TRAJECTORY_TYPES, TRAJECTORY_GROUPS, strict=True):
        if by_type.get(name, {}).get("num_targets", 0) > 0:
            out[group] = {k: by_type[name][k] for k in keys}
    return out


def val_curve(run_dir: str, final_step: int, final_min_ade: float) -> list[list[float]]:
    """[step, val minADE] of the run's evaluations (``metrics.jsonl``), ending with the final
    evaluation of the latest checkpoint."""
    rows = read_metrics(os.path.join(run_dir, "metrics.jsonl"))
    curve = [[r["step"], r["val/overall/minADE"]] for r in rows if "val/overall/minADE" in r]
    if not curve or curve[-1][0] != final_step:
        curve.append([final_step, final_min_ade])
    return curve


# ----------------------------------------------------------------------------------------
# One run (its own process)
# ----------------------------------------------------------------------------------------


class _Budget:
    """Within the block, SIGTERM to this process at ``deadline`` (``time.time()``): the
    training loop answers it with a checkpoint and a return. A budget signal that arrives
    after training is ignored; any other SIGTERM outside the loop interrupts."""

    def __init__(self, deadline: float):
        self.deadline = deadline
        self.fired = False
        self._timer: threading.Timer | None = None

    def _fire(self) -> None:
        self.fired = True
        os.kill(os.getpid(), signal.SIGTERM)

    def _outside_loop(self, signum: int, frame: Any) -> None:
        if not self.fired:
            raise KeyboardInterrupt(signal.Signals(signum).name)

    def __enter__(self) -> _Budget:
        signal.signal(signal.SIGTERM, self._outside_loop)
        delay = max(self.deadline - time.time(), _MIN_SIGNAL_DELAY_S)
        self._timer = threading.Timer(delay, self._fire)
        self._timer.daemon = True
        self._timer.start()
        return self

    def __exit__(self, *exc) -> None:
        self._timer.cancel()


def run_one(run_dir: str, launched_at: float, budget_s: float) -> int:
    """Trains the run of ``run_dir/spec.json`` until its budget is spent or its schedule ends
    (``NO_BUDGET``: until its schedule ends, resuming a checkpoint there), then evaluates the
    latest checkpoint on val; writes ``outcome.json``. Returns the exit status
    (``_RUN_EXIT_INTERRUPTED`` when another signal stopped the training)."""
    with open(os.path.join(run_dir, SPEC_FILE)) as f:
        spec = json.load(f)
    config = ml_collections.ConfigDict(spec["config"])
    if budget_s == NO_BUDGET:
        config.train.time_limit_minutes = 0.0  # the schedule follows the steps
        state = train_loop.train_and_evaluate(config, run_dir)
        spent = False
    else:
        deadline = launched_at + budget_s
        # The learning-rate schedule follows the clock and decays to 0 at the budget's end
        # (``train.time_limit_minutes``); the budget signal stays as the backstop.
        config.train.time_limit_minutes = max(deadline - time.time(), 1e-3) / 60.0
        with _Budget(deadline) as budget:
            state = train_loop.train_and_evaluate(config, run_dir)
        spent = budget.fired or time.time() >= deadline
    wall = time.time() - launched_at
    steps = int(np.asarray(state.step))
    _, train_split = run_config.load_split(config, run_dir, "train", progress=False)
    total = run_config.schedule(config, len(train_split)).total_steps
    reason = "schedule" if steps >= total else "budget" if spent else "interrupted"
    # Without a budget, the wall clock is this process's (a resumed run's earlier ones are
    # in its log).
    outcome = {"steps": steps, "total_steps": total, "stop_reason": reason, "wall_clock_s": wall}
    if reason == "interrupted":
        _write_json(os.path.join(run_dir, OUTCOME_FILE), outcome)
        return _RUN_EXIT_INTERRUPTED
    tic = time.monotonic()
    # The MLP too: its run's checkpoint evaluated as a model is ``evaluate.py --baseline mlp``.
    evaluation.evaluate(config, run_dir, checkpoint="latest", split="val", progress=False)
    outcome.update(eval_s=time.monotonic() - tic, eval_file=os.path.join("eval", "val_latest.json"))
    _write_json(os.path.join(run_dir, OUTCOME_FILE), outcome)
    return 0


def _write_json(path: str, tree: Any) -> None:
    with open(path, "w") as f:
        json.dump(tree, f, indent=2)


# ----------------------------------------------------------------------------------------
# Reports (the runs' records collected here; tables and plots in ``ablation_reports``)
# ----------------------------------------------------------------------------------------


def collect(
    workdir: str, chosen: Sequence[Planned], seeds: Sequence[int], budget_s: float
) -> dict[str, Any]:
    """``results.json``: every variant of this invocation and every other one with records
    in ``workdir``, in table order, with its runs and their mean and spread."""
    names = {p.variant.name for p in chosen}
    runs_dir = os.path.join(workdir, "runs")
    recorded = set(os.listdir(runs_dir)) if os.path.isdir(runs_dir) else set()
    # Runs of other invocations (other --variants or --seeds) are reported too.
    base = _base_of(workdir)
    planned = plan(base, list(seeds), run_config.cache_dir(base, workdir))
    variants = []
    for p in planned:
        if p.variant.name not in names and p.run_name not in recorded:
            continue
        entry: dict[str, Any] = {
            "variant": p.variant.name,
            "kind": p.variant.kind,
            "description": p.variant.description,
            "overrides": dict(p.variant.overrides),
        }
        if p.unavailable:
            entry.update(status="unavailable", reason=f"unavailable: {p.unavailable}", runs=[])
            variants.append(entry)
            continue
        runs = _records(os.path.join(runs_dir, p.run_name))
        entry.update(status="ran" if runs else "not run", same_as=p.same_as or None, runs=runs)
        entry["summary"] = summarise([r for r in runs if r["status"] == "ok"])
        variants.append(entry)
    return {
        "budget_minutes": budget_s / 60.0,
        "seeds": sorted({r["seed"] for v in variants for r in v["runs"]}),
        "miss_threshold_m": float(_base_of(workdir).train.miss_threshold_m),
        "variants": variants,
    }


def _base_of(workdir: str) -> ml_collections.ConfigDict:
    with open(os.path.join(workdir, SWEEP_FILE)) as f:
        return ml_collections.ConfigDict(json.load(f)["config"])


def _records(variant_dir: str) -> list[dict[str, Any]]:
    if not os.path.isdir(variant_dir):
        return []
    out = []
    for name in sorted(os.listdir(variant_dir)):
        path = os.path.join(variant_dir, name, RUN_FILE)
        if os.path.exists(path):
            with open(path) as f:
                record = json.load(f)
            record.pop("config", None)  # the base config and overrides say it
            # A finished run's metrics as this build reads its evaluation (e.g. groups added
            # since, after a re-evaluation with ``evaluate.py``).
            result = _evaluation_of(os.path.join(variant_dir, name))
            if record["status"] == "ok" and result is not None:
                record["metrics"] = metrics_of(result)
            out.append(record)
    return sorted(out, key=lambda r: r["seed"])
