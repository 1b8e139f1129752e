"""Metrics equal a plain numpy loop; accumulators merge across batches; empty groups are NaN."""

from __future__ import annotations

import functools

import jax
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from hdgt_jax import metrics
from hdgt_jax.enums import AgentType

B, A, K, F = 3, 5, 4, 6
accumulate = jax.jit(metrics.accumulate, static_argnames="miss_threshold_m")


def random_inputs(seed: int):
    rng = np.random.default_rng(seed)
    gt = rng.normal(0, 3, (B, A, F, 2)).astype(np.float32)
    traj = (gt[:, :, None] + rng.normal(0, 1.5, (B, A, K, F, 2))).astype(np.float32)
    logits = rng.normal(0, 1, (B, A, K)).astype(np.float32)
    gt_mask = rng.random((B, A, F)) < 0.75
    gt_mask[0, 0] = False  # a target without a valid step does not count
    gt_mask[0, 2, -1] = False  # FDE falls back to the last valid step
    gt_mask[0, 2, 1] = True
    target = rng.random((B, A)) < 0.7
    target[0, :3] = True
    agent_type = rng.integers(0, len(AgentType), (B, A)).astype(np.int32)  # includes OTHER
    return traj, logits, gt, gt_mask, target, agent_type


def numpy_metrics(traj, logits, gt, gt_mask, target, agent_type, threshold):
    rows = {g: [] for g in metrics.GROUPS}
    names = {int(AgentType.VEHICLE): "vehicle", int(AgentType.PEDESTRIAN): "pedestrian"}
    names[int(AgentType.CYCLIST)] = "cyclist"
    for b in range(B):
        for a in range(A):
            steps = np.flatnonzero(gt_mask[b, a])
            if not target[b, a] or len(steps) == 0:
                continue
            err = np.linalg.norm(traj[b, a][:, steps] - gt[b, a][steps], axis=-1)  # [K, S]
            ade, fde = err.mean(1), err[:, -1]
            p = np.exp(logits[b, a] - logits[b, a].max())
            p /= p.sum()
            best = int(np.argmin(fde))
            row = [
                ade.min(),
                fde.min(),
                float(fde.min() > threshold),
                fde[best] + (1 - p[best]) ** 2,
            ]
            rows["overall"].append(row)
            if int(agent_type[b, a]) in names:
                rows[names[int(agent_type[b, a])]].append(row)
    out = {}
    for g, r in rows.items():
        r = np.array(r).reshape(-1, 4)
        means = r.mean(0) if len(r) else np.full(4, np.nan)
        out[g] = dict(zip(metrics.METRICS, means, strict=True), num_targets=len(r))
    return out


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), threshold=st.sampled_from([1.0, 2.0]))
def test_metrics_match_numpy(seed, threshold):
    inputs = random_inputs(seed)
    got = metrics.finalize(accumulate(*inputs, miss_threshold_m=threshold))
    expected = numpy_metrics(*inputs, threshold)
    assert set(got) == set(metrics.GROUPS)
    for g in metrics.GROUPS:
        assert int(got[g]["num_targets"]) == expected[g]["num_targets"]
        for m in metrics.METRICS:
            np.testing.assert_allclose(got[g][m], expected[g][m], rtol=1e-5, atol=1e-6)


def test_merge_equals_one_big_batch():
    inputs = random_inputs(7)
    halves = [tuple(x[:1] for x in inputs), tuple(x[1:] for x in inputs)]
    merged = functools.reduce(
        metrics.merge, (accumulate(*h, miss_threshold_m=2.0) for h in halves), metrics.zeros()
    )
    whole = accumulate(*inputs, miss_threshold_m=2.0)
    for g in metrics.GROUPS:
        for k, v in whole[g].items():
            np.testing.assert_allclose(merged[g][k], v, rtol=1e-6)


def test_empty_group_is_nan_not_perfect():
    *inputs, _ = random_inputs(1)
    agent_type = np.full((B, A), int(AgentType.OTHER), np.int32)  # OTHER: overall only
    agent_type[0] = int(AgentType.VEHICLE)
    got = metrics.finalize(accumulate(*inputs, agent_type, miss_threshold_m=2.0))
    assert int(got["pedestrian"]["num_targets"]) == 0
    assert all(np.isnan(got["pedestrian"][m]) for m in metrics.METRICS)
    assert int(got["overall"]["num_targets"]) > 0
    assert np.isfinite(got["overall"]["minADE"])


def test_perfect_prediction_scores_zero():
    traj, logits, gt, gt_mask, target, agent_type = random_inputs(2)
    traj[:, :, 1] = gt  # mode 1 is exact
    logits[:] = -10.0
    logits[:, :, 1] = 10.0
    got = metrics.finalize(accumulate(traj, logits, gt, gt_mask, target, agent_type))
    np.testing.assert_allclose(got["overall"]["minADE"], 0.0, atol=1e-6)
    np.testing.assert_allclose(got["overall"]["minFDE"], 0.0, atol=1e-6)
    assert got["overall"]["MR"] == 0.0
    np.testing.assert_allclose(got["overall"]["brier_minFDE"], 0.0, atol=1e-6)


# ----------------------------------------------------------------------------------------
# Trajectory types (Waymo's classes)
# ----------------------------------------------------------------------------------------

_classify = jax.jit(metrics.trajectory_types)


