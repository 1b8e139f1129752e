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

   With ``GraphConfig.semantic_edges=False`` (the paper's fully connected ablation) every
   real node of an edge type's source type is a candidate (no radius, no buffers), kept nearest
   first up to the same caps; a lane's lane-lane in-edges are its nearest other lanes, whatever
   the topology, filling the ``lane_next``, ``lane_prev``, ``lane_left`` and ``lane_right``
   slots in that order. Candidates beyond the cap are counted in ``num_truncated`` as always;
   the lanes beyond the four lane-lane sets' total are counted under ``lane_right``, the last
   set filled.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from hdgt_jax.batch import EdgeSet, SceneGraph
from hdgt_jax.data import polylines as pl
from hdgt_jax.data.graph_config import GraphConfig
from hdgt_jax.enums import AGENT_FEATURES, EDGE_TYPES, EdgeType
from hdgt_jax.ops import geometry
from hdgt_jax.scene import Scene, is_frozen_map, remember_shared_map, shared_map_memo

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
    lanes = _map_nodes(scene, cfg, -origin, "lane")
    signs = _map_nodes(scene, cfg, -origin, "sign")
    truncated = {"agents_unobserved": agents.pop("unobserved")}
    num_targets = int(agents["is_target"].sum())
    if cfg.max_targets and num_targets > cfg.max_targets:
        raise ValueError(
            f"scene {scene.scene_id!r}: field 'agents.is_target': {num_targets} targets "
            f"exceed max_targets={cfg.max_targets}"
        )
    target_xy = agents["ref"][agents["is_target"], :2]
    for name, nodes, limit in (
        ("agents", agents, cfg.max_agents),
        ("lanes", lanes, cfg.max_lanes),
        ("signs", signs, cfg.max_signs),
    ):
        truncated[name] = _truncate(nodes, target_xy, limit, scene.scene_id, name)
    edges, distances = {}, {}
    eps = agent_radius(agents, cfg, scene.dt * scene.num_future)
    lane_sets = None if cfg.semantic_edges else _nearest_lane_sets(lanes, cfg)
    for name in EDGE_TYPES:
        if lane_sets is not None and EdgeType(name) in _LANE_RELATIONS:
            edges[name], truncated[name] = lane_sets[name]
        else:
            edges[name], truncated[name] = _edge_set(
                EdgeType(name), agents, lanes, signs, eps, cfg, distances
            )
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
    """The scene's agents translated by ``offset`` [2] (float64). The lane and sign nodes
    are built in the map's frame and translated by ``_map_nodes``."""
    return dataclasses.replace(
        scene,
        agents=dataclasses.replace(
            scene.agents, xy=np.asarray(scene.agents.xy, np.float64) + offset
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
    """Fills invalid steps of ``values [M, H, C]`` linearly from the valid ones (ends held),
    per row; ``valid [M, H]`` has a valid step in every row. ``np.interp``'s formula, all
    rows and channels at once."""
    m, h = valid.shape
    steps = np.arange(h)
    prev = np.maximum.accumulate(np.where(valid, steps, -1), axis=1)
    nxt = np.minimum.accumulate(np.where(valid, steps, h)[:, ::-1], axis=1)[:, ::-1]
    first = np.argmax(valid, axis=1)[:, None]
    last = (h - 1 - np.argmax(valid[:, ::-1], axis=1))[:, None]
    inside = (prev >= 0) & (nxt < h) & ~valid
    lo = np.where(prev >= 0, prev, first)
    hi = np.where(nxt < h, nxt, last)
    row = np.arange(m)[:, None]
    v_lo, v_hi = values[row, lo], values[row, hi]
    width = np.where(inside, hi - lo, 1).astype(np.float64)
    slope = (v_hi - v_lo) / width[..., None]
    interpolated = slope * (steps - lo).astype(np.float64)[..., None] + v_lo
    held = np.where((prev >= 0)[..., None], v_lo, v_hi)  # valid steps: v_lo is the value
    return np.where(inside[..., None], interpolated, held)


def _unwrap_valid(heading: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``np.unwrap`` of each row's valid steps of ``heading [M, H]`` (other steps as given):
    the valid values are moved to the front of the row, the rest of it holds the last one
    (no correction there), unwrapped along the row and moved back."""
    order = np.argsort(~valid, axis=1, kind="stable")
    packed = np.take_along_axis(heading, order, axis=1)
    packed_valid = np.take_along_axis(valid, order, axis=1)
    count = valid.sum(axis=1)
    row = np.arange(len(heading))
    packed = np.where(packed_valid, packed, packed[row, count - 1][:, None])
    out = heading.copy()
    at_row, _ = np.nonzero(packed_valid)
    out[at_row, order[packed_valid]] = np.unwrap(packed, axis=1)[packed_valid]
    return out


def _agent_nodes(scene: Scene, cfg: GraphConfig) -> dict:
    """Agent nodes, all agents at once (see the module docstring, step 1)."""
    a = scene.agents
    h = scene.num_history
    obs_valid = a.valid[:, :h]
    observed = obs_valid.any(axis=1)
    rows = np.flatnonzero(observed)
    valid = obs_valid[rows]
    m = len(rows)
    steps = np.arange(h)
    last = h - 1 - np.argmax(valid[:, ::-1], axis=1)
    extrapolated = steps[None] > last[:, None]
    raw = np.concatenate(
        [
            a.xy[rows, :h],
            a.vel[rows, :h],
            _unwrap_valid(a.heading[rows, :h], valid)[..., None],
            a.length[rows, :h, None],
            a.width[rows, :h, None],
        ],
        axis=-1,
    )
    raw = _interpolate_history(raw, valid)
    # An agent last seen before the current step is carried on at its last velocity (as
    # the authors' release does), so its reference pose, radius, DeltaPoses and future
    # labels use where it is now, not a stale position; those steps are flagged.
    at_last = raw[np.arange(m), last]
    ahead = ((steps[None] - last[:, None]) * scene.dt)[..., None] * at_last[:, None, 2:4]
    raw[..., :2] = np.where(extrapolated[..., None], at_last[:, None, :2] + ahead, raw[..., :2])
    heading_last = geometry.wrap_angle(a.heading[rows, last])
    ref = np.stack([raw[:, -1, 0], raw[:, -1, 1], heading_last], axis=-1)
    ref = ref.reshape(m, 3)
    # One norm per agent: np.linalg.norm of a vector (a dot product) can differ in the last
    # bit from the norm along an axis, and the radius decides edges.
    speed = np.array([np.linalg.norm(v) for v in a.vel[rows, last]], np.float64).reshape(m)
    dth = raw[..., 4] - ref[:, 2, None]
    hist = np.concatenate(
        [
            geometry.to_local(raw[..., :2], ref[:, None]),
            geometry.rotate(raw[..., 2:4], -ref[:, 2, None]),
            np.cos(dth)[..., None],
            np.sin(dth)[..., None],
            raw[..., 5:7],
            valid[..., None],
            extrapolated[..., None],
        ],
        axis=-1,
    ).reshape(m, h, len(AGENT_FEATURES))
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


def _map_nodes(scene: Scene, cfg: GraphConfig, offset: np.ndarray, kind: str) -> dict:
    """The lane (``kind`` "lane") or sign nodes of the scene's map, translated by ``offset``.

    They are built in a frame of the map's own, centred on its first point to the metre
    (exact for points within a factor 2 of it, so the geometry is as precise as in the
    scene's frame, whatever the map's coordinates), and then translated (the points are in
    each piece's frame, which a translation does not change): a map that many scenes share
    (``scene.freeze_map``: an INTERACTION scenario's cases) is split and resampled once."""
    key = (kind, cfg.lane_split_m, cfg.lane_points, cfg.sign_points, scene.num_history)
    built = shared_map_memo(_MAP_NODES, scene.lanes, scene.signs, key)
    if built is None:
        first = [x.centerline for x in scene.lanes[:1]] + [x.points for x in scene.signs[:1]]
        anchor = np.round(np.asarray(first[0], np.float64)[0]) if first else np.zeros(2)
        build = _lane_nodes if kind == "lane" else _sign_nodes
        nodes = build(scene, cfg, -anchor)
        if is_frozen_map(scene.lanes, scene.signs):
            for value in (*nodes.values(), *nodes.get("adjacency", {}).values()):
                if isinstance(value, np.ndarray):
                    value.flags.writeable = False
        built = (nodes, anchor)
        remember_shared_map(_MAP_NODES, scene.lanes, scene.signs, key, built)
    nodes, anchor = built
    ref = nodes["ref"].copy()
    ref[:, :2] += anchor + offset
    return {**nodes, "ref": ref}


_MAP_NODES: dict = {}  # shared read-only maps -> ``_lane_nodes`` / ``_sign_nodes``


def _lane_nodes(scene: Scene, cfg: GraphConfig, offset: np.ndarray) -> dict:
    """Splits the lanes (translated by ``offset``) into pieces, all lanes at once, and maps
    their topology onto the pieces."""
    lanes = scene.lanes
    lines = pl.batch([lane.centerline for lane in lanes], offset)
    pieces = pl.split_and_resample_many(lines, cfg.lane_split_m, cfg.lane_points)
    n = len(pieces.owner)
    first = pieces.first_piece
    last = first + pieces.num_pieces - 1
    row = {lane.id: i for i, lane in enumerate(lanes)}
    adjacency = {}  # relation -> [E, 2] (dst, src) piece pairs
    # Consecutive pieces of a lane, then a lane's last (first) piece to the first (last)
    # pieces of its successors (predecessors).
    inner = np.flatnonzero(pieces.owner[1:] == pieces.owner[:-1])
    for rel, attr, dst_end, src_end, step in (
        (EdgeType.LANE_NEXT, "next", last, first, 1),
        (EdgeType.LANE_PREV, "prev", first, last, -1),
    ):
        links = np.array(
            [(i, row[j]) for i, lane in enumerate(lanes) for j in getattr(lane, attr)], np.int64
        ).reshape(-1, 2)
        within = inner if step == 1 else inner + 1
        adjacency[rel] = _pairs(
            np.concatenate([within, dst_end[links[:, 0]]]),
            np.concatenate([within + step, src_end[links[:, 1]]]),
            n,
        )
    for rel, attr in ((EdgeType.LANE_LEFT, "left"), (EdgeType.LANE_RIGHT, "right")):
        links = np.array(
            [(i, row[j]) for i, lane in enumerate(lanes) for j in getattr(lane, attr)], np.int64
        ).reshape(-1, 2)
        # The stretch of both lanes where the map says they are neighbours (NaN: anywhere).
        spans = np.array(
            [
                lane.neighbor_spans.get(j, _NO_SPAN) if lane.neighbor_spans else _NO_SPAN
                for lane in lanes
                for j in getattr(lane, attr)
            ],
            np.float64,
        ).reshape(-1, 4)
        adjacency[rel] = _pairs(*_overlapping_pieces(pieces, lines, links, spans), n)
    ref = pieces.reference
    points = geometry.to_local(pieces.points, ref[:, None])
    h = scene.num_history
    light = np.array(
        [np.zeros(h, np.int32) if lane.light is None else lane.light for lane in lanes],
        np.int32,
    ).reshape(len(lanes), h)
    owner = pieces.owner
    return {
        "points": points,
        "type": np.array([lane.lane_type for lane in lanes], np.int32).reshape(-1)[owner],
        "light": light[owner],
        "stop": np.array([lane.stop_controlled for lane in lanes], bool).reshape(-1)[owner],
        "boundary": _piece_boundaries(lanes, pieces),
        "speed_limit": np.array([lane.speed_limit for lane in lanes], np.float64).reshape(-1)[
            owner
        ],
        "intersection": np.array([lane.is_intersection for lane in lanes], bool).reshape(-1)[owner],
        "ref": ref,
        "adjacency": adjacency,
        "lane_id": np.array([lane.id for lane in lanes], np.int64).reshape(-1)[owner],
    }


def _pairs(dst: np.ndarray, src: np.ndarray, n: int) -> np.ndarray:
    """[E, 2] the distinct (dst, src) pairs of nodes ``0..n-1``, in row-major order (the
    order ``np.nonzero`` gives for the [n, n] adjacency matrix)."""
    code = np.unique(np.asarray(dst, np.int64) * n + np.asarray(src, np.int64))
    return np.stack([code // n, code % n], axis=-1).reshape(-1, 2)


def _piece_boundaries(lanes, pieces: pl.PieceBatch) -> np.ndarray:
    """int32 [n, 2]: the ``BoundaryType`` of the left and right boundary stretch of each
    piece's lane that holds the piece's middle (arc length), the first such stretch where
    several do; ``UNKNOWN`` (0) where none does."""
    n = len(pieces.owner)
    out = np.zeros((n, 2), np.int32)
    mid = (pieces.start + pieces.end) / 2.0
    for side, attr in enumerate(("left_boundary", "right_boundary")):
        stretches = [getattr(lane, attr) for lane in lanes]
        count = np.array([len(x) for x in stretches], np.int64).reshape(-1)
        if not count.sum():
            continue
        flat = np.array([x for lane in stretches for x in lane], np.float64).reshape(-1, 3)
        first = np.cumsum(count) - count
        piece, k = pl.ragged_index(count[pieces.owner])  # every stretch of each piece's lane
        at = first[pieces.owner[piece]] + k
        holds = (flat[at, 0] - 1e-6 <= mid[piece]) & (mid[piece] <= flat[at, 1] + 1e-6)
        # The first holding stretch per piece (pairs come piece by piece, stretches in order).
        piece, at = piece[holds], at[holds]
        piece, first_of = np.unique(piece, return_index=True)
        out[piece, side] = flat[at[first_of], 2].astype(np.int32)
    return out


# A left / right link without a stated stretch.
_NO_SPAN = (np.nan, np.nan, np.nan, np.nan)


def _meets(lo: np.ndarray, hi: np.ndarray, span_lo: np.ndarray, span_hi: np.ndarray):
    """Whether the intervals ``[lo, hi]`` overlap ``[span_lo, span_hi]`` by more than 1 um,
    or hold it where the span is (within 1 um) a single point; True where the span is NaN."""
    overlap = np.minimum(hi, span_hi) - np.maximum(lo, span_lo) > 1e-6
    point = (span_hi - span_lo <= 1e-6) & (lo - 1e-6 <= span_lo) & (span_lo <= hi + 1e-6)
    return np.isnan(span_lo) | overlap | point


def _overlapping_pieces(
    pieces: pl.PieceBatch, lines: pl.PolylineBatch, links: np.ndarray, spans: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The (piece, neighbour piece) pairs that overlap, over all ``links [P, 2]`` (lane,
    neighbour lane; polylines of the lane batch ``lines``): the arc-length span of a piece's end
    points projected onto the neighbour meets the neighbour piece's span (no overlap where
    the piece lies beyond the neighbour's ends). Where the map states the stretch of both
    lanes along which they are neighbours (``spans [P, 4]``: start, end along the lane, then
    along the neighbour, metres; NaN where it states none), the piece must also meet its
    lane's stretch and the neighbour piece the neighbour's. Returns the piece indices of both
    ends."""
    first = pieces.first_piece
    lane, other = links[:, 0], links[:, 1]
    link, k = pl.ragged_index(pieces.num_pieces[lane])
    piece = first[lane][link] + k  # [E] every piece of every linked lane
    ends = np.stack([pieces.first[piece], pieces.last[piece]], axis=1).reshape(-1, 2)
    s = pl.project_arc_length_rows(lines, np.repeat(other[link], 2), ends)
    s = s.reshape(-1, 2)
    lo, hi = s.min(axis=1), s.max(axis=1)
    e, j = pl.ragged_index(pieces.num_pieces[other[link]])
    near = first[other[link]][e] + j  # every piece of the neighbour, per piece e
    overlap = np.minimum(hi[e], pieces.end[near]) - np.maximum(lo[e], pieces.start[near]) > 1e-6
    span = spans[link][e]
    overlap &= _meets(pieces.start[piece][e], pieces.end[piece][e], span[:, 0], span[:, 1])
    overlap &= _meets(pieces.start[near], pieces.end[near], span[:, 2], span[:, 3])
    return piece[e][overlap], near[overlap]


def _sign_nodes(scene: Scene, cfg: GraphConfig, offset: np.ndarray) -> dict:
    """Sign nodes (translated by ``offset``): a polygon is one node, a polyline is split like
    a lane; nodes in sign order."""
    signs = scene.signs
    flags = [sign.is_polygon for sign in signs]
    is_polygon = np.array(flags, bool).reshape(-1)
    polygons = [
        np.asarray(sign.points, np.float64) + offset
        for sign, flag in zip(signs, flags, strict=True)
        if flag
    ]
    lines = pl.batch(
        [sign.points for sign, flag in zip(signs, flags, strict=True) if not flag], offset
    )
    pieces = pl.split_and_resample_many(lines, cfg.lane_split_m, cfg.sign_points)
    nodes = np.ones(len(signs), np.int64)
    nodes[~is_polygon] = pieces.num_pieces
    start = np.cumsum(nodes) - nodes
    n = int(nodes.sum())
    ref = np.zeros((n, 3))
    samples = np.zeros((n, cfg.sign_points, 2))
    at = start[is_polygon]
    samples[at] = pl.resample_polygons(polygons, cfg.sign_points)
    ref[at] = pl.polygon_references(polygons)
    line, k = pl.ragged_index(pieces.num_pieces)
    at = start[~is_polygon][line] + k
    samples[at] = pieces.points
    ref[at] = pieces.reference
    types = np.array([sign.sign_type for sign in signs], np.int32).reshape(-1)
    return {
        "points": geometry.to_local(samples, ref[:, None]),
        "type": np.repeat(types, nodes),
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
            # Pairs between kept nodes, renumbered (keep is sorted: the order stays).
            new = np.full(n, -1)
            new[keep] = np.arange(len(keep))
            nodes[key] = {}
            for rel, pairs in value.items():
                renamed = new[pairs]
                nodes[key][rel] = renamed[(renamed >= 0).all(axis=1)]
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


def _distance(dst_ref: np.ndarray, src_ref: np.ndarray) -> np.ndarray:
    """Distances between reference points (np.linalg.norm along the last axis, as
    sqrt(dx * dx + dy * dy): the same floats, without a reduction over a length-2 axis)."""
    dx, dy = dst_ref[..., 0] - src_ref[..., 0], dst_ref[..., 1] - src_ref[..., 1]
    return np.sqrt(dx * dx + dy * dy)


def _edge_set(etype: EdgeType, agents, lanes, signs, eps, cfg, distances) -> tuple[dict, int]:
    """One edge type; ``eps`` is ``agent_radius`` per agent node and ``distances`` caches the
    [N_dst, N_src] distance matrices by (dst, src) node type (a reversed pair transposes:
    |a - b| and |b - a| are the same floats). Without ``cfg.semantic_edges`` every real
    source is a candidate (the lane-lane types are ``_nearest_lane_sets``'s)."""
    nodes = {"agent": agents, "lane": lanes, "sign": signs}
    src, dst = nodes[etype.src], nodes[etype.dst]
    k = cfg.max_in_edges[etype.value]
    if etype in _LANE_RELATIONS:
        # Few candidates (the topology's pairs): sorted as a list.
        rows, cols = lanes["adjacency"][etype].T
        dist = _distance(dst["ref"][rows], src["ref"][cols])
        index, mask = _nearest_of(rows, cols, dist, len(dst["ref"]), k)
        num_candidates = len(rows)
    else:
        key = (etype.dst, etype.src)
        if key not in distances:
            if key[::-1] in distances:
                distances[key] = distances[key[::-1]].T
            else:
                distances[key] = _distance(dst["ref"][:, None], src["ref"][None])
        # Many candidates: sorting each row of the matrix is faster than sorting a list.
        if cfg.semantic_edges:
            candidate = distances[key] < radius_threshold(etype, eps)
        else:
            candidate = np.ones(distances[key].shape, bool)
        index, mask = select_nearest(distances[key], candidate, k)
        num_candidates = int(candidate.sum())
    edge_set = _with_poses(index, mask, src["ref"], dst["ref"])
    return edge_set, int(num_candidates - mask.sum())


def _with_poses(index, mask, src_ref, dst_ref) -> dict:
    """The edge set of the slots ``index`` / ``mask`` [N_dst, k] with their DeltaPoses
    (identity in unused slots)."""
    pose = (
        geometry.delta_pose(src_ref[index], dst_ref[:, None])
        if len(src_ref)
        else (np.zeros(index.shape + (4,)))
    )
    pose = np.where(mask[..., None], pose, _IDENTITY_POSE)
    return {"src": index, "mask": mask, "pose": pose}


def _nearest_lane_sets(lanes: dict, cfg: GraphConfig) -> dict:
    """The lane-lane edge sets without topology (``semantic_edges=False``): per lane, its
    nearest other lanes up to the four relations' total cap, in the slots of ``lane_next``,
    ``lane_prev``, ``lane_left`` and ``lane_right`` in that order. Returns relation ->
    (edge set, truncated); the lanes beyond the total cap count under the last relation."""
    ref = lanes["ref"]
    n = len(ref)
    caps = [cfg.max_in_edges[rel.value] for rel in _LANE_RELATIONS]
    dist = _distance(ref[:, None], ref[None])
    index, mask = select_nearest(dist, ~np.eye(n, dtype=bool), sum(caps))
    cut = n * (n - 1) - int(mask.sum())
    out = {}
    start = np.cumsum(caps) - caps
    for i, (rel, lo, k) in enumerate(zip(_LANE_RELATIONS, start, caps, strict=True)):
        edge_set = _with_poses(index[:, lo : lo + k], mask[:, lo : lo + k], ref, ref)
        out[rel.value] = (edge_set, cut if i == len(caps) - 1 else 0)
    return out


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


def _nearest_of(rows: np.ndarray, cols: np.ndarray, dist: np.ndarray, n_dst: int, k: int):
    """``select_nearest`` from a list of candidate pairs (``rows`` / ``cols`` in row-major
    order, as ``np.nonzero`` gives them, and their distances): per row, by rounded distance,
    then by source index."""
    order = np.lexsort((np.round(dist, _DIST_DECIMALS), rows))  # stable: ties keep cols order
    rows, cols = rows[order], cols[order]
    per_row = np.bincount(rows, minlength=n_dst)
    rank = np.arange(len(rows)) - (np.cumsum(per_row) - per_row)[rows]
    keep = rank < k
    index = np.zeros((n_dst, k), np.int64)
    mask = np.zeros((n_dst, k), bool)
    index[rows[keep], rank[keep]] = cols[keep]
    mask[rows[keep], rank[keep]] = True
    return index, mask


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
        agent_id=_pad(agents["id"], a, np.int64, fill=-1),
        lane_points=_pad(lanes["points"], l_, f32),
        lane_type=_pad(lanes["type"], l_, np.int32),
        lane_light=_pad(lanes["light"], l_, np.int32),
        lane_stop=_pad(lanes["stop"], l_, bool),
        lane_boundary=_pad(lanes["boundary"], l_, np.int32),
        lane_speed_limit=_pad(lanes["speed_limit"], l_, f32),
        lane_intersection=_pad(lanes["intersection"], l_, bool),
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
