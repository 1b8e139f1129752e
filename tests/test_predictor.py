"""Using a trained run: ``hdgt_jax.Predictor`` (restore, batching, one compilation, the same
predictions as the evaluation path, clear errors), the ``hdgt-predict`` CLI (CSV, Parquet,
plots) and the exported program of ``hdgt_jax.export`` (same outputs as the live model, runs
without the model code).

One module for the three, so that one run and one compiled predict function serve all of
them. The run is written the way ``train.py`` writes it (``config.json`` and orbax
checkpoints of a ``TrainState`` of configs/tiny.py) with drawn parameters instead of trained
ones: training would cost a minute of compilation, and nothing here depends on the values.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow.parquet as pq
import pytest

from configs import tiny
from hdgt_jax import Predictor, ScenePrediction, evaluation, host_memory, run_config, training
from hdgt_jax import export as export_lib
from hdgt_jax.batch import collate
from hdgt_jax.checkpoints import Checkpoints
from hdgt_jax.commands import export as export_command
from hdgt_jax.commands import predict
from hdgt_jax.data import feeding
from hdgt_jax.data.cache import records
from hdgt_jax.data.datasets import registry
from hdgt_jax.data.datasets import synthetic as synthetic_dataset
from hdgt_jax.data.graph import build_graph
from hdgt_jax.data.simulators import synthetic
from hdgt_jax.predictor import placeholder_scene, run_steps, target_parts

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO.parent / "shared" / "fixtures"
BATCH = 2  # every prediction in this module uses it: one compiled program
COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


def _drawn_state(model, sample, tx, seed: int):
    """A train state of the model's exact structure with drawn values (floats ~ N(0, 0.3^2))."""
    shapes = jax.eval_shape(
        lambda: training.create_train_state(jax.random.key(0), model, sample, tx)
    )
    rng = np.random.default_rng(seed)

    def fill(s):
        if jnp.issubdtype(s.dtype, jnp.floating):
            return rng.normal(0.0, 0.3, s.shape).astype(s.dtype)
        return np.zeros(s.shape, s.dtype)

    return jax.tree.map(fill, shapes)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A run of configs/tiny.py: periodic checkpoints at steps 2 and 4, the best at step 2."""
    workdir = tmp_path_factory.mktemp("predictor") / "tiny"
    workdir.mkdir()
    config = tiny.get_config()
    run_config.write_config(str(workdir), config)
    dt, h, f = run_steps(config)
    graph_cfg = run_config.graph_config(config.data, h, f)
    sample = collate([build_graph(placeholder_scene(dt, h, f), graph_cfg)])
    model = run_config.make_model(config.model, f)
    tx, _ = training.make_optimizer(1e-3, 0.0, 1, 2)
    states = {step: _drawn_state(model, sample, tx, seed=step) for step in (2, 4)}
    ckpts = Checkpoints(str(workdir / "checkpoints"), best_metric=run_config.BEST_METRIC)
    try:
        for step, state in states.items():
            ckpts.save(step, state, {"step": step})
        ckpts.save_if_best(2, states[2], {"step": 2}, {run_config.BEST_METRIC: 1.0})
        ckpts.wait()
    finally:
        ckpts.close()
    return workdir, {step: s.params for step, s in states.items()}


@pytest.fixture(scope="module")
def predictor(run):
    return Predictor.from_workdir(str(run[0]), "latest", batch_size=BATCH)


def _val_scenes(config, num: int | None = None):
    source = run_config.scene_source(config, "val")
    return [source[i] for i in range(num or len(source))]


# ----------------------------------------------------------------------------------------
# Predictor
# ----------------------------------------------------------------------------------------


def _assert_same_params(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), y)


def test_from_workdir_restores_the_config_and_the_checkpoints_parameters(run, predictor):
    workdir, params = run
    assert predictor.step == 4  # "latest"; "best" (step 2) is read by the parquet CLI test
    _assert_same_params(predictor.params, params[4])
    at_step = Predictor.from_workdir(str(workdir), 2, batch_size=BATCH)
    assert at_step.step == 2
    _assert_same_params(at_step.params, params[2])
    config = tiny.get_config()
    assert predictor.config.to_dict() == config.to_dict()
    assert (predictor.dt, predictor.num_history, predictor.num_future) == (0.1, 10, 30)
    assert predictor.num_modes == config.model.num_modes == 3
    # Without the training split's bound on targets per scene: every target is predicted.
    assert predictor.graph_config == run_config.graph_config(config.data, 10, 30, "test")
    assert predictor.graph_config.max_targets == 0 and config.data.max_targets == 2
    assert predictor.batch_size == BATCH
    np.testing.assert_allclose(predictor.timestamps, np.arange(1, 31) * 0.1)


def test_from_workdir_errors_name_the_path(run, tmp_path):
    workdir, _ = run
    with pytest.raises(ValueError, match=f"workdir '{tmp_path / 'none'}' does not exist"):
        Predictor.from_workdir(str(tmp_path / "none"))
    with pytest.raises(ValueError, match=r"config\.json does not exist.*workdir of a training"):
        Predictor.from_workdir(str(tmp_path))
    with pytest.raises(ValueError, match=r"no checkpoint at step 3 .*available: \[2, 4\]"):
        Predictor.from_workdir(str(workdir), 3)
    with pytest.raises(ValueError, match="expected 'latest', 'best' or a step number"):
        Predictor.from_workdir(str(workdir), "newest")


def test_predict_compiles_once_whatever_the_number_of_scenes(predictor):
    scenes = _val_scenes(predictor.config)
    fn = predictor.predict_fn
    before = fn._cache_size()
    compiles = []
    listener = lambda name, *_a, **_k: compiles.append(name)  # noqa: E731
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        results = [predictor.predict(scenes[:n]) for n in (5, 3, 1)]
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    # One program for batch size 2 (none if an earlier test of this process compiled it).
    assert compiles.count(COMPILE_EVENT) == fn._cache_size() - before <= 1
    assert [len(r) for r in results] == [5, 3, 1]
    for shorter in results[1:]:  # a scene's prediction does not depend on its batch mates
        for a, b in zip(shorter, results[0], strict=False):
            np.testing.assert_array_equal(a.trajectories, b.trajectories)
    assert predictor.predict([]) == []


def test_predictions_equal_the_evaluation_path(predictor, run):
    """Per target, what evaluate() saves: the cached split's batches through make_predict_fn."""
    workdir, _ = run
    config = predictor.config
    _, cached = run_config.load_split(config, str(workdir), "val", progress=False)
    rows = []
    for batch in feeding.eval_batches(cached, BATCH):
        pred = jax.device_get(predictor.predict_fn(predictor.params, batch))
        rows.append(evaluation.scene_rows(batch, pred, cached.scene_ids))
    expected = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}

    got = predictor.predict(_val_scenes(config))
    assert all(isinstance(p, ScenePrediction) for p in got)
    assert [p.scene_id for p in got] == list(cached.scene_ids)
    np.testing.assert_array_equal(
        [p.scene_id for p in got for _ in p.agent_ids], expected["scene_id"]
    )
    np.testing.assert_array_equal(np.concatenate([p.agent_ids for p in got]), expected["agent_id"])
    np.testing.assert_array_equal(
        np.concatenate([p.agent_types for p in got]), expected["agent_type"]
    )
    trajectories = np.concatenate([p.trajectories for p in got])
    np.testing.assert_allclose(trajectories, expected["trajectories"], rtol=0, atol=1e-5)
    probabilities = np.concatenate([p.probabilities for p in got])
    np.testing.assert_allclose(probabilities, expected["probabilities"], rtol=0, atol=1e-6)
    k, f = predictor.num_modes, predictor.num_future
    for p in got:
        assert p.trajectories.shape == (p.num_targets, k, f, 2)
        np.testing.assert_allclose(p.probabilities.sum(-1), 1.0, rtol=1e-5)
        assert (np.diff(p.probabilities, axis=-1) <= 0).all()
        assert set(p.truncation) == set(cached.truncation)
    # The tiny padding (6 agents, 8 lane pieces) cuts every synthetic scene's far field.
    assert all(p.truncated for p in got)
    assert {k: sum(p.truncation[k] for p in got) for k in cached.truncation} == dict(
        cached.truncation
    )


