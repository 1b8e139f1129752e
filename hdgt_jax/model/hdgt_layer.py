"""The HDGT layer (paper Sec. 3.4): typed attention over in-edges, node FFN, edge MLP.

Relations. The model attends over *relations*: one relation is one softmax over a
destination's slots with one set of parameters. Normally a relation is one edge type;
``merge_lane_edges`` concatenates the slots of the four lane-lane types into one relation;
with ``heterogeneous=False`` every destination type has one relation made of all its in-edge
types and all relations share one parameter set (a homogeneous graph transformer). With
``typed_map_nodes=False`` lanes and signs are one node type, ``map`` (``node_group``): lane
and sign nodes share their LayerNorm and node-update parameters (and the model their
ViewShift unit), while every edge type keeps its own relation, as in the paper's
"Homogeneous Map Node" ablation ("we merge the node type of all lanes and traffic signs
while keep all the edges unchanged"). A node update reads one aggregate
slot per relation group into its node group, in ``build_relations`` order; a node type
without any relation of a group (a sign has no lane-lane in-edges) reads zeros there, as a
destination without a real slot does.

Per layer, from node features v and edge features e (pre-LayerNorm residual blocks, as in
the paper's Transformer equations; W = ``mlp_ratio`` * H):

  for every relation r into node type n, with query q = W_q LN(v) and, per slot,
    [k | val | z] = W_e LN(e) + b   (one kernel: key, value, edge-MLP input),
  agg_r = sum_k softmax_k(q . k / sqrt(d)) val   (per head; zero without a real slot;
    computed with the key and value blocks applied per destination, ``RelationBlock._attend``),
  v' = v + MLP_n(concat_r agg_r),   v'' = v' + FFN_n(LN(v'))   (FFN: H -> W -> H),
  e' = e + W_2 ReLU(z + W_u LN(u)[src] + W_p DeltaPose)   (H -> W -> H; W_u LN(u) per node).

Which u the edge update reads is ``edge_source``:

* ``"previous"`` -- the paper's equations: u is the source's feature at the layer's input,
  so a node's update reaches its neighbours' edges one layer later and the agents two
  layers later;
* ``"updated"`` -- u is the source's feature *after* this layer's node update, so
  information moves one hop per layer (a departure from the paper, with the same
  parameters per layer).

With ``aggregator="gcn"`` (the paper's "GCN Function" ablation, Sec. 4.3, after LaneGCN)
each in-edge feature goes through a per-relation MLP, the messages are summed over every
in-edge of the destination, and the node is updated by a per-node-type MLP of
[LN(sum), LN(v)] with a residual: v' = v + MLP_n(concat[LN(sum_r sum_k MLP_r(LN(e))), LN(v)]).

Only what can reach the heads is computed and has parameters: ``plan_layers`` walks the
layers backwards from the agent features the heads read (the last layer updates agents
only; with ``"previous"`` the lane / sign updates of the second-to-last layer are unused
too). With ``targets`` (``HDGT.max_targets``) liveness is tracked per row set as well: the
heads read the target agents only, so the last layer updates agents at the target rows
only and the layer before updates the edges into agents there (``LayerPlan.target_nodes``
/ ``target_edges``). The paper's width is ``mlp_ratio=4`` (the authors' release: 3H -> 4H
-> H edge MLPs).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping, Sequence

import chex
import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp

from hdgt_jax.enums import EDGE_TYPES, NODE_TYPES, EdgeType
from hdgt_jax.model.layers import MLP, Dense, LayerNorm, SplitDense
from hdgt_jax.ops.segment import masked_segment_softmax, masked_segment_sum

AGGREGATORS = ("attention", "gcn")
EDGE_SOURCES = ("previous", "updated")
LANE_LANE_TYPES = ("lane_next", "lane_prev", "lane_left", "lane_right")
SHARED = "shared"
MAP = "map"  # the one map node type of ``typed_map_nodes=False``


@dataclasses.dataclass(frozen=True)
class Relation:
    """One softmax over a destination's slots.

    Attributes:
      name: relation name (an edge-type name, ``lane2lane`` or ``{dst}_in``).
      dst: destination node type.
      parts: edge-type names whose slots are concatenated, in this order.
      group: name of the parameter set (``SHARED`` when parameters are shared).
    """

    name: str
    dst: str
    parts: tuple[str, ...]
    group: str

    @property
    def sources(self) -> tuple[str, ...]:
        """Source node type of every part."""
        return tuple(EdgeType(p).src for p in self.parts)


def node_group(node_type: str, heterogeneous: bool, typed_map_nodes: bool = True) -> str:
    """The parameter set (LayerNorms, node update, ViewShift) of a node type."""
    if not heterogeneous:
        return SHARED
    if not typed_map_nodes and node_type in ("lane", "sign"):
        return MAP
    return node_type


def build_relations(
    use_map: bool, heterogeneous: bool, merge_lane_edges: bool, typed_map_nodes: bool = True
) -> tuple[Relation, ...]:
    """The relations of the model for the given ablation switches.

    Without the map only ``agent2agent`` remains (lane and sign nodes are dropped).
    ``typed_map_nodes`` does not change the relations (the paper keeps every edge type when
    it merges the map node types); it is accepted so that every switch reaches this one
    function the same way.
    """
    del typed_map_nodes
    edge_types = EDGE_TYPES if use_map else ("agent2agent",)
    if not heterogeneous:
        dsts = tuple(dict.fromkeys(EdgeType(e).dst for e in edge_types))
        return tuple(
            Relation(f"{d}_in", d, tuple(e for e in edge_types if EdgeType(e).dst == d), SHARED)
            for d in dsts
        )
    relations = []
    for e in edge_types:
        if merge_lane_edges and e in LANE_LANE_TYPES:
            if e == LANE_LANE_TYPES[0]:
                relations.append(Relation("lane2lane", "lane", LANE_LANE_TYPES, "lane2lane"))
            continue
        relations.append(Relation(e, EdgeType(e).dst, (e,), e))
    return tuple(relations)


def aggregate_slots(relations: Sequence[Relation], group_of_node) -> dict[str, tuple[str, ...]]:
    """Per node group, the relation groups whose aggregates its node update reads, in order.

    ``group_of_node``: node type -> node group. Every relation into a node group has a slot;
    a node type of the group without a relation of that relation group reads zeros there.
    """
    slots: dict[str, dict[str, None]] = {}
    seen: set[tuple[str, str]] = set()
    for r in relations:
        if (r.dst, r.group) in seen:
            raise ValueError(f"two relations into {r.dst} share the parameter group {r.group}")
        seen.add((r.dst, r.group))
        slots.setdefault(group_of_node(r.dst), {})[r.group] = None
    return {g: tuple(s) for g, s in slots.items()}


@dataclasses.dataclass(frozen=True)
class LayerPlan:
    """What one layer computes (everything else cannot reach the heads).

    Attributes:
      nodes: node types whose features the layer updates.
      aggregate: relations (names) aggregated into those nodes.
      update_edges: relations whose edge features the layer updates (a later layer reads
        them); always a subset of ``aggregate``.
      target_nodes: of ``nodes``, those updated at the target rows only (``HDGT.max_targets``:
        the heads read only the targets): their relations aggregate at those rows, and the
        layer outputs their features at those rows only.
      target_edges: of ``update_edges``, those updated at the rows of target destinations
        only (output at those rows only).
    """

    nodes: tuple[str, ...]
    aggregate: tuple[str, ...]
    update_edges: tuple[str, ...]
    target_nodes: tuple[str, ...] = ()
    target_edges: tuple[str, ...] = ()


def _sources(relations: Sequence[Relation]) -> set[str]:
    return {s for r in relations for s in r.sources}


def plan_layers(
    relations: Sequence[Relation], num_layers: int, edge_source: str, targets: bool = False
) -> tuple[LayerPlan, ...]:
    """Liveness from the heads backwards: per layer, the updates that can reach them.

    The heads read the agent features after the last layer. A layer that must output node
    type n updates it (reading n's features and the edges of every relation into n); one that
    must output relation r's edges updates them (reading r's edges and its sources' features:
    at the layer's input for ``"previous"``, after the layer's node update for
    ``"updated"``, which makes the layer update the sources too).

    With ``targets`` the heads read the target agents' rows only, and liveness is tracked per
    row set: a node type or relation needed only at the targets' rows is computed there
    (``LayerPlan.target_nodes`` / ``target_edges``); anything read as an edge's source is
    needed at every row. Which updates run (and so the parameters) does not change.
    """
    if edge_source not in EDGE_SOURCES:
        raise ValueError(f"edge_source must be one of {EDGE_SOURCES}, got {edge_source!r}")
    # name -> needed at every row (False: at the target rows only).
    need_nodes: dict[str, bool] = {"agent": not targets}
    need_edges: dict[str, bool] = {}
    by_name = {r.name: r for r in relations}
    plans = []
    for _ in range(num_layers):
        nodes = dict(need_nodes)
        if edge_source == "updated":
            nodes.update(dict.fromkeys(_sources([by_name[e] for e in need_edges]), True))
        aggregate = [r for r in relations if r.dst in nodes]
        update = [r for r in relations if r.name in need_edges]
        plans.append(
            LayerPlan(
                nodes=tuple(t for t in NODE_TYPES if t in nodes),
                aggregate=tuple(r.name for r in aggregate),
                update_edges=tuple(r.name for r in update),
                target_nodes=tuple(t for t in NODE_TYPES if t in nodes and not nodes[t]),
                target_edges=tuple(r.name for r in update if not need_edges[r.name]),
            )
        )
        need_nodes = dict(nodes)
        if edge_source == "previous":
            need_nodes.update(dict.fromkeys(_sources(update), True))
        edges = {r.name: nodes[r.dst] for r in aggregate}
        for r in update:
            edges[r.name] = edges.get(r.name, False) or need_edges[r.name]
        need_edges = edges
    plans.reverse()
    for plan in plans:
        assert set(plan.update_edges) <= set(plan.aggregate), plan
        for name in plan.update_edges:  # edges into target-row nodes are at those rows
            assert by_name[name].dst not in plan.target_nodes or name in plan.target_edges
    return tuple(plans)


def initial_edges(plans: Sequence[LayerPlan]) -> tuple[str, ...]:
    """Relations whose initial (ViewShift) edge features the first layer reads."""
    return tuple(dict.fromkeys(plans[0].aggregate + plans[0].update_edges))


def unreachable_relations(relations: Sequence[Relation], plans: Sequence[LayerPlan]) -> list[str]:
    """Relations that no layer aggregates: they cannot influence any output."""
    used = {name for plan in plans for name in plan.aggregate}
    return [r.name for r in relations if r.name not in used]


def min_layers(relations: Sequence[Relation], edge_source: str, limit: int = 16) -> int:
    """The smallest depth at which every relation reaches the heads."""
    for depth in range(1, limit + 1):
        if not unreachable_relations(relations, plan_layers(relations, depth, edge_source)):
            return depth
    raise ValueError(f"some relations reach no output even with {limit} layers")


@flax.struct.dataclass
class RelationInputs:
    """The fixed (layer-independent) inputs of one relation, slots of all parts concatenated.

    Attributes:
      mask: bool [N_dst, K] real slots.
      pose: float [N_dst, K, 4] DeltaPose per slot.
      src: per part, int [N_dst, K_part] source indices into that part's node array.
    """

    mask: chex.Array
    pose: chex.Array
    src: tuple[chex.Array, ...]


def gather_sources(
    per_node: Mapping[str, chex.Array], relation: Relation, src: Sequence[chex.Array]
) -> chex.Array:
    """Gathers per-node rows onto the relation's slots: -> [N_dst, K, D]."""
    return jnp.concatenate(
        [jnp.take(per_node[s], idx, axis=0) for s, idx in zip(relation.sources, src, strict=True)],
        axis=1,
    )


