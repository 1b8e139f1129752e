"""Random valid ``SceneGraph``s for model tests, built the way graph building builds them.

A ``GlobalScene`` holds node features in the global frame (float64) plus an edge structure;
``to_graph`` expresses every node in its own reference frame and computes DeltaPose in
float64, as preprocessing does. Rigid-transform tests transform the *global* scene and
re-localise it; permutation and padding tests rewrite a ``SceneGraph`` directly.

Padded rows and padded edge slots are filled with random junk (finite values, in-range
indices, sub-type ids in range) rather than zeros, so a test fails if the model reads them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np

from hdgt_jax.batch import EdgeSet, SceneGraph, collate
from hdgt_jax.enums import (
    EDGE_TYPES,
    AgentType,
    BoundaryType,
    EdgeType,
    LaneType,
    LightState,
    SignType,
)
from hdgt_jax.ops import geometry

DEFAULT_SLOTS: Mapping[str, int] = {
    "agent2agent": 4,
    "lane2agent": 3,
    "sign2agent": 2,
    "agent2lane": 3,
    "agent2sign": 2,
    "lane_next": 2,
    "lane_prev": 2,
    "lane_left": 2,
    "lane_right": 2,
}


# A tiny HDGT for property tests (add ``num_future``): two layers with edge_source="updated"
# are the shallowest model in which every relation reaches the heads.
TINY_MODEL: Mapping[str, object] = dict(
    hidden=16, num_layers=2, edge_source="updated", num_heads=2, num_modes=3
)


@dataclasses.dataclass(frozen=True)
class Sizes:
    """Real node counts, padded sizes and per-edge-type slot counts of a random scene."""

    agents: int = 5
    max_agents: int = 7
    lanes: int = 4
    max_lanes: int = 6
    signs: int = 2
    max_signs: int = 3
    history: int = 5
    future: int = 6
    lane_points: int = 5
    sign_points: int = 4
    slots: Mapping[str, int] = dataclasses.field(default_factory=lambda: dict(DEFAULT_SLOTS))

    def count(self, node_type: str) -> tuple[int, int]:
        """(real, padded) sizes of a node type."""
        return {
            "agent": (self.agents, self.max_agents),
            "lane": (self.lanes, self.max_lanes),
            "sign": (self.signs, self.max_signs),
        }[node_type]


@dataclasses.dataclass(frozen=True)
class GlobalScene:
    """Node features in the global frame (float64) and the edge structure of one scene."""

    agent_xy: np.ndarray  # [A, H, 2]
    agent_vel: np.ndarray  # [A, H, 2]
    agent_heading: np.ndarray  # [A, H]
    agent_size: np.ndarray  # [A, H, 2] length, width
    agent_valid: np.ndarray  # bool [A, H]
    agent_extrapolated: np.ndarray  # bool [A, H] steps after the last observation
    agent_future: np.ndarray  # [A, F, 2]
    agent_future_mask: np.ndarray  # bool [A, F]
    agent_type: np.ndarray  # int [A]
    agent_mask: np.ndarray  # bool [A]
    agent_is_target: np.ndarray  # bool [A]
    agent_is_ego: np.ndarray  # bool [A]
    lane_points: np.ndarray  # [L, P, 2]
    lane_type: np.ndarray
    lane_light: np.ndarray  # int [L, H]
    lane_stop: np.ndarray
    lane_boundary: np.ndarray  # int [L, 2]
    lane_speed_limit: np.ndarray  # [L] m/s
    lane_intersection: np.ndarray  # bool [L]
    lane_mask: np.ndarray
    sign_points: np.ndarray  # [S, Q, 2]
    sign_type: np.ndarray
    sign_mask: np.ndarray
    edge_src: Mapping[str, np.ndarray]  # int [N_dst, K]
    edge_mask: Mapping[str, np.ndarray]  # bool [N_dst, K]


def _polyline(rng: np.random.Generator, n: int, points: int, spacing: float) -> np.ndarray:
    """n gently curving polylines [n, points, 2] somewhere in a 100 m square."""
    start = rng.uniform(-50, 50, (n, 1, 2))
    heading = rng.uniform(-np.pi, np.pi, (n, 1)) + np.cumsum(
        rng.normal(0, 0.1, (n, points)), axis=1
    )
    steps = spacing * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    return start + np.cumsum(steps, axis=1) - steps[:, :1]


def _edges(
    rng: np.random.Generator, sizes: Sizes
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Random in-edges: real destinations get 0..K real sources (empty segments included)."""
    srcs, masks = {}, {}
    for name in EDGE_TYPES:
        et = EdgeType(name)
        n_src, max_src = sizes.count(et.src)
        n_dst, max_dst = sizes.count(et.dst)
        k = sizes.slots[name]
        src = rng.integers(0, max_src, (max_dst, k))
        mask = np.zeros((max_dst, k), bool)
        for v in range(n_dst):
            if name == "agent2agent":
                others = rng.permutation([u for u in range(n_src) if u != v])
                chosen = np.concatenate([[v], others])[: rng.integers(1, k + 1)]
            else:
                chosen = rng.permutation(n_src)[: rng.integers(0, k + 1)]
            src[v, : len(chosen)] = chosen
            mask[v, : len(chosen)] = True
        srcs[name], masks[name] = src.astype(np.int32), mask
    return srcs, masks


