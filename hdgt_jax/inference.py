"""Jitted batch inference: trajectories in each scene's frame (``Prediction.frame`` says so;
``Prediction.in_global_frame(batch.scene_origin)`` gives the dataset's global frame, as
``Predictor`` and the exported program do, and refuses to add the origin twice) and sorted
mode probabilities."""

from __future__ import annotations

import functools
from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from hdgt_jax import host_memory
from hdgt_jax.batch import Batch, Prediction
from hdgt_jax.model import batching
from hdgt_jax.ops import geometry


@functools.lru_cache(maxsize=16)
def make_predict_fn(model: nn.Module) -> Callable[[dict, Batch], Prediction]:
    """Builds the jitted ``predict(params, batch) -> Prediction`` (memoised on the model, a
    hashable value, so every caller with an equal model shares one compiled program).

    ``params`` is the model's parameter tree (``state.params``). For every agent slot the
    K modes are sorted by probability, most likely first, and mapped from the agent frame
    to the scene frame with ``agent_ref`` (add ``batch.scene_origin``, on the host in
    float64, for the dataset's global frame); rows with ``target_mask`` False are not
    prediction targets (padding or context agents) and should be ignored.
    """
    return jax.jit(predict_function(model), compiler_options=host_memory.compile_options())


def predict_function(model: nn.Module) -> Callable[[dict, Batch], Prediction]:
    """``make_predict_fn``'s function before ``jax.jit``: for callers that trace it inside a
    program of their own (``hdgt_jax.export``; compiler options belong to the outermost
    jit only)."""

    def predict(params, batch: Batch) -> Prediction:
        traj, logits = batching.apply_batch(model.apply, params, batch)
        return prediction(batch, traj, logits)

    return predict


def prediction(batch: Batch, traj: jax.Array, logits: jax.Array) -> Prediction:
    """The ``Prediction`` of the model outputs ``traj`` [B, A, K, F, 2] (agent frames) and
    ``logits`` [B, A, K]: modes sorted most likely first, trajectories in the scene frame."""
    probs = jax.nn.softmax(logits, axis=-1)  # [B, A, K]
    order = jnp.argsort(-probs, axis=-1, stable=True)
    probs = jnp.take_along_axis(probs, order, axis=-1)
    traj = jnp.take_along_axis(traj, order[..., None, None], axis=2)  # [B, A, K, F, 2]
    ref = batch.agent_ref[:, :, None, None, :]
    return Prediction(
        trajectories=geometry.to_global(traj, ref),
        probabilities=probs,
        target_mask=batch.agent_is_target,
    )
