"""Scene -> padded heterogeneous ``SceneGraph`` (numpy, float64 maths, outside jit).

Steps (HDGT_DESIGN.md sections 1, 2 and 7):

1. Agents observed at least once in the history become nodes; missing observed steps are
   interpolated (held before the first observation) and flagged. An agent last observed
   before the current step is extrapolated to it at constant velocity (steps flagged
   ``extrapolated``). Reference pose = position at the current step (observed or
   extrapolated) and last observed heading.
2. Lanes longer than ``lane_split_m`` are cut into equal pieces; prev/next/left/right carry
   over to the pieces. Long sign polylines (road lines, edges) are cut the same way (they
   have no topology). Polylines are resampled to a fixed point count.
3. Scenes larger than the padding lose the nodes farthest from the targets (targets are
   never dropped, the ego agent only if the targets fill the padding), and every cut is
   counted in ``num_truncated``.
4. Edges: agent i and node j are linked when dist(ref_i, ref_j) < eps_i with
   eps_i = speed_i * future_horizon_s + buffer(type_i); two agents i, j are linked both ways
   when their distance is below max(eps_i, eps_j) (paper Alg. 1). Distances are between reference
   points (a polyline's arc-length middle point, a polygon's centroid), as the paper states;
   the authors' release uses the nearest polyline point instead. Lane-lane edges follow the
   topology. Each destination keeps its ``max_in_edges[type]`` nearest in-edges.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from hdgt_jax.data import polylines as pl
from hdgt_jax.data.graph_config import GraphConfig
from hdgt_jax.ops import geometry
from hdgt_jax.types import AGENT_FEATURES, EDGE_TYPES, EdgeSet, EdgeType, Scene, SceneGraph

# Distances are rounded to this many metres before ordering, so that a rigidly transformed
# copy of a scene (float round-off) orders equidistant candidates the same way.
_DIST_DECIMALS = 6
_IDENTITY_POSE = np.array([0.0, 0.0, 1.0, 0.0])
_LANE_RELATIONS = {
    EdgeType.LANE_NEXT: "next",
    EdgeType.LANE_PREV: "prev",
    EdgeType.LANE_LEFT: "left",
    EdgeType.LANE_RIGHT: "right",
}


def build_graph(
    scene: Scene, cfg: GraphConfig, scene_index: int = 0, float_dtype=np.float32
) -> SceneGraph:
    """Builds the padded graph of one scene. Raises ValueError on invalid scenes.

    ``float_dtype`` is the dtype of the float arrays of the result (all maths is float64;
    tests ask for float64 to check invariances below float32 round-off).
    """
    scene.validate()
    _check_steps(scene, cfg)
    origin = scene_origin(scene)
    scene = _shifted(scene, -origin)
    agents = _agent_nodes(scene, cfg)
    lanes = _lane_nodes(scene, cfg)
    signs = _sign_nodes(scene, cfg)
    truncated = {"agents_unobserved": agents.pop("unobserved")}
    target_xy = agents["ref"][agents["is_target"], :2]
    for name, nodes, limit in (
        ("agents", agents, cfg.max_agents),
        ("lanes", lanes, cfg.max_lanes),
        ("signs", signs, cfg.max_signs),
    ):
        truncated[name] = _truncate(nodes, target_xy, limit, scene.scene_id, name)
    edges = {}
    for name in EDGE_TYPES:
        edges[name], truncated[name] = _edge_set(EdgeType(name), agents, lanes, signs, scene, cfg)
    graph = _assemble(agents, lanes, signs, edges, truncated, cfg, scene_index, float_dtype)
    return graph.replace(scene_origin=origin)


def scene_origin(scene: Scene) -> np.ndarray:
    """float64 [2]: the scene frame's origin, the first target's position at the current step.

    Every coordinate is made relative to it before any geometry, in float64: map-projection
    coordinates (UTM: 1e5 to 1e7 m) would otherwise lose centimetres to round-off in the
    centroid, arc-length and distance sums, and metres once stored as float32.
    """
    a = scene.agents
    first = int(np.flatnonzero(a.is_target)[0])
    return np.asarray(a.xy[first, scene.current_step], np.float64).copy()


def _shifted(scene: Scene, offset: np.ndarray) -> Scene:
    """The scene translated by ``offset`` [2] (float64)."""
    return dataclasses.replace(
        scene,
        agents=dataclasses.replace(
            scene.agents, xy=np.asarray(scene.agents.xy, np.float64) + offset
        ),
        lanes=tuple(
            dataclasses.replace(lane, centerline=np.asarray(lane.centerline, np.float64) + offset)
            for lane in scene.lanes
        ),
        signs=tuple(
            dataclasses.replace(sign, points=np.asarray(sign.points, np.float64) + offset)
            for sign in scene.signs
        ),
    )


def _check_steps(scene: Scene, cfg: GraphConfig) -> None:
    for field, got, want in (
        ("num_history", scene.num_history, cfg.num_history),
        ("num_future", scene.num_future, cfg.num_future),
    ):
        if got != want:
            raise ValueError(
                f"scene {scene.scene_id!r}: field {field!r}: the scene has {got} steps, the "
                f"graph config expects {want}"
            )


# ----------------------------------------------------------------------------------------
# Nodes
# ----------------------------------------------------------------------------------------


def _interpolate_history(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fills invalid steps of ``values [H, C]`` linearly from the valid ones (ends held)."""
    steps = np.arange(values.shape[0])
    good = np.flatnonzero(valid)
    return np.stack(
        [np.interp(steps, good, values[good, c]) for c in range(values.shape[1])], axis=-1
    )


