"""The baselines, with ``HDGT``'s call: ``ConstantVelocity`` (parameter free, K = 1) and
``MLPBaseline``, a map-free MLP over each agent's own observed history, K modes per agent.

Same call as ``HDGT`` (one ``SceneGraph``, or a union of ``num_scenes`` scenes, in;
``(traj [A, K, F, 2], logits [A, K])`` out, in each agent's own frame), so training, losses,
checkpoints, inference and evaluation take it unchanged. It reads ``agent_hist`` and
``agent_type`` only: no map, no other agent, so an agent's prediction cannot change with
anything else in the scene.
"""

from __future__ import annotations

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

from hdgt_jax.batch import SceneGraph
from hdgt_jax.enums import AgentType
from hdgt_jax.model.heads import TrajectoryHead

NUM_AGENT_TYPES = len(AgentType)


class MLPBaseline(nn.Module):
    """Flattened history + one-hot agent type -> ``num_layers`` ReLU layers -> trajectory head.

    Attributes:
      hidden: width of every layer.
      num_layers: hidden layers before the head (>= 1).
      num_modes: K predicted modes.
      num_future: F predicted steps.
    """

    hidden: int = 128
    num_layers: int = 3
    num_modes: int = 6
    num_future: int = 30

    def __post_init__(self):
        for name in ("hidden", "num_layers", "num_modes", "num_future"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"MLPBaseline.{name} must be an integer >= 1, got {value!r}")
        super().__post_init__()

    @nn.compact
    def __call__(self, graph: SceneGraph, num_scenes: int = 1) -> tuple[chex.Array, chex.Array]:
        """graph: one scene (no batch axis) or a union of ``num_scenes`` scenes (every agent
        row is predicted on its own, so the count is not needed) -> (traj [A, K, F, 2] m,
        logits [A, K])."""
        del num_scenes
        hist = graph.agent_hist  # [A, H, C], agent frame
        types = jax.nn.one_hot(graph.agent_type, NUM_AGENT_TYPES, dtype=hist.dtype)
        x = jnp.concatenate([hist.reshape(hist.shape[0], -1), types], axis=-1)
        for i in range(self.num_layers):
            x = nn.relu(nn.Dense(self.hidden, name=f"dense_{i}")(x))
        return TrajectoryHead(self.hidden, self.num_modes, self.num_future, name="head")(x)


class ConstantVelocity(nn.Module):
    """The constant-velocity baseline as a parameter-free model with ``HDGT``'s call: every
    agent keeps its last observed velocity (``apply`` with ``{"params": {}}``).

    In the agent frame the prediction at future step t (1-based) is ``t * dt * v``: one mode
    (K = 1) with logit 0, i.e. probability 1.

    Attributes:
      dt: step length, s.
    """

    dt: float

    def __call__(self, graph: SceneGraph, num_scenes: int = 1) -> tuple[jax.Array, jax.Array]:
        """graph: one scene or a union of ``num_scenes`` scenes (rows are independent) ->
        (traj [A, 1, F, 2] m, logits [A, 1])."""
        del num_scenes
        vel = graph.agent_hist[:, -1, 2:4]  # [A, 2] agent frame, m/s
        num_future = graph.agent_future.shape[-2]
        steps = jnp.arange(1, num_future + 1, dtype=vel.dtype) * self.dt
        traj = steps[:, None] * vel[:, None, None, :]  # [A, 1, F, 2]
        return traj, jnp.zeros(traj.shape[:2], vel.dtype)
