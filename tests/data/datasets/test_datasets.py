"""The three real datasets end to end on the fixtures: one real scene in three formats gives
consistent scenes, real graphs keep the rigid-transform invariance, and each dataset's config
trains, evaluates with its own benchmark metrics and writes its submission."""

from __future__ import annotations

import importlib
import inspect
import json
import os
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from hdgt_jax import evaluation, run_config, train_loop
from hdgt_jax.commands.inspect_data import coverage
from hdgt_jax.data.cache import records
from hdgt_jax.data.datasets import argoverse2, interaction, registry, waymo
from hdgt_jax.data.graph import build_graph
from tests.scene_factory import transform_scene

REPO = Path(__file__).resolve().parents[3]
FIXTURES = REPO.parent / "shared" / "fixtures"
if not FIXTURES.is_dir():
    pytest.skip(f"the fixture folder {FIXTURES} is missing", allow_module_level=True)
AV2_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
AV2_DIR = FIXTURES / "argoverse2" / AV2_ID
WAYMO = FIXTURES / "waymo"
INTERACTION = FIXTURES / "interaction"
# The converted scene: AV2 step s is Waymo step s - 19 and INTERACTION step s - 40.
WAYMO_OFFSET, INTERACTION_OFFSET = 19, 40


@pytest.fixture(scope="module")
def same_scene():
    """The AV2 fixture scenario read from its three formats."""
    av2 = next(argoverse2.scenes_from_path(str(AV2_DIR)))
    wm = next(waymo.scenes_from_path(str(WAYMO / "av2_0a1e6f0a.tfrecord")))
    it = next(
        interaction.scenes_from_path(
            str(INTERACTION / "av2_0a1e6f0a.csv"), map_path=str(INTERACTION / "av2_0a1e6f0a.osm")
        )
    )
    return av2, wm, it


def _positions(scene, offset):
    """{agent id: {AV2 step: xy}} over the scene's valid states."""
    a = scene.agents
    return {
        int(i): {int(t) + offset: a.xy[n, t] for t in np.flatnonzero(a.valid[n])}
        for n, i in enumerate(a.ids)
    }


def test_one_scene_in_three_formats_gives_the_same_agents_targets_and_positions(same_scene):
    av2, wm, it = same_scene
    ids = {name: set(s.agents.ids.tolist()) for name, s in zip("awi", same_scene, strict=True)}
    assert ids["w"] <= ids["a"] and ids["i"] <= ids["a"]
    targets = {
        n: set(s.agents.ids[s.agents.is_target].tolist())
        for n, s in zip("awi", same_scene, strict=False)
    }
    focal = av2.meta["focal_track_id"]
    assert focal == 138951 and focal in targets["w"] and focal in targets["i"]
    assert targets["a"] <= targets["w"]  # Waymo predicts the focal and scored tracks and more
    assert av2.agents.ids[av2.agents.is_ego].tolist() == [139703]
    assert wm.agents.ids[wm.agents.is_ego].tolist() == [139703]
    assert it.agents.ids[it.agents.is_ego].tolist() == [focal]  # interesting agent = focal
    pa, pw, pi = (
        _positions(av2, 0),
        _positions(wm, WAYMO_OFFSET),
        _positions(it, INTERACTION_OFFSET),
    )
    compared = 0
    for other in (pw, pi):
        for agent, states in other.items():
            for step, xy in states.items():
                np.testing.assert_allclose(
                    xy, pa[agent][step], atol=1e-3, err_msg=f"{agent}@{step}"
                )
                compared += 1
    assert compared > 1000


def _lane_graph(scene, relation):
    return {(lane.id, other) for lane in scene.lanes for other in getattr(lane, relation)}


