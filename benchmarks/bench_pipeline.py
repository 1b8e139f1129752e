"""Preprocessing speed, cache size and input-pipeline speed against the train step's demand.

Usage:
  python benchmarks/bench_pipeline.py [--scenes 256] [--waymo-scenes 32] [--batches 200]
      [--threads 2] [--workers 0] [--steps 5]

Prints one line each for:

- ``preprocess``: the local runner in one process (one core) on the default config's
  synthetic split: scenes/s (wall and per CPU second), and the cache's bytes per scene
  (ArrayRecord shards) against the padded arrays' bytes per scene;
- ``bytes``: bytes per scene for the synthetic Waymo preset with ``configs/waymo.py``'s
  padding, and for the real Waymo fixtures (``../shared/fixtures/waymo``, where present);
- ``input``: batches/s of ``train_input.train_iterator`` over the default split (global
  batch of the default config), against the batches/s the default train step consumes
  on this machine (its compiled step timed on one batch).

Quote numbers from a quiet machine; name the CPU.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import jax  # noqa: E402

from configs import default, waymo  # noqa: E402
from hdgt_jax import run_config, training  # noqa: E402
from hdgt_jax.data import train_input  # noqa: E402

FIXTURES = REPO.parent / "shared" / "fixtures" / "waymo"


def _split(config, workdir: str, split: str = "train"):
    wall, cpu = time.perf_counter(), time.process_time()
    _, cached = run_config.load_split(config, workdir, split, progress=False, log=lambda _: None)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return cached, wall, cpu


def _bytes_per_scene(cached) -> tuple[float, float]:
    """(cache bytes, padded-array bytes) per scene."""
    files = [f for f in os.listdir(cached.directory) if f.endswith(".array_record")]
    stored = sum(os.path.getsize(os.path.join(cached.directory, f)) for f in files)
    padded = sum(v.nbytes for v in cached.scene(0).values())
    return stored / len(cached), padded


def bench_preprocess(root: str, num_scenes: int):
    config = default.get_config()
    config.data.num_train_scenes = num_scenes
    cached, wall, cpu = _split(config, os.path.join(root, "default"))
    stored, padded = _bytes_per_scene(cached)
    print(
        f"preprocess: default synthetic, {num_scenes} scenes in {wall:.1f} s wall "
        f"({cpu:.1f} s cpu, one process): {num_scenes / wall:.1f} scenes/s, "
        f"{num_scenes / cpu:.1f} scenes per cpu-second; cache {stored / 1e3:.1f} kB/scene "
        f"(padded arrays {padded / 1e3:.1f} kB/scene, {padded / stored:.1f}x)"
    )
    return config, cached


def bench_bytes(root: str, waymo_scenes: int) -> None:
    config = waymo.get_config()
    config.data.dataset, config.data.preset = "synthetic", "waymo"
    config.data.num_train_scenes = waymo_scenes
    cached, wall, _ = _split(config, os.path.join(root, "waymo_synthetic"))
    stored, padded = _bytes_per_scene(cached)
    print(
        f"bytes: synthetic Waymo preset, configs/waymo.py padding, {waymo_scenes} scenes: "
        f"cache {stored / 1e6:.3f} MB/scene (padded arrays {padded / 1e6:.3f} MB/scene, "
        f"{padded / stored:.1f}x); {waymo_scenes / wall:.1f} scenes/s"
    )
    if not FIXTURES.is_dir():
        print(f"bytes: real Waymo fixtures: {FIXTURES} missing, skipped")
        return
    data = Path(root) / "waymo_real" / "validation"
    data.mkdir(parents=True)
    for f in FIXTURES.glob("*.tfrecord"):
        os.symlink(f, data / f.name)
    config = waymo.get_config()
    config.data.data_dir = str(data.parent)
    cached, _, _ = _split(config, os.path.join(root, "waymo_real_run"), "val")
    stored, padded = _bytes_per_scene(cached)
    print(
        f"bytes: real Waymo fixtures ({len(cached)} scenes), configs/waymo.py padding: cache "
        f"{stored / 1e6:.3f} MB/scene (padded arrays {padded / 1e6:.3f} MB/scene, "
        f"{padded / stored:.1f}x)"
    )


def bench_input(config, cached, *, batches: int, threads: int, workers: int, steps: int):
    batch_size = config.train.batch_size
    with train_input.train_iterator(
        cached, batch_size, seed=0, threads=threads, workers=workers
    ) as it:
        next(it)  # start-up (threads, worker processes) is not timed
        start = time.perf_counter()
        for _ in range(batches):
            _, batch = next(it)
        rate = batches / (time.perf_counter() - start)
    model = run_config.make_model(config.model, batch.agent_future.shape[-2])
    tx, _ = training.make_optimizer(5e-4, 1e-4, 10, 1000)
    state = training.create_train_state(jax.random.key(0), model, batch, tx)
    step = training.make_train_step()
    device_batch = jax.device_put(batch)
    state, metrics = step(state, device_batch, jax.random.key(1))  # compiles
    jax.block_until_ready(metrics["loss"])
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        state, metrics = step(state, device_batch, jax.random.key(1))
        jax.block_until_ready(metrics["loss"])
        times.append(time.perf_counter() - start)
    demand = 1 / statistics.median(times)
    print(
        f"input: grain pipeline, batch {batch_size}, {threads} threads, {workers} workers: "
        f"{rate:.1f} batches/s; the default train step consumes {demand:.2f} batches/s on "
        f"{jax.devices()[0].platform} ({rate / demand:.0f}x headroom)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=256, help="default synthetic scenes")
    parser.add_argument("--waymo-scenes", type=int, default=32, help="synthetic Waymo scenes")
    parser.add_argument("--batches", type=int, default=200, help="input batches timed")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--workers", type=int, default=0)
    parser.add_argument("--steps", type=int, default=5, help="train steps timed")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as root:
        config, cached = bench_preprocess(root, args.scenes)
        bench_bytes(root, args.waymo_scenes)
        bench_input(
            config,
            cached,
            batches=args.batches,
            threads=args.threads,
            workers=args.workers,
            steps=args.steps,
        )


if __name__ == "__main__":
    main()
