"""The workloads the speed benchmark times (``hdgt-benchmark``, ``hdgt_jax.timing.harness``).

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
  synthetic, else W's counts within its padding."""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import os
import sys
from collections.abc import Callable, Mapping

import ml_collections
import numpy as np

from hdgt_jax import run_config
from hdgt_jax.batch import EdgeSet, SceneGraph
from hdgt_jax.data.datasets import registry
from hdgt_jax.data.datasets import synthetic as synthetic_dataset
from hdgt_jax.data.graph import build_graph
from hdgt_jax.data.graph_config import GraphConfig
from hdgt_jax.enums import (
    AGENT_FEATURES,
    EDGE_TYPES,
    AgentType,
    BoundaryType,
    EdgeType,
    LaneType,
    LightState,
    SignType,
)
from hdgt_jax.ops import geometry

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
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
        agent_id=np.where(masks["agent"], np.arange(a), -1).astype(np.int64),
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


def _synthetic_source(
    config: ml_collections.ConfigDict, n: int
) -> synthetic_dataset.SyntheticSource:
    return synthetic_dataset.SyntheticSource(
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
        module = registry.dataset_module(config.data.dataset)
        cfg = run_config.graph_config(config.data, module.NUM_HISTORY, module.NUM_FUTURE)
        make = lambda n: [w_graph(i, cfg) for i in range(n)]  # noqa: E731
    return Workload(os.path.basename(name), config.model, cfg, make)