class RelationBlock(nn.Module):
    """Aggregation and edge update of one relation (one parameter set).

    Attributes:
      hidden: H.
      num_heads: attention heads (H must be a multiple).
      aggregator: "attention" or "gcn".
      update_edges: the block also updates edge features (``update_edge``).
      mlp_ratio: width of the edge MLP (and of the GCN message MLP) in units of H.
      matmul_dtype: of the matmuls that read features ("bfloat16": ``layers.bf16_matmul``).

    The parameters do not depend on the slot count (padding changes no output). A relation
    capped at one slot per destination has a softmax over at most one real slot, which is
    1 whatever the scores: its query and key get no gradient; give it two slots or more.
    """

    hidden: int
    num_heads: int
    aggregator: str
    update_edges: bool
    mlp_ratio: int = 1
    matmul_dtype: str = "float32"

    def setup(self):
        h, w = self.hidden, self.mlp_ratio * self.hidden
        attention = self.aggregator == "attention"
        dense = functools.partial(Dense, matmul_dtype=self.matmul_dtype)
        self.edge_norm = LayerNorm()
        # Everything that reads the edge feature in one kernel: key and value (attention) or
        # the message MLP's first layer (gcn), then the edge MLP's first layer; each block is
        # its own matmul (``SplitDense``: no slices of a wide output).
        widths = (h, h) if attention else (w,)
        self.edge_in = SplitDense(
            widths + ((w,) if self.update_edges else ()), matmul_dtype=self.matmul_dtype
        )
        if attention:
            self.query = dense(h, use_bias=False)
        else:
            self.message_out = dense(h)
        if self.update_edges:
            self.node_in = dense(w, use_bias=False)
            # DeltaPose holds metres: float32 (and only 4 inputs).
            self.pose_in = Dense(w, use_bias=False)
            self.edge_out = dense(h)

    def project_source(self, u_norm: chex.Array) -> chex.Array:
        """Source-node part of the edge MLP's first layer, per node: [N_src, H] -> [N_src, W]."""
        return self.node_in(u_norm)

    def __call__(
        self,
        v_norm: chex.Array,
        edge: chex.Array,
        inputs: RelationInputs,
        z_rows: chex.Array | None = None,
    ) -> tuple[chex.Array, chex.Array | None]:
        """Aggregates the relation's slots for every destination.

        Args:
          v_norm: [N_dst, H] LayerNorm-ed destination features.
          edge: [N_dst, K, H] edge features at the layer's input.
          inputs: mask and DeltaPose of the slots.
          z_rows: int [R]: compute the edge-MLP input at these destination rows only.

        Returns:
          agg [N_dst, H] (zeros for a destination without a real slot) and the edge-MLP
          input z [N_dst (or R), K, W] for ``update_edge`` (None when ``update_edges`` is
          False).
        """
        edge_norm = self.edge_norm(edge)
        last = len(self.edge_in.widths) - 1
        rest = None
        if self.update_edges:
            z_in = edge_norm if z_rows is None else jnp.take(edge_norm, z_rows, axis=0)
            (rest,) = self.edge_in(z_in, only=(last,))
        if self.aggregator == "attention":
            key, value = self.edge_in(edge_norm, only=(0, 1), weights_only=True)
            agg = self._attend(self.query(v_norm), edge_norm, inputs.mask, key, value)
        else:
            (message_in,) = self.edge_in(edge_norm, only=(0,))
            message = self.message_out(nn.relu(message_in))
            agg = masked_segment_sum(message, inputs.mask)
        return agg, rest

    def _attend(
        self,
        q: chex.Array,
        x: chex.Array,
        mask: chex.Array,
        key: tuple[chex.Array, chex.Array],
        value: tuple[chex.Array, chex.Array],
    ) -> chex.Array:
        """Multi-head attention of queries q [N, H] over the slots' normalised edge features
        x [N, K, C], with key and value projections (kernel [C, H], bias [H]) applied per
        destination instead of per slot; -> agg [N, H].

        Both projections are linear, so q . (W_k x + b_k) = (W_k^T q) . x + q . b_k and
        sum_k w_k (W_v x_k + b_v) = W_v (sum_k w_k x_k) + b_v sum_k w_k; q . b_k is the same
        for every slot of a destination and head, so the softmax drops it (the key bias
        gets no gradient, as in the per-slot form, where it sums to zero). The key and value
        of every slot ([N, K, H] each, with their products and gradients) are never formed,
        and the projections cost N instead of N*K rows (``benchmarks/NOTES.md``, attempt
        23). The products with x are batched over destinations, contracting C or K; the
        per-head projections are one 2-D matmul per head (as einsums batched over heads,
        XLA transposes their operands).
        """
        n = x.shape[0]
        heads = self.num_heads
        d = self.hidden // heads
        hi = jax.lax.Precision.HIGHEST
        (wk, _), (wv, bv) = key, value
        cols = [slice(j * d, (j + 1) * d) for j in range(heads)]
        q_in = jnp.stack([jnp.dot(q[:, j], wk[:, j].T, precision=hi) for j in cols], axis=1)
        # Padded slots may hold anything: drop them before they meet a weight of 0.
        x = jnp.where(mask[:, :, None], x, 0.0)
        scores = jnp.einsum("nkc,njc->nkj", x, q_in, precision=hi)
        weights = masked_segment_softmax(scores / math.sqrt(d), mask)  # [N, K, heads]
        pooled = jnp.einsum("nkj,nkc->njc", weights, x, precision=hi)  # [N, heads, C]
        agg = jnp.concatenate(
            [jnp.dot(pooled[:, i], wv[:, j], precision=hi) for i, j in enumerate(cols)], axis=-1
        )
        return agg + (jnp.sum(weights, axis=1)[..., None] * bv.reshape(heads, d)).reshape(n, -1)

    def update_edge(
        self, edge: chex.Array, z: chex.Array, src_part: chex.Array, pose: chex.Array
    ) -> chex.Array:
        """e' = e + W_2 ReLU(z + src_part + W_p DeltaPose).

        Args:
          edge: [N_dst, K, H] edge features at the layer's input.
          z: [N_dst, K, W] from ``__call__``.
          src_part: [N_dst, K, W] gathered ``project_source`` rows of the source nodes.
          pose: [N_dst, K, 4] DeltaPose.
        """
        return edge + self.edge_out(nn.relu(z + src_part + self.pose_in(pose)))


