"""Speed and size of HDGT on a workload (``hdgt_jax.timing.workload``): what
``hdgt-benchmark`` (``python -m hdgt_jax.commands.benchmark``) measures and prints.

Reports: parameters; compile time of the train step and of predict (separately); median /
min / max seconds per batch and per scene over ``--repeats`` timed runs after a warm-up, and
scenes/s; peak RSS (and apart: the resident set after the train step's compilation, its
freed memory handed back as the training loop does, and the peak up to the end of the timed
train steps); XLA's FLOP estimate of a train step (``cost_analysis``, of the unrolled
layers: ``train_step_flops``), the achieved GFLOP/s and its ratio to the matmul peaks
measured in the same process (float32, and bfloat16 operands with float32 accumulation;
``fraction_of_peak`` is against the peak of the model's ``matmul_dtype``); padding efficiency
(real / padded slots per node and edge type); graph-building time per scene (one core) for
synthetic and, where ``../shared/fixtures`` exists, real Waymo fixture scenes.

Quote medians from a quiet machine: another busy process on the same cores slows a step
several times."""

from __future__ import annotations

import math
import os
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from hdgt_jax import host_memory, inference, run_config, training
from hdgt_jax.batch import Batch, collate
from hdgt_jax.data.graph import build_graph
from hdgt_jax.data.graph_config import GraphConfig
from hdgt_jax.data.simulators import synthetic
from hdgt_jax.timing.workload import FIXTURES, REPO, _load_config, workload

# ----------------------------------------------------------------------------------------
# Measurements
# ----------------------------------------------------------------------------------------