def test_scenes_without_targets_give_empty_results_in_place(predictor):
    scenes = _val_scenes(predictor.config, 2)
    a = scenes[0].agents
    no_targets = dataclasses.replace(
        scenes[0],
        scene_id="no-targets",
        agents=dataclasses.replace(a, is_target=np.zeros_like(a.is_target)),
    )
    got = predictor.predict([scenes[1], no_targets, scenes[0]])
    assert [p.scene_id for p in got] == [scenes[1].scene_id, "no-targets", scenes[0].scene_id]
    empty = got[1]
    assert empty.num_targets == 0 and not empty.truncated
    assert empty.trajectories.shape == (0, 3, 30, 2) and empty.probabilities.shape == (0, 3)
    assert got[0].num_targets > 0 and got[2].num_targets > 0


def test_scenes_of_another_layout_or_step_length_are_refused(predictor):
    cfg = dataclasses.replace(synthetic.INTERACTION_LIKE, num_history=11, max_agents=4)
    longer = synthetic.make_scene(0, "test", 0, cfg)
    with pytest.raises(ValueError) as err:
        predictor.predict([longer])
    message = str(err.value)
    assert repr(longer.scene_id) in message
    assert "has 11 history and 30 future steps" in message
    assert "trained on 10 history and 30 future steps" in message
    scene = _val_scenes(predictor.config, 1)[0]
    with pytest.raises(ValueError, match=r"dt=0\.2 s, but the model was trained at dt=0\.1 s"):
        predictor.predict([dataclasses.replace(scene, dt=0.2)])