class NodeUpdate(nn.Module):
    """v' = v + MLP(concat of per-relation aggregates); v'' = v' + FFN(LN(v'))."""

    hidden: int
    mlp_ratio: int = 1
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, v: chex.Array, v_norm: chex.Array, aggs: Sequence[chex.Array]) -> chex.Array:
        """v, v_norm: [N, H]; aggs: per relation [N, H] -> [N, H]."""
        del v_norm  # the attention's query already read it
        combine = MLP((self.hidden, self.hidden), self.matmul_dtype, name="combine")
        v = v + combine(jnp.concatenate(aggs, axis=-1))
        ffn = MLP((self.mlp_ratio * self.hidden, self.hidden), self.matmul_dtype, name="ffn")
        return v + ffn(LayerNorm(name="ffn_norm")(v))


class GCNNodeUpdate(nn.Module):
    """The GCN ablation's node update: v' = v + MLP(concat[LN(sum of aggregates), LN(v)])."""

    hidden: int
    mlp_ratio: int = 1
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, v: chex.Array, v_norm: chex.Array, aggs: Sequence[chex.Array]) -> chex.Array:
        """v, v_norm: [N, H]; aggs: per relation [N, H] (summed messages) -> [N, H]."""
        total = LayerNorm(name="agg_norm")(sum(aggs))
        mlp = MLP((self.mlp_ratio * self.hidden, self.hidden), self.matmul_dtype, name="update")
        return v + mlp(jnp.concatenate([total, v_norm], axis=-1))


