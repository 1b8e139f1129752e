"""Jitted inference: shapes, modes sorted by probability, the global transform inside jit,
one compilation per padding, and global predictions that move with a rigid transform."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hdgt_jax.batch import Prediction, collate
from hdgt_jax.inference import make_predict_fn
from hdgt_jax.model.hdgt import HDGT
from hdgt_jax.ops import geometry
from tests import graph_factory as gf

SIZES = gf.Sizes()
MODEL = HDGT(**gf.TINY_MODEL, num_future=SIZES.future)


@functools.cache
def params():
    return gf.random_params(MODEL, gf.random_graph(0, SIZES), seed=1)["params"]


@functools.cache
def predict():
    return make_predict_fn(MODEL)


def batch_of(*seeds):
    return collate([gf.random_graph(s, SIZES) for s in seeds])


def test_prediction_shapes_sorting_and_global_frame():
    batch = batch_of(0, 1)
    pred = predict()(params(), batch)
    assert isinstance(pred, Prediction)
    b, a, k, f = 2, SIZES.max_agents, MODEL.num_modes, MODEL.num_future
    chex.assert_shape(pred.trajectories, (b, a, k, f, 2))
    chex.assert_shape(pred.probabilities, (b, a, k))
    chex.assert_type([pred.trajectories, pred.probabilities], jnp.float32)
    np.testing.assert_array_equal(pred.target_mask, batch.agent_is_target)

    probs = np.asarray(pred.probabilities)
    assert np.all(np.diff(probs, axis=-1) <= 0)
    np.testing.assert_allclose(probs.sum(-1), 1.0, rtol=1e-5)

    # Reference: the model's agent-frame output, sorted and mapped to the scene frame here.
    forward = jax.jit(jax.vmap(MODEL.apply, in_axes=(None, 0)))
    traj, logits = forward({"params": params()}, batch)
    traj, logits = np.asarray(traj, np.float64), np.asarray(logits, np.float64)
    order = np.argsort(-logits, axis=-1, kind="stable")
    expected = geometry.to_global(
        np.take_along_axis(traj, order[..., None, None], axis=2),
        np.asarray(batch.agent_ref, np.float64)[:, :, None, None],
    )
    real = np.asarray(batch.agent_mask)
    np.testing.assert_allclose(pred.trajectories[real], expected[real], rtol=1e-5, atol=1e-4)

    # The frame is part of the returned type: the scene's, moved to the global frame once.
    assert pred.frame == "scene"
    origin = np.array([[3.0e6, -4.0e5], [1.0, 2.0]])
    world = jax.device_get(pred).in_global_frame(origin)
    assert world.frame == "global" and world.trajectories.dtype == np.float64
    np.testing.assert_array_equal(
        world.trajectories - origin[:, None, None, None], np.asarray(pred.trajectories, np.float64)
    )
    with pytest.raises(ValueError, match="in the 'global' frame already"):
        world.in_global_frame(origin)


def test_predict_compiles_once_per_padding():
    assert make_predict_fn(MODEL) is make_predict_fn(MODEL)  # memoised on the model
    fn = make_predict_fn.__wrapped__(MODEL)  # a fresh jitted function: nothing cached yet
    compiles = []
    listener = lambda name, *_a, **_k: compiles.append(name)  # noqa: E731
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        first = fn(params(), batch_of(2, 3))
        second = fn(params(), batch_of(4, 5))
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert compiles.count("/jax/core/compile/backend_compile_duration") == 1
    assert not np.allclose(first.trajectories, second.trajectories)
    assert "callback" not in fn.lower(params(), batch_of(2, 3)).as_text().lower()


def test_global_predictions_move_with_a_rigid_transform():
    rotation, translation = 2.1, np.array([-250.0, 130.0])
    scenes = [gf.random_scene(s, SIZES) for s in (6, 7)]
    batch = collate([gf.to_graph(s) for s in scenes])
    moved = collate([gf.to_graph(gf.transform_scene(s, rotation, translation)) for s in scenes])
    pred = predict()(params(), batch)
    pred_moved = predict()(params(), moved)
    expected = geometry.rotate(np.asarray(pred.trajectories, np.float64), rotation) + translation
    real = np.asarray(batch.agent_mask)
    # float32 scene-frame coordinates of a few hundred metres: ~1e-4 m round-off.
    np.testing.assert_allclose(pred_moved.trajectories[real], expected[real], atol=2e-3)
    np.testing.assert_allclose(
        pred_moved.probabilities[real], pred.probabilities[real], rtol=1e-4, atol=1e-6
    )
