"""A batch of scenes as one graph: the per-scene model run once on their disjoint union.

``union`` merges the leading batch axis of every node and edge array into the node axis and
offsets every edge's source index by its scene's first node, so scene b owns rows
[b * N, (b + 1) * N) of each node type and no edge joins two scenes. The model then sees one
(larger) graph: every matmul has a single row axis and every gather a flat index, which XLA's
CPU backend runs without the transposes that a ``jax.vmap`` over the scenes puts around the
weight gradients (``benchmarks/NOTES.md``). The outputs are exactly the per-scene outputs:
nothing in the model mixes nodes except along edges (the fixed-frame ablation's per-scene
origin reads ``num_scenes``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import chex
import jax.numpy as jnp

from hdgt_jax.batch import Batch, EdgeSet, SceneGraph
from hdgt_jax.enums import EdgeType

# Batch fields that are not node arrays: they keep their batch axis (the model reads none).
_PER_SCENE = ("edges", "num_truncated", "scene_index", "scene_origin")


def _merge(x: chex.Array) -> chex.Array:
    return x.reshape((-1,) + x.shape[2:])


def union(batch: Batch) -> SceneGraph:
    """The B scenes of ``batch`` as one graph of B times the nodes and slots (see module)."""
    num_scenes = batch.agent_mask.shape[0]
    node_arrays = {
        name: _merge(getattr(batch, name))
        for name in batch.__dataclass_fields__
        if name not in _PER_SCENE
    }
    edges = {}
    for name, edge_set in batch.edges.items():
        src_type = EdgeType(name).src
        per_scene = getattr(batch, f"{src_type}_mask").shape[1]
        offset = (jnp.arange(num_scenes, dtype=edge_set.src.dtype) * per_scene)[:, None, None]
        edges[name] = EdgeSet(
            src=_merge(edge_set.src + offset),
            mask=_merge(edge_set.mask),
            pose=_merge(edge_set.pose),
        )
    return batch.replace(**node_arrays, edges=edges)


def split(x: chex.Array, num_scenes: int) -> chex.Array:
    """Per-node outputs of the union [B * N, ...] -> [B, N, ...]."""
    return x.reshape((num_scenes, -1) + x.shape[1:])


def apply_batch(apply_fn: Callable[..., Any], params: Any, batch: Batch) -> tuple[Any, Any]:
    """``apply_fn({"params": params}, graph, num_scenes=B)`` on the union of the batch:
    traj [B, A, K, F, 2], logits [B, A, K], as a ``jax.vmap`` of the per-scene apply."""
    num_scenes = batch.agent_mask.shape[0]
    traj, logits = apply_fn({"params": params}, union(batch), num_scenes=num_scenes)
    return split(traj, num_scenes), split(logits, num_scenes)
