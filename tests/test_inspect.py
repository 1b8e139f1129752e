"""The inspect CLI: one JSON line per scene with the documented keys, and a plot."""

from __future__ import annotations

import json

import numpy as np

from hdgt_jax.data import inspect
from hdgt_jax.data.graph import build_graph
from hdgt_jax.data.graph_config import GraphConfig
from hdgt_jax.types import EDGE_TYPES
from hdgt_jax.viz import save_graph_plot
from tests.scene_factory import random_scene


def test_inspect_prints_one_json_line_per_scene_and_plots(tmp_path, capsys):
    png = tmp_path / "scene.png"
    inspect.main(["--num-scenes", "3", "--max-agents", "8", "--plot", str(png)])
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3
    rows = [json.loads(line) for line in lines]
    assert len({r["scene_id"] for r in rows}) == 3
    for r in rows:
        assert {"num_agents", "num_targets", "num_lanes", "num_signs", "edges", "truncated"} <= set(
            r
        )
        assert set(r["edges"]) == set(EDGE_TYPES)
        assert {"agents", "lanes", "signs", *EDGE_TYPES} <= set(r["truncated"])
        assert 1 <= r["num_targets"] <= r["num_agents"] <= 8
        assert r["edges"]["agent2agent"] >= r["num_agents"]  # self-loops at least
    assert png.stat().st_size > 10_000


def test_plot_with_predictions(tmp_path):
    cfg = GraphConfig(max_agents=16, max_lanes=32, max_signs=8)
    g = build_graph(random_scene(0), cfg)
    traj = np.cumsum(np.ones((16, 3, 30, 2)), axis=2) + g.agent_ref[:, None, None, :2]
    probs = np.tile([0.6, 0.3, 0.1], (16, 1))
    save_graph_plot(tmp_path / "p.png", g, trajectories=traj, probabilities=probs, title="t")
    assert (tmp_path / "p.png").stat().st_size > 10_000