def test_one_scene_in_three_formats_gives_the_same_lanes_and_lane_graph(same_scene):
    av2, wm, it = same_scene
    assert len(av2.lanes) == len(wm.lanes) == len(it.lanes) == 71
    assert {lane.id for lane in av2.lanes} == {lane.id for lane in wm.lanes}
    assert {lane.id for lane in av2.lanes} == {lane.id for lane in it.lanes}
    for relation in ("next", "prev", "left", "right"):
        assert _lane_graph(wm, relation) == _lane_graph(av2, relation), relation
    # lanelet2's routing graphs (vehicle and bicycle, merged) link every lane as AV2 does:
    # 33 successors between vehicle lanes, 34 between bike lanes and 12 from one to the other.
    bike = {lane.id for lane in it.lanes if lane.lane_type == 3}
    for relation, count in (("next", 79), ("prev", 79), ("left", 7), ("right", 7)):
        assert _lane_graph(it, relation) == _lane_graph(av2, relation), relation
        assert len(_lane_graph(av2, relation)) == count, relation
    mixed = {(u, v) for u, v in _lane_graph(av2, "next") if (u in bike) != (v in bike)}
    assert len(mixed) == 12


def _graph_config(name, num_history, num_future):
    config = importlib.import_module(f"configs.{name}").get_config()
    return run_config.graph_config(config.data, num_history, num_future)


@pytest.mark.parametrize(
    "dataset, path",
    [
        ("waymo", WAYMO / "womd_real_scenario_a.tfrecord"),
        ("argoverse2", AV2_DIR),
        ("interaction", INTERACTION / "av2_0a1e6f0a.csv"),
    ],
)
def test_real_scene_graphs_are_invariant_to_a_rigid_transform(dataset, path):
    module = {"waymo": waymo, "argoverse2": argoverse2, "interaction": interaction}[dataset]
    kwargs = {"map_path": str(path.with_suffix(".osm"))} if dataset == "interaction" else {}
    scene = next(module.scenes_from_path(str(path), **kwargs))
    cfg = _graph_config(dataset, module.NUM_HISTORY, module.NUM_FUTURE)
    moved = transform_scene(scene, 0.7, (-312.5, 1043.0))
    g0 = build_graph(scene, cfg, float_dtype=np.float64)
    g1 = build_graph(moved, cfg, float_dtype=np.float64)
    assert int(g0.agent_mask.sum()) > 10 and int(g0.lane_mask.sum()) > 50
    for field in ("agent_hist", "agent_future", "lane_points", "sign_points"):
        np.testing.assert_allclose(getattr(g1, field), getattr(g0, field), atol=1e-5, err_msg=field)
    for name, es in g0.edges.items():
        np.testing.assert_array_equal(g1.edges[name].mask, es.mask, err_msg=name)
        np.testing.assert_array_equal(g1.edges[name].src, es.src, err_msg=name)
        np.testing.assert_allclose(g1.edges[name].pose, es.pose, atol=1e-5, err_msg=name)
    assert coverage([g0]) == coverage([g1])


@pytest.mark.parametrize(
    "dataset, path",
    [
        ("waymo", WAYMO / "womd_real_scenario_a.tfrecord"),
        ("argoverse2", AV2_DIR),
        ("interaction", INTERACTION / "av2_0a1e6f0a.csv"),
    ],
)
def test_real_scene_graphs_do_not_change_when_the_scene_is_far_from_the_map_origin(dataset, path):
    """Map-projection coordinates (UTM: up to 1e7 m) lose nothing: graph building subtracts
    the scene origin in float64 first, so every float32 graph array stays the same."""
    module = {"waymo": waymo, "argoverse2": argoverse2, "interaction": interaction}[dataset]
    kwargs = {"map_path": str(path.with_suffix(".osm"))} if dataset == "interaction" else {}
    scene = next(module.scenes_from_path(str(path), **kwargs))
    cfg = _graph_config(dataset, module.NUM_HISTORY, module.NUM_FUTURE)
    base = records.graph_to_arrays(build_graph(scene, cfg))
    for shift in (1e3, 1e6, 1e7):
        far = build_graph(transform_scene(scene, 0.0, (shift, -shift)), cfg)
        np.testing.assert_allclose(
            far.scene_origin - base["scene_origin"], [shift, -shift], rtol=0, atol=1e-6
        )
        for key, value in records.graph_to_arrays(far).items():
            if key == "scene_origin":
                continue
            if value.dtype.kind == "f":
                np.testing.assert_allclose(value, base[key], rtol=0, atol=1e-4, err_msg=key)
            else:
                np.testing.assert_array_equal(value, base[key], err_msg=f"{key} at {shift} m")


