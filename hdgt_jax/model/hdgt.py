"""HDGT: encoders -> ViewShift -> ``num_layers`` HDGT layers -> per-type heads, for one scene.

The module reads one ``SceneGraph`` without a batch axis: one scene, or a batch merged into
one disjoint graph (``batching.union``, run by ``batching.apply_batch``), so that every
matmul has one row axis. Parameter tree: ``agent_encoder``, ``lane_encoder``,
``sign_encoder``, ``view_shift_{agent,lane,sign}``, ``layer_0`` .. ``layer_{L-1}`` (each
holding only the updates that can reach the heads, ``HDGT.plans``: the last layer updates
agents only), ``out_norm`` and ``heads`` (leading axis: one parameter set per ``AgentType``).
Consecutive layers with equal plans (from 4 layers: all but the last two) are one
``nn.scan`` over stacked parameters, ``layers_{i}_to_{j}`` (leading axis: the layer), so
that compile time barely grows with depth. With ``max_targets`` the last layers compute at
the target rows only what only the targets read (``HDGT.target_plans``).

Ablation switches (paper Sec. 4.5-4.6):

* ``frame="fixed"``: the "Fixed Reference" strategy. Every node's input is re-expressed in
  the frame of the ego (autonomous) vehicle as in the paper, or, in scenes without one (the
  synthetic scenes), of the scene's first target (``fixed_frame_origin``); every DeltaPose
  becomes the identity (all nodes share that one frame), the heads predict in that frame
  and the trajectories are mapped back into each agent's own frame before returning, so
  losses and inference are the same for both frames.
* ``use_map=False``: lane and sign nodes and every edge touching them are dropped.
* ``heterogeneous=False``: one parameter set for all node, edge and agent types (the
  per-modality encoders stay, since their inputs differ); each destination attends over all
  of its in-edges in one softmax.
* ``merge_lane_edges=True``: the four lane-lane edge types form one relation.
* ``typed_map_nodes=False``: lanes and signs are one map node type (paper Table 6): one
  parameter set downstream of the (per-modality) encoders: one ViewShift unit
  ``view_shift_map``, one LayerNorm / node update ``norm_map`` / ``node_map``; every edge
  type keeps its own relation and parameters ("we merge the node type of all lanes and
  traffic signs while keep all the edges unchanged"). With ``heterogeneous=False``
  everything is shared already and the switch changes nothing.
* ``edge_features="relative"``: the paper's "Relative Edge" strategy (Sec. 4.5): each
  in-edge's initial feature is the source node's own input (history, or lane / sign points)
  re-expressed in the destination's frame by the slot's DeltaPose and encoded per slot by
  the source type's encoder (the nodes' encoder modules and parameters), instead of the
  ViewShift of the source's node feature; no ViewShift parameters are built. The encoders
  run once per edge slot instead of once per node.
* ``aggregator="gcn"``: the paper's "GCN Function": per-relation message MLPs summed over the
  in-edges and an MLP node update of [aggregate, old feature] replace the attention and FFN.
"""

from __future__ import annotations

import functools
import warnings
from typing import Any

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

from hdgt_jax.batch import SceneGraph
from hdgt_jax.enums import AGENT_FEATURES, AgentType, EdgeType
from hdgt_jax.model.encoders import AgentEncoder, LaneEncoder, SignEncoder, ViewShift
from hdgt_jax.model.hdgt_layer import (
    AGGREGATORS,
    EDGE_SOURCES,
    HDGTLayer,
    LayerPlan,
    Relation,
    RelationInputs,
    build_relations,
    gather_sources,
    initial_edges,
    min_layers,
    node_group,
    plan_layers,
    unreachable_relations,
)
from hdgt_jax.model.heads import TypedHeads
from hdgt_jax.model.layers import MATMUL_DTYPES, LayerNorm
from hdgt_jax.ops import geometry

FRAMES = ("relative", "fixed")
EDGE_FEATURES = ("viewshift", "relative")
NUM_AGENT_TYPES = len(AgentType)
_IDENTITY_POSE = (0.0, 0.0, 1.0, 0.0)
_XY = slice(AGENT_FEATURES.index("x"), AGENT_FEATURES.index("y") + 1)
_VEL = slice(AGENT_FEATURES.index("vx"), AGENT_FEATURES.index("vy") + 1)
_HEADING = slice(AGENT_FEATURES.index("cos_h"), AGENT_FEATURES.index("sin_h") + 1)


