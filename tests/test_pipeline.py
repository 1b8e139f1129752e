"""Data pipeline: dataset dispatch errors, the preprocessing cache, epoch order, prefetching."""

from __future__ import annotations

import dataclasses
import os
import threading

import jax
import numpy as np
import pytest

from hdgt_jax.data import graph as graph_lib
from hdgt_jax.data import pipeline
from hdgt_jax.data.graph import build_graph
from hdgt_jax.data.graph_config import GraphConfig
from tests.scene_factory import random_scene

GRAPH = GraphConfig(max_agents=6, max_lanes=8, max_signs=4, lane_points=4, sign_points=4)


@dataclasses.dataclass(frozen=True)
class RandomSource:
    """A scene source over ``random_scene`` (any split, ``num`` scenes)."""

    num: int
    seed: int = 0
    dt: float = 0.1
    num_history: int = 10
    num_future: int = 30

    def __len__(self) -> int:
        return self.num

    def __getitem__(self, index: int):
        return random_scene(self.seed * 1000 + index, num_agents=8)

    def describe(self) -> dict:
        return {"dataset": "random", "num": self.num, "seed": self.seed}


@pytest.fixture(scope="module")
def cached(tmp_path_factory):
    cache_dir = str(tmp_path_factory.mktemp("cache"))
    messages = []
    split = pipeline.preprocess(
        RandomSource(7),
        GRAPH,
        cache_dir,
        split="train",
        shard_size=3,
        log=messages.append,
        progress=False,
    )
    return split, cache_dir, messages


def test_cache_matches_direct_graph_building_and_reports_truncation(cached):
    split, _, messages = cached
    assert len(split) == 7
    files = sorted(os.listdir(split.directory))
    assert files == ["manifest.json", "shard_00000.npz", "shard_00001.npz", "shard_00002.npz"]
    source = RandomSource(7)
    expected = [build_graph(source[i], GRAPH, scene_index=i) for i in range(7)]
    assert split.scene_ids == tuple(source[i].scene_id for i in range(7))
    for i in (0, 4, 6):
        got = split.batch(np.array([i]))
        want = jax.tree.map(lambda x: np.asarray(x)[None], expected[i])
        assert jax.tree.structure(got) == jax.tree.structure(want)
        jax.tree.map(np.testing.assert_array_equal, got, want)
        got.validate()
    totals = {k: sum(int(g.num_truncated[k]) for g in expected) for k in expected[0].num_truncated}
    assert split.truncation == totals
    assert any(totals.values()), "the random scenes should overflow the tiny padding"
    cut = ", ".join(f"{k}={v}" for k, v in sorted(totals.items()) if v)
    assert messages == [f"train: built cache {split.directory} (7 scenes); padding truncated {cut}"]


def test_second_call_reuses_the_cache_without_building(cached, monkeypatch):
    split, cache_dir, _ = cached

    def fail(*args, **kwargs):
        raise AssertionError("graphs rebuilt although the cache exists")

    monkeypatch.setattr(graph_lib, "build_graph", fail)
    messages = []
    again = pipeline.preprocess(
        RandomSource(7), GRAPH, cache_dir, split="train", log=messages.append, progress=False
    )
    assert again.directory == split.directory
    assert messages[0].startswith("train: reused cache")
    jax.tree.map(np.testing.assert_array_equal, dict(again.arrays), dict(split.arrays))


def test_cache_key_follows_source_and_graph_config():
    base = pipeline.cache_key(RandomSource(7), GRAPH)
    assert base == pipeline.cache_key(RandomSource(7), GraphConfig(**dataclasses.asdict(GRAPH)))
    assert base != pipeline.cache_key(RandomSource(8), GRAPH)
    assert base != pipeline.cache_key(RandomSource(7, seed=1), GRAPH)
    assert base != pipeline.cache_key(RandomSource(7), dataclasses.replace(GRAPH, max_agents=7))
    edges = {**GRAPH.max_in_edges, "lane2agent": 3}
    assert base != pipeline.cache_key(
        RandomSource(7), dataclasses.replace(GRAPH, max_in_edges=edges)
    )


