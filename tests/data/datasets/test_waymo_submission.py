"""The Waymo Open Motion challenge submission (``hdgt_jax/data/datasets/waymo_submission.py``): the
wire format (checked by a hand walk of the bytes, so a wrong field number shows), the writer
on the fixture scenarios (one prediction per ``tracks_to_predict`` entry, at most 6
trajectories of 16 points at 2 Hz, the header, shards, the report of what is missing) and
``evaluate.py --submission`` end to end against ``Predictor``.

The fixture scenarios' ids and tracks to predict are read from the TFRecords directly
(``_official``), not through the loader.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import tarfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import waymo as waymo_config
from hdgt_jax import Predictor, evaluation, run_config, training
from hdgt_jax.batch import collate
from hdgt_jax.checkpoints import Checkpoints
from hdgt_jax.data.datasets import tfrecord, waymo
from hdgt_jax.data.datasets import waymo_proto as wp
from hdgt_jax.data.datasets import waymo_submission as ws
from hdgt_jax.data.graph import build_graph
from hdgt_jax.predictor import placeholder_scene, run_steps
from tests.data.datasets.test_waymo import _fields

REPO = Path(__file__).resolve().parents[3]
FIXTURES = REPO.parent / "shared" / "fixtures" / "waymo"
if not FIXTURES.is_dir():
    pytest.skip(f"the fixture folder {FIXTURES} is missing", allow_module_level=True)
# In file-name order, as a split directory lists them.
NAMES = ("av2_0a1e6f0a", "womd_real_scenario_a", "womd_real_scenario_b")
HEADER = {
    "account_name": "someone@example.com",
    "unique_method_name": "hdgt_jax_test",
    "authors": ["A. One, B. Two", "C. Three"],
    "affiliation": "Nowhere",
    "description": "a test",
    "method_link": "https://example.com/hdgt",
    "uses_lidar_data": False,
    "uses_camera_data": True,
    "uses_public_model_pretraining": False,
    "public_model_names": ["none"],
}


def _official(name: str) -> tuple[str, list[int]]:
    """(scenario_id, tracks_to_predict track ids) of a fixture file's only record."""
    (raw,) = list(tfrecord.iter_records(str(FIXTURES / f"{name}.tfrecord")))
    scenario = wp.Scenario.FromString(raw)
    return scenario.scenario_id, [
        scenario.tracks[p.track_index].id for p in scenario.tracks_to_predict
    ]


@pytest.fixture(scope="module")
def scenes():
    return [next(waymo.scenes_from_path(str(FIXTURES / f"{n}.tfrecord"))) for n in NAMES]


def _rows(scenes, num_modes: int = 8, seed: int = 0) -> dict[str, np.ndarray]:
    """Target rows of ``scenes`` (scene = position in the list), in shuffled order.
    Trajectories say where they come from: x = 1000 * row + 100 * mode + step (10 Hz future
    step), y = -x."""
    scene, agent = [], []
    for i, s in enumerate(scenes):
        ids = s.agents.ids[s.agents.is_target]
        scene += [i] * len(ids)
        agent += ids.tolist()
    rng = np.random.default_rng(seed)
    n, perm = len(agent), rng.permutation(len(agent))
    x = (
        1000.0 * np.arange(n)[:, None, None]
        + 100.0 * np.arange(num_modes)[None, :, None]
        + np.arange(waymo.NUM_FUTURE)
    )
    prob = rng.dirichlet(np.ones(num_modes), n)
    return {
        "scene": np.asarray(scene, np.int64)[perm],
        "agent_id": np.asarray(agent, np.int64)[perm],
        "traj": np.stack([x, -x], axis=-1),
        "prob": -np.sort(-prob, axis=1),
    }


def _row_of(rows, scene: int, agent: int) -> int:
    (row,) = np.flatnonzero((rows["scene"] == scene) & (rows["agent_id"] == agent))
    return int(row)


# ----------------------------------------------------------------------------------------
# Schema and header
# ----------------------------------------------------------------------------------------


