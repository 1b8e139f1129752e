"""The inspect CLI: one JSON line per scene with the documented keys, and a plot."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hdgt_jax.commands import inspect_data
from hdgt_jax.data.graph import build_graph
from hdgt_jax.data.graph_config import GraphConfig
from hdgt_jax.enums import EDGE_TYPES
from hdgt_jax.viz import save_graph_plot
from tests.scene_factory import random_scene


def test_inspect_prints_one_json_line_per_scene_and_plots(tmp_path, capsys):
    png = tmp_path / "scene.png"
    inspect_data.main(["--num-scenes", "3", "--max-agents", "8", "--plot", str(png)])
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


FIXTURES = Path(__file__).resolve().parents[2].parent / "shared" / "fixtures"
REAL_PATHS = {
    "waymo": [str(FIXTURES / "waymo" / "womd_real_scenario_a.tfrecord")],
    "argoverse2": [str(FIXTURES / "argoverse2" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151")],
    "interaction": [
        str(FIXTURES / "interaction" / "av2_0a1e6f0a.csv"),
        "--map",
        str(FIXTURES / "interaction" / "av2_0a1e6f0a.osm"),
    ],
}


@pytest.mark.skipif(not FIXTURES.is_dir(), reason=f"the fixture folder {FIXTURES} is missing")
@pytest.mark.parametrize("dataset", sorted(REAL_PATHS))
def test_inspect_reads_every_dataset_with_its_config_padding_and_plots(dataset, tmp_path, capsys):
    plots = tmp_path / "plots"
    args = ["--dataset", dataset, *REAL_PATHS[dataset], "--config", f"configs/{dataset}.py"]
    inspect_data.main([*args, "--coverage", "--plot", str(plots)])
    out = capsys.readouterr().out.strip().splitlines()
    row = json.loads(out[0])
    assert row["num_targets"] >= 1 and row["num_lanes"] > 50
    assert "num_dropped_agents" in row
    table = out[1:]
    assert table[0].split() == ["padding", "coverage", "kept", "real", "share"]
    shares = {line.split()[0]: line.split() for line in table[1:]}
    assert set(shares) == {"agents", "lanes", "signs", *EDGE_TYPES}
    kept, real = int(shares["agents"][1]), int(shares["agents"][2])
    assert kept == row["num_agents"] and real == kept + row["truncated"]["agents"]
    (png,) = plots.iterdir()
    assert png.suffix == ".png" and png.stat().st_size > 10_000


def test_inspect_errors_name_the_file_in_one_line(tmp_path, capsys):
    bad = tmp_path / "broken.tfrecord"
    bad.write_bytes(b"\x05\x00\x00")
    with pytest.raises(SystemExit) as exit_info:
        inspect_data.main(["--dataset", "waymo", str(bad)])
    assert exit_info.value.code == 1
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("error: ") and "broken.tfrecord" in line
    with pytest.raises(ValueError, match="broken.tfrecord"):  # the traceback, on request
        inspect_data.main(["--dataset", "waymo", str(bad), "--verbosity", "1"])
    with pytest.raises(SystemExit, match="--num-scenes must be >= 1, got 0"):
        inspect_data.main(["--dataset", "synthetic", "--num-scenes", "0"])


def test_a_config_file_works_from_any_directory_in_a_plain_shell(tmp_path):
    """``--config configs/waymo.py`` imports ``configs.default``: the command puts the
    repository on the path itself, as a console script run from elsewhere needs."""
    import os
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[2]
    plain = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "PYTHONPATH")}
    done = subprocess.run(
        [sys.executable, "-m", "hdgt_jax.commands.inspect_data", "--dataset=waymo",
         *REAL_PATHS["waymo"], f"--config={repo / 'configs' / 'waymo.py'}", "--coverage"],
        cwd=tmp_path, env={**plain, "JAX_PLATFORMS": "cpu"}, capture_output=True, text=True,
        timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    row = json.loads(done.stdout.splitlines()[0])
    assert row["scene_id"] == "637f20cafde22ff8" and row["num_lanes"] > 0
    assert "padding coverage" in done.stdout


def test_a_path_without_scenes_is_said_and_no_scene_at_all_is_an_error(tmp_path, capsys):
    empty = tmp_path / "empty.tfrecord"
    empty.write_bytes(b"")
    inspect_data.main(["--dataset", "waymo", str(empty), *REAL_PATHS["waymo"]])
    captured = capsys.readouterr()
    assert f"warning: 0 scenes in {empty} (dataset 'waymo')" in captured.err
    assert len(captured.out.strip().splitlines()) == 1  # the real scene's line
    header = tmp_path / "header_only.csv"
    header.write_text(
        (FIXTURES / "interaction" / "av2_0a1e6f0a.csv").read_text().splitlines()[0] + "\n"
    )
    with pytest.raises(SystemExit) as exit_info:
        inspect_data.main(
            ["--dataset", "interaction", str(header),
             "--map", str(FIXTURES / "interaction" / "av2_0a1e6f0a.osm")]
        )  # fmt: skip
    assert exit_info.value.code == 1
    err = capsys.readouterr().err
    assert f"0 scenes in {header}" in err and "error: no interaction scene in" in err


def test_plot_file_names_never_collide_and_never_leave_the_directory():
    from hdgt_jax.viz import UniqueNames, file_name

    names = UniqueNames()
    assert names.stem("x/y") == ("x_y", False)
    assert names.stem("x_y") == ("x_y-2", True)  # the same file name: another one
    assert names.stem("x/y") == ("x_y-3", True)  # one id twice
    assert names.stem("X_Y") == ("X_Y-4", True)  # case-insensitive file systems
    assert file_name("..") == "__" and file_name(".hidden") == "_hidden" and file_name("") == "_"
