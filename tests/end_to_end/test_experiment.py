"""End to end on configs/tiny.py: train.py and evaluate.py write every promised file, and bad
configs, data and losses stop with clear errors. Resuming (after crashes, signals and damage,
bit-identical to an uninterrupted run) is tested in ``test_faults.py``.

The runs go through the command-line entry points in subprocesses that share one persistent
XLA compilation cache and one tiny run with ``test_faults.py`` (``conftest.py``).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
import pytest

from configs import mlp_baseline, tiny
from hdgt_jax import evaluation, run_config, train_loop
from hdgt_jax.data.cache import store as cache_store
from tests.conftest import run_script

REPO = Path(__file__).resolve().parents[2]
STEPS = 8  # tiny: num_steps 8, log and evaluate every 2, checkpoint every 4


def _state(workdir: Path, step: int, kind: str = "periodic"):
    """The train-state tree of a checkpoint, as nested dicts of numpy arrays."""
    with ocp.StandardCheckpointer() as ckptr:
        return ckptr.restore(workdir / "checkpoints" / kind / str(step) / "state")


def _steps(workdir: Path, kind: str = "periodic") -> list[int]:
    return sorted(
        int(p.name) for p in (workdir / "checkpoints" / kind).iterdir() if p.name.isdigit()
    )


@pytest.fixture(scope="module")
def trained(tiny_run, subprocess_env):
    workdir, train = tiny_run
    evaluation = run_script(
        "evaluate.py", f"--workdir={workdir}", "--checkpoint=best", env=subprocess_env
    )
    assert evaluation.returncode == 0, evaluation.stderr[-5000:]
    return workdir, train, evaluation


def test_training_writes_config_metrics_tensorboard_plots_and_checkpoints(trained):
    workdir, train, _ = trained
    assert json.loads((workdir / "config.json").read_text()) == tiny.get_config().to_dict()
    assert "constant-velocity baseline on val: minADE" in train.stdout

    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [0, 2, 4, 6, 8]
    assert {"baseline/val/overall/minADE", "baseline/val/overall/minFDE"} <= set(rows[0])
    for row in rows[1:]:
        for key in ("loss", "reg_loss", "cls_loss", "lr", "grad_norm", "scenes_per_s", "minADE"):
            assert f"train/{key}" in row, (key, row)
    for row in rows[1:]:
        assert {f"val/overall/{m}" for m in ("minADE", "minFDE", "MR", "brier_minFDE")} <= set(row)
        assert "val/vehicle/minADE" in row
    for row in rows:
        for key, value in row.items():
            assert math.isfinite(value), (row["step"], key, value)
    assert rows[1]["train/lr"] < rows[2]["train/lr"]  # warm-up

    events = list((workdir / "tensorboard").glob("events.out.tfevents.*"))
    assert events and events[0].stat().st_size > 1000
    assert (workdir / "plots" / "curves.png").stat().st_size > 10_000
    for step in (2, 4, 6, 8):
        plots = list((workdir / "plots").glob(f"pred_{step}_*.png"))
        assert len(plots) == tiny.get_config().train.num_eval_plot_scenes
    assert _steps(workdir) == [4, 8]
    # The best checkpoint is the evaluation with the lowest minFDE, checkpoint step or not.
    best = min(rows[1:], key=lambda r: r["val/overall/minFDE"])["step"]
    assert _steps(workdir, "best") == [best]
    for leaf in jax.tree.leaves(_state(workdir, STEPS)["flat_params"]):
        assert np.isfinite(leaf).all()


def test_evaluate_writes_metrics_and_predictions(trained):
    workdir, _, evaluation = trained
    assert "minADE" in evaluation.stdout and "vehicle" in evaluation.stdout
    result = json.loads((workdir / "eval" / "val_best.json").read_text())
    for key in ("minADE", "minFDE", "MR", "brier_minFDE", "num_targets"):
        assert math.isfinite(result[key])
    assert result["vehicle"]["num_targets"] == result["num_targets"] > 0  # vehicles only
    assert result["pedestrian"] == {**result["pedestrian"], "num_targets": 0, "minADE": None}
    # Same parameters, same data: the numbers logged at the best step during training.
    best = _steps(workdir, "best")[0]
    assert result["step"] == best
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    logged = next(r for r in rows if r["step"] == best)
    for key in ("minADE", "minFDE", "MR", "brier_minFDE"):
        assert result[key] == pytest.approx(logged[f"val/overall/{key}"], rel=1e-5)

    pred = np.load(workdir / "eval" / "val_best.npz")
    config = tiny.get_config()
    val = cache_store.load_cache(next((workdir / "cache").glob("val-*")).as_posix())
    num_targets = int(val.arrays["agent_is_target"].sum())
    k, f = config.model.num_modes, 30
    assert pred["trajectories"].shape == (num_targets, k, f, 2)
    assert pred["probabilities"].shape == (num_targets, k)
    assert pred["scene_id"].shape == pred["agent_id"].shape == (num_targets,)
    assert set(pred["scene_id"]) <= set(val.scene_ids)
    assert np.isfinite(pred["trajectories"]).all()
    np.testing.assert_allclose(pred["probabilities"].sum(-1), 1.0, rtol=1e-5)
    assert (np.diff(pred["probabilities"], axis=-1) <= 0).all()  # most likely first


def test_resume_refuses_a_config_that_changes_the_model_or_the_data(trained):
    workdir, _, _ = trained
    config = tiny.get_config()
    config.model.hidden = 32
    config.data.max_agents = 7
    config.train.num_steps = 12  # allowed: extends the run
    with pytest.raises(ValueError, match="cannot resume") as err:
        train_loop.train_and_evaluate(config, str(workdir))
    message = str(err.value)
    assert "2 field(s)" in message
    assert "model.hidden: 16 -> 32" in message and "data.max_agents: 6 -> 7" in message
    assert "train.num_steps:" not in message


def test_a_run_saved_before_a_field_existed_resumes_with_that_fields_old_value(trained, tmp_path):
    """A config.json without a field added since (``run_config.LATER_FIELDS``) compares as
    that field's old value: the run resumes unless the field is given another value."""
    workdir, _, _ = trained
    saved = json.loads((workdir / run_config.CONFIG_FILE).read_text())
    del saved["train"]["supervise"]
    old = tmp_path / "old_run"
    old.mkdir()
    (old / run_config.CONFIG_FILE).write_text(json.dumps(saved))
    config = tiny.get_config()
    run_config.check_resume_config(str(old), config)
    assert run_config.loop_settings(ml_collections.ConfigDict(saved)).supervise == "targets"
    config.train.supervise = "agents"
    with pytest.raises(ValueError, match="train.supervise: 'targets' -> 'agents'"):
        run_config.check_resume_config(str(old), config)