class HDGTLayer(nn.Module):
    """One HDGT layer: the node and edge updates of its ``LayerPlan``.

    Attributes:
      hidden, num_heads, aggregator, mlp_ratio: see ``RelationBlock``.
      relations: the model's relations (``build_relations``).
      heterogeneous: per-node-type LayerNorm/NodeUpdate parameters (else shared).
      typed_map_nodes: lanes and signs have their own LayerNorm/NodeUpdate parameters (else
        one set, ``map``; see ``node_group``).
      plan: what this layer updates (``plan_layers``).
      edge_source: "previous" (the paper) or "updated"; see the module docstring.
      matmul_dtype: see ``RelationBlock``.
    """

    hidden: int
    num_heads: int
    aggregator: str
    relations: tuple[Relation, ...]
    heterogeneous: bool
    plan: LayerPlan
    edge_source: str = "updated"
    mlp_ratio: int = 1
    matmul_dtype: str = "float32"
    typed_map_nodes: bool = True

    @nn.compact
    def __call__(
        self,
        nodes: Mapping[str, chex.Array],
        edges: Mapping[str, chex.Array],
        inputs: Mapping[str, RelationInputs],
        rows: chex.Array | None = None,
    ) -> tuple[dict[str, chex.Array], dict[str, chex.Array]]:
        """Updates the planned nodes and edges.

        Args:
          nodes: node type -> [N, H], the layer's input (at least what the plan reads).
          edges: relation name -> [N_dst, K, H] (at least what the plan reads).
          inputs: relation name -> its masks, DeltaPoses and source indices.
          rows: int [R], R < N_agent: the target agents' rows, where the plan's
            ``target_nodes`` and ``target_edges`` are computed (required when it has any).
            Their arrays may come in at every row or already at these rows only ([R, ...]).

        Returns:
          The updated nodes (``plan.nodes``) and edges (``plan.update_edges``); those of
          ``plan.target_nodes`` / ``plan.target_edges`` at ``rows`` only.
        """
        plan = self.plan
        if (plan.target_nodes or plan.target_edges) and rows is None:
            raise ValueError(f"HDGTLayer: the plan {plan} computes target rows; pass rows")
        group = functools.partial(
            node_group, heterogeneous=self.heterogeneous, typed_map_nodes=self.typed_map_nodes
        )
        by_name = {r.name: r for r in self.relations}
        aggregated = [by_name[n] for n in plan.aggregate]
        updated = [by_name[n] for n in plan.update_edges]
        read = set(plan.nodes)
        if self.edge_source == "previous":
            read |= _sources(updated)
        read_types = [t for t in NODE_TYPES if t in read]
        norms = {g: LayerNorm(name=f"norm_{g}") for g in dict.fromkeys(map(group, read_types))}
        normed = {t: norms[group(t)](nodes[t]) for t in read_types}

        def at_rows(x: chex.Array) -> chex.Array:
            """``x`` at the target rows (it may hold every row or those already)."""
            return x if x.shape[0] == rows.shape[0] else jnp.take(x, rows, axis=0)

        def rows_of(r: Relation) -> RelationInputs:
            """The relation's inputs at the rows of target destinations."""
            return jax.tree.map(at_rows, inputs[r.name])

        # Each array needed at the target rows is gathered once.
        at_targets = [
            r for r in aggregated if r.dst in plan.target_nodes or r.name in plan.target_edges
        ]
        row_inputs = {r.name: rows_of(r) for r in at_targets}
        row_edges = {r.name: at_rows(edges[r.name]) for r in at_targets}
        row_normed = {t: at_rows(normed[t]) for t in plan.target_nodes}
        updating_groups = {r.group for r in updated}
        blocks = {
            g: RelationBlock(
                self.hidden,
                self.num_heads,
                self.aggregator,
                g in updating_groups,
                self.mlp_ratio,
                self.matmul_dtype,
                name=f"rel_{g}",
            )
            for g in dict.fromkeys(r.group for r in aggregated)
        }
        aggs: dict[str, dict[str, chex.Array]] = {}
        edge_mlp_in: dict[str, chex.Array] = {}
        for r in aggregated:
            block = blocks[r.group]
            if r.dst in plan.target_nodes:
                agg, z = block(row_normed[r.dst], row_edges[r.name], row_inputs[r.name])
            else:
                z_rows = rows if r.name in plan.target_edges else None
                agg, z = block(normed[r.dst], edges[r.name], inputs[r.name], z_rows)
            aggs.setdefault(r.dst, {})[r.group] = agg
            if r.name in plan.update_edges:
                edge_mlp_in[r.name] = z
        slots = aggregate_slots(self.relations, group)

        def node_aggs(t: str, v: chex.Array) -> list[chex.Array]:
            zeros = jnp.zeros_like(v)
            return [aggs[t].get(g, zeros) for g in slots[group(t)]]

        update_cls = NodeUpdate if self.aggregator == "attention" else GCNNodeUpdate
        updates = {
            g: update_cls(self.hidden, self.mlp_ratio, self.matmul_dtype, name=f"node_{g}")
            for g in dict.fromkeys(map(group, plan.nodes))
        }
        new_nodes = {}
        for t in plan.nodes:
            v, v_norm = nodes[t], normed[t]
            if t in plan.target_nodes:
                v, v_norm = at_rows(v), row_normed[t]
            new_nodes[t] = updates[group(t)](v, v_norm, node_aggs(t, v))

        # Edge sources are needed at every row (``plan_layers``).
        if self.edge_source == "previous":
            src_feats = normed
        else:
            src_types = [t for t in NODE_TYPES if t in _sources(updated)]
            src_norms = {
                g: LayerNorm(name=f"norm_updated_{g}") for g in dict.fromkeys(map(group, src_types))
            }
            src_feats = {t: src_norms[group(t)](new_nodes[t]) for t in src_types}
        projected: dict[tuple[str, str], chex.Array] = {}
        new_edges: dict[str, chex.Array] = {}
        for r in updated:
            block = blocks[r.group]
            for s in r.sources:
                if (r.group, s) not in projected:
                    projected[(r.group, s)] = block.project_source(src_feats[s])
            per_node = {s: projected[(r.group, s)] for s in r.sources}
            edge, rel = edges[r.name], inputs[r.name]
            if r.name in plan.target_edges:
                edge, rel = row_edges[r.name], row_inputs[r.name]
            src_part = gather_sources(per_node, r, rel.src)
            new_edges[r.name] = block.update_edge(edge, edge_mlp_in[r.name], src_part, rel.pose)
        return new_nodes, new_edges