# ----------------------------------------------------------------------------------------
# Train, evaluate, submit: each dataset's config on its fixtures
# ----------------------------------------------------------------------------------------


def _link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    os.symlink(src, dst)


def _waymo_dir(root: Path) -> Path:
    for split in ("training", "validation"):
        for name in ("womd_real_scenario_a", "womd_real_scenario_b", "av2_0a1e6f0a"):
            _link(WAYMO / f"{name}.tfrecord", root / split / f"{name}.tfrecord")
    return root


def _argoverse2_dir(root: Path) -> Path:
    for split in ("train", "val"):
        _link(AV2_DIR, root / split / AV2_ID)
    # The test split: the same scenario with its observed rows only, as AV2 ships it.
    test = root / "test" / AV2_ID
    test.mkdir(parents=True)
    table = pq.read_table(AV2_DIR / f"scenario_{AV2_ID}.parquet")
    observed = table.filter(table.column("observed"))
    pq.write_table(observed, test / f"scenario_{AV2_ID}.parquet")
    _link(AV2_DIR / f"log_map_archive_{AV2_ID}.json", test / f"log_map_archive_{AV2_ID}.json")
    return root


def _interaction_dir(root: Path) -> Path:
    _link(INTERACTION / "av2_0a1e6f0a.osm", root / "maps" / "Converted.osm")
    for split in ("train", "val"):
        _link(INTERACTION / "av2_0a1e6f0a.csv", root / split / f"Converted_{split}.csv")
    # The test split: the observed frames 1-10 only.
    lines = (INTERACTION / "av2_0a1e6f0a.csv").read_text().splitlines()
    frame = lines[0].split(",").index("frame_id")
    observed = [lines[0]] + [ln for ln in lines[1:] if int(ln.split(",")[frame]) <= 10]
    (root / "test_single-agent").mkdir(parents=True)
    (root / "test_single-agent" / "Converted_obs.csv").write_text("\n".join(observed) + "\n")
    return root


DATA_DIRS = {"waymo": _waymo_dir, "argoverse2": _argoverse2_dir, "interaction": _interaction_dir}
# val targets of the fixtures: Waymo 3 + 4 + 6, AV2 focal + scored, INTERACTION 12.
VAL_TARGETS = {"waymo": 13, "argoverse2": 2, "interaction": 12}


def _tiny(config, data_dir: Path):
    config.data.data_dir = str(data_dir)
    # The data path is under test, not the model: one layer compiles in half the time.
    config.model.update(hidden=16, num_layers=1, allow_unreachable=True, num_heads=2, num_modes=6)
    config.optim.warmup_epochs = 0.0
    config.train.update(
        batch_size=2,
        eval_batch_size=2,
        num_steps=2,
        log_every=1,
        eval_every=2,
        checkpoint_every=2,
        num_eval_plot_scenes=0,
    )
    return config


