"""The prepare CLI: a split is preprocessed into the cache training reads, with a summary."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from configs import waymo as waymo_config
from hdgt_jax import run_config
from hdgt_jax.data.prepare import prepare

FIXTURES = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures"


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