def _rotate(xy: chex.Array, pose: chex.Array) -> chex.Array:
    """Rotates ``xy [..., 2]`` by the angle whose (cos, sin) are ``pose[..., 2:4]``."""
    c, s = pose[..., 2], pose[..., 3]
    x, y = xy[..., 0], xy[..., 1]
    return jnp.stack([c * x - s * y, s * x + c * y], axis=-1)


def apply_pose(xy: chex.Array, pose: chex.Array) -> chex.Array:
    """Maps points of frame u into frame v, given ``pose = delta_pose(ref_u, ref_v)``."""
    return _rotate(xy, pose) + pose[..., :2]


def fixed_frame_origin(graph: SceneGraph, num_scenes: int = 1) -> chex.Array:
    """The row of the fixed-frame ablation's origin agent: the ego (autonomous) vehicle, as
    in the paper (Sec. 4.5), where the dataset names it; else the scene's first target.

    For a union of ``num_scenes`` scenes (``batching.union``): int [num_scenes], one row per
    scene (rows of the union); for one scene: a scalar.
    """
    if num_scenes == 1:
        ego = graph.agent_is_ego & graph.agent_mask
        return jnp.where(ego.any(), jnp.argmax(ego), jnp.argmax(graph.agent_is_target))
    per_scene = graph.agent_mask.shape[0] // num_scenes
    ego = (graph.agent_is_ego & graph.agent_mask).reshape(num_scenes, per_scene)
    target = graph.agent_is_target.reshape(num_scenes, per_scene)
    row = jnp.where(ego.any(axis=1), jnp.argmax(ego, axis=1), jnp.argmax(target, axis=1))
    return row + per_scene * jnp.arange(num_scenes)


