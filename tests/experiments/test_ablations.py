"""The ablation sweep (``python -m hdgt_jax.commands.ablations``): a budget-stopped tiny
run and the constant-velocity baseline give reports with comparable numbers, a switch the
config lacks is reported as unavailable, finished runs are skipped on a re-run and a crashed
run is reported and retried.

The trained variant of the smoke run is the MLP baseline: its runs take the same path as
HDGT's (a process of its own, ``train_and_evaluate`` stopped by the budget, ``evaluate`` of
the latest checkpoint) and compile in seconds, where a tiny HDGT's train step alone takes
tens of seconds to compile on 2 cores.
"""

from __future__ import annotations

import functools
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import pytest

from configs import default, tiny
from hdgt_jax import evaluation
from hdgt_jax.experiments import ablation_reports, variants
from hdgt_jax.experiments import sweep as sweep_lib
from tests.conftest import run_script

_BUDGET_MINUTES = 0.05  # 3 s from the process start: spent before the first step compiles


# Where every switch of the table exists, the sweep runs on the tiny config without this
# variant's field (one only the HDGT constructor reads, which then takes its default).
_FALLBACK = ("relative_edge", "model.edge_features")


def _missing_switch() -> tuple[str, str, bool]:
    """(variant, field, dropped): the first variant whose switch the tiny config lacks (yet),
    else ``_FALLBACK`` with dropped=True (the sweep's config drops that field)."""
    config = tiny.get_config()
    for variant in variants.VARIANTS:
        missing = [f for f in variant.overrides if not variants.has_field(config, f)]
        if missing:
            return variant.name, missing[0], False
    assert variants.has_field(config, _FALLBACK[1]), _FALLBACK
    return (*_FALLBACK, True)


_UNAVAILABLE, _MISSING_FIELD, _DROPPED = _missing_switch()
_VARIANTS = ["constant_velocity", "mlp", _UNAVAILABLE]


def _tiny_config():
    config = tiny.get_config()
    config.train.num_steps = 4
    config.train.eval_every = 2
    if _DROPPED:
        section, field = _MISSING_FIELD.split(".")
        del config[section][field]
    return config


# The same base config for the sweep's command line (a config file reads no test module).
_DROPPED_CONFIG = f"""from configs import tiny


def get_config():
    config = tiny.get_config()
    del config.{_MISSING_FIELD.split(".")[0]}["{_MISSING_FIELD.split(".")[1]}"]
    return config
"""


