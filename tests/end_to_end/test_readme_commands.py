"""The README's commands as a user runs them: subprocesses in the user's environment (the
suite's ``XLA_FLAGS`` and every other test setting removed), from the repository root, on the
tiny config and the real-format fixtures, one shared workdir: train, resume, evaluate,
predict (CSV with plots, Parquet), export then load and run the program, inspect, prepare and
the INTERACTION-format data export. A test-only setting never hides a failure here; the one
thing the commands share is a fresh persistent compilation cache (``JAX_COMPILATION_CACHE_DIR``,
which a user may set too: it returns the programs XLA compiled, never other ones), so that the
resumed run and the evaluation do not compile the tiny run's programs again."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

REPO = Path(__file__).resolve().parents[2]
FIXTURES = REPO.parent / "shared" / "fixtures"
INTERACTION = FIXTURES / "interaction"
# What the suite sets for its own processes, and a user's shell does not have.
TEST_SETTINGS = (
    "XLA_FLAGS",
    "JAX_COMPILATION_CACHE_DIR",
    "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
    "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES",
    "JAX_PLATFORMS",
    "PYTHONPATH",
)
TINY = "--config=configs/tiny.py"

_LOAD_AND_RUN = """
import sys
import numpy as np
from hdgt_jax import export
from hdgt_jax.data.datasets import interaction
program = export.load(sys.argv[1])
scenes = list(interaction.scenes_from_path(sys.argv[2], map_path=sys.argv[3]))[:2]
pred = program(program.batch_of(scenes))
assert np.isfinite(pred.trajectories[pred.target_mask]).all()
print(program.batch_size, pred.trajectories.shape[2], int(pred.target_mask.sum()))
"""


_CACHE: dict[str, str] = {}  # the module's compilation cache (set by the ``runs`` fixture)


def _user_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in TEST_SETTINGS}
    if _CACHE:
        env["JAX_COMPILATION_CACHE_DIR"] = _CACHE["dir"]
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    return env


def _run(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, *argv],
        cwd=REPO,
        env=_user_env(),
        capture_output=True,
        text=True,
        timeout=900,
    )


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, subprocess.CompletedProcess | Path]:
    """Every command once, in the order a user goes; each result by name."""
    base = tmp_path_factory.mktemp("readme")
    _CACHE["dir"] = str(base / "xla_cache")
    w = base / "hdgt_tiny"
    out: dict = {"base": base, "workdir": w}
    # The first run stops at step 4; the same command with more steps resumes it.
    out["train"] = _run("train.py", f"--workdir={w}", TINY, "--config.train.num_steps=4")
    out["resume"] = _run("train.py", f"--workdir={w}", TINY, "--config.train.num_steps=6")
    out["evaluate"] = _run("evaluate.py", f"--workdir={w}", "--checkpoint=best", "--split=val")
    # Under another padding: its own file, the run's results stay.
    out["evaluate_other"] = _run(
        "evaluate.py", f"--workdir={w}", "--checkpoint=best", "--split=val", TINY,
        "--config.data.max_lanes=2",
    )  # fmt: skip
    out["predict_csv"] = _run(
        "-m", "hdgt_jax.commands.predict", f"--workdir={w}", "--checkpoint=best",
        "--dataset=synthetic", "--num-scenes=4", f"--out={base / 'pred.csv'}",
        f"--plot={base / 'pred_plots'}",
    )  # fmt: skip
    out["predict_parquet"] = _run(
        "-m", "hdgt_jax.commands.predict", f"--workdir={w}", "--dataset=interaction",
        str(INTERACTION / "TestScenarioForScripts_vehicle_tracks_000.csv"),
        f"--map={INTERACTION / 'TestScenarioForScripts.osm'}", f"--out={base / 'pred.parquet'}",
    )  # fmt: skip
    out["export"] = _run(
        "-m", "hdgt_jax.commands.export", f"--workdir={w}", "--checkpoint=best",
        f"--out={base / 'export'}", "--batch-size=2",
    )  # fmt: skip
    out["inspect"] = _run(
        "-m", "hdgt_jax.commands.inspect_data", "--dataset=interaction",
        str(INTERACTION / "av2_0a1e6f0a.csv"), f"--map={INTERACTION / 'av2_0a1e6f0a.osm'}",
        "--config=configs/interaction.py", "--coverage", f"--plot={base / 'scene.png'}",
    )  # fmt: skip
    out["prepare"] = _run(
        "-m", "hdgt_jax.commands.prepare", TINY, f"--workdir={base / 'prepared'}", "--split=val"
    )
    out["data_export"] = _run(
        "-m", "hdgt_jax.commands.export_dataset", "--format=interaction",
        f"--out={base / 'exported'}", "--num-scenes=6", "--num-val-scenes=3",
        "--num-scenarios=1",
    )  # fmt: skip
    return out


def _ok(done: subprocess.CompletedProcess) -> str:
    assert done.returncode == 0, (done.args, done.stderr[-3000:])
    return done.stdout + done.stderr


def test_train_then_the_same_command_resumes(runs):
    _ok(runs["train"])
    resumed = _ok(runs["resume"])
    assert "resumed from" in resumed and "at step 4" in resumed
    w = runs["workdir"]
    steps = sorted(int(s) for s in os.listdir(w / "checkpoints" / "periodic"))
    assert steps[-1] == 6
    rows = [json.loads(line) for line in (w / "metrics.jsonl").read_text().splitlines()]
    assert max(r["step"] for r in rows) == 6


def test_evaluate_writes_its_results_and_another_config_its_own(runs):
    _ok(runs["evaluate"])
    eval_dir = runs["workdir"] / "eval"
    result = json.loads((eval_dir / "val_best.json").read_text())
    assert result["num_targets"] > 0 and np.isfinite(result["minADE"])
    assert (result["split"], result["checkpoint"]) == ("val", "best")
    assert result["config"]["is_the_runs"] and result["config"]["data"]["max_lanes"] == 8
    assert (eval_dir / "val_best.npz").exists()
    _ok(runs["evaluate_other"])
    (other,) = [p for p in eval_dir.iterdir() if p.name.startswith("val_best_config-")
                and p.suffix == ".json"]  # fmt: skip
    record = json.loads(other.read_text())["config"]
    assert not record["is_the_runs"] and record["data"]["max_lanes"] == 2
    assert other.name == f"val_best_config-{record['hash']}.json"
    assert json.loads((eval_dir / "val_best.json").read_text()) == result  # untouched


def test_predict_writes_csv_with_plots_and_parquet(runs):
    _ok(runs["predict_csv"])
    base = runs["base"]
    with open(base / "pred.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0][:2] == ["scene_id", "agent_id"] and "x_1" in rows[0] and len(rows) > 1
    assert len(os.listdir(base / "pred_plots")) == 4
    _ok(runs["predict_parquet"])
    table = pq.read_table(base / "pred.parquet")
    assert table.num_rows > 0 and "x_30" in table.column_names


def test_export_loads_and_runs_without_the_model_code(runs):
    _ok(runs["export"])
    done = _run(
        "-c", _LOAD_AND_RUN, str(runs["base"] / "export"),
        str(INTERACTION / "TestScenarioForScripts_vehicle_tracks_000.csv"),
        str(INTERACTION / "TestScenarioForScripts.osm"),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    batch, modes, targets = done.stdout.split()
    assert (batch, modes) == ("2", "3") and int(targets) > 0  # the batch asked for, tiny's K


def test_inspect_prepare_and_the_data_export(runs):
    row = json.loads(_ok(runs["inspect"]).splitlines()[0])
    assert row["scene_id"] == "av2_0a1e6f0a/1" and row["edges"]["lane_next"] > 0
    assert (runs["base"] / "scene.png").exists()
    summary = json.loads(runs["prepare"].stdout.strip().splitlines()[-1])
    assert runs["prepare"].returncode == 0 and summary["split"] == "val" and summary["scenes"] > 0
    _ok(runs["data_export"])
    exported = runs["base"] / "exported"
    assert json.loads((exported / "export.json").read_text())["cases"]
    assert any(p.suffix == ".osm" for p in (exported / "maps").iterdir())