@pytest.mark.parametrize("dataset", sorted(DATA_DIRS))
def test_dataset_config_trains_evaluates_and_submits(dataset, tmp_path, capsys):
    config = importlib.import_module(f"configs.{dataset}").get_config()
    config = _tiny(config, DATA_DIRS[dataset](tmp_path / "data"))
    workdir = tmp_path / "run"
    train_loop.train_and_evaluate(config, str(workdir))
    result = evaluation.evaluate(config, str(workdir), split="val", progress=False)
    out = capsys.readouterr().out
    assert f"{dataset} benchmark metrics" in out
    assert result["num_targets"] == VAL_TARGETS[dataset]
    bench = result["benchmark"]
    assert bench["dataset"] == dataset and bench["selection"]["minADE"]
    headline = importlib.import_module(f"hdgt_jax.leaderboard.{dataset}").HEADLINE
    for key in headline:
        assert np.isfinite(bench["metrics"][key]), key
    if dataset == "waymo":  # overlaps with every object of the scenario, soft mAP
        for key in ("overlap_rate_3s", "soft_mAP_8s"):
            assert bench["metrics"]["vehicle"][key] is not None, key
        assert bench["metrics"]["count"]["overlap_rate_3s"] == VAL_TARGETS[dataset]
    saved = json.loads((workdir / "eval" / "val_latest.json").read_text())
    assert saved["benchmark"]["selection"] == bench["selection"]
    if dataset == "waymo":
        return  # the Waymo submission: tests/data/datasets/test_waymo_submission.py
    sub = tmp_path / ("sub.parquet" if dataset == "argoverse2" else "sub")
    test = evaluation.evaluate(
        config, str(workdir), split="test", submission=str(sub), progress=False
    )
    assert test["num_targets"] == 0  # no future labels in the test split
    if dataset == "argoverse2":
        table = pq.read_table(sub).to_pydict()
        # The focal track only (the scored track 139344 is a training target, not scored).
        assert set(table["track_id"]) == {"138951"}
        assert len(table["track_id"]) == 6
        for track in ("138951",):
            p = [
                q
                for q, t in zip(table["probability"], table["track_id"], strict=False)
                if t == track
            ]
            assert sum(p) == pytest.approx(1.0)
        assert all(len(x) == 60 for x in table["predicted_trajectory_x"])
    else:
        for kind in ("single_agent", "multi_agent"):
            rows = (sub / kind / "Converted_sub.csv").read_text().splitlines()
            assert len(rows) == 1 + 12 * 30, kind
            header = rows[0].split(",")
            assert header[:4] == ["case_id", "track_id", "frame_id", "timestamp_ms"]
            frames = sorted({int(r.split(",")[2]) for r in rows[1:]})
            assert frames == list(range(11, 41))


@pytest.mark.parametrize("name", sorted(registry.DATASET_MODULES))
def test_every_dataset_module_meets_the_contract(name):
    """``base.DatasetModule``: the constants, the two readers with the stated parameters, a
    leaderboard module with the metric and submission interface, path options that are
    keywords of ``scenes_from_path``."""
    module = registry.dataset_module(name)
    for attr, kind in (("DT", float), ("NUM_HISTORY", int), ("NUM_FUTURE", int)):
        assert isinstance(getattr(module, attr), kind), attr
    assert module.DT > 0 and module.NUM_HISTORY >= 1 and module.NUM_FUTURE >= 1
    split_params = inspect.signature(module.open_split).parameters
    assert list(split_params)[:3] == ["data_dir", "split", "num_scenes"]
    assert split_params["cache_dir"].kind is inspect.Parameter.KEYWORD_ONLY
    path_params = inspect.signature(module.scenes_from_path).parameters
    for option, (keyword, help_text) in module.PATH_OPTIONS.items():
        assert keyword in path_params and help_text, option
    board = registry.leaderboard_module(name)
    assert board is not None and board.__name__ == f"hdgt_jax.leaderboard.{module.LEADERBOARD}"
    for fn in ("accumulate", "merge", "zeros", "finalize", "write_submission"):
        assert callable(getattr(board, fn)), fn
    assert board.HEADLINE and board.SELECTION


def test_path_options_belong_to_their_dataset():
    assert registry.path_options() == {
        "map": ("interaction: the .osm map of a track CSV", "interaction")
    }
    assert registry.path_kwargs("interaction", {"map": "m.osm"}) == {"map_path": "m.osm"}
    assert registry.path_kwargs("waymo", {"map": None}) == {}
    with pytest.raises(ValueError, match="--map is for --dataset interaction only"):
        registry.path_kwargs("waymo", {"map": "m.osm"})
    assert registry.leaderboard_module("synthetic") is None
