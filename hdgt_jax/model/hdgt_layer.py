"""The HDGT layer (paper Sec. 3.4): typed attention over in-edges, node FFN, edge MLP.

Relations. The model attends over *relations*: one relation is one softmax over a
destination's slots with one set of parameters. Normally a relation is one edge type;
``merge_lane_edges`` concatenates the slots of the four lane-lane types into one relation;
with ``heterogeneous=False`` every destination type has one relation made of all its in-edge
types and all relations share one parameter set (a homogeneous graph transformer).

Per layer, from the previous layer's node features v and edge features e (pre-LayerNorm
residual blocks, as in the paper's Transformer equations):

  for every relation r into node type n, with query q = W_q LN(v) and, per slot,
    [k | val | z] = W_e LN(e) + b   (one fused matmul: key, value, edge-MLP input),
  agg_r = sum_k softmax_k(q . k / sqrt(d)) val   (per head; zero without a real slot),
  v' = v + MLP_n(concat_r agg_r),   v'' = v' + FFN_n(LN(v')),
  e' = e + W_2 ReLU(z + W_u LN(u)[src] + W_p DeltaPose)   (W_u LN(u) computed per node).

With ``aggregator="gcn"`` the attention becomes a masked mean of ``val`` (no query, no key).
MLP and FFN widths are H (H -> H -> H); the per-slot cost is about 4 H^2 multiply-adds.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

import chex
import flax.linen as nn
import flax.struct
import jax.numpy as jnp

from hdgt_jax.model.layers import MLP
from hdgt_jax.ops.segment import (
    masked_segment_mean,
    masked_segment_softmax,
    masked_segment_weighted_sum,
)
from hdgt_jax.types import EDGE_TYPES, EdgeType

AGGREGATORS = ("attention", "gcn")
LANE_LANE_TYPES = ("lane_next", "lane_prev", "lane_left", "lane_right")
SHARED = "shared"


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


def build_relations(
    use_map: bool, heterogeneous: bool, merge_lane_edges: bool
) -> tuple[Relation, ...]:
    """The relations of the model for the given ablation switches.

    Without the map only ``agent2agent`` remains (lane and sign nodes are dropped).
    """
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
      update_edges: also produce the updated edge features (not needed in the last layer).
    """

    hidden: int
    num_heads: int
    aggregator: str
    update_edges: bool

    def setup(self):
        h = self.hidden
        attention = self.aggregator == "attention"
        self.edge_norm = nn.LayerNorm()
        # Everything that reads the edge feature in one matmul: key, value, edge-MLP input.
        self.edge_in = nn.Dense((2 if attention else 1) * h + (h if self.update_edges else 0))
        if attention:
            self.query = nn.Dense(h, use_bias=False)
        if self.update_edges:
            self.node_in = nn.Dense(h, use_bias=False)
            self.pose_in = nn.Dense(h, use_bias=False)
            self.edge_out = nn.Dense(h)

    def project_source(self, u_norm: chex.Array) -> chex.Array:
        """Source-node part of the edge MLP's first layer, per node: [N_src, H] -> [N_src, H]."""
        return self.node_in(u_norm)

    def __call__(
        self,
        v_norm: chex.Array,
        edge: chex.Array,
        inputs: RelationInputs,
        src_part: chex.Array | None,
    ) -> tuple[chex.Array, chex.Array | None]:
        """Aggregates the relation's slots for every destination and updates the slots.

        Args:
          v_norm: [N_dst, H] LayerNorm-ed destination features.
          edge: [N_dst, K, H] edge features of the previous layer.
          inputs: mask and DeltaPose of the slots.
          src_part: [N_dst, K, H] gathered ``project_source`` rows (None without edge update).

        Returns:
          agg [N_dst, H] (zeros for a destination without a real slot) and the updated edge
          features [N_dst, K, H] (None when ``update_edges`` is False).
        """
        h = self.hidden
        n, k = inputs.mask.shape
        fused = self.edge_in(self.edge_norm(edge))
        if self.aggregator == "attention":
            d = h // self.num_heads
            q = self.query(v_norm).reshape(n, self.num_heads, d)
            key = fused[..., :h].reshape(n, k, self.num_heads, d)
            val = fused[..., h : 2 * h].reshape(n, k, self.num_heads, d)
            scores = jnp.einsum("nhd,nkhd->nkh", q, key) / math.sqrt(d)
            weights = masked_segment_softmax(scores, inputs.mask)
            agg = masked_segment_weighted_sum(weights, val, inputs.mask).reshape(n, h)
            rest = fused[..., 2 * h :]
        else:
            agg = masked_segment_mean(fused[..., :h], inputs.mask)
            rest = fused[..., h:]
        if not self.update_edges:
            return agg, None
        hid = nn.relu(rest + src_part + self.pose_in(inputs.pose))
        return agg, edge + self.edge_out(hid)