def test_wire_format_has_the_official_field_numbers():
    """DATA_FORMATS.md section 2.6, field by field, read back by hand."""
    header = ws.check_request("x.tar.gz", HEADER)
    sub = ws.MotionChallengeSubmission(
        submission_type=ws.MotionChallengeSubmission.MOTION_PREDICTION,
        num_model_parameters="1235K",
        **header,
    )
    scenario = sub.scenario_predictions.add(scenario_id="abc")
    obj = scenario.single_predictions.predictions.add(object_id=1580)
    xs = np.arange(16, dtype=np.float32)
    obj.trajectories.add(trajectory=ws.Trajectory(center_x=xs, center_y=-xs), confidence=0.25)
    top = _fields(sub.SerializeToString())
    strings = {3: "someone@example.com", 4: "hdgt_jax_test", 6: "Nowhere", 7: "a test"}
    strings |= {8: "https://example.com/hdgt", 12: "1235K"}
    for number, text in strings.items():
        assert top[number] == [(2, text.encode())], number
    assert top[5] == [(2, b"A. One"), (2, b"B. Two"), (2, b"C. Three")]  # authors
    assert top[13] == [(2, b"none")]  # public_model_names
    assert top[2] == [(0, 1)]  # submission_type MOTION_PREDICTION
    assert top[9] == [(0, 0)] and top[10] == [(0, 1)] and top[11] == [(0, 0)]  # always set
    (scenario_bytes,) = [v for _, v in top[1]]
    fields = _fields(scenario_bytes)
    assert fields[1] == [(2, b"abc")] and 3 not in fields  # single_predictions, not joint
    (prediction_set,) = [v for _, v in fields[2]]
    (single,) = [v for _, v in _fields(prediction_set)[1]]
    single = _fields(single)
    assert single[1] == [(0, 1580)]
    scored = _fields(single[2][0][1])
    assert scored[2] == [(5, struct.pack("<f", 0.25))]
    trajectory = _fields(scored[1][0][1])
    assert trajectory[2] == [(2, xs.tobytes())]  # packed float32, little-endian
    assert trajectory[3] == [(2, (-xs).tobytes())]


def test_header_check_names_the_missing_flag_and_the_archive_suffix():
    required = {"account_name": "--submission-account", "unique_method_name": "--submission-method"}
    for key, flag in required.items():
        with pytest.raises(ValueError, match=f"^{flag} is required for a Waymo submission"):
            ws.check_request("s.tar.gz", {**HEADER, key: "  "})
    with pytest.raises(ValueError, match=r"--submission='s.zip'.*ending in \.tar\.gz"):
        ws.check_request("s.zip", HEADER)
    with pytest.raises(ValueError, match="unknown fields"):
        ws.check_request("s.tar.gz", {**HEADER, "acount_name": "x"})
    header = ws.check_request("s.tar.gz", {**HEADER, "authors": "X, Y,", "affiliation": ""})
    assert header["authors"] == ["X", "Y"] and "affiliation" not in header


def test_evaluate_refuses_a_waymo_submission_without_account_before_any_work(tmp_path):
    config = waymo_config.get_config()  # no data dir, no run: the check comes first
    with pytest.raises(ValueError, match="--submission-account is required"):
        evaluation.evaluate(
            config,
            str(tmp_path / "none"),
            split="test",
            submission=str(tmp_path / "s.tar.gz"),
            submission_header={"unique_method_name": "m"},
        )
    with pytest.raises(ValueError, match="give a path ending in .tar.gz"):
        evaluation.evaluate(config, str(tmp_path / "none"), submission=str(tmp_path / "s"))


@pytest.mark.parametrize(
    "count, text",
    [
        (0, "0"),
        (99_999, "99999"),
        (100_000, "100K"),
        (1_234_567, "1235K"),
        (123_456_789, "123M"),
        (5 * 10**9, "5000M"),
    ],
)
def test_parameter_count_is_an_integer_with_a_multiplier_suffix(count, text):
    assert ws.format_parameter_count(count) == text


# ----------------------------------------------------------------------------------------
# The writer
# ----------------------------------------------------------------------------------------