def _interaction_scenes(csv_name: str = "av2_0a1e6f0a", map_name: str = "") -> list:
    folder = FIXTURES / "interaction"
    map_path = folder / f"{map_name or csv_name}.osm"
    paths = [str(folder / f"{csv_name}.csv")]
    return list(registry.scenes_of_paths("interaction", paths, {"map": str(map_path)}))


def test_every_target_is_predicted_beyond_the_runs_bounds(predictor):
    """The real INTERACTION case 1 has 12 targets: more than the run's max_targets (2) and
    its agent slots (6). Cut into parts of max_targets targets, every target is predicted,
    in the scene's order, each as in its part predicted alone; smaller scenes around it keep
    their own predictions whatever shares their batch."""
    (big,) = _interaction_scenes()
    targets = np.asarray(big.agents.is_target)
    assert targets.sum() == 12 > predictor.graph_config.max_agents == 6
    assert predictor.graph_config.max_targets == 0 and predictor.targets_per_part == 2
    small = _val_scenes(predictor.config, 2)
    got = predictor.predict([small[0], big, small[1]])
    assert [p.scene_id for p in got] == [small[0].scene_id, big.scene_id, small[1].scene_id]
    whole = got[1]
    np.testing.assert_array_equal(whole.agent_ids, np.asarray(big.agents.ids)[targets])
    assert whole.trajectories.shape == (12, 3, 30, 2) and np.isfinite(whole.trajectories).all()
    parts = target_parts(big, predictor.targets_per_part)
    assert len(parts) == 6 and sum(int(p.agents.is_target.sum()) for p in parts) == 12
    alone = predictor.predict(parts)
    np.testing.assert_array_equal(np.concatenate([p.agent_ids for p in alone]), whole.agent_ids)
    np.testing.assert_array_equal(
        np.concatenate([p.trajectories for p in alone]), whole.trajectories
    )
    np.testing.assert_array_equal(
        np.concatenate([p.probabilities for p in alone]), whole.probabilities
    )
    for scene, mixed in zip(small, (got[0], got[2]), strict=True):
        (own,) = predictor.predict([scene])
        np.testing.assert_array_equal(own.trajectories, mixed.trajectories)
    with pytest.raises(ValueError, match="12 targets do not fit one graph of max_agents=6"):
        predictor.build_graph(big)


def test_more_targets_than_max_targets_fit_one_graph(predictor):
    """max_targets bounds the training graphs only: a scene of 3 targets (the run's bound is
    2) is one graph of the unbounded eval model, and all 3 are predicted."""
    (big,) = _interaction_scenes()
    three = target_parts(big, 3)[0]
    (graph,) = predictor.build_graphs(three)
    assert int(graph.agent_is_target.sum()) == 3
    (got,) = predictor.predict([three])
    np.testing.assert_array_equal(
        got.agent_ids, np.asarray(big.agents.ids)[big.agents.is_target][:3]
    )
    assert np.isfinite(got.trajectories).all()
    with pytest.raises(ValueError, match="3 targets exceed max_targets=2"):
        build_graph(three, run_config.graph_config(predictor.config.data, 10, 30))  # training's


# ----------------------------------------------------------------------------------------
# The predict CLI
# ----------------------------------------------------------------------------------------


def _cli(*args: str) -> None:
    predict.main([*args, "--batch-size", str(BATCH), "--quiet"])


