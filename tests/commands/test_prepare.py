"""The prepare CLI: a split is preprocessed into the cache training reads, with a summary, by
the local runner or Apache Beam (DirectRunner)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from configs import tiny
from configs import waymo as waymo_config
from hdgt_jax import run_config
from hdgt_jax.commands.prepare import prepare

REPO = Path(__file__).resolve().parents[2]
FIXTURES = REPO.parent / "shared" / "fixtures"


@pytest.mark.skipif(not FIXTURES.is_dir(), reason=f"the fixture folder {FIXTURES} is missing")
def test_prepare_builds_the_cache_training_reads_and_sums_what_was_dropped(tmp_path, capsys):
    data = tmp_path / "waymo" / "validation"
    data.mkdir(parents=True)
    for name in ("womd_real_scenario_a", "womd_real_scenario_b", "av2_0a1e6f0a"):
        os.symlink(FIXTURES / "waymo" / f"{name}.tfrecord", data / f"{name}.tfrecord")
    config = waymo_config.get_config()
    config.data.data_dir = str(tmp_path / "waymo")
    workdir = tmp_path / "run"
    (summary,) = prepare(config, str(workdir), ["val"], progress=False)
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == summary
    assert summary["scenes"] == 3 and summary["skipped_scenes"] == 0
    assert summary["targets"] == 3 + 4 + 6
    # Tracks never observed in the history: 28 (scenario a) + 141 (b) + 29 (converted AV2).
    assert summary["dropped_agents"] == 28 + 141 + 29
    assert summary["truncated"]["agents"] == 0 and summary["truncated"]["lane2agent"] > 0
    # Training finds the same cache instead of building another one.
    _, cached = run_config.load_split(config, str(workdir), "val", progress=False)
    assert cached.directory == summary["cache"]
    assert len(os.listdir(workdir / "cache")) == 2  # the split and the Waymo file indexes


def test_prepare_needs_somewhere_to_write():
    config = waymo_config.get_config()
    with pytest.raises(ValueError, match="--workdir or --config.data.cache_dir"):
        prepare(config, "", ["train"])


def test_the_beam_runner_writes_the_cache_the_local_runner_writes(tmp_path, subprocess_env):
    """``--runner beam`` (Beam's DirectRunner in multi-process mode, 2 worker processes,
    from the command line) and the local runner give the same shards, byte for byte, and the
    same manifest."""
    local = tmp_path / "local"
    (summary,) = prepare(tiny.get_config(), str(local), ["val"], progress=False, num_workers=0)
    beam = tmp_path / "beam"
    args = ("--config=configs/tiny.py", f"--workdir={beam}", "--split=val", "--runner=beam")
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "hdgt_jax.commands.prepare",
            *args,
            "--num-workers=0",
            "--beam-args=--runner=DirectRunner --direct_running_mode=multi_processing "
            "--direct_num_workers=2",
        ],
        cwd=REPO,
        env=subprocess_env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stderr.count("Python sdk harness exiting") == 2  # two worker processes
    beam_summary = json.loads(result.stdout.strip().splitlines()[-1])
    name = os.path.basename(summary["cache"])
    assert beam_summary == {**summary, "cache": str(beam / "cache" / name)}
    assert summary["padding"]["agents"]["capacity"] == tiny.get_config().data.max_agents
    files = sorted(os.listdir(local / "cache" / name))
    assert files == sorted(os.listdir(beam / "cache" / name))
    assert files[0] == "manifest.json" and files[1].endswith(".array_record")
    for file in files:
        assert (local / "cache" / name / file).read_bytes() == (
            beam / "cache" / name / file
        ).read_bytes(), file


def test_an_unknown_runner_is_refused(tmp_path):
    with pytest.raises(ValueError, match="preprocessing runner 'spark': expected 'local' or"):
        prepare(tiny.get_config(), str(tmp_path), ["val"], runner="spark", progress=False)