def test_resume_keeps_the_validation_set_and_max_targets_does_not_change_it(trained, tmp_path):
    """The run's validation set is recorded; a resume that would measure another one is
    refused before anything is written. max_targets bounds the training graphs only: with
    another bound the validation set (and its targets) is the same."""
    workdir, _, _ = trained
    saved = json.loads((workdir / run_config.VALIDATION_FILE).read_text())
    assert saved["num_scenes"] == 5 and saved["num_not_built"] == 0
    config = tiny.get_config()
    config.data.max_targets = 1
    config.data.cache_dir = str(tmp_path / "cache")  # the run's own caches stay as they are
    _, val = run_config.load_split(config, str(workdir), "val", progress=False)
    assert run_config.validation_record(val) == saved
    _, train_split = run_config.load_split(config, str(workdir), "train", progress=False)
    assert train_split.failed  # the training graphs do keep the bound (scenes of 2 targets)
    config.data.max_targets = tiny.get_config().data.max_targets
    config.data.num_val_scenes = 3
    before = (workdir / "metrics.jsonl").read_text()
    with pytest.raises(ValueError, match="its validation set changed") as err:
        train_loop.train_and_evaluate(config, str(workdir))
    assert "num_scenes: 5 -> 3" in str(err.value) and "data.num_val_scenes" in str(err.value)
    assert (workdir / "metrics.jsonl").read_text() == before
    assert json.loads((workdir / run_config.VALIDATION_FILE).read_text()) == saved


def test_nan_loss_stops_training_and_keeps_the_last_good_checkpoint(
    trained, tmp_path, subprocess_env
):
    workdir, _, _ = trained
    run = tmp_path / "nan"
    args = [
        f"--workdir={run}",
        "--config=configs/tiny.py",
        f"--config.data.cache_dir={workdir}/cache",
        "--config.train.debug_nan_at_step=6",
        "--config.train.checkpoint_every=2",
    ]
    result = run_script("train.py", *args, env=subprocess_env)
    assert result.returncode != 0
    assert "error: non-finite training metrics at step 6" in result.stderr
    assert "the last good checkpoint is step 4" in result.stderr
    assert _steps(run) == [2, 4]
    for leaf in jax.tree.leaves(_state(run, 4)):
        assert np.isfinite(leaf).all()


@pytest.mark.parametrize("make_dir", [False, True], ids=["missing", "empty"])
def test_missing_or_empty_data_dir_is_a_clear_error(tmp_path, make_dir):
    data_dir = tmp_path / "interaction"
    if make_dir:
        data_dir.mkdir()
    config = tiny.get_config()
    config.data.dataset = "interaction"
    config.data.data_dir = str(data_dir)
    reason = "is empty" if make_dir else "does not exist"
    with pytest.raises(ValueError, match=f"data.data_dir '{data_dir}'.*{reason}"):
        train_loop.train_and_evaluate(config, str(tmp_path / "run"))


