"""Optimizer schedule and clipping, agent-drop augmentation, the jitted train/eval steps
(metrics, one compilation per padding, no host callback, donated state), and learning:
300 steps on 8 synthetic scenes cut the training loss by at least 80 %."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from hdgt_jax import metrics, training
from hdgt_jax.batch import collate
from hdgt_jax.data.graph import build_graph
from hdgt_jax.data.graph_config import GraphConfig
from hdgt_jax.data.simulators import synthetic
from hdgt_jax.enums import EdgeType
from hdgt_jax.inference import make_predict_fn
from hdgt_jax.model.hdgt import HDGT
from tests import graph_factory as gf

GRAPH_CONFIG = GraphConfig(
    max_agents=12,
    max_lanes=24,
    max_signs=8,
    lane_points=10,
    sign_points=10,
    max_in_edges={
        "agent2agent": 6,
        "lane2agent": 6,
        "sign2agent": 3,
        "agent2lane": 3,
        "agent2sign": 3,
        "lane_next": 2,
        "lane_prev": 2,
        "lane_left": 1,
        "lane_right": 1,
    },
)
MODEL = HDGT(
    hidden=32, num_layers=2, edge_source="updated", num_heads=4, num_modes=6, num_future=30
)
NUM_STEPS = 300


@functools.cache
def scenes_batch():
    """The 8 synthetic training scenes, as one batch (numpy)."""
    scenes = synthetic.generate(8, split="train", seed=0)
    return collate([build_graph(s, GRAPH_CONFIG, scene_index=i) for i, s in enumerate(scenes)])


def half(batch, which: int):
    return jax.tree.map(lambda x: x[4 * which : 4 * which + 4], batch)


@functools.cache
def initial_params():
    tx, _ = training.make_optimizer(1e-3, 1e-4, 10, 100)
    return training.create_train_state(jax.random.key(0), MODEL, half(scenes_batch(), 0), tx).params


@functools.cache
def optimizer():
    # One optimizer object: it is a static field of the train state, so a new one would
    # mean a new compilation of the step.
    return training.make_optimizer(2e-3, 1e-4, 20, NUM_STEPS)[0]


def fresh_state():
    """A new state (the step donates its input) from the cached initial parameters."""
    params = jax.tree.map(jnp.array, initial_params())
    return training.TrainState.create(apply_fn=MODEL.apply, params=params, tx=optimizer())


@functools.cache
def train_step():
    return training.make_train_step()


# ----------------------------------------------------------------------------------------
# Optimizer
# ----------------------------------------------------------------------------------------


def test_schedule_warms_up_then_decays_to_zero():
    _, schedule = training.make_optimizer(1e-3, 1e-4, warmup_steps=10, total_steps=50)
    for step, lr in [(0, 0.0), (5, 5e-4), (10, 1e-3), (30, 5e-4), (50, 0.0), (80, 0.0)]:
        np.testing.assert_allclose(schedule(step), lr, atol=1e-9, err_msg=f"step {step}")
    _, no_warmup = training.make_optimizer(1e-3, 0.0, warmup_steps=0, total_steps=4)
    np.testing.assert_allclose([no_warmup(s) for s in range(5)], [1e-3, 7.5e-4, 5e-4, 2.5e-4, 0])


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(learning_rate=0.0), "learning_rate"),
        (dict(weight_decay=-1.0), "weight_decay"),
        (dict(warmup_steps=100), "warmup_steps"),
        (dict(clip_norm=0.0), "clip_norm"),
    ],
)
def test_optimizer_rejects_bad_arguments(kwargs, field):
    args = dict(learning_rate=1e-3, weight_decay=1e-4, warmup_steps=10, total_steps=100)
    with pytest.raises(ValueError, match=field):
        training.make_optimizer(**{**args, **kwargs})


def test_gradient_is_clipped_to_global_norm():
    tx, _ = training.make_optimizer(1e-3, 0.0, 1, 10, clip_norm=10.0)
    params = {"a": jnp.zeros(3), "w": jnp.zeros(4)}
    grads = {"a": jnp.zeros(3), "w": jnp.array([100.0, 0.0, 0.0, 0.0])}
    _, state = tx.update(grads, tx.init(params), params)
    (adam_state, *_) = state[1].inner_state
    # Adam's first moment after one step is (1 - b1) * clipped gradient; the optimizer works
    # on one flat vector of the leaves in tree order.
    np.testing.assert_allclose(adam_state.mu, [0, 0, 0, 1.0, 0, 0, 0], rtol=1e-6)


def test_flat_optimizer_updates_like_the_per_leaf_one():
    tx, _ = training.make_optimizer(1e-2, 1e-3, 1, 10, clip_norm=1.0)
    reference = optax.chain(
        optax.clip_by_global_norm(1.0),
        optax.inject_hyperparams(optax.adamw)(
            learning_rate=optax.join_schedules(
                [optax.linear_schedule(0.0, 1e-2, 1), optax.linear_schedule(1e-2, 0.0, 9)], [1]
            ),
            weight_decay=1e-3,
        ),
    )
    rng = np.random.default_rng(0)
    params = {"b": jnp.asarray(rng.normal(size=(3,))), "k": jnp.asarray(rng.normal(size=(2, 5)))}
    flat, per_leaf = (params, tx.init(params)), (params, reference.init(params))
    for _ in range(4):
        grads = jax.tree.map(lambda p: jnp.asarray(rng.normal(size=p.shape) * 3), params)
        out = []
        for (p, s), t in ((flat, tx), (per_leaf, reference)):
            updates, s = t.update(grads, s, p)
            out.append((optax.apply_updates(p, updates), s))
        flat, per_leaf = out
        for a, b in zip(jax.tree.leaves(flat[0]), jax.tree.leaves(per_leaf[0]), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)


def test_param_layout_round_trips_a_tree_and_names_bad_input():
    rng = np.random.default_rng(1)
    params = {
        "z": {"kernel": jnp.asarray(rng.normal(size=(2, 3)), jnp.float32)},
        "a": jnp.asarray(rng.normal(size=(4,)), jnp.float32),
        "s": jnp.asarray(rng.normal(size=()), jnp.float32),
    }
    layout = training.ParamLayout.of(params)
    flat = layout.flatten(params)
    assert flat.shape == (11,) and layout.size == 11
    # Leaves in tree order ("a", "s", "z"), each raveled.
    np.testing.assert_array_equal(flat[:4], params["a"])
    np.testing.assert_array_equal(flat[5:], np.ravel(params["z"]["kernel"]))
    back = layout.unflatten(flat)
    # The same tree from numpy and from the jitted split (for sharded vectors).
    for tree in (back, layout.unflatten_host(np.asarray(flat)), training._unflatten(layout, flat)):
        assert jax.tree.structure(tree) == jax.tree.structure(params)
        for a, b in zip(jax.tree.leaves(tree), jax.tree.leaves(params), strict=True):
            assert a.shape == b.shape
            np.testing.assert_array_equal(a, b)
    assert hash(layout) == hash(
        training.ParamLayout.of(back)
    ) and layout == training.ParamLayout.of(back)
    with pytest.raises(ValueError, match="expected a vector of 11 parameters, got shape"):
        layout.unflatten(jnp.zeros(10))
    with pytest.raises(ValueError, match="float32"):
        training.ParamLayout.of({"w": jnp.zeros(2, jnp.bfloat16)})


def test_flat_train_state_updates_like_flax_train_state():
    from flax.training import train_state

    tx, _ = training.make_optimizer(1e-2, 1e-3, 1, 10, clip_norm=1.0)
    rng = np.random.default_rng(2)
    params = {"b": jnp.asarray(rng.normal(size=(3,))), "k": jnp.asarray(rng.normal(size=(2, 5)))}
    ours = training.TrainState.create(apply_fn=None, params=params, tx=tx)
    theirs = train_state.TrainState.create(apply_fn=None, params=params, tx=tx)
    assert ours.flat_params.shape == (13,)
    for _ in range(3):
        grads = jax.tree.map(lambda p: jnp.asarray(rng.normal(size=p.shape)), params)
        ours, theirs = ours.apply_gradients(grads=grads), theirs.apply_gradients(grads=grads)
        for a, b in zip(jax.tree.leaves(ours.params), jax.tree.leaves(theirs.params), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    assert int(ours.step) == int(theirs.step) == 3
    # Shapes only (as when a checkpoint is restored into it): the view is abstract too.
    shapes = jax.eval_shape(lambda: training.TrainState.create(apply_fn=None, params=params, tx=tx))
    view = shapes.params
    assert isinstance(view["k"], jax.ShapeDtypeStruct) and view["k"].shape == (2, 5)


def test_global_norm_is_the_norm_of_all_leaves():
    tree = {"a": jnp.array([3.0, 0.0]), "b": {"c": jnp.array([[4.0]]), "d": jnp.zeros((2, 2))}}
    np.testing.assert_allclose(training.global_norm(tree), 5.0, rtol=1e-6)
    np.testing.assert_allclose(training.global_norm(tree), optax.tree.norm(tree), rtol=1e-6)


def test_set_schedule_count_moves_only_the_learning_rate_schedule():
    tx, schedule = training.make_optimizer(1e-3, 0.0, warmup_steps=2, total_steps=10)
    params = {"w": jnp.ones(3)}
    state = training.TrainState.create(apply_fn=None, params=params, tx=tx)
    grads = {"w": jnp.full(3, 0.5)}
    state = state.apply_gradients(grads=grads)  # update 1: schedule(0) = 0
    moved = training.set_schedule_count(state, 7)
    assert jax.tree.structure(moved) == jax.tree.structure(state)
    for a, b in zip(jax.tree.leaves(moved), jax.tree.leaves(state), strict=True):
        assert np.asarray(a).dtype == np.asarray(b).dtype and np.shape(a) == np.shape(b)
    after, plain = moved.apply_gradients(grads=grads), state.apply_gradients(grads=grads)
    lr = lambda s: float(s.opt_state[1].hyperparams["learning_rate"])  # noqa: E731
    np.testing.assert_allclose(lr(after), schedule(7), rtol=1e-6)
    np.testing.assert_allclose(lr(plain), schedule(1), rtol=1e-6)
    # Adam's bias correction still counts real updates; the schedule goes on from 8.
    assert int(after.opt_state[1].inner_state[0].count) == 2
    np.testing.assert_allclose(lr(after.apply_gradients(grads=grads)), schedule(8), rtol=1e-6)
    with pytest.raises(ValueError, match="no scheduled learning rate"):
        training.set_schedule_count(
            training.TrainState.create(apply_fn=None, params=params, tx=optax.sgd(1e-3)), 3
        )


# ----------------------------------------------------------------------------------------
# Agent drop
# ----------------------------------------------------------------------------------------


def test_agent_drop_masks_nodes_and_their_edges_only():
    sizes = gf.Sizes(agents=30, max_agents=32)
    graph = gf.random_graph(0, sizes)
    drop = jax.jit(jax.vmap(training.drop_agents, in_axes=(None, 0, None)), static_argnums=2)
    dropped = drop(graph, jax.random.split(jax.random.key(1), 200), 0.1)
    kept = np.asarray(dropped.agent_mask)  # [200, A]
    candidates = graph.agent_mask & ~graph.agent_is_target
    assert np.all(kept[:, graph.agent_is_target])
    assert not np.any(kept[:, ~graph.agent_mask])
    rate = 1 - kept[:, candidates].mean()
    assert 0.08 < rate < 0.12, rate
    for name, es in graph.edges.items():
        et = EdgeType(name)
        expected = np.broadcast_to(es.mask, kept.shape[:1] + es.mask.shape)
        if et.src == "agent":
            expected = expected & np.take_along_axis(kept[:, None, :], es.src[None], axis=2)
        if et.dst == "agent":
            expected = expected & kept[:, :, None]
        np.testing.assert_array_equal(dropped.edges[name].mask, expected, err_msg=name)
        np.testing.assert_array_equal(dropped.edges[name].src[0], es.src)
    unchanged = jax.jit(training.drop_agents, static_argnums=2)(graph, jax.random.key(2), 0.0)
    chex.assert_trees_all_equal(unchanged, graph)


# ----------------------------------------------------------------------------------------
# Train and eval steps
# ----------------------------------------------------------------------------------------


def test_train_step_metrics_compile_once_and_donate():
    step = train_step()
    batch = scenes_batch()
    state = fresh_state()
    rng = jax.random.key(3)
    compiles = []
    listener = lambda name, *_a, **_k: compiles.append(name)  # noqa: E731
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        state, first = step(state, half(batch, 0), rng)
        old = state
        state, second = step(state, half(batch, 1), rng)  # other scenes, same padding
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert compiles.count("/jax/core/compile/backend_compile_duration") == 1
    assert old.flat_params.is_deleted()
    assert int(state.step) == 2

    expected = {"loss", "reg_loss", "cls_loss", "num_targets", "grad_norm", "learning_rate"}
    assert expected | {"accumulators"} == set(second)
    chex.assert_tree_all_finite({k: second[k] for k in expected})
    # Warm-up: the first update uses learning rate 0, the second 2e-3 / 20.
    np.testing.assert_allclose(first["learning_rate"], 0.0)
    np.testing.assert_allclose(second["learning_rate"], 1e-4, rtol=1e-6)
    np.testing.assert_allclose(
        second["loss"], second["reg_loss"] + 0.1 * second["cls_loss"], rtol=1e-6
    )
    acc = second["accumulators"]
    assert int(acc["overall"]["count"]) == int(second["num_targets"]) > 0

    text = step.lower(state, half(batch, 0), rng).as_text()
    assert "callback" not in text.lower()


def test_eval_step_matches_model_and_merges():
    eval_step = training.make_eval_step(MODEL)
    params = initial_params()
    batch = scenes_batch()
    outputs = [eval_step(params, half(batch, i)) for i in range(2)]
    parts = [acc for acc, _ in outputs]
    # The prediction of the same run of the model is inference's.
    want = make_predict_fn(MODEL)(params, half(batch, 1))
    chex.assert_trees_all_close(outputs[1][1], want, rtol=1e-6, atol=1e-5)
    merged = metrics.finalize(metrics.merge(*parts))
    forward = jax.jit(jax.vmap(MODEL.apply, in_axes=(None, 0)))
    traj, logits = forward({"params": params}, batch)
    direct = metrics.finalize(
        metrics.accumulate(
            traj,
            logits,
            batch.agent_future,
            batch.agent_future_mask,
            batch.agent_is_target,
            batch.agent_type,
        )
    )
    for group in metrics.GROUPS:
        for key, value in direct[group].items():
            np.testing.assert_allclose(merged[group][key], value, rtol=1e-4, err_msg=key)
    assert int(merged["overall"]["num_targets"]) == int(batch.agent_is_target.sum())


def test_training_on_eight_synthetic_scenes_cuts_the_loss_by_80_percent():
    step = train_step()
    # Two batches of 4 scenes, alternated: the same padding as above, so no new compilation.
    halves = [jax.device_put(half(scenes_batch(), i)) for i in range(2)]
    state = fresh_state()
    rng = jax.random.key(0)
    losses = []
    for i in range(NUM_STEPS):
        state, out = step(state, halves[i % 2], rng)
        losses.append(out["loss"])
    losses = np.asarray(jax.device_get(losses))
    assert np.all(np.isfinite(losses))
    start, end = losses[:10].mean(), losses[-10:].mean()
    print(f"training loss: first 10 steps {start:.3f}, last 10 steps {end:.3f}")
    assert end <= 0.2 * start, (start, end)


def test_create_train_state_needs_a_batch_axis():
    tx, _ = training.make_optimizer(1e-3, 0.0, 0, 10)
    with pytest.raises(ValueError, match="batch axis"):
        training.create_train_state(jax.random.key(0), MODEL, gf.random_graph(0), tx)


def test_supervising_every_agent_scores_the_non_targets_futures_too():
    """``supervise="agents"``: the loss also scores every real non-target with a labelled
    future step (the MLP baseline: the same loss path, a fast compile)."""
    from hdgt_jax.model.baselines import MLPBaseline

    model = MLPBaseline(hidden=16, num_layers=1, num_modes=3, num_future=30)
    batch = jax.tree.map(np.asarray, half(scenes_batch(), 0))
    tx = optimizer()
    params = training.create_train_state(jax.random.key(0), model, batch, tx).params
    steps = {s: training.make_train_step(0.0, supervise=s) for s in training.SUPERVISE}

    def loss(supervise, b):
        state = training.TrainState.create(apply_fn=model.apply, params=params, tx=tx)
        _, out = steps[supervise](state, b, jax.random.key(1))
        return float(out["loss"]), int(out["num_targets"]), out["accumulators"]

    others = batch.agent_mask & ~batch.agent_is_target & batch.agent_future_mask.any(-1)
    assert others.any()
    moved = batch.replace(agent_future=np.where(others[..., None, None], 50.0, batch.agent_future))
    base, n_targets, acc = loss("targets", batch)
    assert loss("targets", moved)[0] == base  # a non-target's future is not scored
    every, n_agents, acc_every = loss("agents", batch)
    assert n_agents == n_targets + int(others.sum())
    assert loss("agents", moved)[0] > every
    # Without labelled non-targets the two losses are one; the metrics score targets only.
    unlabelled = batch.replace(agent_future_mask=batch.agent_future_mask & ~others[..., None])
    assert loss("agents", unlabelled)[0] == pytest.approx(loss("targets", unlabelled)[0])
    assert int(acc_every["overall"]["count"]) == int(acc["overall"]["count"])
    with pytest.raises(ValueError, match="supervise must be one of"):
        training.make_train_step(supervise="everyone")
