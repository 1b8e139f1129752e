"""Benchmark evaluation on host copies of predictions: per-target rows, the dataset's metric
set, and submission files.

``experiment.evaluate`` runs the jitted model over a split; for each batch it hands the host
batch and prediction to ``target_rows`` and accumulates the dataset's benchmark metrics
(``hdgt_jax.benchmark_metrics``) next to the generic ones of ``metrics.py``. Everything here
is numpy in the scene's global frame.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from hdgt_jax.ops import geometry
from hdgt_jax.types import Batch, Prediction

# The generic metrics of ``metrics.py`` and how they select over modes (written into every
# evaluation JSON next to the benchmark's own rules).
GENERIC_SELECTION: Mapping[str, str] = {
    "minADE": "min over modes of the ADE over the valid future steps",
    "minFDE": "min over modes of the error at the last valid future step",
    "MR": "minFDE > train.miss_threshold_m",
    "brier_minFDE": "FDE of the min-FDE mode + (1 - its probability)^2",
}


def target_rows(batch: Batch, pred: Prediction) -> dict[str, np.ndarray]:
    """One row per real target of a host batch, in the dataset's global frame (the scene
    frame plus ``batch.scene_origin``): the ``benchmark_metrics`` input.

    Keys: scene (index in the split), agent_id, agent_type, is_ego, traj [N, K, F, 2],
    prob [N, K] (most likely first), gt [N, F, 2], gt_mask [N, F], gt_heading [N, F],
    gt_vel [N, F, 2], cur_xy [N, 2], cur_heading [N], cur_vel [N, 2], length [N], width [N].
    """
    b, a = np.nonzero(np.asarray(pred.target_mask) & np.asarray(batch.agent_is_target))
    origin = np.asarray(batch.scene_origin[b], np.float64)  # [N, 2] scene -> global frame
    ref = np.asarray(batch.agent_ref[b, a], np.float64)  # [N, 3], scene frame
    ref[:, :2] += origin
    hist = np.asarray(batch.agent_hist[b, a, -1], np.float64)  # current step, agent frame
    state = np.asarray(batch.agent_future_state[b, a], np.float64)  # [N, F, 3]
    th = ref[:, 2]
    return {
        "scene": np.asarray(batch.scene_index[b], np.int64),
        "agent_id": np.asarray(batch.agent_id[b, a], np.int64),
        "agent_type": np.asarray(batch.agent_type[b, a], np.int32),
        "is_ego": np.asarray(batch.agent_is_ego[b, a], bool),
        "traj": np.asarray(pred.trajectories[b, a], np.float64) + origin[:, None, None],
        "prob": np.asarray(pred.probabilities[b, a], np.float64),
        "gt": geometry.to_global(np.asarray(batch.agent_future[b, a], np.float64), ref[:, None]),
        "gt_mask": np.asarray(batch.agent_future_mask[b, a], bool),
        "gt_heading": geometry.wrap_angle(state[..., 2] + th[:, None]),
        "gt_vel": geometry.rotate(state[..., :2], th[:, None]),
        "cur_xy": ref[:, :2],
        "cur_heading": geometry.wrap_angle(th + np.arctan2(hist[:, 5], hist[:, 4])),
        "cur_vel": geometry.rotate(hist[:, 2:4], th),
        "length": hist[:, 6],
        "width": hist[:, 7],
    }


def benchmark_module(dataset: str) -> Any | None:
    """The ``benchmark_metrics`` module of a dataset, or None (synthetic: generic only)."""
    from hdgt_jax import benchmark_metrics

    return benchmark_metrics.METRIC_SETS.get(dataset)


def benchmark_kwargs(module: Any, num_modes: int) -> dict[str, Any]:
    """Arguments of ``module.accumulate`` for a model with ``num_modes`` modes: a benchmark
    that scores K = 6 scores a model with fewer modes at its own K."""
    if hasattr(module, "NUM_MODES"):
        return {"num_modes": tuple(dict.fromkeys(min(k, num_modes) for k in module.NUM_MODES))}
    return {}


def format_benchmark(dataset: str, result: Mapping[str, Any], headline: Sequence[str]) -> str:
    """The benchmark's headline metrics first, then every other scalar, one per line."""
    scalars = {k: v for k, v in result.items() if not isinstance(v, Mapping)}
    order = [k for k in headline if k in scalars] + sorted(set(scalars) - set(headline))
    lines = [f"{dataset} benchmark metrics"]
    for k in order:
        v = scalars[k]
        lines.append(f"  {k:<24}{v:>12d}" if isinstance(v, int) else f"  {k:<24}{v:>12.4f}")
    return "\n".join(lines)


def write_submission(
    dataset: str, out: str, rows: Mapping[str, np.ndarray], scene_meta: Sequence[Mapping]
) -> list[str]:
    """Writes the benchmark's submission file(s) from the target rows of a whole split.

    ``rows``: ``scene`` (index into ``scene_meta``), ``agent_id``, ``is_ego``, ``traj``
    [N, K, F, 2], ``prob`` [N, K] (most likely first). INTERACTION: ``out`` is a directory
    that gets ``single_agent/<Scenario>_sub.csv`` and ``multi_agent/<Scenario>_sub.csv``;
    Argoverse 2: ``out`` is the submission ``.parquet`` file.

    Returns:
      The paths written.
    """
    if dataset == "interaction":
        from hdgt_jax.data import interaction

        metas = [scene_meta[i] for i in rows["scene"]]
        future = slice(interaction.NUM_HISTORY, None)
        sub = {
            "scenario": np.asarray([m["scenario"] for m in metas], str),
            "case_id": np.asarray([m["case_id"] for m in metas], np.int64),
            "track_id": np.asarray(rows["agent_id"], np.int64),
            "frame_ids": np.asarray([m["frame_ids"][future] for m in metas], np.int64),
            "timestamps_ms": np.asarray([m["timestamps_ms"][future] for m in metas], np.int64),
            "interesting_agent": np.asarray(rows["is_ego"], bool),
            "trajectories": np.asarray(rows["traj"])[:, : interaction.MAX_MODES],
        }
        return [
            *interaction.write_submission(
                os.path.join(out, "single_agent"), sub, multi_agent=False
            ),
            *interaction.write_submission(os.path.join(out, "multi_agent"), sub, multi_agent=True),
        ]
    if dataset == "argoverse2":
        from hdgt_jax.data import argoverse2

        metas = [scene_meta[i] for i in rows["scene"]]
        argoverse2.write_submission(
            out,
            argoverse2.SubmissionRows(
                scenario_ids=np.asarray([m["scenario_id"] for m in metas], str),
                track_names=np.asarray(
                    [
                        argoverse2.track_name(m, int(a))
                        for m, a in zip(metas, rows["agent_id"], strict=True)
                    ],
                    str,
                ),
                trajectories=rows["traj"],
                probabilities=rows["prob"],
            ),
        )
        return [out]
    raise ValueError(
        f"--submission: no submission format for dataset {dataset!r} "
        "(INTERACTION and Argoverse 2 have one)"
    )