def _timed(fn: Callable[[], Any], repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return times


def matmul_peak_gflops(n: int = 2048, repeats: int = 10, dtype: str = "float32") -> float:
    """Median GFLOP/s of an [n, n] @ [n, n] matmul through XLA in this process: float32, or
    bfloat16 operands with float32 accumulation (``dtype="bfloat16"``)."""
    x = jax.random.normal(jax.random.key(0), (n, n), jnp.float32).astype(dtype)
    mm = jax.jit(lambda a, b: jnp.dot(a, b, preferred_element_type=jnp.float32))
    jax.block_until_ready(mm(x, x))
    return 2 * n**3 / statistics.median(_timed(lambda: mm(x, x), repeats)) / 1e9


def train_step_flops(
    model_cfg: ml_collections.ConfigDict, num_future: int, batch: Batch, max_targets: int = 0
) -> float:
    """XLA's FLOP estimate of one train step, from the lowered program of the model with
    unrolled layers: a scanned body (``HDGT.scan_layers``) is counted once by the cost
    analysis, whatever its trip count, while unrolled it is counted per layer. The lowered
    estimate is within 1 % of the compiled one (48.2 vs 48.6 GFLOP on W at 3 layers)."""
    unrolled = model_cfg.copy_and_resolve_references()
    unrolled.scan_layers = False
    model = run_config.make_model(unrolled, num_future, max_targets)
    tx, _ = training.make_optimizer(5e-4, 1e-4, 10, 1000)
    state = jax.eval_shape(lambda: training.create_train_state(jax.random.key(0), model, batch, tx))
    return _flops(training.make_train_step().lower(state, batch, jax.random.key(1)))


def _flops(program: Any) -> float:
    cost = program.cost_analysis()
    if isinstance(cost, Sequence):  # older jax: one dict per device
        cost = cost[0]
    return float(cost.get("flops", float("nan")))


def padding_efficiency(batch: Batch) -> dict[str, float]:
    """Real / padded slots per node type and edge type (over the batch)."""
    out = {
        node: float(np.mean(getattr(batch, f"{node}_mask"))) for node in ("agent", "lane", "sign")
    }
    for name, es in batch.edges.items():
        out[name] = float(np.mean(es.mask))
    slots = sum(es.mask[0].size for es in batch.edges.values())
    out["edge_slots_per_scene"] = slots
    real = sum(es.mask.sum(axis=(-2, -1)) for es in batch.edges.values())  # [B]
    out["real_edges_per_scene"] = float(np.mean(real))
    return out


def graph_building_ms(num_scenes: int = 8) -> dict[str, float]:
    """Mean milliseconds per scene of ``build_graph`` (one process) with the Waymo config's
    padding: synthetic Waymo-like scenes, and the real Waymo fixtures where present."""
    config = _load_config(os.path.join(REPO, "configs", "waymo.py"))
    from hdgt_jax.data.datasets import waymo

    cfg = run_config.graph_config(config.data, waymo.NUM_HISTORY, waymo.NUM_FUTURE)
    out = {}
    scenes = synthetic.generate(num_scenes, "train", 0, synthetic.WAYMO_LIKE)
    out["synthetic_waymo_like"] = _build_ms(scenes, cfg)
    fixture_dir = os.path.join(FIXTURES, "waymo")
    if os.path.isdir(fixture_dir):
        real = [
            s
            for f in sorted(os.listdir(fixture_dir))
            if ".tfrecord" in f
            for s in waymo.scenes_from_path(os.path.join(fixture_dir, f))
        ]
        if real:
            out["waymo_fixtures"] = _build_ms(real, cfg)
    return out


def _build_ms(scenes, cfg: GraphConfig, repeats: int = 3) -> float:
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        for i, s in enumerate(scenes):
            build_graph(s, cfg, scene_index=i)
        best = min(best, (time.perf_counter() - start) / len(scenes))
    return 1e3 * best


def run(
    name: str,
    *,
    layers: int | None,
    batch_size: int,
    repeats: int,
    matmul_dtype: str | None = None,
) -> dict[str, Any]:
    """Every measurement of the module docstring, as one JSON-able dict."""
    w = workload(name)
    model_cfg = w.model_config.copy_and_resolve_references()
    if layers:
        model_cfg.num_layers = layers
    if matmul_dtype:
        model_cfg.matmul_dtype = matmul_dtype
    model = run_config.make_model(model_cfg, w.graph_config.num_future, w.graph_config.max_targets)
    graphs = w.make_graphs(batch_size)
    host_batch = collate(graphs)
    batch = jax.device_put(host_batch)
    tx, _ = training.make_optimizer(5e-4, 1e-4, 10, 1000)
    one_device = jax.sharding.Mesh(np.array(jax.devices()[:1]), ("data",))
    abstract = training.abstract_train_state(model, host_batch, tx, one_device)
    params = int(abstract.flat_params.size)
    rng = jax.random.key(1)

    # As the training loop does (experiment._compile): the step is compiled before the
    # state is initialised, with JAX's caches dropped and freed memory handed back.
    step = training.make_train_step()
    host_memory.drop_program_caches()
    start = time.perf_counter()
    compiled_step = step.lower(abstract, batch, rng).compile()
    compile_train = time.perf_counter() - start
    host_memory.release_freed_memory()
    rss_after_compile = host_memory.current_rss_mb()
    state = training.create_train_state(jax.random.key(0), model, host_batch, tx)
    host_memory.drop_program_caches()  # the initialiser's program and its garbage
    flops = train_step_flops(
        model_cfg, w.graph_config.num_future, batch, w.graph_config.max_targets
    )

    def train_once():
        nonlocal state
        state, metrics = compiled_step(state, batch, rng)
        return metrics["loss"]

    train_once()  # warm-up
    train_times = _timed(train_once, repeats)
    peak_train = host_memory.peak_rss_mb()

    predict = inference.make_predict_fn(model)
    start = time.perf_counter()
    tree = state.params  # once: the tree view is a copy (training.TrainState)
    compiled_predict = predict.lower(tree, batch).compile()
    compile_predict = time.perf_counter() - start
    host_memory.release_freed_memory()
    jax.block_until_ready(compiled_predict(tree, batch))
    infer_times = _timed(lambda: compiled_predict(tree, batch), repeats)

    peak = matmul_peak_gflops()
    peak_bf16 = matmul_peak_gflops(dtype="bfloat16")
    dtype = model.matmul_dtype  # "auto" resolved (``run_config.resolve_matmul_dtype``)
    median_train = statistics.median(train_times)
    achieved = flops / median_train / 1e9
    return {
        "workload": w.name,
        "layers": int(model_cfg.num_layers),
        "hidden": int(model_cfg.hidden),
        "batch_size": batch_size,
        "repeats": repeats,
        "params": params,
        "compile_s": compile_train,
        "compile_predict_s": compile_predict,
        "train_s_per_batch": _stats(train_times),
        "infer_s_per_batch": _stats(infer_times),
        "train_s_per_scene": median_train / batch_size,
        "infer_s_per_scene": statistics.median(infer_times) / batch_size,
        "train_scenes_per_s": batch_size / median_train,
        "infer_scenes_per_s": batch_size / statistics.median(infer_times),
        "peak_rss_mb": host_memory.peak_rss_mb(),
        # The process's resident memory after the train step's compilation (freed compiler
        # memory returned) and its peak up to the end of the timed train steps.
        "rss_after_train_compile_mb": rss_after_compile,
        "peak_rss_train_mb": peak_train,
        "gflops_per_step": flops / 1e9,
        "achieved_gflops": achieved,
        "matmul_dtype": dtype,
        "matmul_dtype_config": model_cfg.get("matmul_dtype", "float32"),
        "matmul_peak_gflops": peak,
        "matmul_peak_bf16_gflops": peak_bf16,
        # Against the peak of the matmuls the model runs (bfloat16 or float32) ...
        "fraction_of_peak": achieved / (peak_bf16 if dtype == "bfloat16" else peak),
        # ... and against the float32 peak whatever the model runs.
        "fraction_of_f32_peak": achieved / peak,
        "padding_efficiency": padding_efficiency(host_batch),
        "graph_build_ms_per_scene": graph_building_ms(),
        "devices": [str(d) for d in jax.devices()],
        # How the programs were compiled (``host_memory.compile_options``; XLA_FLAGS win).
        "compile_options": host_memory.compile_options(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def _stats(times: list[float]) -> dict[str, float]:
    return {"median": statistics.median(times), "min": min(times), "max": max(times)}


def format_report(r: Mapping[str, Any]) -> str:
    b = r["batch_size"]
    t, i = r["train_s_per_batch"], r["infer_s_per_batch"]
    lines = [
        f"workload {r['workload']}: hidden {r['hidden']}, {r['layers']} layers, batch {b}, "
        f"{r['params'] / 1e6:.2f} M parameters, {r['matmul_dtype']} matmuls "
        f"({', '.join(r['devices'])})",
        f"compile: train step {r['compile_s']:.1f} s, predict {r['compile_predict_s']:.1f} s "
        f"(options {r['compile_options']}, XLA_FLAGS {r['xla_flags']!r})",
        f"train step: {t['median']:.3f} s per batch (min {t['min']:.3f}, max {t['max']:.3f}; "
        f"{r['repeats']} runs) = {t['median'] / b:.3f} s per scene, "
        f"{r['train_scenes_per_s']:.1f} scenes/s",
        f"predict:    {i['median']:.3f} s per batch (min {i['min']:.3f}, max {i['max']:.3f}) = "
        f"{i['median'] / b:.4f} s per scene, {r['infer_scenes_per_s']:.1f} scenes/s",
        f"XLA cost analysis: {r['gflops_per_step']:.1f} GFLOP per train step -> "
        f"{r['achieved_gflops']:.1f} GFLOP/s achieved; matmul peak f32 "
        f"{r['matmul_peak_gflops']:.1f} GFLOP/s ({100 * r['fraction_of_f32_peak']:.0f} % of it), "
        f"bf16 {r['matmul_peak_bf16_gflops']:.1f} GFLOP/s "
        f"({100 * r['achieved_gflops'] / r['matmul_peak_bf16_gflops']:.0f} %)",
        f"peak RSS {r['peak_rss_mb']:.0f} MB (up to the end of the train steps "
        f"{r['peak_rss_train_mb']:.0f} MB; after the train step's compilation "
        f"{r['rss_after_train_compile_mb']:.0f} MB)",
        "padding efficiency (real / padded): "
        + ", ".join(
            f"{k} {v:.2f}"
            for k, v in r["padding_efficiency"].items()
            if k not in ("edge_slots_per_scene", "real_edges_per_scene")
        )
        + f"; {r['padding_efficiency']['real_edges_per_scene']:.0f} real edges in "
        f"{r['padding_efficiency']['edge_slots_per_scene']} slots per scene",
        "graph building (Waymo config padding, one process): "
        + ", ".join(f"{k} {v:.1f} ms/scene" for k, v in r["graph_build_ms_per_scene"].items()),
    ]
    return "\n".join(lines)