def test_cli_writes_csv_rows_and_one_plot_per_scene(run, predictor, tmp_path):
    workdir, _ = run
    out, plots = tmp_path / "pred.csv", tmp_path / "plots"
    _cli("--workdir", str(workdir), "--dataset", "synthetic", "--num-scenes", "3",
         "--out", str(out), "--plot", str(plots))  # fmt: skip
    with open(out) as f:
        rows = list(csv.DictReader(f))
    f_steps = predictor.num_future
    columns = ["scene_id", "agent_id", "agent_type", "mode", "probability", "truncated"]
    columns += [f"x_{t}" for t in range(1, f_steps + 1)] + [f"y_{t}" for t in range(1, f_steps + 1)]
    assert list(rows[0]) == columns
    # The same scenes through the API: the run's generator settings, split "test".
    data = predictor.config.data
    source = synthetic_dataset.SyntheticSource("test", 3, 0, data.preset, data.synthetic.to_dict())
    expected = predictor.predict([source[i] for i in range(3)])
    assert len(rows) == sum(p.num_targets for p in expected) * predictor.num_modes
    first = expected[0]
    row = rows[1]  # scene 0, first target, mode 1
    assert row["scene_id"] == first.scene_id and int(row["agent_id"]) == first.agent_ids[0]
    assert row["agent_type"] == "vehicle" and row["mode"] == "1" and row["truncated"] == "true"
    assert float(row["probability"]) == pytest.approx(first.probabilities[0, 1], rel=1e-6)
    xy = first.trajectories[0, 1]
    assert float(row[f"x_{f_steps}"]) == pytest.approx(xy[-1, 0], rel=1e-6)
    assert float(row["y_1"]) == pytest.approx(xy[0, 1], rel=1e-6)
    pngs = sorted(plots.glob("*.png"))
    assert [p.stem for p in pngs] == [p.scene_id for p in expected]
    assert all(p.stat().st_size > 10_000 for p in pngs)


def test_cli_writes_parquet_for_real_scenes(run, tmp_path):
    workdir, _ = run
    folder = FIXTURES / "interaction"
    if not folder.is_dir():
        pytest.skip(f"fixture folder {folder} is missing")
    out = tmp_path / "pred.parquet"
    _cli("--workdir", str(workdir), "--checkpoint", "best", "--dataset", "interaction",
         str(folder / "TestScenarioForScripts_vehicle_tracks_000.csv"),
         "--map", str(folder / "TestScenarioForScripts.osm"), "--out", str(out))  # fmt: skip
    table = pq.read_table(out)
    meta = json.loads(table.schema.metadata[b"hdgt_jax"])
    assert meta["dt"] == 0.1 and meta["step"] == 2 and meta["num_future"] == 30
    data = table.to_pydict()
    assert table.num_rows == (1 + 2) * 3  # two 4 s windows with 1 and 2 targets, K = 3
    assert len(set(data["scene_id"])) == 2 and set(data["mode"]) == {0, 1, 2}
    assert len(table.column_names) == 6 + 2 * 30
    assert all(np.isfinite(data["x_30"]))


def test_cli_skip_bad_goes_on_past_a_damaged_file_and_warns_of_a_wrong_map(run, tmp_path, capsys):
    workdir, _ = run
    folder = FIXTURES / "interaction"
    good = folder / "TestScenarioForScripts_vehicle_tracks_000.csv"
    lines = good.read_text().splitlines()
    lines[4] = lines[4].replace(",2.5,", ",abc,", 1)
    bad = tmp_path / "TestScenarioForScripts_vehicle_tracks_001.csv"
    bad.write_text("\n".join(lines) + "\n")
    out = tmp_path / "pred.csv"
    argv = ["--workdir", str(workdir), "--dataset", "interaction", str(bad), str(good),
            "--map", str(folder / "TestScenarioForScripts.osm"), "--out", str(out)]  # fmt: skip
    with pytest.raises(SystemExit):
        _cli(*argv)
    err = capsys.readouterr().err
    assert "vehicle_tracks_001.csv" in err and "--skip-bad goes on without the file" in err
    assert not out.exists()
    _cli(*argv, "--skip-bad")
    err = capsys.readouterr().err
    assert re.search(r"skipping a file: .*vehicle_tracks_001\.csv", err), err
    assert "skipped 1 file(s) and 0 scene(s)" in err
    with open(out) as f:
        assert len(list(csv.DictReader(f))) == (1 + 2) * 3  # the good file's 3 targets, K = 3
    # The map of another scenario: predicted, with a warning per scene and a count.
    _cli("--workdir", str(workdir), "--dataset", "interaction", str(good),
         "--map", str(folder / "av2_0a1e6f0a.osm"), "--out", str(out))  # fmt: skip
    err = capsys.readouterr().err
    assert err.count("the map is most likely another scene's") == 2, err
    assert "2 scene(s) have a map that seems not to be theirs" in err
    # The same file twice: its scene ids come again, which is said.
    _cli("--workdir", str(workdir), "--dataset", "interaction", str(good), str(good),
         "--map", str(folder / "TestScenarioForScripts.osm"), "--out", str(out))  # fmt: skip
    err = capsys.readouterr().err
    assert re.search(r"scene id '.*/1' again \(scenes 1 and 3\)", err), err


