"""The padded graph of one scene and the batch the model reads (pytrees).

``SceneGraph`` is one scene after graph building and padding (``hdgt_jax.data.graph``): fixed
sizes from the graph config, every node in its own reference frame. ``Batch`` is a stack of
``SceneGraph``s with a leading batch axis; it is the only input of the model. ``Prediction``
is the output of the jitted batch inference function.

Shape letters used in docstrings:
  B batch, A ``max_agents``, L ``max_lanes``, S ``max_signs``, H history steps
  (``current_step + 1``), F future steps, P points per lane, Q points per sign,
  K_e in-edge slots per destination for edge type ``e``."""

from __future__ import annotations

from collections.abc import Mapping

import chex
import flax.struct
import jax.numpy as jnp
import numpy as np

from hdgt_jax.enums import AGENT_FEATURES, EDGE_TYPES, EdgeType

# ----------------------------------------------------------------------------------------
# Padded graph and batch (pytrees)
# ----------------------------------------------------------------------------------------


@flax.struct.dataclass
class EdgeSet:
    """The in-edges of one type, dst-major: slot ``[v, k]`` is the k-th in-edge of node v.

    Slots are sorted nearest-first; padded slots have ``mask == False``, ``src == 0`` (a safe
    in-range index) and ``pose == (0, 0, 1, 0)``.

    Attributes (without / with the batch axis):
      src: int32 [N_dst, K] / [B, N_dst, K]    index of the source node in its node array.
      mask: bool [N_dst, K] / [B, N_dst, K]    True for real edges.
      pose: float32 [N_dst, K, 4] / [B, ...]   DeltaPose(u -> v) = (dx, dy, cos dth, sin dth):
                                               u's reference relative to v's, in v's frame.
    """

    src: chex.Array
    mask: chex.Array
    pose: chex.Array


