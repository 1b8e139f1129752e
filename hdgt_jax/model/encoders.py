"""Node encoders (paper Sec. 3.3): each node's input, in its own frame, -> one vector.

* agents: a ResNet-like 1-D CNN over the history (3 stages x 2 residual blocks, widths
  H/4, H/2, H as in LaneGCN's ActorNet, stride 2 between stages), max-pooled over time,
  plus an agent-type embedding. The paper uses "a shared 1D-CNN" for all agents (our design
  notes list the temporal encoder among the per-type parts; we follow the paper, which also
  keeps this encoder at a quarter of the cost of four per-type copies);
* lanes and signs: a two-layer simplified PointNet over per-point (x, y, unit tangent)
  features, with learnable sub-type embeddings; lanes add their traffic-light state over
  the history and their stop-sign control;
* ``ViewShift``: the initial edge feature e0(u -> v) = MLP_type(u)(concat[u0, DeltaPose]),
  one MLP per source *node* type (agent, lane, sign), as in the paper's Eq. (1) (one for
  lanes and signs with ``HDGT.typed_map_nodes=False``; none with
  ``HDGT.edge_features="relative"``, where the encoders above encode every edge slot).

Shape letters: N nodes, T history steps, P points, H ``hidden``.
"""

from __future__ import annotations

import functools

import chex
import flax.linen as nn
import jax.numpy as jnp
import numpy as np

from hdgt_jax.enums import BoundaryType, LaneType, LightState, SignType
from hdgt_jax.model.layers import MLP, Dense, LayerNorm, bf16_matmul

NUM_LANE_TYPES = len(LaneType)
NUM_BOUNDARY_TYPES = len(BoundaryType)
SPEED_LIMIT_SCALE = 20.0  # m/s: the lane encoder reads speed limits over this
NUM_SIGN_TYPES = len(SignType)
NUM_LIGHT_STATES = len(LightState)
# Sign sub-types whose points form a closed polygon (their first point follows the last).
_POLYGON_SIGN = np.array([SignType(i).is_polygon for i in range(NUM_SIGN_TYPES)])


class ResidualBlock1D(nn.Module):
    """conv3 -> LN -> ReLU -> conv3 -> LN, plus a (projected) shortcut, then ReLU."""

    features: int
    stride: int = 1

    @nn.compact
    def __call__(self, x: chex.Array) -> chex.Array:
        """x: [N, T, C] -> [N, ceil(T / stride), features]."""
        conv = functools.partial(nn.Conv, self.features, padding="SAME")
        y = conv((3,), strides=(self.stride,), name="conv_0")(x)
        y = nn.relu(LayerNorm(name="norm_0")(y))
        y = LayerNorm(name="norm_1")(conv((3,), name="conv_1")(y))
        if self.stride != 1 or x.shape[-1] != self.features:
            x = conv((1,), strides=(self.stride,), use_bias=False, name="shortcut")(x)
            x = LayerNorm(name="shortcut_norm")(x)
        return nn.relu(x + y)