def test_cli_errors_are_one_line_and_name_the_way_out(run, tmp_path, capsys):
    workdir, _ = run
    cases = [
        (["--dataset", "waymo", str(tmp_path / "missing.tfrecord")], "missing.tfrecord: no such"),
        (["--dataset", "synthetic", "--num-scenes", "1", "--out", "x.txt"], "must be one of"),
        (["--dataset", "synthetic"], "needs --num-scenes"),
    ]
    for args, message in cases:
        argv = ["--workdir", str(workdir), "--out", str(tmp_path / "p.csv"), *args]
        with pytest.raises(SystemExit) as err:
            _cli(*argv)
        assert err.value.code == 1
        (line,) = capsys.readouterr().err.strip().splitlines()
        assert line.startswith("error: ") and message in line, line
    with pytest.raises(SystemExit):
        _cli("--workdir", str(tmp_path / "nope"), "--dataset", "synthetic", "--num-scenes", "1",
             "--out", str(tmp_path / "p.csv"))  # fmt: skip
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        export_command.main(["--workdir", str(tmp_path), "--out", str(tmp_path / "exported")])
    assert re.search(r"error: .*config\.json does not exist", capsys.readouterr().err)


# ----------------------------------------------------------------------------------------
# The exported program
# ----------------------------------------------------------------------------------------

_RUN_EXPORTED = """
import sys
import numpy as np
from hdgt_jax import export
program = export.load(sys.argv[1])
inputs = dict(np.load(sys.argv[2]))
full, first = program(inputs), program({k: v[:1] for k, v in inputs.items()})
np.savez(sys.argv[3], trajectories=full.trajectories, probabilities=full.probabilities,
         target_mask=full.target_mask, first=first.trajectories, frame=full.frame)
print(",".join(sorted(m for m in sys.modules if m.startswith("hdgt_jax"))))
"""