def _track(speed, end_xy, end_heading, end_speed=None, heading=0.0, origin=(0.0, 0.0)):
    """(current features [10], future [F, 2], future state [F, 3], mask [F]) of one agent
    that starts at ``origin`` with ``heading`` and ends (step F-1) at ``end_xy`` with
    ``end_heading``, both given relative to the start pose and rotated into the frame."""
    c, s = np.cos(heading), np.sin(heading)
    rot = np.array([[c, -s], [s, c]])
    current = np.zeros(10, np.float32)
    current[:2] = origin
    current[2:4] = rot @ [speed, 0.0]
    current[4:6] = c, s
    current[8] = 1.0
    future = np.zeros((F, 2), np.float32)
    state = np.zeros((F, 3), np.float32)
    mask = np.ones(F, bool)
    end_speed = speed if end_speed is None else end_speed
    future[-1] = np.asarray(origin) + rot @ np.asarray(end_xy)
    h = heading + end_heading
    state[-1] = end_speed * np.cos(h), end_speed * np.sin(h), np.angle(np.exp(1j * h))
    return current, future, state, mask


# One track of every class: (expected type, track arguments).
_EXAMPLES = (
    ("stationary", (1.0, (3.0, 0.5), 0.1)),
    ("straight", (10.0, (40.0, 3.0), 0.2)),
    ("straight_left", (10.0, (40.0, 6.0), 0.1)),
    ("straight_right", (10.0, (40.0, -6.0), -0.1)),
    ("left_u_turn", (5.0, (-8.0, 10.0), 3.0)),
    ("left_turn", (8.0, (15.0, 15.0), np.pi / 2)),
    ("right_u_turn", (5.0, (-8.0, -10.0), -3.0)),
    ("right_turn", (8.0, (15.0, -15.0), -np.pi / 2)),
    # A slow track that moves 6 m is not stationary; a fast one that moves 2 m is not either.
    ("straight", (1.0, (6.0, 0.0), 0.0)),
    ("straight", (3.0, (2.0, 0.0), 0.0, 3.0)),
    # Turned right but ended on the left: Waymo calls it a left turn.
    ("left_turn", (8.0, (15.0, 2.0), -1.0)),
)


def _batch(tracks):
    return tuple(np.stack(x) for x in zip(*tracks, strict=True))


def test_every_trajectory_type_is_recognised():
    names = [name for name, _ in _EXAMPLES]
    got = np.asarray(_classify(*_batch([_track(*args) for _, args in _EXAMPLES])))
    assert [metrics.TRAJECTORY_TYPES[i] for i in got] == names
    assert set(names) == set(metrics.TRAJECTORY_TYPES) - {"unclassified"}


def test_unobserved_agents_are_unclassified_and_the_last_valid_step_ends_a_track():
    current, future, state, mask = _track(8.0, (15.0, 15.0), np.pi / 2)
    unobserved = current.copy()
    unobserved[8] = 0.0
    no_future = np.zeros_like(mask)
    # The turn is over by step 2; later labels missing (their values are never read).
    early = future.copy(), state.copy(), np.zeros_like(mask)
    early[0][2], early[1][2], early[2][:3] = future[-1], state[-1], True
    early[0][-1], early[1][-1] = 99.0, 0.0
    got = _classify(
        *_batch(
            [
                (unobserved, future, state, mask),
                (current, future, state, no_future),
                (current, *early),
            ]
        )
    )
    assert [metrics.TRAJECTORY_TYPES[i] for i in np.asarray(got)] == [
        "unclassified",
        "unclassified",
        "left_turn",
    ]


@settings(max_examples=25, deadline=None)
@given(
    heading=st.floats(-np.pi, np.pi),
    x=st.floats(-50.0, 50.0),
    y=st.floats(-50.0, 50.0),
)
def test_the_type_does_not_depend_on_the_start_pose(heading, x, y):
    """The same motion from any start pose (the current step need not be the frame's
    origin, and the headings may wrap around pi) has the same type."""
    tracks = [_track(*args[:3], *args[3:], heading=heading, origin=(x, y)) for _, args in _EXAMPLES]
    got = np.asarray(_classify(*_batch(tracks)))
    assert [metrics.TRAJECTORY_TYPES[i] for i in got] == [name for name, _ in _EXAMPLES]


def test_trajectory_groups_partition_the_targets_and_match_numpy():
    traj, logits, gt, gt_mask, target, agent_type = random_inputs(3)
    kinds = np.random.default_rng(0).integers(0, len(metrics.TRAJECTORY_TYPES), (B, A))
    kinds = kinds.astype(np.int32)
    got = metrics.finalize(
        jax.jit(metrics.accumulate)(
            traj, logits, gt, gt_mask, target, agent_type, trajectory_type=kinds
        )
    )
    assert set(got) == set(metrics.GROUPS) | set(metrics.TRAJECTORY_GROUPS)
    counts = [int(got[g]["num_targets"]) for g in metrics.TRAJECTORY_GROUPS]
    assert sum(counts) == int(got["overall"]["num_targets"]) and max(counts) > 0
    for i, group in enumerate(metrics.TRAJECTORY_GROUPS):
        only = target & (kinds == i)
        expected = numpy_metrics(traj, logits, gt, gt_mask, only, agent_type, 2.0)["overall"]
        assert int(got[group]["num_targets"]) == expected["num_targets"]
        for m in metrics.METRICS:
            np.testing.assert_allclose(got[group][m], expected[m], rtol=1e-5, atol=1e-6)
    merged = metrics.merge(
        metrics.zeros(trajectory_groups=True),
        got_acc := jax.jit(metrics.accumulate)(
            traj, logits, gt, gt_mask, target, agent_type, trajectory_type=kinds
        ),
    )
    assert jax.tree.structure(merged) == jax.tree.structure(got_acc)