def test_evaluate_refuses_another_model(trained):
    workdir, _, _ = trained
    config = tiny.get_config()
    config.model.num_modes = 4
    with pytest.raises(ValueError, match="model.num_modes: 3 -> 4"):
        evaluation.evaluate(config, str(workdir))


def test_interval_fields_are_checked(tmp_path):
    config = tiny.get_config()
    config.train.eval_every = 0
    with pytest.raises(ValueError, match="train.eval_every must be >= 1, got 0"):
        train_loop.train_and_evaluate(config, str(tmp_path / "run"))


def test_supervising_every_agent_is_checked_against_the_target_bound(tmp_path):
    config = tiny.get_config()
    config.train.supervise = "everyone"
    with pytest.raises(ValueError, match="train.supervise must be one of"):
        train_loop.train_and_evaluate(config, str(tmp_path / "run"))
    config.train.supervise = "agents"  # the tiny config bounds the targets per graph
    with pytest.raises(ValueError, match="needs data.max_targets=0 \\(got 2\\)"):
        train_loop.train_and_evaluate(config, str(tmp_path / "run"))
    config.data.max_targets = 0
    run_config.validate_config(config)


def test_time_limit_stops_with_a_checkpoint_and_the_schedule_decayed(
    trained, tmp_path, monkeypatch
):
    # The map-free MLP on the tiny data. The limit is set to end 10 s after the first step
    # (whatever the start-up took on a loaded machine); the unit test above covers a limit
    # counted from the start.
    first_step_done = train_loop._TimeLimit.first_step_done

    def ten_seconds_after_the_first_step(self, step):
        self.deadline = train_loop.time.monotonic() + 10.0
        first_step_done(self, step)

    monkeypatch.setattr(train_loop._TimeLimit, "first_step_done", ten_seconds_after_the_first_step)
    workdir, _, _ = trained
    config = tiny.get_config()
    config.model = mlp_baseline.get_config().model
    config.model.num_modes = tiny.get_config().model.num_modes
    config.data.cache_dir = str(workdir / "cache")
    total = 1_000_000  # far more steps than fit: the clock ends the run
    config.train.num_steps = total
    config.train.time_limit_minutes = 0.25
    config.train.log_every = 10
    config.train.eval_every = 100_000
    config.train.checkpoint_every = 100_000
    config.train.num_eval_plot_scenes = 0
    run = tmp_path / "timed"
    state = train_loop.train_and_evaluate(config, str(run))
    stopped_at = int(state.step)
    assert 50 < stopped_at < total
    assert _steps(run) == [stopped_at]
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["step"] == stopped_at and "val/overall/minADE" in rows[-1]
    lrs = [r["train/lr"] for r in rows if "train/lr" in r]
    peak = config.optim.learning_rate
    # The schedule followed the clock, not the steps: by the stop it had decayed (almost) to
    # 0, while the step count alone would have kept it at the peak.
    assert lrs[-1] < 0.05 * peak
    top = int(np.argmax(lrs))
    assert lrs[top] > 0.5 * peak
    assert all(b <= a for a, b in zip(lrs[top:], lrs[top + 1 :], strict=False))


def test_loop_settings_are_the_configs_values_typed():
    config = tiny.get_config()
    config.train.checkpoint_every_minutes = 2
    settings = run_config.loop_settings(config)
    assert settings.batch_size == config.train.batch_size and settings.seed == config.seed
    assert settings.checkpoint_every_minutes == 2.0
    assert isinstance(settings.checkpoint_every_minutes, float)
    assert settings.learning_rate == config.optim.learning_rate
    del config.train["checkpoint_every_minutes"]  # an older config file: the default
    assert run_config.loop_settings(config).checkpoint_every_minutes == 0.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        settings.batch_size = 1


def test_time_limit_schedule_follows_the_clock(monkeypatch):
    now = [100.0]
    monkeypatch.setattr(train_loop.time, "monotonic", lambda: now[0])
    config = tiny.get_config()
    settings = run_config.loop_settings(config)
    assert train_loop._TimeLimit.from_settings(settings, 0.0, 100) is None  # off by default
    config.train.time_limit_minutes = 1.0
    limit = train_loop._TimeLimit.from_settings(run_config.loop_settings(config), 100.0, 1000)
    now[0] = 120.0  # data preparation and compilation took 20 s of the 60
    assert limit.count(0) == 0  # the steps count until the first step is done
    limit.first_step_done(1)
    assert limit.count(1) == 1
    now[0] = 140.0  # half the time left at the first step
    assert limit.count(5) == int((0.001 + 0.999 * 0.5) * 1000)
    assert limit.count(900) == 900  # the steps, when they are further along
    assert not limit.expired()
    now[0] = 170.0
    assert limit.expired() and limit.count(600) == 999  # never the schedule's 0 at the end