def test_interrupted_build_leaves_no_cache(tmp_path, monkeypatch):
    calls = []

    def build_then_fail(scene, cfg, scene_index=0):
        calls.append(scene_index)
        if scene_index == 4:
            raise KeyboardInterrupt
        return build_graph(scene, cfg, scene_index=scene_index)

    monkeypatch.setattr(graph_lib, "build_graph", build_then_fail)
    with pytest.raises(KeyboardInterrupt):
        pipeline.preprocess(
            RandomSource(7),
            GRAPH,
            str(tmp_path),
            split="val",
            shard_size=2,
            progress=False,
            log=lambda _: None,
        )
    assert calls == [0, 1, 2, 3, 4]
    assert os.listdir(tmp_path) == []


def test_padding_rows_carry_no_targets(cached):
    split, _, _ = cached
    batch = split.batch(np.array([2, -1]))
    assert batch.scene_index.tolist() == [2, -1]
    assert batch.agent_is_target[0].any() and not batch.agent_is_target[1].any()
    assert not batch.agent_future_mask[1].any()
    np.testing.assert_array_equal(batch.agent_hist[1], split.arrays["agent_hist"][0])


@pytest.mark.parametrize("num_scenes,batch_size", [(10, 4), (8, 4), (3, 5)])
def test_each_epoch_covers_every_scene_once_in_a_seeded_order(num_scenes, batch_size):
    orders = [pipeline.epoch_order(num_scenes, batch_size, epoch=e, seed=3) for e in range(3)]
    for order in orders:
        assert order.shape == (pipeline.steps_per_epoch(num_scenes, batch_size), batch_size)
        real = order[order >= 0]
        assert sorted(real.tolist()) == list(range(num_scenes))
        # Padding only at the end of the epoch.
        assert (order.reshape(-1)[num_scenes:] == -1).all()
    np.testing.assert_array_equal(
        orders[1], pipeline.epoch_order(num_scenes, batch_size, epoch=1, seed=3)
    )
    assert not np.array_equal(
        orders[1], pipeline.epoch_order(num_scenes, batch_size, epoch=1, seed=4)
    )
    if num_scenes > 3:
        assert not np.array_equal(orders[0], orders[1])


def test_train_batches_resume_at_any_step(cached):
    split, _, _ = cached
    full = pipeline.train_batches(split, 3, seed=5)
    run = [next(full) for _ in range(9)]  # 3 batches per epoch: three epochs
    assert [s for s, _ in run] == list(range(9))
    for start in (1, 3, 7):
        resumed = pipeline.train_batches(split, 3, seed=5, start_step=start)
        for step, batch in run[start:]:
            got_step, got = next(resumed)
            assert got_step == step
            np.testing.assert_array_equal(got.scene_index, batch.scene_index)
    epoch0 = np.concatenate([b.scene_index for _, b in run[:3]])
    assert sorted(epoch0[epoch0 >= 0].tolist()) == list(range(7))


def test_process_slices_tile_the_global_batch(cached):
    split, _, _ = cached
    global_batch = next(pipeline.train_batches(split, 4, seed=0))[1]
    parts = [
        next(pipeline.train_batches(split, 4, seed=0, process_index=p, process_count=2))[1]
        for p in range(2)
    ]
    np.testing.assert_array_equal(
        np.concatenate([p.scene_index for p in parts]), global_batch.scene_index
    )
    with pytest.raises(ValueError, match="batch size 3 must be a positive multiple of the 2"):
        next(pipeline.train_batches(split, 3, seed=0, process_count=2))


def test_eval_batches_one_ordered_pass(cached):
    split, _, _ = cached
    ids = np.concatenate([b.scene_index for b in pipeline.eval_batches(split, 3)])
    assert ids.tolist() == [0, 1, 2, 3, 4, 5, 6, -1, -1]
    assert len(list(pipeline.eval_batches(split, 3, limit=1))) == 1


def test_prefetcher_yields_in_order_and_reraises():
    with pipeline.Prefetcher(iter(range(20)), size=3, transform=lambda x: x * 2) as items:
        assert list(items) == [2 * i for i in range(20)]

    def broken():
        yield 1
        raise RuntimeError("loader failed")

    items = pipeline.Prefetcher(broken(), size=2)
    assert next(items) == 1
    with pytest.raises(RuntimeError, match="loader failed"):
        next(items)
    items.close()


def test_prefetcher_close_stops_an_endless_producer():
    def endless():
        i = 0
        while True:
            yield i
            i += 1

    before = threading.active_count()
    items = pipeline.Prefetcher(endless(), size=2)
    assert next(items) == 0
    items.close()
    assert threading.active_count() == before