def _agent_nodes(scene: Scene, cfg: GraphConfig) -> dict:
    a = scene.agents
    h = scene.num_history
    obs_valid = a.valid[:, :h]
    observed = obs_valid.any(axis=1)
    rows = np.flatnonzero(observed)
    hist = np.zeros((len(rows), h, len(AGENT_FEATURES)))
    ref = np.zeros((len(rows), 3))
    speed = np.zeros(len(rows))
    for out, i in enumerate(rows):
        valid = obs_valid[i]
        last = int(np.flatnonzero(valid)[-1])
        extrapolated = np.arange(h) > last
        heading = a.heading[i, :h].copy()
        heading[valid] = np.unwrap(heading[valid])
        raw = np.concatenate(
            [
                a.xy[i, :h],
                a.vel[i, :h],
                heading[:, None],
                a.length[i, :h, None],
                a.width[i, :h, None],
            ],
            axis=-1,
        )
        raw = _interpolate_history(raw, valid)
        # An agent last seen before the current step is carried on at its last velocity (as
        # the authors' release does), so its reference pose, radius, DeltaPoses and future
        # labels use where it is now, not a stale position; those steps are flagged.
        raw[extrapolated, :2] = raw[last, :2] + np.outer(
            (np.flatnonzero(extrapolated) - last) * scene.dt, raw[last, 2:4]
        )
        ref[out] = (raw[-1, 0], raw[-1, 1], geometry.wrap_angle(a.heading[i, last]))
        speed[out] = np.linalg.norm(a.vel[i, last])
        dth = raw[:, 4] - ref[out, 2]
        hist[out] = np.concatenate(
            [
                geometry.to_local(raw[:, :2], ref[out]),
                geometry.rotate(raw[:, 2:4], -ref[out, 2]),
                np.cos(dth)[:, None],
                np.sin(dth)[:, None],
                raw[:, 5:7],
                valid[:, None],
                extrapolated[:, None],
            ],
            axis=-1,
        )
    fut_valid = a.valid[rows, h:]
    future = geometry.to_local(np.nan_to_num(a.xy[rows, h:]), ref[:, None])
    future = np.where(fut_valid[..., None], future, 0.0)
    # Labels the benchmark metrics need beyond positions (Waymo / INTERACTION miss rates rotate
    # into the ground-truth heading and scale by its speed): velocity and heading, agent frame.
    fut_vel = geometry.rotate(np.nan_to_num(a.vel[rows, h:]), -ref[:, 2, None])
    fut_heading = geometry.wrap_angle(np.nan_to_num(a.heading[rows, h:]) - ref[:, 2, None])
    future_state = np.concatenate([fut_vel, fut_heading[..., None]], axis=-1)
    future_state = np.where(fut_valid[..., None], future_state, 0.0)
    return {
        "hist": hist,
        "type": a.types[rows].astype(np.int32),
        "is_target": a.is_target[rows],
        "is_ego": (np.zeros(a.num, bool) if a.is_ego is None else np.asarray(a.is_ego))[rows],
        "future": future,
        "future_mask": fut_valid,
        "future_state": future_state,
        "ref": ref,
        "id": a.ids[rows],
        "speed": speed,
        "unobserved": int((~observed).sum()),
    }


