r"""Speed and size of HDGT on a fixed workload: ``python -m hdgt_jax.benchmark``.

  python -m hdgt_jax.benchmark [--workload W|synthetic|CONFIG.py] [--layers N]
      [--batch-size B] [--repeats R] [--matmul-dtype float32|bfloat16|auto] [--json]

Workloads:

- ``W`` (default): the reference Waymo-shaped workload, built at graph level with the real
  node and edge counts of the authors' graph builder: per scene 64 agents (48 vehicles, 10
  pedestrians, 6 cyclists; 8 targets), 11 observed + 80 future steps, 200 lane pieces and 40
  signs of 20 points, and 7,278 real in-edges (``W_EDGES``). Padding is sized like ours for
  real data: nodes and per-type in-edge slots about 10 % above the real counts
  (``w_graph_config``). Model: ``configs/waymo.py`` (hidden 128, 4 heads, K = 6), 6 layers
  unless ``--layers``.
- ``synthetic``: scenes of the default synthetic generator with ``configs/default.py``'s
  padding and model.
- ``CONFIG.py``: a config file's padding and model; synthetic scenes when its dataset is
  synthetic, else W's counts within its padding.

Reports: parameters; compile time of the train step and of predict (separately); median /
min / max seconds per batch and per scene over ``--repeats`` timed runs after a warm-up, and
scenes/s; peak RSS (and apart: the resident set after the train step's compilation, its
freed memory handed back as the training loop does, and the peak up to the end of the timed
train steps); XLA's FLOP estimate of a train step (``cost_analysis``, of the unrolled
layers: ``train_step_flops``), the achieved GFLOP/s and its ratio to the matmul peaks
measured in the same process (float32, and bfloat16 operands with float32 accumulation;
``fraction_of_peak`` is against the peak of the model's ``matmul_dtype``); padding efficiency
(real / padded slots per node and edge type); graph-building time per scene (one core) for
synthetic and, where ``../shared/fixtures`` exists, real Waymo fixture scenes. ``--json``
prints one JSON object instead of the table.

Quote medians from a quiet machine: another busy process on the same cores slows a step
several times.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import math
import os
import statistics
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from hdgt_jax import host_memory, inference, run_config, training
from hdgt_jax.data import pipeline, synthetic
from hdgt_jax.data.graph import build_graph
from hdgt_jax.data.graph_config import GraphConfig
from hdgt_jax.ops import geometry
from hdgt_jax.types import (
    AGENT_FEATURES,
    EDGE_TYPES,
    AgentType,
    Batch,
    BoundaryType,
    EdgeSet,
    EdgeType,
    LaneType,
    LightState,
    SceneGraph,
    SignType,
    collate,
)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIXTURES = os.path.join(os.path.dirname(REPO), "shared", "fixtures")

# W: real counts per scene, as the authors' graph builder produces them.
W_AGENTS = {AgentType.VEHICLE: 48, AgentType.PEDESTRIAN: 10, AgentType.CYCLIST: 6}
W_TARGETS = 8
W_HISTORY, W_FUTURE = 11, 80
W_LANES, W_SIGNS, W_POINTS = 200, 40, 20
W_EDGES: Mapping[str, int] = {
    "agent2agent": 1879,  # self-loops included
    "lane2agent": 1886,
    "sign2agent": 1021,
    "agent2lane": 1886,
    "agent2sign": 0,  # the authors' graph has no agent -> sign edges
    "lane_next": 203,
    "lane_prev": 203,
    "lane_left": 100,
    "lane_right": 100,
}
_HEADROOM = 1.1  # padding about 10 % above the real counts


def _padded(count: float, multiple: int = 1) -> int:
    return max(1, multiple * math.ceil(_HEADROOM * count / multiple))


def w_graph_config() -> GraphConfig:
    """W's padding: nodes 10 % above the real counts (multiples of 8), in-edge slots 10 %
    above the mean in-degree of each type (at least 2 where real edges exist: one slot
    would make the softmax 1 whatever the scores)."""
    agents = sum(W_AGENTS.values())
    dst_count = {"agent": agents, "lane": W_LANES, "sign": W_SIGNS}
    slots = {}
    for name, total in W_EDGES.items():
        mean = total / dst_count[EdgeType(name).dst]
        slots[name] = 1 if total == 0 else max(2, _padded(mean))
    return GraphConfig(
        max_agents=_padded(agents, 8),
        max_lanes=_padded(W_LANES, 8),
        max_signs=_padded(W_SIGNS, 8),
        lane_points=W_POINTS,
        sign_points=W_POINTS,
        num_history=W_HISTORY,
        num_future=W_FUTURE,
        max_in_edges=slots,
        max_targets=W_TARGETS,
    )


def w_graph(seed: int, cfg: GraphConfig | None = None) -> SceneGraph:
    """One W scene as a padded graph: random features, W's real node and edge counts (within
    ``cfg``'s padding, default ``w_graph_config()``), every in-degree as even as the totals
    allow, poses consistent with random reference poses."""
    cfg = cfg or w_graph_config()
    rng = np.random.default_rng(seed)
    attr_rng = np.random.default_rng([seed, 28])
    types = np.concatenate([np.full(n, int(t)) for t, n in W_AGENTS.items()])
    real = {
        "agent": min(len(types), cfg.max_agents),
        "lane": min(W_LANES, cfg.max_lanes),
        "sign": min(W_SIGNS, cfg.max_signs),
    }
    padded = {"agent": cfg.max_agents, "lane": cfg.max_lanes, "sign": cfg.max_signs}
    refs = {}
    for node, n in padded.items():
        ref = np.zeros((n, 3))
        ref[: real[node], :2] = rng.uniform(-100, 100, (real[node], 2))
        ref[: real[node], 2] = rng.uniform(-np.pi, np.pi, real[node])
        refs[node] = ref
    masks = {node: np.arange(n) < real[node] for node, n in padded.items()}
    a, h, f = cfg.max_agents, cfg.num_history, cfg.num_future
    hist = rng.normal(size=(a, h, len(AGENT_FEATURES))).astype(np.float32)
    hist[..., AGENT_FEATURES.index("valid")] = 1.0
    hist[..., AGENT_FEATURES.index("extrapolated")] = 0.0
    hist *= masks["agent"][:, None, None]
    is_target = np.arange(a) < min(W_TARGETS, real["agent"])
    future = np.cumsum(rng.normal(size=(a, f, 2)), axis=1) * masks["agent"][:, None, None]
    edges, truncated = {}, {}
    for name in EDGE_TYPES:
        et = EdgeType(name)
        k = cfg.max_in_edges[name]
        n_dst, n_src = real[et.dst], real[et.src]
        degree = _even_degrees(W_EDGES[name], n_dst, min(k, n_src), rng)
        truncated[name] = W_EDGES[name] - int(degree.sum())
        src = np.zeros((padded[et.dst], k), np.int32)
        mask = np.zeros((padded[et.dst], k), bool)
        for v in range(n_dst):
            picks = rng.choice(n_src, size=degree[v], replace=False)
            if name == "agent2agent" and degree[v]:
                picks[0] = v  # the self-loop
            src[v, : degree[v]] = picks
            mask[v, : degree[v]] = True
        pose = geometry.delta_pose(refs[et.src][src], refs[et.dst][:, None])
        pose = np.where(mask[..., None], pose, [0.0, 0.0, 1.0, 0.0])
        edges[name] = EdgeSet(src=src, mask=mask, pose=pose.astype(np.float32))
    l_, s = cfg.max_lanes, cfg.max_signs
    lane_points = rng.normal(size=(l_, cfg.lane_points, 2)) * masks["lane"][:, None, None]
    sign_points = rng.normal(size=(s, cfg.sign_points, 2)) * masks["sign"][:, None, None]
    cut = {
        "agents": len(types) - real["agent"],
        "lanes": W_LANES - real["lane"],
        "signs": W_SIGNS - real["sign"],
        "agents_unobserved": 0,
    }
    f32, i32 = np.float32, np.int32
    return SceneGraph(
        agent_hist=hist,
        agent_type=np.where(masks["agent"], np.resize(types, a), 0).astype(i32),
        agent_mask=masks["agent"],
        agent_is_target=is_target,
        agent_is_ego=np.arange(a) == 0,
        agent_future=future.astype(f32),
        agent_future_mask=masks["agent"][:, None] & np.ones((a, f), bool),
        agent_future_state=np.zeros((a, f, 3), f32),
        agent_ref=refs["agent"].astype(f32),
        agent_id=np.where(masks["agent"], np.arange(a), -1).astype(i32),
        lane_points=lane_points.astype(f32),
        lane_type=(rng.integers(1, len(LaneType), l_) * masks["lane"]).astype(i32),
        lane_light=rng.integers(0, len(LightState), (l_, h)).astype(i32),
        lane_stop=rng.random(l_) < 0.1,
        # Map attributes from their own stream: the rest of workload W stays as it was.
        lane_boundary=attr_rng.integers(0, len(BoundaryType), (l_, 2)).astype(i32),
        lane_speed_limit=np.where(attr_rng.random(l_) < 0.5, 13.4, 0.0).astype(f32),
        lane_intersection=attr_rng.random(l_) < 0.2,
        lane_mask=masks["lane"],
        lane_ref=refs["lane"].astype(f32),
        sign_points=sign_points.astype(f32),
        sign_type=rng.integers(0, len(SignType), s).astype(i32),
        sign_mask=masks["sign"],
        sign_ref=refs["sign"].astype(f32),
        edges=edges,
        num_truncated={k: np.int32(v) for k, v in {**cut, **truncated}.items()},
        scene_index=np.int32(seed),
        scene_origin=np.zeros(2, np.float64),
    )


def _even_degrees(total: int, n_dst: int, cap: int, rng: np.random.Generator) -> np.ndarray:
    """In-degrees [n_dst] summing to ``total`` (at most ``cap`` each), as even as possible."""
    if n_dst == 0:
        return np.zeros(0, int)
    total = min(total, n_dst * cap)
    degree = np.full(n_dst, total // n_dst)
    degree[rng.choice(n_dst, size=total % n_dst, replace=False)] += 1
    return degree


# ----------------------------------------------------------------------------------------
# Workloads
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Workload:
    name: str
    model_config: ml_collections.ConfigDict
    graph_config: GraphConfig
    make_graphs: Callable[[int], list[SceneGraph]]  # batch size -> graphs


def _load_config(path: str) -> ml_collections.ConfigDict:
    if REPO not in sys.path:  # config files import ``configs.default``
        sys.path.insert(0, REPO)
    spec = importlib.util.spec_from_file_location("benchmark_config", path)
    if spec is None or spec.loader is None:
        raise ValueError(f"--workload {path!r}: not W, synthetic or a config file")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.get_config()


def _synthetic_source(config: ml_collections.ConfigDict, n: int) -> pipeline.SyntheticSource:
    return pipeline.SyntheticSource(
        split="train",
        num_scenes=n,
        seed=config.seed,
        preset=config.data.preset,
        overrides=config.data.synthetic.to_dict(),
    )


def _synthetic_graphs(config: ml_collections.ConfigDict, cfg: GraphConfig, n: int):
    source = _synthetic_source(config, n)
    return [build_graph(source[i], cfg, scene_index=i) for i in range(n)]


def workload(name: str) -> Workload:
    """The workload ``name``: "W", "synthetic" or a config file path."""
    if name == "W":
        config = _load_config(os.path.join(REPO, "configs", "waymo.py"))
        cfg = w_graph_config()
        return Workload("W", config.model, cfg, lambda n: [w_graph(i, cfg) for i in range(n)])
    path = os.path.join(REPO, "configs", "default.py") if name == "synthetic" else name
    if not os.path.isfile(path):
        raise ValueError(f"--workload {name!r}: not W, synthetic or an existing config file")
    config = _load_config(path)
    if config.data.dataset == "synthetic":
        source = _synthetic_source(config, 1)
        cfg = run_config.graph_config(config.data, source.num_history, source.num_future)
        make = lambda n: _synthetic_graphs(config, cfg, n)  # noqa: E731
    else:
        module = importlib.import_module(f"hdgt_jax.data.{config.data.dataset}")
        cfg = run_config.graph_config(config.data, module.NUM_HISTORY, module.NUM_FUTURE)
        make = lambda n: [w_graph(i, cfg) for i in range(n)]  # noqa: E731
    return Workload(os.path.basename(name), config.model, cfg, make)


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
    from hdgt_jax.data import waymo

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


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(
        prog="python -m hdgt_jax.benchmark",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--workload", default="W", help="W, synthetic or a config file")
    p.add_argument("--layers", type=int, default=None, help="default: the workload's model")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--repeats", type=int, default=10, help="timed runs after a warm-up")
    p.add_argument(
        "--matmul-dtype",
        choices=("float32", "bfloat16", run_config.AUTO_MATMUL_DTYPE),
        default=None,
        help="the model's matmul_dtype (default: the workload's config)",
    )
    p.add_argument("--json", action="store_true", help="one JSON object instead of the table")
    args = p.parse_args(argv)
    if args.batch_size < 1 or args.repeats < 1:
        raise SystemExit("error: --batch-size and --repeats must be >= 1")
    result = run(
        args.workload,
        layers=args.layers,
        batch_size=args.batch_size,
        repeats=args.repeats,
        matmul_dtype=args.matmul_dtype,
    )
    print(json.dumps(result) if args.json else format_report(result))


if __name__ == "__main__":
    main()