class NodeUpdate(nn.Module):
    """v' = v + MLP(concat of per-relation aggregates); v'' = v' + FFN(LN(v'))."""

    hidden: int

    @nn.compact
    def __call__(self, v: chex.Array, aggs: Sequence[chex.Array]) -> chex.Array:
        """v: [N, H]; aggs: per relation [N, H] -> [N, H]."""
        v = v + MLP((self.hidden, self.hidden), name="combine")(jnp.concatenate(aggs, axis=-1))
        return v + MLP((self.hidden, self.hidden), name="ffn")(nn.LayerNorm(name="ffn_norm")(v))


class HDGTLayer(nn.Module):
    """One HDGT layer: all nodes and edges updated at once from the previous layer's values.

    Attributes:
      hidden, num_heads, aggregator: see ``RelationBlock``.
      relations: the model's relations (``build_relations``).
      heterogeneous: per-node-type LayerNorm/NodeUpdate parameters (else shared).
      last: the last layer updates only agent nodes (the heads read nothing else), so it
        has no edge update and no lane/sign update.
    """

    hidden: int
    num_heads: int
    aggregator: str
    relations: tuple[Relation, ...]
    heterogeneous: bool
    last: bool

    @nn.compact
    def __call__(
        self,
        nodes: Mapping[str, chex.Array],
        edges: Mapping[str, chex.Array],
        inputs: Mapping[str, RelationInputs],
    ) -> tuple[dict[str, chex.Array], dict[str, chex.Array]]:
        """Updates every node and edge from the previous layer's values.

        Args:
          nodes: node type -> [N, H].
          edges: relation name -> [N_dst, K, H].
          inputs: relation name -> its masks, DeltaPoses and source indices.

        Returns:
          The updated nodes (only "agent" in the last layer) and edges (none in the last
          layer).
        """
        node_group = (lambda t: t) if self.heterogeneous else (lambda t: SHARED)
        relations = [r for r in self.relations if not self.last or r.dst == "agent"]
        # Without an edge update only destinations read the normalised features.
        used = {r.dst for r in relations} | (set() if self.last else set(nodes))
        used_types = [t for t in nodes if t in used]
        norms = {
            g: nn.LayerNorm(name=f"norm_{g}")
            for g in dict.fromkeys(node_group(t) for t in used_types)
        }
        normed = {t: norms[node_group(t)](nodes[t]) for t in used_types}

        blocks = {
            g: RelationBlock(
                self.hidden, self.num_heads, self.aggregator, not self.last, name=f"rel_{g}"
            )
            for g in dict.fromkeys(r.group for r in relations)
        }
        projected: dict[tuple[str, str], chex.Array] = {}
        aggs: dict[str, list[chex.Array]] = {}
        new_edges: dict[str, chex.Array] = {}
        for r in relations:
            block = blocks[r.group]
            src_part = None
            if not self.last:
                for s in r.sources:
                    if (r.group, s) not in projected:
                        projected[(r.group, s)] = block.project_source(normed[s])
                per_node = {s: projected[(r.group, s)] for s in r.sources}
                src_part = gather_sources(per_node, r, inputs[r.name].src)
            agg, edge = block(normed[r.dst], edges[r.name], inputs[r.name], src_part)
            aggs.setdefault(r.dst, []).append(agg)
            if edge is not None:
                new_edges[r.name] = edge

        updates = {
            g: NodeUpdate(self.hidden, name=f"node_{g}")
            for g in dict.fromkeys(node_group(t) for t in aggs)
        }
        new_nodes = {t: updates[node_group(t)](nodes[t], a) for t, a in aggs.items()}
        return new_nodes, new_edges
