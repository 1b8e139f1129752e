"""Prediction throughput on the CPU: the ``hdgt_jax.commands.predict`` CLI path and its parts.

Usage (from the repository root):
  PYTHONPATH=. python benchmarks/bench_predict.py                      # every group
  PYTHONPATH=. python benchmarks/bench_predict.py --groups synthetic --num-synthetic 200

Groups: ``interaction``, ``waymo``, ``argoverse2`` (the real-format fixtures of
../shared/fixtures, each with a run of its dataset's config) and ``synthetic``
(``--num-synthetic`` scenes of configs/default.py). Each run is written as ``train.py``
writes one (config.json and a checkpoint) with initialised, untrained parameters: the values
do not change the cost. Per group it prints the CLI end to end (restore, read the files,
build graphs, infer, write the Parquet table; compilation excluded by a first warm-up call)
and, separately, reading, graph building, inference alone (prebuilt batches, host transfer
included) and ``Predictor.predict`` (graph building and inference overlapped), per scene.
Quote the machine and whether it was quiet.
"""

from __future__ import annotations

import argparse
import importlib
import statistics
import tempfile
import time
from pathlib import Path

import jax

from hdgt_jax import run_config, training
from hdgt_jax.batch import collate
from hdgt_jax.checkpoints import Checkpoints
from hdgt_jax.commands import predict
from hdgt_jax.predictor import Predictor

FIXTURES = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures"
# group -> (config module, CLI invocations: (PATHs, --map or None))
GROUPS = {
    "interaction": (
        "configs.interaction",
        [
            (["interaction/TestScenarioForScripts_vehicle_tracks_000.csv"],
             "interaction/TestScenarioForScripts.osm"),
            (["interaction/av2_0a1e6f0a.csv"], "interaction/av2_0a1e6f0a.osm"),
        ],
    ),
    "waymo": ("configs.waymo", [(["waymo"], None)]),
    "argoverse2": (
        "configs.argoverse2", [(["argoverse2/0a1e6f0a-1817-4a98-b02e-db8c9327d151"], None)]
    ),
    "synthetic": ("configs.default", []),
}  # fmt: skip


def make_run(workdir: Path, config) -> None:
    """A run directory as train.py leaves it, with initialised parameters (step 0)."""
    workdir.mkdir(parents=True)
    run_config.write_config(str(workdir), config)
    shell = Predictor(config, None, batch_size=1)
    tx, _ = training.make_optimizer(1e-3, 0.0, 1, 2)
    state = training.create_train_state(jax.random.key(0), shell.model, shell.example_batch(), tx)
    ckpts = Checkpoints(str(workdir / "checkpoints"))
    ckpts.save(0, state, {"step": 0})
    ckpts.wait()
    ckpts.close()


def _timed(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), out


def _describe(name: str, config, batch: int) -> str:
    m, d = config.model, config.data
    return (
        f"{name}: {m.hidden} hidden, {m.num_layers} layers, K={m.num_modes}, padding "
        f"{d.max_agents} agents / {d.max_lanes} lanes / {d.max_signs} signs, batch {batch}"
    )


def bench_group(name: str, root: Path, args) -> None:
    module, invocations = GROUPS[name]
    config = importlib.import_module(module).get_config()
    batch = args.batch_size or (16 if name == "synthetic" else 4)
    workdir = root / name
    make_run(workdir, config)
    out = str(root / f"{name}.parquet")
    if name == "synthetic":
        cli_args = [["--dataset", "synthetic", "--num-scenes", str(args.num_synthetic)]]
    else:
        cli_args = [
            ["--dataset", name, *[str(FIXTURES / p) for p in paths]]
            + (["--map", str(FIXTURES / m)] if m else [])
            for paths, m in invocations
        ]
    common = ["--workdir", str(workdir), "--out", out, "--batch-size", str(batch), "--quiet"]

    def cli(invocations=cli_args):
        for a in invocations:
            predict.main([*a, *common])

    warm_up = cli_args
    if name == "synthetic":  # the program depends on the batch size only
        warm_up = [["--dataset", "synthetic", "--num-scenes", str(batch)]]
    start = time.perf_counter()
    cli(warm_up)  # compiles
    first = time.perf_counter() - start
    repeats = 1 if name == "synthetic" else args.repeats
    cli_s, _ = _timed(cli, repeats)

    restore_s, predictor = _timed(
        lambda: Predictor.from_workdir(str(workdir), batch_size=batch), repeats
    )

    def read():
        parsed = [predict._parser().parse_args([*a, *common]) for a in cli_args]
        return [s for p in parsed for s in predict._scenes(p, predictor)[0]]

    read_s, scenes = _timed(read, repeats)
    graph_s, graphs = _timed(lambda: [predictor.build_graph(s) for s in scenes], repeats)
    graphs = [g for g in graphs if g is not None]

    def infer():
        for i in range(0, len(graphs), batch):
            chunk = graphs[i : i + batch]
            chunk += [chunk[0]] * (batch - len(chunk))
            jax.device_get(predictor.predict_fn(predictor.params, collate(chunk)))

    infer_s, _ = _timed(infer, repeats)
    predict_s, _ = _timed(lambda: predictor.predict(scenes), repeats)
    n = len(scenes)
    ms = lambda s: f"{1e3 * s / n:.1f} ms"  # noqa: E731
    targets = sum(int(g.agent_is_target.sum()) for g in graphs)
    print(_describe(name, config, batch) + f"; {n} scenes, {targets} targets")
    print(
        f"  CLI end to end: {cli_s:.2f} s = {n / cli_s:.1f} scenes/s "
        f"(warm-up call, compilation included: {first:.1f} s)"
    )
    print(
        f"  per scene: restore {1e3 * restore_s:.0f} ms per run, read {ms(read_s)}, "
        f"build graphs {ms(graph_s)}, inference {ms(infer_s)}; Predictor.predict {ms(predict_s)} "
        f"= {n / predict_s:.1f} scenes/s (graphs + inference: {ms(graph_s + infer_s)})"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--groups", default=",".join(GROUPS), help="comma-separated")
    parser.add_argument("--num-synthetic", type=int, default=1000)
    parser.add_argument("--batch-size", type=int, default=None, help="default 4 / 16 (synthetic)")
    parser.add_argument("--repeats", type=int, default=3, help="medians of this many (fixtures)")
    args = parser.parse_args()
    print(f"devices: {jax.devices()}; jax {jax.__version__}")
    with tempfile.TemporaryDirectory() as root:
        for name in args.groups.split(","):
            bench_group(name, Path(root), args)


if __name__ == "__main__":
    main()
