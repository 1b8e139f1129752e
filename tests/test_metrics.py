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