def test_submission_holds_every_track_to_predict_at_2hz_in_shards(scenes, tmp_path, capsys):
    rows = _rows(scenes, num_modes=8)
    out = str(tmp_path / "sub.tar.gz")
    metas = [s.meta for s in scenes]
    paths, report = ws.write(out, rows, metas, HEADER, num_parameters=1_234_567, max_shard_bytes=1)
    assert paths == [out, str(tmp_path / "sub_report.json")]
    shards = ws.read(out)
    # One scenario per shard (1 byte each at most), named as Waymo's tutorials do.
    assert list(shards) == [f"motion_submission.binproto-{i:05d}-of-00003" for i in range(3)]
    expected_header = {**ws.check_request(out, HEADER), "num_model_parameters": "1235K"}
    seen = []
    for shard in shards.values():
        assert shard.submission_type == ws.MotionChallengeSubmission.MOTION_PREDICTION
        for key, value in expected_header.items():
            got = getattr(shard, key)
            assert (list(got) if isinstance(value, list) else got) == value, key
        for key in ("uses_lidar_data", "uses_camera_data", "uses_public_model_pretraining"):
            assert shard.HasField(key), key
        seen += list(shard.scenario_predictions)
    assert [p.scenario_id for p in seen] == [_official(n)[0] for n in NAMES]
    for index, (name, predictions) in enumerate(zip(NAMES, seen, strict=True)):
        assert predictions.WhichOneof("prediction_set") == "single_predictions"
        objects = predictions.single_predictions.predictions
        assert [o.object_id for o in objects] == _official(name)[1], name
        for obj in objects:
            row = _row_of(rows, index, obj.object_id)
            assert len(obj.trajectories) == 6  # 8 modes given, at most 6 kept
            for k, scored in enumerate(obj.trajectories):
                x = 1000.0 * row + 100.0 * k + np.arange(4, 80, 5)  # steps 4, 9, ..., 79
                np.testing.assert_array_equal(scored.trajectory.center_x, x.astype(np.float32))
                np.testing.assert_array_equal(scored.trajectory.center_y, -x.astype(np.float32))
                assert scored.confidence == np.float32(rows["prob"][row, k])
    assert report.num_scenarios == 3 and report.num_predictions == 6 + 3 + 4
    assert report.missing_scenarios == () and report.missing_tracks == ()
    saved = json.loads((tmp_path / "sub_report.json").read_text())
    assert saved["num_missing_tracks"] == 0 and saved["header"] == expected_header
    assert "every tracks_to_predict track is predicted" in capsys.readouterr().out
    # The default shard size keeps the three scenarios in one file.
    ws.write(out, rows, metas, HEADER, num_parameters=1)
    assert list(ws.read(out)) == ["motion_submission.binproto-00000-of-00001"]


def test_missing_tracks_and_failed_scenes_are_named_and_counted(scenes, tmp_path, capsys):
    """Scene 0 (av2) failed to build, scene 2 (b) has no rows, scene 1 (a) lacks a track."""
    split = tmp_path / "data" / "validation"
    split.mkdir(parents=True)
    for name in NAMES:
        os.symlink(FIXTURES / f"{name}.tfrecord", split / f"{name}.tfrecord")
    source = waymo.open_split(str(tmp_path / "data"), "val", 0)
    built = scenes[1:]  # the cache holds a and b; av2 is in its ``failed``
    rows = _rows(built, num_modes=3)
    lost = _official("womd_real_scenario_a")[1][1]
    keep = (rows["scene"] == 0) & (rows["agent_id"] != lost)
    rows = {k: v[keep] for k, v in rows.items()}
    out = str(tmp_path / "sub.tar.gz")
    failed = [{"index": 0, "error": "6 targets exceed max_targets=5"}]
    _, report = ws.write(out, rows, [s.meta for s in built], HEADER, failed=failed, source=source)
    (shard,) = ws.read(out).values()
    (only,) = shard.scenario_predictions
    a_id, a_tracks = _official("womd_real_scenario_a")
    assert only.scenario_id == a_id
    assert [o.object_id for o in only.single_predictions.predictions] == [
        t for t in a_tracks if t != lost
    ]
    assert all(len(o.trajectories) == 3 for o in only.single_predictions.predictions)
    assert report.missing_tracks == ({"scenario_id": a_id, "track_id": lost},)
    b_id, b_tracks = _official("womd_real_scenario_b")
    av2_id, av2_tracks = _official("av2_0a1e6f0a")
    by_id = {s["scenario_id"]: s for s in report.missing_scenarios}
    assert set(by_id) == {b_id, av2_id}
    assert by_id[b_id]["tracks_to_predict"] == b_tracks
    assert by_id[av2_id]["tracks_to_predict"] == av2_tracks
    assert by_id[av2_id]["file"] == "av2_0a1e6f0a.tfrecord" and by_id[av2_id]["record"] == 0
    assert by_id[av2_id]["error"] == failed[0]["error"]
    assert report.num_missing_tracks == 1 + len(b_tracks) + len(av2_tracks) == 11
    saved = json.loads((tmp_path / "sub_report.json").read_text())
    assert saved["num_missing_scenarios"] == 2 and saved["num_missing_tracks"] == 11
    assert saved["num_scenarios"] == 1 and saved["num_predictions"] == len(a_tracks) - 1
    printed = capsys.readouterr().out
    assert "NOT predicted: 2 scenarios and 11 tracks to predict" in printed
    for name in (a_id, b_id, av2_id):
        assert name in printed
    # A row for a track that is not to be predicted means meta and rows disagree.
    stray = {k: v.copy() for k, v in rows.items()}
    stray["agent_id"][0] = 10**6
    with pytest.raises(ValueError, match=r"rows for tracks \[1000000\] that are not in its"):
        ws.write(out, stray, [s.meta for s in built], HEADER)