@flax.struct.dataclass
class SceneGraph:
    """One scene as a fixed-size heterogeneous graph; a ``Batch`` is the same with a leading
    batch axis B on every array. Every node is expressed in its own reference frame.

    Agents:
      agent_hist: float32 [A, H, 10]  per-step features in the agent frame
                                      (``AGENT_FEATURES``): x, y, vx, vy,
                                      cos/sin(heading - th_ref), length, width, valid
                                      (1 if observed, 0 if interpolated, held or
                                      extrapolated), extrapolated (1 after the last
                                      observation: carried on at constant velocity).
      agent_type: int32 [A]           ``AgentType``; 0 for padding.
      agent_mask: bool [A]            real agent.
      agent_is_target: bool [A]       prediction target (implies agent_mask).
      agent_is_ego: bool [A]          the autonomous vehicle, where the dataset names it.
      agent_future: float32 [A, F, 2] future positions in the agent frame (0 where invalid).
      agent_future_mask: bool [A, F]  future label observed.
      agent_future_state: float32 [A, F, 3] future velocity (vx, vy) and heading relative to
                                      the reference heading, agent frame (0 where invalid);
                                      labels of the benchmark metrics only.
      agent_ref: float32 [A, 3]       reference pose (x, y, th) in the scene frame: the
                                      position at the current step (extrapolated at constant
                                      velocity if unobserved there), last observed heading.
      agent_id: int64 [A]             dataset track id (exact: ids beyond int32 occur, e.g.
                                      AV2's); -1 for padding. Host only: on a device it is
                                      int32 and unused (bookkeeping, not a model input).
    Lanes (centerline pieces after splitting):
      lane_points: float32 [L, P, 2]  resampled centerline in the lane frame.
      lane_type: int32 [L]            ``LaneType``.
      lane_light: int32 [L, H]        ``LightState`` per observed step.
      lane_stop: bool [L]             stop-sign controlled.
      lane_boundary: int32 [L, 2]     ``BoundaryType`` of the piece's left and right side (at
                                      its middle); the ``lane_left`` / ``lane_right`` in-edges
                                      of a piece cross its left / right side.
      lane_speed_limit: float32 [L]   m/s; 0 where the map gives none.
      lane_intersection: bool [L]     inside an intersection.
      lane_mask: bool [L]
      lane_ref: float32 [L, 3]        middle point, first->last direction.
    Signs:
      sign_points: float32 [S, Q, 2]  resampled polyline / polygon in the sign frame.
      sign_type: int32 [S]            ``SignType``.
      sign_mask: bool [S]
      sign_ref: float32 [S, 3]        polyline: middle point, first->last direction;
                                      polygon: centroid, longest-edge direction.
    Edges:
      edges: dict edge-type name -> ``EdgeSet`` (see ``EDGE_TYPES``).
    Bookkeeping:
      num_truncated: dict name -> int32 [] how many items were dropped: "agents", "lanes",
                     "signs" (nodes farthest from the targets, beyond the padding), one
                     entry per edge type (in-edges beyond the slot cap, farthest first) and
                     "agents_unobserved" (agents never valid in the history: no node).
      scene_index: int32 []           position of the scene in its split (for scene ids).
      scene_origin: float64 [2]       where the scene frame's origin lies in the dataset's
                                      global frame (m): graph building subtracts it first
                                      (the first target's current position), so that no
                                      float32 array holds map-projection-sized coordinates.
                                      Host only: on a device it is float32 and unused.
    """

    agent_hist: chex.Array
    agent_type: chex.Array
    agent_mask: chex.Array
    agent_is_target: chex.Array
    agent_is_ego: chex.Array
    agent_future: chex.Array
    agent_future_mask: chex.Array
    agent_future_state: chex.Array
    agent_ref: chex.Array
    agent_id: chex.Array
    lane_points: chex.Array
    lane_type: chex.Array
    lane_light: chex.Array
    lane_stop: chex.Array
    lane_boundary: chex.Array
    lane_speed_limit: chex.Array
    lane_intersection: chex.Array
    lane_mask: chex.Array
    lane_ref: chex.Array
    sign_points: chex.Array
    sign_type: chex.Array
    sign_mask: chex.Array
    sign_ref: chex.Array
    edges: Mapping[str, EdgeSet]
    num_truncated: Mapping[str, chex.Array]
    scene_index: chex.Array
    scene_origin: chex.Array

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.agent_mask.shape[:-1])

    def node_mask(self, node_type: str) -> chex.Array:
        return getattr(self, f"{node_type}_mask")

    def validate(self) -> SceneGraph:
        """Chex assertions on every shape and dtype; works with or without a batch axis."""
        b = self.batch_shape
        a = self.agent_mask.shape[-1]
        h = self.agent_hist.shape[-2]
        f = self.agent_future.shape[-2]
        n_lane = self.lane_mask.shape[-1]
        n_sign = self.sign_mask.shape[-1]
        p = self.lane_points.shape[-2]
        q = self.sign_points.shape[-2]
        chex.assert_shape(self.agent_hist, (*b, a, h, len(AGENT_FEATURES)))
        chex.assert_shape(
            [
                self.agent_type,
                self.agent_mask,
                self.agent_is_target,
                self.agent_is_ego,
                self.agent_id,
            ],
            (*b, a),
        )
        chex.assert_shape(self.agent_future, (*b, a, f, 2))
        chex.assert_shape(self.agent_future_mask, (*b, a, f))
        chex.assert_shape(self.agent_future_state, (*b, a, f, 3))
        chex.assert_shape(self.agent_ref, (*b, a, 3))
        chex.assert_shape(self.lane_points, (*b, n_lane, p, 2))
        chex.assert_shape(
            [
                self.lane_type,
                self.lane_stop,
                self.lane_speed_limit,
                self.lane_intersection,
                self.lane_mask,
            ],
            (*b, n_lane),
        )
        chex.assert_shape(self.lane_boundary, (*b, n_lane, 2))
        chex.assert_shape(self.lane_light, (*b, n_lane, h))
        chex.assert_shape(self.lane_ref, (*b, n_lane, 3))
        chex.assert_shape(self.sign_points, (*b, n_sign, q, 2))
        chex.assert_shape([self.sign_type, self.sign_mask], (*b, n_sign))
        chex.assert_shape(self.sign_ref, (*b, n_sign, 3))
        chex.assert_type(
            [
                self.agent_hist,
                self.agent_future,
                self.agent_future_state,
                self.agent_ref,
                self.lane_points,
                self.lane_ref,
                self.lane_speed_limit,
                self.sign_points,
                self.sign_ref,
            ],
            jnp.float32,
        )
        chex.assert_type(
            [
                self.agent_type,
                self.lane_type,
                self.lane_light,
                self.lane_boundary,
                self.sign_type,
                self.scene_index,
            ],
            jnp.int32,
        )
        chex.assert_type(
            [
                self.agent_mask,
                self.agent_is_target,
                self.agent_is_ego,
                self.agent_future_mask,
                self.lane_mask,
                self.lane_stop,
                self.lane_intersection,
                self.sign_mask,
            ],
            jnp.bool_,
        )
        if np.dtype(self.agent_id.dtype) not in (np.int64, np.int32):  # int32: a device copy
            raise AssertionError(f"agent_id is {self.agent_id.dtype}, expected int64")
        chex.assert_shape(self.scene_index, b)
        chex.assert_shape(self.scene_origin, (*b, 2))
        sizes = {"agent": a, "lane": n_lane, "sign": n_sign}
        if set(self.edges) != set(EDGE_TYPES):
            raise AssertionError(f"edge types {sorted(self.edges)} != {sorted(EDGE_TYPES)}")
        for name, es in self.edges.items():
            et = EdgeType(name)
            k = es.src.shape[-1]
            chex.assert_shape([es.src, es.mask], (*b, sizes[et.dst], k))
            chex.assert_shape(es.pose, (*b, sizes[et.dst], k, 4))
            chex.assert_type(es.src, jnp.int32)
            chex.assert_type(es.mask, jnp.bool_)
            chex.assert_type(es.pose, jnp.float32)
        for count in self.num_truncated.values():
            chex.assert_shape(count, b)
            chex.assert_type(count, jnp.int32)
        return self