@pytest.fixture(scope="module")
def sweep(tmp_path_factory, subprocess_env):
    """(workdir, output) of a one-seed sweep of the tiny config: the MLP stopped by its
    budget, constant velocity, and a variant whose switch the config lacks."""
    workdir = tmp_path_factory.mktemp("ablations") / "sweep"
    config_file = "configs/tiny.py"
    if _DROPPED:
        config_file = str(workdir.parent / "tiny_without_switch.py")
        with open(config_file, "w") as f:
            f.write(_DROPPED_CONFIG)
    proc = run_script(
        "-m",
        "hdgt_jax.commands.ablations",
        f"--workdir={workdir}",
        f"--config={config_file}",
        "--config.train.num_steps=4",
        "--config.train.eval_every=2",
        f"--variants={','.join(_VARIANTS)}",
        "--seeds=1",
        f"--budget-minutes={_BUDGET_MINUTES}",
        env=subprocess_env,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return workdir, proc.stdout


def _finite(value) -> bool:
    return isinstance(value, int | float) and math.isfinite(value)


def test_reports_hold_finite_numbers_on_the_same_targets(sweep):
    workdir, _ = sweep
    results = json.loads((workdir / "results.json").read_text())
    by_name = {v["variant"]: v for v in results["variants"]}
    assert list(by_name) == [_UNAVAILABLE, "mlp", "constant_velocity"]  # table order
    targets = set()
    for name in ("mlp", "constant_velocity"):
        (run,) = by_name[name]["runs"]
        assert run["status"] == "ok" and run["seed"] == 0
        overall = run["metrics"]["overall"]
        for key in ("minADE", "minFDE", "MR", "brier_minFDE"):
            assert _finite(overall[key]), (name, key, overall[key])
        assert run["metrics"]["vehicle"]["num_targets"] > 0  # per-type groups with targets
        # Every target in exactly one trajectory type.
        kinds = [v for g, v in run["metrics"].items() if g.startswith("trajectory/")]
        assert kinds and sum(v["num_targets"] for v in kinds) == overall["num_targets"]
        targets.add(overall["num_targets"])
        summary = by_name[name]["summary"]["overall"]
        assert summary["minADE"] == {"mean": overall["minADE"], "std": 0.0, "n": 1}
    assert len(targets) == 1 and targets.pop() > 0
    table = (workdir / "results.md").read_text()
    for name in ("mlp", "constant_velocity"):
        row = next(line for line in table.splitlines() if line.startswith(f"| {name} |"))
        minade = by_name[name]["runs"][0]["metrics"]["overall"]["minADE"]
        assert f"{minade:.3f}" in row
    by_type = table.split("## minADE (m) by trajectory type")[1]
    for name in ("mlp", "constant_velocity"):
        row = next(line for line in by_type.splitlines() if line.startswith(f"| {name} |"))
        group = next(g for g in by_name[name]["runs"][0]["metrics"] if g.startswith("traj"))
        minade = by_name[name]["runs"][0]["metrics"][group]["minADE"]
        assert f"{minade:.3f}" in row, (group, row)
    png = (workdir / "val_curves.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 5000


def test_the_budget_stops_training_and_the_checkpoint_is_evaluated(sweep):
    workdir, _ = sweep
    run = json.loads((workdir / "runs" / "mlp" / "seed_0" / "run.json").read_text())
    assert run["stop_reason"] == "budget"
    # The signal came while the first step compiled: the loop stops after that step.
    assert 1 <= run["steps"] < run["total_steps"] == 4
    assert run["wall_clock_s"] >= 60 * _BUDGET_MINUTES
    evaluated = json.loads(
        (workdir / "runs" / "mlp" / "seed_0" / "eval" / "val_latest.json").read_text()
    )
    assert evaluated["step"] == run["steps"]
    assert run["metrics"]["overall"]["minADE"] == evaluated["minADE"]
    assert run["curve"][-1] == [run["steps"], evaluated["minADE"]]
    trained = json.loads((workdir / "runs" / "mlp" / "seed_0" / "config.json").read_text())
    assert trained["model"]["name"] == "mlp"
    assert trained["model"]["num_modes"] == tiny.get_config().model.num_modes  # the HDGTs' K
    assert trained["data"]["cache_dir"] == str(workdir / "cache")  # graphs built once


def test_a_missing_switch_is_reported_unavailable(sweep):
    workdir, out = sweep
    results = json.loads((workdir / "results.json").read_text())
    (entry,) = [v for v in results["variants"] if v["variant"] == _UNAVAILABLE]
    reason = f"unavailable: config has no field {_MISSING_FIELD}"
    assert (entry["status"], entry["reason"], entry["runs"]) == ("unavailable", reason, [])
    assert f"{_UNAVAILABLE}: {reason}" in out
    assert reason in (workdir / "results.md").read_text()
    assert not (workdir / "runs" / _UNAVAILABLE).exists()


def test_a_rerun_skips_finished_runs_and_refuses_other_settings(sweep, capsys):
    workdir, _ = sweep
    record = workdir / "runs" / "mlp" / "seed_0" / "run.json"
    before = (record.stat().st_mtime_ns, record.read_text())
    sweep_lib.run_sweep(
        str(workdir), _tiny_config(), seeds=1, budget_minutes=_BUDGET_MINUTES, variants=_VARIANTS
    )
    assert "mlp seed 0: done before, skipped" in capsys.readouterr().out
    assert (record.stat().st_mtime_ns, record.read_text()) == before
    # A finished run's metrics are read again from its evaluation (e.g. after a re-evaluation
    # that adds groups): the reports follow it.
    evaluated = workdir / "runs" / "mlp" / "seed_0" / "eval" / "val_latest.json"
    original = evaluated.read_text()
    try:
        evaluated.write_text(json.dumps({**json.loads(original), "minADE": 123.0}))
        results = sweep_lib.run_sweep(
            str(workdir), _tiny_config(), seeds=1, budget_minutes=_BUDGET_MINUTES, variants=["mlp"]
        )
        (run,) = results["variants"][0]["runs"]
        assert run["metrics"]["overall"]["minADE"] == 123.0
    finally:
        evaluated.write_text(original)
        sweep_lib.run_sweep(
            str(workdir),
            _tiny_config(),
            seeds=1,
            budget_minutes=_BUDGET_MINUTES,
            variants=_VARIANTS,
        )
    with pytest.raises(ValueError, match="budget: 0.05 min -> 0.1 min"):
        sweep_lib.run_sweep(
            str(workdir), _tiny_config(), seeds=1, budget_minutes=0.1, variants=_VARIANTS
        )
    other = _tiny_config()
    other.model.hidden = 8
    with pytest.raises(ValueError, match="model.hidden: 16 -> 8"):
        sweep_lib.run_sweep(
            str(workdir), other, seeds=1, budget_minutes=_BUDGET_MINUTES, variants=_VARIANTS
        )


def _copy_sweep(src, dst, seed: int, scale: float, **config_changes):
    """The reports of ``src`` as a sweep of base seed ``seed`` whose runs' minADE is scaled
    by ``scale`` (``config_changes``: "section.field" -> value in its base config)."""
    dst.mkdir(parents=True)
    settings = json.loads((src / "sweep.json").read_text())
    settings["config"]["seed"] = seed
    for key, value in config_changes.items():
        section, field = key.split(".")
        settings["config"][section][field] = value
    (dst / "sweep.json").write_text(json.dumps(settings))
    results = json.loads((src / "results.json").read_text())
    for v in results["variants"]:
        for run in v["runs"]:
            run["seed"] = seed
            run["metrics"]["overall"]["minADE"] *= scale
    results["seeds"] = [seed]
    (dst / "results.json").write_text(json.dumps(results))


def test_sweeps_of_other_seeds_merge_into_one_report_and_others_are_refused(sweep, tmp_path):
    """``--merge``: the reports of sweeps of one base config and other seeds (run on other
    machines, say) as one, the mean and spread over all their runs; other settings or a seed
    run twice are errors that name them."""
    workdir, _ = sweep
    second = tmp_path / "seed_1"
    _copy_sweep(workdir, second, seed=1, scale=2.0, **{"data.cache_dir": "/elsewhere/cache"})
    out = tmp_path / "merged"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_", "JAX_"))}
    proc = run_script(
        "-m", "hdgt_jax.commands.ablations", f"--workdir={out}",
        f"--merge={workdir},{second}", env=env,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    merged = json.loads((out / "results.json").read_text())
    original = json.loads((workdir / "results.json").read_text())
    assert merged["seeds"] == [0, 1]
    by_name = {v["variant"]: v for v in merged["variants"]}
    assert list(by_name) == [v["variant"] for v in original["variants"]]
    assert by_name[_UNAVAILABLE]["status"] == "unavailable"
    for name in ("mlp", "constant_velocity"):
        seed0 = {v["variant"]: v for v in original["variants"]}[name]["runs"][0]
        value = seed0["metrics"]["overall"]["minADE"]
        runs = by_name[name]["runs"]
        assert [r["seed"] for r in runs] == [0, 1]
        stat = by_name[name]["summary"]["overall"]["minADE"]
        assert stat["n"] == 2
        assert stat["mean"] == pytest.approx(1.5 * value)
        assert stat["std"] == pytest.approx(value / math.sqrt(2))  # of (v, 2v), ddof=1
        row = next(ln for ln in (out / "results.md").read_text().splitlines()
                   if ln.startswith(f"| {name} |"))  # fmt: skip
        assert f"{1.5 * value:.3f} ± {value / math.sqrt(2):.3f}" in row
    assert (out / "val_curves.png").read_bytes().startswith(b"\x89PNG")
    assert (out / "sweep.json").read_text() == (workdir / "sweep.json").read_text()
    # Merged reports merge again; a seed in two sweeps, other settings: errors naming them.
    third = tmp_path / "seed_2"
    _copy_sweep(workdir, third, seed=2, scale=3.0)
    again = ablation_reports.merge([str(out), str(third)])
    assert again["seeds"] == [0, 1, 2]
    with pytest.raises(ValueError, match="variant mlp seed 0 is in both"):
        ablation_reports.merge([str(workdir), str(out)])
    wider = tmp_path / "wider"
    _copy_sweep(workdir, wider, seed=1, scale=1.0, **{"model.hidden": 8})
    with pytest.raises(ValueError, match="model.hidden: 16 -> 8"):
        ablation_reports.merge([str(workdir), str(wider)])
    with pytest.raises(ValueError, match="not a sweep directory"):
        ablation_reports.merge([str(workdir), str(tmp_path)])


def test_unfinished_and_crashed_runs_are_run_again_and_crashes_reported(
    tmp_path, monkeypatch, capsys
):
    workdir = tmp_path / "sweep"
    leftover = workdir / "runs" / "constant_velocity" / "seed_0" / "eval" / "partial.json"
    leftover.parent.mkdir(parents=True)
    leftover.write_text("{")  # a run the sweep was interrupted in: started afresh
    real = evaluation.evaluate

    def broken(*args, **kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(evaluation, "evaluate", broken)
    results = sweep_lib.run_sweep(
        str(workdir), _tiny_config(), seeds=1, budget_minutes=1, variants=["constant_velocity"]
    )
    (run,) = results["variants"][0]["runs"]
    assert run["status"] == "crashed" and "disk on fire" in run["error"]
    assert "unfinished run (the sweep was interrupted)" in capsys.readouterr().out
    assert not leftover.exists()
    assert results["variants"][0]["summary"] == {}
    table = (workdir / "results.md").read_text()
    assert "| constant_velocity | " in table and "0 (1 crashed)" in table
    assert "## Crashed runs" in table and "disk on fire" in table
    monkeypatch.setattr(evaluation, "evaluate", real)
    results = sweep_lib.run_sweep(
        str(workdir), _tiny_config(), seeds=1, budget_minutes=1, variants=["constant_velocity"]
    )
    assert "crashed before" in capsys.readouterr().out
    (run,) = results["variants"][0]["runs"]
    assert run["status"] == "ok" and _finite(run["metrics"]["overall"]["minADE"])


def test_sweeps_of_one_dataset_share_the_cache_the_base_config_names(tmp_path, capsys):
    """``data.cache_dir`` in the base config is where the graphs go (not ``DIR/cache``): a
    second sweep (another lever, other seeds) reads the first one's graphs."""
    shared = tmp_path / "graphs"
    config = _tiny_config()
    config.data.cache_dir = str(shared)
    outputs = []
    for name in ("first", "second"):
        results = sweep_lib.run_sweep(
            str(tmp_path / name), config, seeds=1, budget_minutes=1,
            variants=["constant_velocity"],
        )  # fmt: skip
        (run,) = results["variants"][0]["runs"]
        assert run["status"] == "ok" and _finite(run["metrics"]["overall"]["minADE"])
        assert not (tmp_path / name / "cache").exists()
        outputs.append(capsys.readouterr().out)
    built = sorted(p.name.split("-")[0] for p in shared.iterdir() if "-" in p.name)
    assert built == ["train", "val"], sorted(p.name for p in shared.iterdir())
    assert outputs[0].count(f"built cache {shared}") == 2
    assert "built cache" not in outputs[1] and f"reused cache {shared}" in outputs[1]


def test_the_default_budget_fits_the_whole_table_into_90_minutes():
    config = default.get_config()
    seeds = [0, 1]
    planned = sweep_lib.plan(config, seeds, "cache")
    by_name = {p.variant.name: p for p in planned}
    assert list(by_name) == [v.name for v in variants.VARIANTS]
    for p in planned:
        if p.unavailable:  # declared, not faked: the field is really missing
            missing = [f for f in p.variant.overrides if not variants.has_field(config, f)]
            assert p.unavailable == f"config has no field {missing[0]}" and not p.configs
    assert by_name["layers_3"].same_as == "full"  # the default has 3 layers: no second copy
    assert by_name["layers_1"].configs[1].model.num_layers == 1
    assert by_name["mlp"].configs[0].model.name == "mlp"
    assert by_name["mlp"].configs[0].model.num_modes == config.model.num_modes
    assert [c.seed for c in by_name["gcn"].configs.values()] == seeds
    budget = sweep_lib.default_budget_s(planned, len(seeds))
    # fully_connected builds graphs of its own (data.semantic_edges): twice the preparation.
    assert sweep_lib.data_sections(planned) == 2
    runs = len(sweep_lib.trained(planned)) * len(seeds)
    assert runs >= 2 * 9  # 8 HDGT variants (layers_3 is full) and the MLP, two seeds each
    assert 60 <= budget and sweep_lib.estimate_minutes(planned, len(seeds), budget) <= 90
    with pytest.raises(ValueError, match="unknown variant"):
        sweep_lib.select(planned, ["full", "nope"])
    assert os.path.exists(os.path.join(sweep_lib.REPO, "configs", "default.py"))


def test_an_equal_steps_sweep_trains_whole_schedules_and_resumes_an_unfinished_run(
    tmp_path, capsys, subprocess_env, monkeypatch
):
    """``--budget-minutes=0``: no time limit, the run trains its schedule; a run the sweep
    was interrupted in goes on from its last checkpoint instead of starting again. The
    reports are written after every run, so an interrupted sweep has its finished rows."""
    workdir = tmp_path / "sweep"
    config = _tiny_config()
    config.train.checkpoint_every = 2
    # The smoke sweep's compilation cache: its MLP programs are these runs' too.
    sweep = functools.partial(
        sweep_lib.run_sweep,
        seeds=1,
        budget_minutes=0,
        variants=["mlp", "constant_velocity"],
        env=subprocess_env,
    )
    real_run = sweep_lib._run

    def interrupted_at_the_baseline(planned, *args, **kwargs):
        if planned.variant.kind == "constant_velocity":
            raise KeyboardInterrupt
        return real_run(planned, *args, **kwargs)

    monkeypatch.setattr(sweep_lib, "_run", interrupted_at_the_baseline)
    with pytest.raises(KeyboardInterrupt):
        sweep(str(workdir), config)
    rows: dict[str, str] = {}  # variant -> its row of the first table
    for line in (workdir / "results.md").read_text().splitlines():
        if line.startswith("| "):
            rows.setdefault(line.split(" | ")[0][2:], line)
    assert "| 1 | 4 |" in rows["mlp"]  # one run of 4 steps
    assert rows["constant_velocity"].split(" | ")[2] == "0"  # not run yet
    monkeypatch.setattr(sweep_lib, "_run", real_run)
    results = sweep(str(workdir), config)
    assert "mlp seed 0: done before, skipped" in capsys.readouterr().out
    (run,) = results["variants"][0]["runs"]
    assert results["variants"][1]["runs"][0]["status"] == "ok"  # the baseline
    assert run["status"] == "ok" and run["steps"] == run["total_steps"] == 4
    assert run["stop_reason"] == "schedule" and [s for s, _ in run["curve"]] == [2, 4]
    assert "equal steps" in (workdir / "results.md").read_text()
    # Interrupted after the step-2 checkpoint: its record and later checkpoints are gone.
    run_dir = workdir / "runs" / "mlp" / "seed_0"
    for name in (sweep_lib.RUN_FILE, sweep_lib.OUTCOME_FILE):
        (run_dir / name).unlink()
    for ckpt in (run_dir / "checkpoints" / "periodic").iterdir():
        if ckpt.name != "2":
            shutil.rmtree(ckpt)
    capsys.readouterr()
    resumed = sweep(str(workdir), config)
    assert "unfinished run (the sweep was interrupted): resuming it" in capsys.readouterr().out
    (again,) = resumed["variants"][0]["runs"]
    assert again["status"] == "ok" and again["steps"] == 4
    log = (run_dir / sweep_lib.LOG_FILE).read_text()
    assert "at step 2" in log.split("resumed from")[-1][:400], log[-2000:]
    assert again["metrics"]["overall"] == pytest.approx(run["metrics"]["overall"])
    with pytest.raises(ValueError, match="0 for equal steps"):
        sweep_lib.run_sweep(str(workdir), config, seeds=1, budget_minutes=-1, variants=["mlp"])


def test_terminating_the_sweep_stops_its_run_and_leaves_it_to_resume(tmp_path, monkeypatch):
    """``kill`` (SIGTERM) of the sweep stops the run process it waits on, as Ctrl-C does,
    instead of ending the sweep alone and leaving the run training on, holding its directory
    (the next sweep then found the run's lock held and recorded a crash). The run is left
    unfinished, for the next sweep to resume, and the previous SIGTERM handler comes back."""
    started: list[subprocess.Popen] = []
    real_popen = subprocess.Popen

    def sleeper(cmd, **kwargs):  # a run process that would train on for minutes
        started.append(real_popen([sys.executable, "-c", "import time; time.sleep(300)"], **kwargs))
        return started[-1]

    monkeypatch.setattr(sweep_lib.subprocess, "Popen", sleeper)

    def terminate_once_the_run_started():
        deadline = time.monotonic() + 120
        while not started and time.monotonic() < deadline:
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGTERM)

    def not_the_sweep(signum, frame):
        raise AssertionError("SIGTERM reached the handler from before the sweep")

    previous = signal.signal(signal.SIGTERM, not_the_sweep)
    try:
        threading.Thread(target=terminate_once_the_run_started, daemon=True).start()
        with pytest.raises(KeyboardInterrupt, match="SIGTERM"):
            sweep_lib.run_sweep(
                str(tmp_path / "sweep"), _tiny_config(), seeds=1, budget_minutes=0, variants=["mlp"]
            )
        assert signal.getsignal(signal.SIGTERM) is not_the_sweep
    finally:
        signal.signal(signal.SIGTERM, previous)
    (run,) = started
    assert run.returncode is not None  # stopped and waited for, not left running
    run_dir = tmp_path / "sweep" / "runs" / "mlp" / "seed_0"
    assert run_dir.is_dir() and not (run_dir / sweep_lib.RUN_FILE).exists()  # unfinished


def test_a_moved_cache_keeps_finished_runs_and_other_settings_are_refused(tmp_path, capsys):
    """Where the graphs are cached, how many processes build them and how often the run logs
    change nothing a run computes: a sweep continued with them changed keeps its settings and
    skips its finished runs. Any other field is refused, by name, for the sweep and the run."""
    base = _tiny_config()
    moved = _tiny_config()
    moved.data.cache_dir = str(tmp_path / "elsewhere")
    moved.data.num_workers = 2
    moved.train.log_every = 1
    other = _tiny_config()
    other.optim.learning_rate = 3e-3
    sweep_dir = str(tmp_path / "sweep")
    sweep_lib.check_sweep_file(sweep_dir, 60.0, base)
    sweep_lib.check_sweep_file(sweep_dir, 60.0, moved)
    with pytest.raises(ValueError, match=r"optim\.learning_rate: 0\.0005 -> 0\.003"):
        sweep_lib.check_sweep_file(sweep_dir, 60.0, other)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    record = {"status": "ok", "config": base.to_dict()}
    (run_dir / sweep_lib.RUN_FILE).write_text(json.dumps(record))
    assert sweep_lib._finished(str(run_dir), moved, "[1/1] full seed 0") == record
    assert "done before, skipped" in capsys.readouterr().out
    with pytest.raises(ValueError, match=r"optim\.learning_rate.*Delete"):
        sweep_lib._finished(str(run_dir), other, "[1/1] full seed 0")