def _lane_nodes(scene: Scene, cfg: GraphConfig) -> dict:
    """Splits lanes into pieces and maps their topology onto the pieces."""
    lines = {lane.id: np.asarray(lane.centerline, np.float64) for lane in scene.lanes}
    split = {
        lane.id: pl.split_and_resample(lines[lane.id], cfg.lane_split_m, cfg.lane_points)
        for lane in scene.lanes
    }
    lane_pieces, owner, order, start = {}, [], [], 0
    for lane in scene.lanes:
        count = len(split[lane.id].cuts) - 1
        lane_pieces[lane.id] = np.arange(start, start + count)
        owner.extend([lane] * count)
        order.extend(range(count))
        start += count
    n = start
    adjacency = {rel: np.zeros((n, n), bool) for rel in _LANE_RELATIONS}  # [dst, src]
    for p, (lane, k) in enumerate(zip(owner, order, strict=True)):
        ids = lane_pieces[lane.id]
        nxt = [ids[k + 1]] if k + 1 < len(ids) else [lane_pieces[j][0] for j in lane.next]
        prv = [ids[k - 1]] if k > 0 else [lane_pieces[j][-1] for j in lane.prev]
        adjacency[EdgeType.LANE_NEXT][p, nxt] = True
        adjacency[EdgeType.LANE_PREV][p, prv] = True
    for lane in scene.lanes:
        for rel, ids_of in ((EdgeType.LANE_LEFT, lane.left), (EdgeType.LANE_RIGHT, lane.right)):
            for other in ids_of:
                overlap = _overlapping_pieces(split[lane.id], lines[other], split[other])
                adjacency[rel][np.ix_(lane_pieces[lane.id], lane_pieces[other])] |= overlap
    parts = [split[lane.id] for lane in scene.lanes]
    ref = np.concatenate([np.zeros((0, 3))] + [q.reference for q in parts])
    samples = np.concatenate([np.zeros((0, cfg.lane_points, 2))] + [q.points for q in parts])
    points = geometry.to_local(samples, ref[:, None])
    light = np.array(
        [
            np.zeros(scene.num_history, np.int32) if lane.light is None else lane.light
            for lane in owner
        ],
        np.int32,
    ).reshape(n, scene.num_history)
    return {
        "points": points,
        "type": np.array([lane.lane_type for lane in owner], np.int32),
        "light": light,
        "stop": np.array([lane.stop_controlled for lane in owner], bool),
        "ref": ref,
        "adjacency": adjacency,
        "lane_id": np.array([lane.id for lane in owner], np.int64),
    }


def _overlapping_pieces(pieces: pl.Pieces, other: np.ndarray, other_pieces: pl.Pieces):
    """[n, m] whether piece i of a lane overlaps piece j of its neighbour ``other``: the
    arc-length span of piece i's end points projected onto the neighbour meets piece j's
    span (no overlap where the piece lies beyond the neighbour's ends)."""
    ends = np.stack([pieces.first, pieces.last], axis=1).reshape(-1, 2)
    s = pl.project_arc_length(other, ends).reshape(-1, 2)
    lo, hi = s.min(axis=1)[:, None], s.max(axis=1)[:, None]
    a, b = other_pieces.cuts[None, :-1], other_pieces.cuts[None, 1:]
    return np.minimum(hi, b) - np.maximum(lo, a) > 1e-6