# A Batch is a SceneGraph whose arrays carry a leading batch axis (see ``collate``).
Batch = SceneGraph


def collate(graphs: list[SceneGraph]) -> Batch:
    """Stacks per-scene graphs (numpy) into a ``Batch`` with a leading batch axis."""
    if not graphs:
        raise ValueError("collate needs at least one graph")
    return _tree_stack(graphs)


def _tree_stack(graphs: list[SceneGraph]) -> Batch:
    import jax

    return jax.tree.map(lambda *xs: np.stack(xs), *graphs)


# ``Prediction.frame``: the scene frame (what the jitted program returns) or the dataset's.
SCENE_FRAME, GLOBAL_FRAME = "scene", "global"


@flax.struct.dataclass
class Prediction:
    """Output of the jitted batch inference function.

    Attributes:
      trajectories: [B, A, K, F, 2]  positions in the frame ``frame`` names, modes sorted by
                                     probability (most likely first).
      probabilities: float32 [B, A, K]  mode probabilities (softmax), sorted descending.
      target_mask: bool [B, A]       which rows are prediction targets.
      frame: "scene" (float32; the dataset's global frame minus the batch's
        ``scene_origin``: what the jitted program returns) or "global" (float64, the
        origin added once by ``in_global_frame``). Static: it is part of the type a
        program returns, not an array.
    """

    trajectories: chex.Array
    probabilities: chex.Array
    target_mask: chex.Array
    frame: str = flax.struct.field(pytree_node=False, default=SCENE_FRAME)

    def in_global_frame(self, scene_origin: np.ndarray) -> Prediction:
        """This host prediction in the dataset's global frame: float64 trajectories plus
        ``scene_origin`` [B, 2] (the batch's). Raises ValueError on a prediction already in
        the global frame, so the origin is never added twice."""
        if self.frame != SCENE_FRAME:
            raise ValueError(
                f"the prediction is in the {self.frame!r} frame already: scene_origin is added once"
            )
        origin = np.asarray(scene_origin, np.float64)[:, None, None, None, :]
        return self.replace(
            trajectories=np.asarray(self.trajectories, np.float64) + origin, frame=GLOBAL_FRAME
        )