def test_file_datasets_need_an_existing_non_empty_data_dir(tmp_path):
    with pytest.raises(ValueError, match="data.data_dir is not set"):
        pipeline.load_scenes("interaction", "train")
    missing = tmp_path / "missing"
    with pytest.raises(ValueError, match=f"data.data_dir '{missing}'.*does not exist"):
        pipeline.load_scenes("interaction", "train", data_dir=str(missing))
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match=f"data.data_dir '{empty}'.*is empty"):
        pipeline.load_scenes("waymo", "val", data_dir=str(empty))
    (empty / "file").write_text("x")
    with pytest.raises(ValueError, match="no loader for dataset 'nuscenes'"):
        pipeline.load_scenes("nuscenes", "val", data_dir=str(empty))


def test_synthetic_source_checks_its_arguments():
    with pytest.raises(ValueError, match="unknown synthetic preset 'argo'"):
        pipeline.load_scenes("synthetic", "train", num_scenes=2, preset="argo")
    with pytest.raises(ValueError, match="data.num_train_scenes must be >= 1"):
        pipeline.load_scenes("synthetic", "train", num_scenes=0, preset="interaction")
    with pytest.raises(ValueError, match="data.synthetic.max_lanes: not a SyntheticConfig field"):
        pipeline.load_scenes(
            "synthetic",
            "train",
            num_scenes=2,
            preset="interaction",
            synthetic_overrides={"max_lanes": 3},
        )
    source = pipeline.load_scenes(
        "synthetic",
        "val",
        num_scenes=2,
        preset="interaction",
        synthetic_overrides={"max_agents": 5, "max_targets": 1},
    )
    assert (len(source), source.num_history, source.num_future, source.dt) == (2, 10, 30, 0.1)
    scene = source[1]
    assert scene.agents.num <= 5 and scene.agents.is_target.sum() == 1
    assert source.describe()["generator"]["max_agents"] == 5


def test_worker_processes_build_the_same_cache(cached, tmp_path):
    split, _, _ = cached
    parallel = pipeline.preprocess(
        RandomSource(7),
        GRAPH,
        str(tmp_path),
        split="train",
        shard_size=3,
        num_workers=2,
        progress=False,
        log=lambda _: None,
    )
    assert parallel.scene_ids == split.scene_ids and parallel.truncation == split.truncation
    jax.tree.map(np.testing.assert_array_equal, dict(parallel.arrays), dict(split.arrays))


@dataclasses.dataclass(frozen=True)
class PartlyBadSource(RandomSource):
    """Scene 1 raises like a loader on a damaged file; every scene carries loader meta."""

    def __getitem__(self, index: int):
        if index == 1:
            raise ValueError("record 1 of 'part-0.tfrecord': data CRC mismatch")
        scene = super().__getitem__(index)
        return dataclasses.replace(scene, meta={"num_dropped_agents": index, "file": "x"})

    def describe(self) -> dict:
        return {**super().describe(), "bad": 1}


def test_a_bad_scene_is_skipped_and_counted_unless_strict(tmp_path):
    messages = []
    split = pipeline.preprocess(
        PartlyBadSource(4),
        GRAPH,
        str(tmp_path),
        split="train",
        log=messages.append,
        progress=False,
    )
    assert len(split) == 3
    assert [f["index"] for f in split.failed] == [1]
    assert "data CRC mismatch" in split.failed[0]["error"]
    assert any("skipping scene 1" in m and "part-0.tfrecord" in m for m in messages)
    assert "1 skipped" in messages[-1]
    # Positions in the cached split, not the source: scene ids and meta line up without gaps.
    np.testing.assert_array_equal(split.arrays["scene_index"], [0, 1, 2])
    assert [m["num_dropped_agents"] for m in split.scene_meta] == [0, 2, 3]
    expected = [PartlyBadSource(4)[i].scene_id for i in (0, 2, 3)]
    assert list(split.scene_ids) == expected
    with pytest.raises(ValueError, match="scene 1 of the split: record 1 of 'part-0.tfrecord'"):
        pipeline.preprocess(
            PartlyBadSource(4),
            GRAPH,
            str(tmp_path / "strict"),
            split="train",
            strict=True,
            progress=False,
        )
    assert not os.listdir(tmp_path / "strict")  # nothing half-written left behind