def _sign_nodes(scene: Scene, cfg: GraphConfig) -> dict:
    shapes, types, refs = [], [], []
    for sign in scene.signs:
        pts = np.asarray(sign.points, np.float64)
        if sign.is_polygon:
            shapes.append(pl.resample_polygon(pts, cfg.sign_points))
            refs.append(pl.polygon_reference(pts))
            types.append(sign.sign_type)
            continue
        pieces = pl.split_and_resample(pts, cfg.lane_split_m, cfg.sign_points)
        shapes.extend(pieces.points)
        refs.extend(pieces.reference)
        types.extend([sign.sign_type] * len(pieces.reference))
    n = len(shapes)
    ref = np.array(refs).reshape(n, 3)
    points = geometry.to_local(np.array(shapes).reshape(n, cfg.sign_points, 2), ref[:, None])
    return {
        "points": points,
        "type": np.array(types, np.int32).reshape(n),
        "ref": ref,
    }


def _truncate(nodes: dict, target_xy: np.ndarray, limit: int, scene_id: str, name: str) -> int:
    """Keeps the ``limit`` nodes nearest to any target (targets first), in their original
    order. Edits ``nodes`` in place and returns how many were cut."""
    n = len(nodes["ref"])
    if n <= limit:
        return 0
    dist = np.linalg.norm(nodes["ref"][:, None, :2] - target_xy[None], axis=-1).min(axis=1)
    if "is_target" in nodes:
        if nodes["is_target"].sum() > limit:
            raise ValueError(
                f"scene {scene_id!r}: field 'agents.is_target': {int(nodes['is_target'].sum())} "
                f"targets do not fit into max_agents={limit}"
            )
        # Targets first, then the ego (the fixed-frame ablation's origin).
        dist = np.where(nodes["is_target"], -2.0, np.where(nodes["is_ego"], -1.0, dist))
    keep = np.sort(np.argsort(np.round(dist, _DIST_DECIMALS), kind="stable")[:limit])
    for key, value in list(nodes.items()):
        if key == "adjacency":
            nodes[key] = {rel: m[np.ix_(keep, keep)] for rel, m in value.items()}
        else:
            nodes[key] = value[keep]
    return n - limit


# ----------------------------------------------------------------------------------------
# Edges
# ----------------------------------------------------------------------------------------


def agent_radius(agents: dict, cfg: GraphConfig, horizon_s: float) -> np.ndarray:
    """eps_i = speed_i * horizon + buffer(type_i), metres, per agent node."""
    buffer = np.array([cfg.radius_buffer_m[int(t)] for t in agents["type"]], np.float64)
    return agents["speed"] * horizon_s + buffer


def radius_threshold(etype: EdgeType, eps: np.ndarray) -> np.ndarray:
    """The distance below which a radius edge of type ``etype`` exists, broadcast to
    [N_dst, N_src] (``eps`` per agent node).

    Agent-agent edges are symmetric (paper Alg. 1 sets both A[i, j] and A[j, i] when the
    distance is below eps_i; the authors' release uses max(eps_i, eps_j), the same rule): a
    pedestrian hears a fast vehicle inside the vehicle's radius even when it is outside its
    own. Between an agent and a map node the agent's radius decides, whichever end it is.
    """
    if etype == EdgeType.AGENT2AGENT:
        return np.maximum(eps[:, None], eps[None, :])
    return eps[:, None] if etype.dst == "agent" else eps[None, :]


def _edge_set(etype: EdgeType, agents, lanes, signs, scene, cfg) -> tuple[dict, int]:
    nodes = {"agent": agents, "lane": lanes, "sign": signs}
    src, dst = nodes[etype.src], nodes[etype.dst]
    dist = np.linalg.norm(dst["ref"][:, None, :2] - src["ref"][None, :, :2], axis=-1)
    if etype in _LANE_RELATIONS:
        candidate = lanes["adjacency"][etype]
    else:
        eps = agent_radius(agents, cfg, scene.dt * scene.num_future)
        candidate = dist < radius_threshold(etype, eps)
    index, mask = select_nearest(dist, candidate, cfg.max_in_edges[etype.value])
    pose = (
        geometry.delta_pose(src["ref"][index], dst["ref"][:, None])
        if len(src["ref"])
        else (np.zeros(index.shape + (4,)))
    )
    pose = np.where(mask[..., None], pose, _IDENTITY_POSE)
    return {"src": index, "mask": mask, "pose": pose}, int(candidate.sum() - mask.sum())