class AgentEncoder(nn.Module):
    """The agent temporal encoder: 3 stages x 2 residual blocks, max over time, plus an
    agent-type embedding (the sub-type, like the map elements' sub-type embeddings).

    Attributes:
      hidden: output width H.
      num_agent_types: size of the type embedding table.
    """

    hidden: int
    num_agent_types: int

    @nn.compact
    def __call__(self, hist: chex.Array, agent_type: chex.Array) -> chex.Array:
        """hist: float [A, T, C] features (``AGENT_FEATURES``); agent_type: int [A] -> [A, H]."""
        widths = (max(self.hidden // 4, 1), max(self.hidden // 2, 1), self.hidden)
        x = hist
        for stage, width in enumerate(widths):
            for block in range(2):
                stride = 2 if stage > 0 and block == 0 else 1
                x = ResidualBlock1D(width, stride, name=f"stage{stage}_block{block}")(x)
        embed = nn.Embed(self.num_agent_types, self.hidden, name="type_embed")
        return jnp.max(x, axis=-2) + embed(agent_type)


def _unit(v: chex.Array) -> chex.Array:
    """Unit vectors along the last axis; zero vectors stay zero (double where, no NaN)."""
    sq = jnp.sum(v * v, axis=-1, keepdims=True)
    positive = sq > 0
    return v * jnp.where(positive, 1.0 / jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def polyline_point_features(points: chex.Array, closed: chex.Array) -> chex.Array:
    """Per-point PointNet inputs: position and unit tangent (central differences).

    Args:
      points: float [N, P, 2] in the node's frame, P >= 2.
      closed: bool [N] polygons: the tangent wraps around (last point -> first).

    Returns:
      float [N, P, 4]: x, y, tangent x, tangent y.
    """
    nxt = jnp.roll(points, -1, axis=1)
    prv = jnp.roll(points, 1, axis=1)
    # Open polylines use one-sided differences at their two ends.
    nxt_open = nxt.at[:, -1].set(points[:, -1])
    prv_open = prv.at[:, 0].set(points[:, 0])
    c = closed[:, None, None]
    tangent = jnp.where(c, nxt, nxt_open) - jnp.where(c, prv, prv_open)
    return jnp.concatenate([points, _unit(tangent)], axis=-1)


class PointPoolDense(nn.Module):
    """``Dense(features)`` of ``concat[x, broadcast(pooled)]`` over the points, computed as a
    per-point matmul of ``x`` plus a per-node matmul of ``pooled`` broadcast over the points:
    the same parameters (``kernel`` [2C, F], ``bias``) and initialisation as that ``Dense``,
    without the concatenated [N, P, 2C] array and with half of its matmul's FLOPs."""

    features: int
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: chex.Array, pooled: chex.Array) -> chex.Array:
        """x: [N, P, C]; pooled: [N, C] -> [N, P, features]."""
        n, p, c = x.shape
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (2 * c, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        matmul = bf16_matmul if self.matmul_dtype == "bfloat16" else jnp.dot
        per_point = matmul(x.reshape(n * p, c), kernel[:c]).reshape(n, p, self.features)
        return per_point + (matmul(pooled, kernel[c:]) + bias)[:, None]


class PointNet(nn.Module):
    """Two simplified PointNet layers: per-point MLP, max-pool, concat back; final max-pool."""

    hidden: int
    matmul_dtype: str = "float32"  # of the second layer (its inputs are normalised)

    @nn.compact
    def __call__(self, feats: chex.Array) -> chex.Array:
        """feats: [N, P, C] -> [N, hidden]."""
        h = nn.relu(LayerNorm(name="norm_0")(Dense(self.hidden // 2, name="dense_0")(feats)))
        # The second layer reads concat[h, max over points of h] (``PointPoolDense``).
        dense_1 = PointPoolDense(self.hidden, self.matmul_dtype, name="dense_1")
        h = nn.relu(LayerNorm(name="norm_1")(dense_1(h, jnp.max(h, axis=1))))
        return jnp.max(h, axis=1)


class LaneEncoder(nn.Module):
    """Lane pieces: PointNet geometry + lane-type embedding + light history + stop control +
    the map's attributes: left / right boundary types, speed limit, intersection flag."""

    hidden: int
    matmul_dtype: str = "float32"  # of the PointNet's second layer

    @nn.compact
    def __call__(
        self,
        points: chex.Array,
        lane_type: chex.Array,
        light: chex.Array,
        stop: chex.Array,
        boundary: chex.Array,
        speed_limit: chex.Array,
        intersection: chex.Array,
    ) -> chex.Array:
        """points: [L, P, 2]; lane_type: int [L]; light: int [L, T]; stop: bool [L];
        boundary: int [L, 2] (left, right ``BoundaryType``); speed_limit: [L] m/s (0:
        unknown); intersection: bool [L] -> [L, H]."""
        closed = jnp.zeros(points.shape[:1], bool)
        geometry = PointNet(self.hidden, self.matmul_dtype, name="pointnet")(
            polyline_point_features(points, closed)
        )
        type_emb = nn.Embed(NUM_LANE_TYPES, self.hidden // 4, name="type_embed")(lane_type)
        # One-hot states of every history step, flattened: the MLP sees when a light changed.
        light_feat = nn.one_hot(light, NUM_LIGHT_STATES).reshape(light.shape[0], -1)
        # One table for both sides; left and right stay apart by their place in the concat.
        sides = nn.Embed(NUM_BOUNDARY_TYPES, self.hidden // 8, name="boundary_embed")(boundary)
        dtype = geometry.dtype
        known = (speed_limit > 0).astype(dtype)
        ctx = jnp.concatenate(
            [
                geometry,
                type_emb,
                light_feat,
                stop[:, None].astype(dtype),
                sides.reshape(sides.shape[0], -1),
                # Speed limits are tens of m/s: scaled to about 1, with a known flag.
                (speed_limit * (1.0 / SPEED_LIMIT_SCALE))[:, None].astype(dtype),
                known[:, None],
                intersection[:, None].astype(dtype),
            ],
            axis=-1,
        )
        return MLP((self.hidden, self.hidden), name="mlp")(ctx)


class SignEncoder(nn.Module):
    """Signs (polylines and polygons): PointNet geometry + sign-type embedding."""

    hidden: int
    matmul_dtype: str = "float32"  # of the PointNet's second layer

    @nn.compact
    def __call__(self, points: chex.Array, sign_type: chex.Array) -> chex.Array:
        """points: [S, Q, 2]; sign_type: int [S] -> [S, H]."""
        closed = jnp.asarray(_POLYGON_SIGN)[sign_type]
        geometry = PointNet(self.hidden, self.matmul_dtype, name="pointnet")(
            polyline_point_features(points, closed)
        )
        type_emb = nn.Embed(NUM_SIGN_TYPES, self.hidden // 4, name="type_embed")(sign_type)
        return MLP((self.hidden, self.hidden), name="mlp")(
            jnp.concatenate([geometry, type_emb], axis=-1)
        )


class ViewShift(nn.Module):
    """e0(u -> v) = W2 ReLU(W_u u0 + W_p DeltaPose + b) + b2, one instance per source type.

    The first layer's source part is a per-node matmul (``project``), gathered onto the
    edge slots by the caller; only the 4-wide pose part and the second layer run per slot.
    """

    hidden: int
    matmul_dtype: str = "float32"  # of node_in and out (pose_in reads metres: float32)

    def setup(self):
        self.node_in = Dense(self.hidden, use_bias=False, matmul_dtype=self.matmul_dtype)
        self.pose_in = Dense(self.hidden)
        self.out = Dense(self.hidden, matmul_dtype=self.matmul_dtype)

    def project(self, u0: chex.Array) -> chex.Array:
        """u0: [N_src, H] -> source part of the first layer [N_src, H]."""
        return self.node_in(u0)

    def __call__(self, src_part: chex.Array, pose: chex.Array) -> chex.Array:
        """src_part: [N_dst, K, H] gathered ``project`` rows; pose: [N_dst, K, 4] -> e0."""
        return self.out(nn.relu(src_part + self.pose_in(pose)))