def random_scene(seed: int, sizes: Sizes = Sizes()) -> GlobalScene:
    """A random scene: moving agents, curved lanes, polyline and polygon signs."""
    rng = np.random.default_rng(seed)
    attr_rng = np.random.default_rng([seed, 28])
    a, h, f = sizes.max_agents, sizes.history, sizes.future
    speed = rng.uniform(0, 12, (a, 1))
    heading = rng.uniform(-np.pi, np.pi, (a, 1)) + np.cumsum(
        rng.normal(0, 0.05, (a, h + f)), axis=1
    )
    vel = speed[..., None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    xy = rng.uniform(-40, 40, (a, 1, 2)) + np.cumsum(vel * 0.1, axis=1)
    size = np.broadcast_to(
        np.stack([rng.uniform(1, 5, a), rng.uniform(0.5, 2.5, a)], -1)[:, None], (a, h, 2)
    )
    valid = rng.random((a, h)) > 0.2
    valid[:, -1] = True
    # Some agents were last seen a step or two before the current one (graph building carries
    # them on at constant velocity; here the positions are exact anyway).
    # (A separate stream keeps the other draws of ``seed`` as they were.)
    last_seen = h - 1 - np.random.default_rng([seed, 1]).choice(3, a, p=[0.6, 0.2, 0.2])
    extrapolated = np.arange(h)[None] > last_seen[:, None]
    valid &= ~extrapolated
    valid[np.arange(a), last_seen] = True
    agent_mask = np.arange(a) < sizes.agents
    is_target = agent_mask & (rng.random(a) < 0.5)
    is_target[rng.integers(0, sizes.agents)] = True
    is_ego = np.zeros(a, bool)
    is_ego[np.random.default_rng([seed, 2]).integers(0, sizes.agents)] = True

    sign_type = rng.integers(0, len(SignType), sizes.max_signs)
    sign_points = _polyline(rng, sizes.max_signs, sizes.sign_points, 1.5)
    for i, t in enumerate(sign_type):
        if SignType(int(t)).is_polygon:  # a small rotated box
            angles = rng.uniform(-np.pi, np.pi) + np.linspace(
                0, 2 * np.pi, sizes.sign_points, endpoint=False
            )
            radius = rng.uniform(1, 4)
            sign_points[i] = sign_points[i, 0] + radius * np.stack(
                [np.cos(angles), 0.6 * np.sin(angles)], -1
            )
    edge_src, edge_mask = _edges(rng, sizes)
    return GlobalScene(
        agent_xy=xy[:, :h],
        agent_vel=vel[:, :h],
        agent_heading=heading[:, :h],
        agent_size=np.array(size),
        agent_valid=valid,
        agent_extrapolated=extrapolated,
        agent_future=xy[:, h:],
        agent_future_mask=rng.random((a, f)) > 0.15,
        agent_type=rng.integers(0, len(AgentType), a).astype(np.int32),
        agent_mask=agent_mask,
        agent_is_target=is_target,
        agent_is_ego=is_ego,
        lane_points=_polyline(rng, sizes.max_lanes, sizes.lane_points, 2.0),
        lane_type=rng.integers(0, len(LaneType), sizes.max_lanes).astype(np.int32),
        lane_light=rng.integers(0, len(LightState), (sizes.max_lanes, h)).astype(np.int32),
        lane_stop=rng.random(sizes.max_lanes) < 0.3,
        # The map attributes added later draw from their own stream, so that the scenes'
        # other values stay what they were.
        lane_boundary=attr_rng.integers(0, len(BoundaryType), (sizes.max_lanes, 2)).astype(
            np.int32
        ),
        lane_speed_limit=np.where(
            attr_rng.random(sizes.max_lanes) < 0.7, attr_rng.uniform(5, 30, sizes.max_lanes), 0.0
        ),
        lane_intersection=attr_rng.random(sizes.max_lanes) < 0.3,
        lane_mask=np.arange(sizes.max_lanes) < sizes.lanes,
        sign_points=sign_points,
        sign_type=sign_type.astype(np.int32),
        sign_mask=np.arange(sizes.max_signs) < sizes.signs,
        edge_src=edge_src,
        edge_mask=edge_mask,
    )


def transform_scene(scene: GlobalScene, rotation: float, translation) -> GlobalScene:
    """The same scene after one rigid 2-D transform (rotate by ``rotation``, then translate)."""
    t = np.asarray(translation, np.float64)

    def move(xy):
        return geometry.rotate(xy, np.float64(rotation)) + t

    return dataclasses.replace(
        scene,
        agent_xy=move(scene.agent_xy),
        agent_vel=geometry.rotate(scene.agent_vel, np.float64(rotation)),
        agent_heading=scene.agent_heading + rotation,
        agent_future=move(scene.agent_future),
        lane_points=move(scene.lane_points),
        sign_points=move(scene.sign_points),
    )


def _polyline_ref(points: np.ndarray) -> np.ndarray:
    """[N, P, 2] -> [N, 3]: mean point, direction first -> last point."""
    d = points[:, -1] - points[:, 0]
    return np.concatenate([points.mean(1), np.arctan2(d[:, 1], d[:, 0])[:, None]], -1)


def refs(scene: GlobalScene) -> dict[str, np.ndarray]:
    """Reference poses (x, y, theta) of every node type, float64."""
    agent = np.concatenate([scene.agent_xy[:, -1], scene.agent_heading[:, -1:]], -1)
    return {
        "agent": agent,
        "lane": _polyline_ref(scene.lane_points),
        "sign": _polyline_ref(scene.sign_points),
    }


def to_graph(scene: GlobalScene, scene_index: int = 0) -> SceneGraph:
    """Expresses every node in its own frame and computes DeltaPose in float64."""
    r = refs(scene)
    ra = r["agent"][:, None]
    rel_heading = scene.agent_heading - ra[..., 2]
    hist = np.concatenate(
        [
            geometry.to_local(scene.agent_xy, ra),
            geometry.rotate(scene.agent_vel, -ra[..., 2]),
            np.cos(rel_heading)[..., None],
            np.sin(rel_heading)[..., None],
            scene.agent_size,
            scene.agent_valid[..., None].astype(np.float64),
            scene.agent_extrapolated[..., None].astype(np.float64),
        ],
        axis=-1,
    )
    future = geometry.to_local(scene.agent_future, ra) * scene.agent_future_mask[..., None]
    edges = {}
    for name in EDGE_TYPES:
        et = EdgeType(name)
        src = scene.edge_src[name]
        pose = geometry.delta_pose(r[et.src][src], r[et.dst][:, None])
        edges[name] = EdgeSet(src=src, mask=scene.edge_mask[name], pose=pose.astype(np.float32))
    f32 = lambda x: np.asarray(x, np.float32)
    i32 = lambda x: np.asarray(x, np.int32)
    a = scene.agent_mask.shape[0]
    return SceneGraph(
        agent_hist=f32(hist),
        agent_type=i32(scene.agent_type),
        agent_mask=scene.agent_mask.copy(),
        agent_is_target=scene.agent_is_target.copy(),
        agent_is_ego=scene.agent_is_ego.copy(),
        agent_future=f32(future),
        agent_future_mask=scene.agent_future_mask.copy(),
        # Benchmark-metric labels only (not a model input): velocity from the future positions.
        agent_future_state=f32(_future_state(future, scene.agent_future_mask)),
        agent_ref=f32(r["agent"]),
        agent_id=np.where(scene.agent_mask, np.arange(a), -1).astype(np.int64),
        lane_points=f32(geometry.to_local(scene.lane_points, r["lane"][:, None])),
        lane_type=i32(scene.lane_type),
        lane_light=i32(scene.lane_light),
        lane_stop=scene.lane_stop.copy(),
        lane_boundary=i32(scene.lane_boundary),
        lane_speed_limit=f32(scene.lane_speed_limit),
        lane_intersection=scene.lane_intersection.copy(),
        lane_mask=scene.lane_mask.copy(),
        lane_ref=f32(r["lane"]),
        sign_points=f32(geometry.to_local(scene.sign_points, r["sign"][:, None])),
        sign_type=i32(scene.sign_type),
        sign_mask=scene.sign_mask.copy(),
        sign_ref=f32(r["sign"]),
        edges=edges,
        num_truncated={k: np.int32(0) for k in ("agents", "lanes", "signs", *EDGE_TYPES)},
        scene_index=np.int32(scene_index),
        scene_origin=np.zeros(2, np.float64),
    )


def _future_state(future: np.ndarray, mask: np.ndarray) -> np.ndarray:
    vel = np.diff(future, axis=-2, prepend=future[..., :1, :])
    heading = np.arctan2(vel[..., 1], vel[..., 0])
    return np.concatenate([vel, heading[..., None]], axis=-1) * mask[..., None]


def random_graph(seed: int, sizes: Sizes = Sizes()) -> SceneGraph:
    """``to_graph(random_scene(seed, sizes))``."""
    return to_graph(random_scene(seed, sizes), scene_index=seed)


def random_batch(seeds, sizes: Sizes = Sizes()) -> SceneGraph:
    """A ``Batch`` of ``random_graph(seed, sizes)`` for every seed (numpy)."""
    return collate([random_graph(s, sizes) for s in seeds])


_NODE_FIELDS = {
    "agent": (
        "agent_hist",
        "agent_type",
        "agent_mask",
        "agent_is_target",
        "agent_is_ego",
        "agent_future",
        "agent_future_mask",
        "agent_future_state",
        "agent_ref",
        "agent_id",
    ),
    "lane": (
        "lane_points",
        "lane_type",
        "lane_light",
        "lane_stop",
        "lane_boundary",
        "lane_speed_limit",
        "lane_intersection",
        "lane_mask",
        "lane_ref",
    ),
    "sign": ("sign_points", "sign_type", "sign_mask", "sign_ref"),
}
# Fields that must stay False on padded rows; ids must stay in range.
_FALSE_ON_PADDING = ("agent_mask", "agent_is_target", "agent_is_ego", "lane_mask", "sign_mask")
_ID_RANGE = {
    "agent_type": len(AgentType),
    "lane_type": len(LaneType),
    "lane_light": len(LightState),
    "lane_boundary": len(BoundaryType),
    "sign_type": len(SignType),
}


def _junk(rng: np.random.Generator, name: str, like: np.ndarray, n: int) -> np.ndarray:
    shape = (n, *like.shape[1:])
    if name in _FALSE_ON_PADDING:
        return np.zeros(shape, bool)
    if name == "agent_id":
        return np.full(shape, -1, np.int32)
    if name in _ID_RANGE:
        return rng.integers(0, _ID_RANGE[name], shape).astype(np.int32)
    if like.dtype == np.bool_:
        return rng.random(shape) < 0.5
    return (rng.normal(0, 10, shape)).astype(like.dtype)


def pad_graph(
    graph: SceneGraph,
    agents: int = 0,
    lanes: int = 0,
    signs: int = 0,
    slots: int = 0,
    seed: int = 0,
) -> SceneGraph:
    """Appends padded nodes and ``slots`` padded in-edge slots per edge type, all junk."""
    rng = np.random.default_rng(seed)
    extra = {"agent": agents, "lane": lanes, "sign": signs}
    fields = {}
    for node_type, names in _NODE_FIELDS.items():
        for name in names:
            old = np.asarray(getattr(graph, name))
            fields[name] = np.concatenate([old, _junk(rng, name, old, extra[node_type])])
    new_size = {t: fields[f"{t}_mask"].shape[0] for t in _NODE_FIELDS}
    edges = {}
    for name, es in graph.edges.items():
        et = EdgeType(name)
        n_dst, k = es.src.shape
        rows, cols = n_dst + extra[et.dst], k + slots
        src = rng.integers(0, new_size[et.src], (rows, cols)).astype(np.int32)
        src[:n_dst, :k] = es.src
        mask = np.zeros((rows, cols), bool)
        mask[:n_dst, :k] = es.mask
        pose = rng.normal(0, 10, (rows, cols, 4)).astype(np.float32)
        pose[:n_dst, :k] = es.pose
        edges[name] = EdgeSet(src=src, mask=mask, pose=pose)
    return graph.replace(edges=edges, **fields)


def permute_graph(
    graph: SceneGraph,
    perms: Mapping[str, np.ndarray],
    slot_seed: int | None = None,
) -> SceneGraph:
    """Reorders nodes: row i of node type t becomes old row ``perms[t][i]``.

    Edge rows follow their destination, source indices are renumbered, and with
    ``slot_seed`` the slots within every destination row are shuffled as well.
    """
    fields = {}
    for node_type, perm in perms.items():
        for name in _NODE_FIELDS[node_type]:
            fields[name] = np.asarray(getattr(graph, name))[perm]
    inverse = {t: np.argsort(p) for t, p in perms.items()}
    rng = np.random.default_rng(slot_seed)
    edges = {}
    for name, es in graph.edges.items():
        et = EdgeType(name)
        src, mask, pose = (np.asarray(x) for x in (es.src, es.mask, es.pose))
        if et.src in inverse:
            src = inverse[et.src][src].astype(np.int32)
        if et.dst in perms:
            src, mask, pose = (x[perms[et.dst]] for x in (src, mask, pose))
        if slot_seed is not None:
            order = np.argsort(rng.random(src.shape), axis=1)
            src, mask = (np.take_along_axis(x, order, 1) for x in (src, mask))
            pose = np.take_along_axis(pose, order[..., None], 1)
        edges[name] = EdgeSet(src=src, mask=mask, pose=pose)
    return graph.replace(edges=edges, **fields)


def random_params(model, *inputs, seed: int = 0):
    """Random parameters for ``model`` (applied to ``inputs``) without compiling its initialiser.

    Shapes come from ``jax.eval_shape(model.init)``; kernels are drawn with std
    1/sqrt(fan_in), LayerNorm scales around 1, biases small but non-zero (so tests also see
    what biases do), embeddings unit normal. Property tests hold for any parameters, and
    this skips the several seconds XLA needs to compile hundreds of random initialisers.
    """
    import jax

    shapes = jax.eval_shape(model.init, jax.random.key(0), *inputs)
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        name = str(getattr(path[-1], "key", path[-1]))
        if name == "kernel":
            std = 1.0 / np.sqrt(leaf.shape[-2])
        elif name == "scale":
            return (1.0 + rng.normal(0, 0.1, leaf.shape)).astype(leaf.dtype)
        elif name == "embedding":
            std = 1.0
        else:
            std = 0.1
        return rng.normal(0, std, leaf.shape).astype(leaf.dtype)

    return jax.tree_util.tree_map_with_path(draw, shapes)