def select_nearest(dist: np.ndarray, candidate: np.ndarray, k: int):
    """Per destination row, the ``k`` nearest candidate sources (ties by index).

    Args:
      dist: [N_dst, N_src] distances; candidate: bool [N_dst, N_src].
    Returns:
      index int64 [N_dst, k] (0 in unused slots) and mask bool [N_dst, k].
    """
    n_dst, n_src = dist.shape
    if n_src == 0:
        return np.zeros((n_dst, k), np.int64), np.zeros((n_dst, k), bool)
    key = np.where(candidate, np.round(dist, _DIST_DECIMALS), np.inf)
    order = np.argsort(key, axis=1, kind="stable")[:, :k]
    mask = np.take_along_axis(candidate, order, axis=1)
    if order.shape[1] < k:
        pad = k - order.shape[1]
        order = np.pad(order, ((0, 0), (0, pad)))
        mask = np.pad(mask, ((0, 0), (0, pad)))
    return np.where(mask, order, 0), mask


# ----------------------------------------------------------------------------------------
# Padding
# ----------------------------------------------------------------------------------------


def _pad(x: np.ndarray, n: int, dtype, fill=0) -> np.ndarray:
    out = np.full((n,) + x.shape[1:], fill, dtype)
    out[: len(x)] = x
    return out


def _assemble(
    agents, lanes, signs, edges, truncated, cfg: GraphConfig, scene_index, f32
) -> SceneGraph:
    a, l_, s = cfg.max_agents, cfg.max_lanes, cfg.max_signs
    sizes = {"agent": a, "lane": l_, "sign": s}
    edge_sets = {}
    for name, e in edges.items():
        n_dst = sizes[EdgeType(name).dst]
        pose = np.tile(_IDENTITY_POSE.astype(f32), (n_dst, e["src"].shape[1], 1))
        pose[: len(e["pose"])] = e["pose"]
        edge_sets[name] = EdgeSet(
            src=_pad(e["src"], n_dst, np.int32), mask=_pad(e["mask"], n_dst, bool), pose=pose
        )
    n_agents = len(agents["ref"])
    return SceneGraph(
        agent_hist=_pad(agents["hist"], a, f32),
        agent_type=_pad(agents["type"], a, np.int32),
        agent_mask=_pad(np.ones(n_agents, bool), a, bool),
        agent_is_target=_pad(agents["is_target"], a, bool),
        agent_is_ego=_pad(agents["is_ego"], a, bool),
        agent_future=_pad(agents["future"], a, f32),
        agent_future_mask=_pad(agents["future_mask"], a, bool),
        agent_future_state=_pad(agents["future_state"], a, f32),
        agent_ref=_pad(agents["ref"], a, f32),
        agent_id=_pad(agents["id"], a, np.int32, fill=-1),
        lane_points=_pad(lanes["points"], l_, f32),
        lane_type=_pad(lanes["type"], l_, np.int32),
        lane_light=_pad(lanes["light"], l_, np.int32),
        lane_stop=_pad(lanes["stop"], l_, bool),
        lane_mask=_pad(np.ones(len(lanes["ref"]), bool), l_, bool),
        lane_ref=_pad(lanes["ref"], l_, f32),
        sign_points=_pad(signs["points"], s, f32),
        sign_type=_pad(signs["type"], s, np.int32),
        sign_mask=_pad(np.ones(len(signs["ref"]), bool), s, bool),
        sign_ref=_pad(signs["ref"], s, f32),
        edges=edge_sets,
        num_truncated={k: np.int32(v) for k, v in truncated.items()},
        scene_index=np.int32(scene_index),
        scene_origin=np.zeros(2, np.float64),
    )


def graph_summary(graph: SceneGraph) -> dict:
    """Per-scene counts for inspection: nodes, edges per type, truncation per kind."""
    return {
        "num_agents": int(graph.agent_mask.sum()),
        "num_targets": int(graph.agent_is_target.sum()),
        "num_lanes": int(graph.lane_mask.sum()),
        "num_signs": int(graph.sign_mask.sum()),
        "edges": {name: int(e.mask.sum()) for name, e in graph.edges.items()},
        "truncated": {k: int(v) for k, v in graph.num_truncated.items()},
    }