def _origin_refs(graph: SceneGraph, num_scenes: int, num_nodes: int) -> chex.Array:
    """The origin agent's reference pose for each of ``num_nodes`` nodes of one node type
    (scene s owns rows [s * n, (s + 1) * n) of the union): [num_nodes, 3] (or [3])."""
    ref = graph.agent_ref[fixed_frame_origin(graph, num_scenes)]
    return ref if num_scenes == 1 else jnp.repeat(ref, num_nodes // num_scenes, axis=0)


def transform_hist(hist: chex.Array, pose: chex.Array) -> chex.Array:
    """Agent histories ``[N, T, C]`` of frame u in frame v, ``pose [N, 4]`` per row:
    positions moved, velocities and headings rotated, the other channels kept."""
    pose = pose[:, None]
    hist = hist.at[..., _XY].set(apply_pose(hist[..., _XY], pose))
    hist = hist.at[..., _VEL].set(_rotate(hist[..., _VEL], pose))
    return hist.at[..., _HEADING].set(_rotate(hist[..., _HEADING], pose))


def _fixed_frame_inputs(
    graph: SceneGraph, num_scenes: int
) -> tuple[chex.Array, chex.Array, chex.Array]:
    """History, lane points and sign points re-expressed in the origin agent's frame."""

    def pose(node_ref: chex.Array) -> chex.Array:
        return geometry.delta_pose(node_ref, _origin_refs(graph, num_scenes, len(node_ref)))

    hist = transform_hist(graph.agent_hist, pose(graph.agent_ref))
    lanes = apply_pose(graph.lane_points, pose(graph.lane_ref)[:, None])
    signs = apply_pose(graph.sign_points, pose(graph.sign_ref)[:, None])
    return hist, lanes, signs


def _relation_inputs(
    graph: SceneGraph, relation: Relation, node_masks: dict[str, chex.Array], fixed: bool
) -> RelationInputs:
    """Concatenates the slots of the relation's edge types.

    A slot is real only if its mask is set and both end nodes are real, so dropping a node
    (agent-drop augmentation, ``use_map``) needs only its node mask.
    """
    masks, poses, srcs = [], [], []
    for part in relation.parts:
        edge_set = graph.edges[part]
        edge_type = EdgeType(part)
        src_real = jnp.take(node_masks[edge_type.src], edge_set.src, axis=0)
        masks.append(edge_set.mask & src_real & node_masks[edge_type.dst][:, None])
        poses.append(edge_set.pose)
        srcs.append(edge_set.src)
    pose = jnp.concatenate(poses, axis=1)
    if fixed:
        # All nodes live in one frame, so every DeltaPose is the identity.
        pose = jnp.broadcast_to(jnp.asarray(_IDENTITY_POSE, pose.dtype), pose.shape)
    return RelationInputs(jnp.concatenate(masks, axis=1), pose, tuple(srcs))


def layer_runs(plans: tuple[LayerPlan, ...]) -> list[tuple[int, int]]:
    """[start, stop) ranges of consecutive layers with equal plans (one scanned module each
    when longer than one layer); a layer that computes target rows only is its own run."""
    runs = []
    for i, plan in enumerate(plans):
        at_targets = plan.target_nodes or plan.target_edges
        if runs and plans[runs[-1][0]] == plan and not at_targets:
            runs[-1] = (runs[-1][0], i + 1)
        else:
            runs.append((i, i + 1))
    return runs


class _ScannedLayer(nn.Module):
    """One ``HDGTLayer`` as an ``nn.scan`` body: carry (nodes, edges), broadcast inputs."""

    layer: Any  # functools.partial of HDGTLayer without the plan
    plan: LayerPlan
    keep_edges: bool  # also output every layer's edges (for ``intermediates``)

    @nn.compact
    def __call__(self, carry, inputs):
        nodes, edges = self.layer(self.plan, name="layer")(*carry, inputs)
        return (nodes, edges), (edges if self.keep_edges else None)


class HDGT(nn.Module):
    """Heterogeneous Driving Graph Transformer for one scene.

    Attributes:
      hidden: feature width H (paper: 128).
      num_layers: HDGT layers (paper: 3 on INTERACTION, 6 on Waymo).
      num_heads: attention heads; ``hidden`` must be a multiple.
      num_modes: K predicted modes.
      num_future: F predicted steps.
      frame: "relative" (every node in its own frame, the paper's method) or "fixed".
      use_map: use lane and sign nodes.
      heterogeneous: type-specific parameters (False: one shared set).
      merge_lane_edges: one relation for the four lane-lane edge types.
      typed_map_nodes: lanes and signs are distinct node types (False: one map node type).
      edge_features: initial edge features: "viewshift" (the paper's method) or "relative"
        (the source's input in the destination's frame, encoded per slot).
      aggregator: "attention" or "gcn".
      edge_source: what a layer's edge update reads of its source node: "previous" (the
        layer's input, the paper's equations) or "updated" (after the layer's node update:
        one hop per layer; measured better on the synthetic val split, see the README);
        see ``hdgt_layer``.
      mlp_ratio: width of the node FFNs and edge MLPs in units of ``hidden`` (the paper and
        the authors' release: 4).
      allow_unreachable: build a model in which some relation cannot reach the heads (too
        few layers, e.g. for a depth ablation) with a warning; by default that is an error.
        Parameters that cannot get a gradient are never built either way.
      matmul_dtype: "float32", or "bfloat16" for the matmuls that read features (edges,
        node updates, ViewShift, the PointNets' second layer): bfloat16 operands, float32
        accumulation, results and parameters (``layers.bf16_matmul``). Encoder inputs,
        DeltaPoses, LayerNorms, softmaxes and the heads stay float32. Several times faster
        on CPUs with bfloat16 matrix units and on GPUs, slower on other CPUs; accuracy in the
        README. A config's ``"auto"`` is resolved before the model is built
        (``run_config.resolve_matmul_dtype``).
      scan_layers: run consecutive layers with equal plans as one ``nn.scan`` (parameters
        ``layers_{i}_to_{j}``, stacked); False unrolls them (``layer_{i}``): the same function,
        compiled once per layer.
      max_targets: at most this many prediction targets per scene (the graph builder's
        ``GraphConfig.max_targets`` guarantees it); 0: no bound. With a bound below the
        agent slots, what only the targets' outputs read is computed at their rows only
        (``target_plans``: the last layer's agent update and the heads, and the edges into
        agents of the layer before), and the outputs of non-target rows are zero. The
        target rows' outputs and every gradient are the same as without the bound. A scene
        with more targets gets NaN outputs for the targets beyond the bound (never a silent
        zero).
    """

    hidden: int = 128
    num_layers: int = 3
    num_heads: int = 8
    num_modes: int = 6
    num_future: int = 30
    frame: str = "relative"
    use_map: bool = True
    heterogeneous: bool = True
    merge_lane_edges: bool = False
    typed_map_nodes: bool = True
    edge_features: str = "viewshift"
    aggregator: str = "attention"
    edge_source: str = "updated"
    mlp_ratio: int = 1
    allow_unreachable: bool = False
    matmul_dtype: str = "float32"
    scan_layers: bool = True
    max_targets: int = 0

    def __post_init__(self):
        if self.frame not in FRAMES:
            raise ValueError(f"HDGT.frame must be one of {FRAMES}, got {self.frame!r}")
        if self.aggregator not in AGGREGATORS:
            raise ValueError(
                f"HDGT.aggregator must be one of {AGGREGATORS}, got {self.aggregator!r}"
            )
        if self.edge_features not in EDGE_FEATURES:
            raise ValueError(
                f"HDGT.edge_features must be one of {EDGE_FEATURES}, got {self.edge_features!r}"
            )
        if self.edge_source not in EDGE_SOURCES:
            raise ValueError(
                f"HDGT.edge_source must be one of {EDGE_SOURCES}, got {self.edge_source!r}"
            )
        if self.matmul_dtype not in MATMUL_DTYPES:
            raise ValueError(
                f"HDGT.matmul_dtype must be one of {MATMUL_DTYPES}, got {self.matmul_dtype!r}"
            )
        for name in ("hidden", "num_layers", "num_heads", "num_modes", "num_future", "mlp_ratio"):
            if getattr(self, name) < 1:
                raise ValueError(f"HDGT.{name} must be >= 1, got {getattr(self, name)}")
        if self.max_targets < 0:
            raise ValueError(f"HDGT.max_targets must be >= 0 (0: no bound), got {self.max_targets}")
        if self.hidden % self.num_heads or self.hidden < 4:
            raise ValueError(
                f"HDGT.hidden ({self.hidden}) must be >= 4 and a multiple of "
                f"HDGT.num_heads ({self.num_heads})"
            )
        self._check_reach()
        super().__post_init__()

    @property
    def relations(self) -> tuple[Relation, ...]:
        return build_relations(
            self.use_map, self.heterogeneous, self.merge_lane_edges, self.typed_map_nodes
        )

    @property
    def plans(self) -> tuple[LayerPlan, ...]:
        """Per layer, the updates that can reach the heads (``hdgt_layer.plan_layers``), at
        every row (``target_plans``: at the target rows where that suffices)."""
        return plan_layers(self.relations, self.num_layers, self.edge_source)

    @property
    def target_plans(self) -> tuple[LayerPlan, ...]:
        """``plans`` with the updates that only the targets' outputs read at their rows only
        (``max_targets``): the same updates and parameters."""
        return plan_layers(self.relations, self.num_layers, self.edge_source, targets=True)

    @property
    def runs(self) -> list[tuple[int, int]]:
        """[start, stop) layer ranges, one module each (``layers_{i}_to_{j}`` when scanned,
        else ``layer_{i}``). Taken from ``target_plans`` whether or not ``max_targets`` bounds
        the targets, so that the bound never changes the parameter names."""
        if not self.scan_layers:
            return [(i, i + 1) for i in range(self.num_layers)]
        return layer_runs(self.target_plans)

    def _check_reach(self) -> None:
        unreachable = unreachable_relations(self.relations, self.plans)
        if not unreachable:
            return
        message = (
            f"HDGT with num_layers={self.num_layers} and edge_source={self.edge_source!r}: the "
            f"relations {unreachable} cannot reach the prediction heads (their parameters are "
            f"not built and their inputs are ignored). Every relation reaches them from "
            f"num_layers={min_layers(self.relations, self.edge_source)}"
        )
        if not self.allow_unreachable:
            raise ValueError(
                f"{message}; use that depth, or set allow_unreachable=True (e.g. for a depth "
                "ablation)."
            )
        warnings.warn(message + ".", UserWarning, stacklevel=1)

    @nn.compact
    def __call__(self, graph: SceneGraph, num_scenes: int = 1) -> tuple[chex.Array, chex.Array]:
        """Predicts every agent slot of one scene, or of a union of scenes.

        Args:
          graph: one ``SceneGraph`` without a batch axis, or the union of ``num_scenes``
            scenes (``batching.union``; ``batching.apply_batch`` runs a ``Batch``).
          num_scenes: how many scenes ``graph`` holds (only the fixed-frame ablation, whose
            frame is per scene, reads it).

        Returns:
          traj: float32 [A, K, F, 2] positions in each agent's own frame, metres.
          logits: float32 [A, K] mode logits.
          Rows of padded agents hold finite values that mean nothing; with ``max_targets``
          the rows of every non-target are zero (see ``max_targets``).
        """
        if graph.agent_mask.ndim != 1:
            raise ValueError(
                f"HDGT expects one scene, got agent_mask of shape {graph.agent_mask.shape}: "
                "run a batch with batching.apply_batch (or jax.vmap the apply)"
            )
        graph = jax.tree.map(jnp.asarray, graph)
        fixed = self.frame == "fixed"
        head_types = NUM_AGENT_TYPES if self.heterogeneous else 1
        num_agents = graph.agent_mask.shape[0]
        targets = None
        if 0 < self.max_targets < num_agents // num_scenes:
            # The target rows, then out-of-range fill: [R] (gathers clip, scatters drop).
            targets = jnp.nonzero(
                graph.agent_is_target, size=num_scenes * self.max_targets, fill_value=num_agents
            )[0]
            rows = jnp.minimum(targets, num_agents - 1)
        relations = self.relations
        plans = self.plans if targets is None else self.target_plans
        by_name = {r.name: r for r in relations}
        first = initial_edges(plans)

        if fixed:
            hist, lane_points, sign_points = _fixed_frame_inputs(graph, num_scenes)
        else:
            hist, lane_points, sign_points = graph.agent_hist, graph.lane_points, graph.sign_points
        # Each modality's encoder inputs (in the node's own frame, or the fixed frame) and
        # the encoder, which ``edge_features="relative"`` also runs per edge slot.
        raw = {"agent": (hist, graph.agent_type)}
        encoders = {"agent": AgentEncoder(self.hidden, NUM_AGENT_TYPES, name="agent_encoder")}
        node_masks = {"agent": graph.agent_mask}
        if self.use_map:
            raw["lane"] = (
                lane_points,
                graph.lane_type,
                graph.lane_light,
                graph.lane_stop,
                graph.lane_boundary,
                graph.lane_speed_limit,
                graph.lane_intersection,
            )
            raw["sign"] = (sign_points, graph.sign_type)
            encoders["lane"] = LaneEncoder(self.hidden, self.matmul_dtype, name="lane_encoder")
            encoders["sign"] = SignEncoder(self.hidden, self.matmul_dtype, name="sign_encoder")
            node_masks["lane"] = graph.lane_mask
            node_masks["sign"] = graph.sign_mask
        nodes = {t: encoders[t](*raw[t]) for t in encoders}
        inputs = {r.name: _relation_inputs(graph, r, node_masks, fixed) for r in relations}
        if self.edge_features == "relative":
            edges = _relative_edges(encoders, raw, [by_name[n] for n in first], inputs)
        else:
            edges = self._view_shift(nodes, [by_name[n] for n in first], inputs)
        # Edge features entering every layer, then leaving the last one (for tests and
        # inspection: ``apply(..., mutable="intermediates")``; a no-op otherwise).
        self.sow("intermediates", "edges", edges)

        layer = functools.partial(
            HDGTLayer,
            self.hidden,
            self.num_heads,
            self.aggregator,
            relations,
            self.heterogeneous,
            edge_source=self.edge_source,
            typed_map_nodes=self.typed_map_nodes,
            mlp_ratio=self.mlp_ratio,
            matmul_dtype=self.matmul_dtype,
        )
        keep = self.is_mutable_collection("intermediates")
        runs = self.runs
        for start, stop in runs:
            if stop - start == 1:
                nodes, edges = layer(plans[start], name=f"layer_{start}")(
                    nodes, edges, inputs, None if targets is None else rows
                )
                self.sow("intermediates", "edges", edges)
                continue
            # Identical consecutive layers: one scanned body over stacked parameters, so
            # compile time does not grow with depth.
            scanned = nn.scan(
                _ScannedLayer,
                variable_axes={"params": 0},
                split_rngs={"params": True},
                in_axes=nn.broadcast,
                length=stop - start,
            )(layer, plans[start], keep, name=f"layers_{start}_to_{stop - 1}")
            (nodes, edges), per_layer = scanned((nodes, edges), inputs)
            for i in range(stop - start if keep else 0):
                self.sow("intermediates", "edges", jax.tree.map(lambda x, i=i: x[i], per_layer))

        agent = LayerNorm(name="out_norm")(nodes["agent"])
        agent_type = graph.agent_type if targets is None else graph.agent_type[rows]
        traj, logits = TypedHeads(
            self.hidden, self.num_modes, self.num_future, head_types, name="heads"
        )(agent, agent_type)
        if targets is not None:
            traj, logits = _scatter_targets(graph.agent_is_target, targets, traj, logits)
        if fixed:
            ref = _origin_refs(graph, num_scenes, graph.agent_ref.shape[0])
            traj = apply_pose(traj, geometry.delta_pose(ref, graph.agent_ref)[:, None, None])
        return traj, logits

    def _view_shift(
        self,
        nodes: dict[str, chex.Array],
        relations: list[Relation],
        inputs: dict[str, RelationInputs],
    ) -> dict[str, chex.Array]:
        """Initial edge features e0 of the given relations: relation name -> [N_dst, K, H]."""
        group = functools.partial(
            node_group, heterogeneous=self.heterogeneous, typed_map_nodes=self.typed_map_nodes
        )
        sources = [s for s in nodes if any(s in r.sources for r in relations)]
        units = {
            g: ViewShift(self.hidden, self.matmul_dtype, name=f"view_shift_{g}")
            for g in dict.fromkeys(group(s) for s in sources)
        }
        projected = {s: units[group(s)].project(nodes[s]) for s in sources}
        edges = {}
        for r in relations:
            (unit_name,) = {group(s) for s in r.sources}
            src_part = gather_sources(projected, r, inputs[r.name].src)
            edges[r.name] = units[unit_name](src_part, inputs[r.name].pose)
        return edges


def _scatter_targets(
    is_target: chex.Array, targets: chex.Array, traj: chex.Array, logits: chex.Array
) -> tuple[chex.Array, chex.Array]:
    """Outputs at the target rows ``targets`` [R] (fill entries out of range) -> every row:
    zero at non-target rows, NaN at targets beyond the bound (not in ``targets``)."""
    n = is_target.shape[0]
    covered = jnp.zeros(n, bool).at[targets].set(True, mode="drop")
    missed = is_target & ~covered

    def scatter(x: chex.Array) -> chex.Array:
        full = jnp.zeros((n,) + x.shape[1:], x.dtype).at[targets].set(x, mode="drop")
        return jnp.where(missed.reshape((n,) + (1,) * (x.ndim - 1)), jnp.nan, full)

    return scatter(traj), scatter(logits)


def _inputs_in_frame(
    node_type: str, raw: tuple[chex.Array, ...], pose: chex.Array
) -> tuple[chex.Array, ...]:
    """A node type's encoder inputs (rows already gathered onto slots) moved by ``pose``
    [M, 4] per row into the destination's frame; ids and flags are kept."""
    if node_type == "agent":
        hist, *rest = raw
        return (transform_hist(hist, pose), *rest)
    points, *rest = raw
    return (apply_pose(points, pose[:, None]), *rest)


def _relative_edges(
    encoders: dict[str, nn.Module],
    raw: dict[str, tuple[chex.Array, ...]],
    relations: list[Relation],
    inputs: dict[str, RelationInputs],
) -> dict[str, chex.Array]:
    """The Relative Edge strategy's initial edge features: relation name -> [N_dst, K, H].

    Per slot, the source's encoder inputs are gathered, re-expressed in the destination's
    frame with the slot's DeltaPose and encoded by the source type's encoder. Padded slots
    (whose source index and DeltaPose may hold anything) encode all-zero inputs with the
    identity pose, so that they stay finite and carry no gradient to any input.
    """
    identity = jnp.asarray(_IDENTITY_POSE, jnp.float32)
    edges = {}
    for r in relations:
        rel = inputs[r.name]
        start, parts = 0, []
        for s, idx in zip(r.sources, rel.src, strict=True):
            n, k = idx.shape
            mask = rel.mask[:, start : start + k].reshape(-1)
            pose = rel.pose[:, start : start + k].reshape(-1, 4)
            start += k
            pose = jnp.where(mask[:, None], pose, identity.astype(pose.dtype))
            flat = idx.reshape(-1)

            def gather(x, flat=flat, mask=mask):
                x = jnp.take(x, flat, axis=0)
                keep = mask.reshape(mask.shape + (1,) * (x.ndim - 1))
                return jnp.where(keep, x, jnp.zeros((), x.dtype))

            moved = _inputs_in_frame(s, tuple(gather(x) for x in raw[s]), pose)
            parts.append(encoders[s](*moved).reshape(n, k, -1))
        edges[r.name] = jnp.concatenate(parts, axis=1)
    return edges