def test_archive_is_replaced_whole_or_not_at_all(scenes, tmp_path, monkeypatch):
    out = tmp_path / "sub.tar.gz"
    out.write_bytes(b"the previous submission")

    def fail(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(tarfile.TarFile, "addfile", fail)
    with pytest.raises(OSError, match="disk full"):
        ws.write(str(out), _rows(scenes), [s.meta for s in scenes], HEADER)
    assert out.read_bytes() == b"the previous submission"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sub.tar.gz"]


# ----------------------------------------------------------------------------------------
# evaluate.py --submission end to end
# ----------------------------------------------------------------------------------------


def _history_only(name: str, directory: Path) -> None:
    """The fixture record as the test split ships it: the 11 observed steps only."""
    (raw,) = list(tfrecord.iter_records(str(FIXTURES / f"{name}.tfrecord")))
    scenario = wp.Scenario.FromString(raw)
    del scenario.timestamps_seconds[waymo.NUM_HISTORY :]
    del scenario.dynamic_map_states[waymo.NUM_HISTORY :]
    for track in scenario.tracks:
        del track.states[waymo.NUM_HISTORY :]
    tfrecord.write_records(str(directory / f"{name}.tfrecord"), [scenario.SerializeToString()])


@pytest.fixture(scope="module")
def waymo_run(tmp_path_factory):
    """A run of configs/waymo.py with a tiny model and drawn parameters (written the way
    train.py writes it), and a test split of the three fixtures, history only. max_agents=5
    makes the av2 scenario (6 tracks to predict) fail to build."""
    root = tmp_path_factory.mktemp("waymo_submission")
    (root / "data" / "testing").mkdir(parents=True)
    for name in NAMES:
        _history_only(name, root / "data" / "testing")
    (root / "data" / "validation").mkdir()
    for name in NAMES:  # the val split: the records with their futures
        os.symlink(FIXTURES / f"{name}.tfrecord", root / "data" / "validation" / f"{name}.tfrecord")
    config = waymo_config.get_config()
    config.data.data_dir = str(root / "data")
    config.data.max_agents = config.data.max_targets = 5
    config.model.update(hidden=16, num_layers=1, allow_unreachable=True, num_heads=2, num_modes=6)
    config.train.update(batch_size=2, eval_batch_size=2)
    workdir = root / "run"
    workdir.mkdir()
    run_config.write_config(str(workdir), config)
    dt, h, f = run_steps(config)
    sample = collate(
        [build_graph(placeholder_scene(dt, h, f), run_config.graph_config(config.data, h, f))]
    )
    model = run_config.run_model(config, f)
    tx, _ = training.make_optimizer(1e-3, 0.0, 1, 2)
    shapes = jax.eval_shape(
        lambda: training.create_train_state(jax.random.key(0), model, sample, tx)
    )
    rng = np.random.default_rng(0)
    state = jax.tree.map(
        lambda s: (
            rng.normal(0.0, 0.3, s.shape).astype(s.dtype)
            if jnp.issubdtype(s.dtype, jnp.floating)
            else np.zeros(s.shape, s.dtype)
        ),
        shapes,
    )
    ckpts = Checkpoints(str(workdir / "checkpoints"), best_metric=run_config.BEST_METRIC)
    try:
        ckpts.save(1, state, {"step": 1})
        ckpts.wait()
    finally:
        ckpts.close()
    num_params = sum(int(np.size(x)) for x in jax.tree.leaves(state.params))
    return workdir, config, num_params


def test_evaluate_cli_writes_the_submission_of_the_test_split(waymo_run, tmp_path, subprocess_env):
    workdir, config, num_params = waymo_run
    out = tmp_path / "sub.tar.gz"
    flags = [
        f"--workdir={workdir}", "--split=test", f"--submission={out}",
        "--submission-account=someone@example.com", "--submission-method=hdgt_jax_test",
        "--submission-authors=A. One,B. Two", "--submission-authors=C. Three",
        "--submission-affiliation=Nowhere", "--submission-description=a test",
        "--submission-method-link=https://example.com/hdgt", "--submission-uses-camera",
        "--submission-public-model-names=none",
    ]  # fmt: skip

    def evaluate(*more):
        return subprocess.run(
            [sys.executable, "evaluate.py", *flags, *more],
            cwd=REPO,
            env=subprocess_env,
            capture_output=True,
            text=True,
            timeout=600,
        )

    # A scene that could not be built: no incomplete submission without being asked for.
    refused = evaluate()
    assert refused.returncode == 1 and not out.exists()
    (line,) = [x for x in refused.stderr.splitlines() if x.startswith("error: ")]
    assert "--submission: 1 of the 3 test scenes could not be built" in line
    assert "6 targets do not fit into max_agents=5" in line
    assert "--submission-allow-missing" in line
    proc = evaluate("--submission-allow-missing")
    assert proc.returncode == 0, proc.stderr[-5000:]
    assert "NOT predicted: 1 scenarios and 6 tracks to predict" in proc.stdout
    assert "1 of the 3 test scenes could not be built and are in no metric" in proc.stderr
    (shard,) = ws.read(str(out)).values()
    expected = {**ws.check_request(str(out), HEADER)}
    expected["num_model_parameters"] = ws.format_parameter_count(num_params)
    for key, value in expected.items():
        got = getattr(shard, key)
        assert (list(got) if isinstance(value, list) else got) == value, key
    report = json.loads((tmp_path / "sub_report.json").read_text())
    av2_id, av2_tracks = _official(NAMES[0])
    (failed,) = report["missing_scenarios"]
    assert failed["scenario_id"] == av2_id and failed["tracks_to_predict"] == av2_tracks
    assert "do not fit into max_agents=5" in failed["error"]
    assert report["num_missing_tracks"] == len(av2_tracks) and report["missing_tracks"] == []
    # The written scenarios: every track to predict, the 2 Hz subsample of Predictor's.
    predictor = Predictor.from_workdir(str(workdir), batch_size=2)
    source = run_config.scene_source(config, "test")
    expected_scenes = predictor.predict([source[1], source[2]])
    ids = [_official(n)[0] for n in NAMES[1:]]
    assert [p.scenario_id for p in shard.scenario_predictions] == ids
    for name, got, want in zip(NAMES[1:], shard.scenario_predictions, expected_scenes, strict=True):
        assert want.scene_id == got.scenario_id
        objects = got.single_predictions.predictions
        assert [o.object_id for o in objects] == _official(name)[1]  # tracks_to_predict order
        row = {int(a): i for i, a in enumerate(want.agent_ids)}  # Predictor: scene order
        assert sorted(row) == sorted(_official(name)[1])
        for obj in objects:
            traj, prob = (
                want.trajectories[row[obj.object_id]],
                want.probabilities[row[obj.object_id]],
            )
            assert len(obj.trajectories) == 6
            for k, scored in enumerate(obj.trajectories):
                assert len(scored.trajectory.center_x) == len(scored.trajectory.center_y) == 16
                xy = np.stack([scored.trajectory.center_x, scored.trajectory.center_y], -1)
                np.testing.assert_allclose(xy, traj[k, 4::5], rtol=0, atol=1e-2)
                assert scored.confidence == pytest.approx(prob[k], abs=1e-6)


def test_distributed_evaluation_gives_the_benchmark_metrics_of_one_process(
    waymo_run, tmp_path, subprocess_env
):
    """evaluate.py --distributed with 2 processes (one CPU device each) merges both
    processes' accumulators: the generic metrics and Waymo's metric set (mAP, overlap with
    every object of the scenario) are those of one process."""
    from tests.end_to_end.test_multiprocess import _pair

    workdir, _, _ = waymo_run
    result = workdir / "eval" / "val_latest.json"
    args = [f"--workdir={workdir}", "--split=val"]
    alone = subprocess.run(
        [sys.executable, "evaluate.py", *args], cwd=REPO, env=subprocess_env,
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert alone.returncode == 0, alone.stderr[-3000:]
    one = json.loads(result.read_text())
    result.unlink()
    codes, logs = _pair("evaluate.py", args, subprocess_env, tmp_path, "eval")
    assert codes == [0, 0], [log[-3000:] for log in logs]
    two = json.loads(result.read_text())
    assert two["num_targets"] == one["num_targets"] > 0
    for key in ("minADE", "minFDE", "MR", "brier_minFDE"):
        assert two[key] == pytest.approx(one[key], rel=1e-5), key
    flat_one, flat_two = _flat(one["benchmark"]["metrics"]), _flat(two["benchmark"]["metrics"])
    assert flat_one.keys() == flat_two.keys() and len(flat_one) > 40
    for key, value in flat_one.items():
        if value is None:
            assert flat_two[key] is None, key
        else:
            assert flat_two[key] == pytest.approx(value, rel=1e-5, abs=1e-6), key
    assert flat_one["num_scenes_not_built"] == 1  # av2: 6 tracks, 5 agent slots


def _flat(tree, prefix=""):
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}/"))
        else:
            out[prefix + key] = value
    return out
