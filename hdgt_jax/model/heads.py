"""Output heads (paper Sec. 3.5): per agent type, a regression MLP and a classification MLP."""

from __future__ import annotations

import chex
import flax.linen as nn
import jax.numpy as jnp

from hdgt_jax.model.layers import MLP, per_type, select_by_type


class TrajectoryHead(nn.Module):
    """One parameter set: K modes x F steps x 2 in the agent frame, and K mode logits."""

    hidden: int
    num_modes: int
    num_future: int

    @nn.compact
    def __call__(self, x: chex.Array) -> tuple[chex.Array, chex.Array]:
        """x: [A, H] -> (traj [A, K, F, 2] metres, logits [A, K])."""
        k, f = self.num_modes, self.num_future
        traj = MLP((self.hidden, k * f * 2), name="regression")(x)
        logits = MLP((self.hidden, k), name="classification")(x)
        return traj.reshape(x.shape[0], k, f, 2), logits


class TypedHeads(nn.Module):
    """``TrajectoryHead`` with one parameter set per agent type (or one shared set).

    Attributes:
      num_types: parameter sets; agent types >= num_types use the last set.
    """

    hidden: int
    num_modes: int
    num_future: int
    num_types: int

    @nn.compact
    def __call__(self, x: chex.Array, agent_type: chex.Array) -> tuple[chex.Array, chex.Array]:
        """x: [A, H]; agent_type: int [A] -> (traj [A, K, F, 2], logits [A, K])."""
        traj, logits = per_type(TrajectoryHead, self.num_types)(
            self.hidden, self.num_modes, self.num_future, name="head"
        )(x)
        types = jnp.minimum(agent_type, self.num_types - 1)
        return select_by_type(traj, types), select_by_type(logits, types)
