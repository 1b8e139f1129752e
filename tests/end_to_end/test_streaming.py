"""Streaming: a split whose padded graphs are larger than a memory cap is preprocessed, trained
on and read end to end (every scene, one epoch of the input pipeline) by a process whose
resident memory grows by less than that cap in each phase (sampled every 2 ms).

The run goes through a subprocess (its memory is its own) with the tiny config's shapes, so
it shares the XLA compilation cache and the test worker of the tiny run (``conftest.py``).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
NUM_SCENES = 1000
CAP_MB = 6.0  # resident memory a phase may add; the split's padded graphs take ~10.7 MB

# Samples the child's resident memory every 2 ms during a phase; reports the most it added.
CHILD = """
import json, sys, threading, time

def rss_mb():
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) for l in f if l.startswith("VmRSS")) / 1024

class Peak:
    def __enter__(self):
        self.base, self.peak, self.stop = rss_mb(), 0.0, threading.Event()
        self.thread = threading.Thread(target=self.sample, daemon=True)
        self.thread.start()
        return self

    def sample(self):
        while not self.stop.is_set():
            self.peak = max(self.peak, rss_mb())
            time.sleep(0.002)

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join()
        self.added = max(self.peak, rss_mb()) - self.base

from configs import tiny
from hdgt_jax import run_config, train_loop
from hdgt_jax.data import feeding, train_input

workdir, num_scenes = sys.argv[1], int(sys.argv[2])
config = tiny.get_config()
config.data.num_train_scenes = num_scenes
config.data.num_workers = 2
config.data.shard_size = 128
# The tiny run's schedule (3 warm-up steps of 8), so its compiled step is reused.
config.optim.warmup_epochs = 3 / feeding.steps_per_epoch(num_scenes, config.train.batch_size)
out = {"start": time.time()}
run_config.load_split(config, workdir, "val", progress=False)  # loads the libraries
with Peak() as phase:
    _, split = run_config.load_split(config, workdir, "train", progress=False)
out["preprocess_added_mb"] = phase.added
out["preprocessed_s"] = time.time() - out["start"]
state = train_loop.train_and_evaluate(config, workdir)
out["trained_steps"] = int(state.step)
out["trained_s"] = time.time() - out["start"]
with Peak() as phase, train_input.train_iterator(split, 4, seed=0) as batches:
    seen = set()
    for _ in range(feeding.steps_per_epoch(num_scenes, 4)):
        seen.update(int(i) for i in next(batches)[1].scene_index if i >= 0)
out["epoch_added_mb"] = phase.added
out["epoch_scenes"] = len(seen)
out["padded_mb"] = num_scenes * sum(v.nbytes for v in split.scene(0).values()) / 2**20
print(json.dumps(out))
"""


@pytest.mark.xdist_group("tiny_runs")
def test_a_split_larger_than_the_memory_cap_is_preprocessed_and_trained_on(
    tiny_run, subprocess_env, tmp_path
):
    del tiny_run  # run first: it fills the compilation cache with the tiny programs
    result = subprocess.run(
        [sys.executable, "-c", CHILD, str(tmp_path / "run"), str(NUM_SCENES)],
        cwd=REPO,
        env=subprocess_env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-5000:]
    out = json.loads(result.stdout.strip().splitlines()[-1])
    assert out["padded_mb"] > 1.5 * CAP_MB, out  # the split would not fit under the cap
    assert out["trained_steps"] == 8
    assert out["epoch_scenes"] == NUM_SCENES
    assert out["preprocess_added_mb"] < CAP_MB, out
    assert out["epoch_added_mb"] < CAP_MB, out