def test_exported_program_matches_the_live_model_without_the_model_code(
    predictor, tmp_path, monkeypatch
):
    directory = tmp_path / "exported"
    # The README's command as a user runs it: a plain environment, without the suite's
    # XLA_FLAGS (with them the model's programs take no compiler options, which once hid an
    # export that failed for every user: a nested jit may not carry them).
    plain = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    done = subprocess.run(
        [sys.executable, "-m", "hdgt_jax.commands.export", f"--workdir={predictor.workdir}",
         "--checkpoint=latest", f"--batch-size={BATCH}", f"--out={directory}"],
        cwd=REPO, env={**plain, "JAX_PLATFORMS": "cpu"}, capture_output=True, text=True,
        timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"wrote {directory}: {export_lib.PROGRAM_FILE}" in done.stdout
    sig = json.loads((directory / export_lib.SIGNATURE_FILE).read_text())
    again = json.loads(json.dumps(export_lib.export(predictor, str(tmp_path / "again"))))
    # The same fields and parameters (the program's bytes carry the tracing process's
    # source locations).
    assert {k: v for k, v in sig.items() if k != "sha256"} == {
        k: v for k, v in again.items() if k != "sha256"
    }
    assert sig["sha256"]["params"] == again["sha256"]["params"]
    assert sig["jax_version"] == jax.__version__ and sig["batch_size"] == BATCH
    assert (sig["dt"], sig["num_history"], sig["num_future"], sig["num_modes"]) == (0.1, 10, 30, 3)
    assert sig["graph_config"]["max_agents"] == 6 and sig["run"]["step"] == 4
    inputs = {d["name"]: d for d in sig["inputs"]}
    assert inputs["agent_hist"]["shape"] == [BATCH, 6, 10, 10]
    assert inputs["edges/lane2agent/pose"]["dtype"] == "float32"
    assert not {"agent_future", "scene_index", "scene_origin"} & set(inputs)
    assert [o["name"] for o in sig["outputs"]] == ["trajectories", "probabilities", "target_mask"]
    assert sig["outputs"][0]["shape"] == [BATCH, 6, 3, 30, 2]

    batch = collate([predictor.build_graph(s) for s in _val_scenes(predictor.config, BATCH)])
    np.savez(tmp_path / "inputs.npz", **records.graph_to_arrays(batch))
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    done = subprocess.run(
        [sys.executable, "-c", _RUN_EXPORTED, str(directory), str(tmp_path / "inputs.npz"),
         str(tmp_path / "out.npz")],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    modules = done.stdout.strip().splitlines()[-1].split(",")
    assert "hdgt_jax.export" in modules and not any(m.startswith("hdgt_jax.model") for m in modules)

    out = np.load(tmp_path / "out.npz")
    live = jax.device_get(predictor.predict_fn(predictor.params, batch))
    # The live program's scene frame plus the graphs' origins: the global frame, float64.
    expected = np.asarray(live.trajectories, np.float64) + batch.scene_origin[:, None, None, None]
    assert out["trajectories"].dtype == np.float64
    assert live.frame == "scene" and str(out["frame"]) == "global"
    np.testing.assert_array_equal(out["target_mask"], live.target_mask)
    np.testing.assert_allclose(out["trajectories"], expected, rtol=0, atol=1e-5)
    np.testing.assert_allclose(out["probabilities"], live.probabilities, rtol=0, atol=1e-6)
    np.testing.assert_allclose(out["first"][0], expected[0], rtol=0, atol=1e-5)

    # The loader compiles with the library's options (``host_memory.compile_options``): one
    # that XLA does not know fails the compilation, by name.
    monkeypatch.setattr(host_memory, "compile_options", lambda: {"xla_cpu_no_such_option": 1})
    with pytest.raises(Exception, match="xla_cpu_no_such_option"):
        export_lib.load(str(directory))(records.graph_to_arrays(batch))


def test_a_failed_re_export_keeps_the_working_export(predictor, tmp_path, monkeypatch):
    directory = tmp_path / "exported"
    export_lib.export(predictor, str(directory))
    before = {n: (directory / n).read_bytes() for n in os.listdir(directory)}

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(export_lib.json, "dump", full_disk)  # the last file written
    with pytest.raises(OSError, match=f"cannot write {directory}: No space left"):
        export_lib.export(predictor, str(directory))
    monkeypatch.undo()
    assert {n: (directory / n).read_bytes() for n in os.listdir(directory)} == before
    assert sorted(os.listdir(tmp_path)) == ["exported"]  # no temporary directory left
    assert export_lib.load(str(directory)).batch_size == BATCH
    # A directory of other files is not an export to replace.
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(ValueError, match=r"mine: not an export directory.*notes.txt"):
        export_lib.export(predictor, str(tmp_path / "mine"))
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"


def test_a_tampered_export_is_refused_naming_the_file(predictor, tmp_path):
    good = tmp_path / "good"
    export_lib.export(predictor, str(good))
    assert export_lib.load(str(good)).num_modes == 3

    def copy(name):
        target = tmp_path / name
        target.mkdir()
        for f in os.listdir(good):
            (target / f).write_bytes((good / f).read_bytes())
        return target

    edited = copy("edited")
    sig = json.loads((edited / export_lib.SIGNATURE_FILE).read_text())
    sig["dt"] = 0.5  # a field the program cannot check
    (edited / export_lib.SIGNATURE_FILE).write_text(json.dumps(sig))
    with pytest.raises(ValueError, match=r"edited.*signature.json: the signature was edited"):
        export_lib.load(str(edited))
    for kind, name in (("program", export_lib.PROGRAM_FILE), ("params", export_lib.PARAMS_FILE)):
        damaged = copy(f"damaged_{kind}")
        data = bytearray((damaged / name).read_bytes())
        data[len(data) // 2] ^= 0xFF
        (damaged / name).write_bytes(bytes(data))
        with pytest.raises(ValueError, match=rf"{name}: the exported {kind} is damaged"):
            export_lib.load(str(damaged))
    torn = copy("torn")
    text = (torn / export_lib.SIGNATURE_FILE).read_text()
    (torn / export_lib.SIGNATURE_FILE).write_text(text[: len(text) // 2])
    with pytest.raises(ValueError, match=r"torn.*signature.json: not a readable signature"):
        export_lib.load(str(torn))
