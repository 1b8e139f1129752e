"""Argoverse 2 single-agent metrics: minADE, minFDE, MR and brier-minFDE for K = 6 and 1.

The leaderboard convention on top of av2's ``eval/metrics.py`` (DATA_FORMATS.md §3.4).
Units: metres. For each K the K most likely modes are kept (K = 1: the most likely one),
and the *best* mode is the one with the smallest FDE (error at the last future step):

* minFDE_K = FDE of the best mode; minADE_K = ADE of that same mode (not the smallest ADE
  over the modes, which Waymo and INTERACTION use); MR_K: minFDE_K > 2.0 m;
* brier_minFDE_K = minFDE_K + (1 - p)^2, p the best mode's probability renormalised over
  the K kept modes (uniform when they carry no probability), so brier_minFDE_1 = minFDE_1.

Only targets whose last future step is observed count; the others are counted in
``num_skipped``. ADE averages over the observed future steps (scored AV2 tracks are fully
observed, where this is the plain mean).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from hdgt_jax.benchmark_metrics import _common
from hdgt_jax.benchmark_metrics._common import leaf_mean, mean_leaf, mean_zero

merge = _common.merge

METRICS: tuple[str, ...] = ("minADE", "minFDE", "MR", "brier_minFDE")
NUM_MODES: tuple[int, ...] = (6, 1)
HEADLINE: tuple[str, ...] = (
    "brier_minFDE_6",
    "minADE_6",
    "minFDE_6",
    "MR_6",
    "minADE_1",
    "minFDE_1",
    "MR_1",
)
SELECTION: dict[str, str] = {
    "minADE": "ADE of the mode with the smallest FDE (Argoverse rule)",
    "minFDE": "smallest FDE over the K most likely modes",
    "MR": "minFDE > miss threshold (2 m)",
    "brier_minFDE": "minFDE + (1 - p)^2 of the smallest-FDE mode, p renormalised over K",
}
REQUIRED: tuple[str, ...] = ("traj", "prob", "gt", "gt_mask")


def zeros() -> dict:
    """The neutral element of ``merge`` (for the default K values)."""
    return {
        **{f"{m}_{k}": mean_zero() for k in NUM_MODES for m in METRICS},
        "num_skipped": 0,
    }


def accumulate(
    rows: Mapping[str, np.ndarray],
    *,
    num_modes: Sequence[int] = NUM_MODES,
    miss_threshold_m: float = 2.0,
) -> dict:
    """Metric sums and counts of one batch.

    Args:
      rows: the benchmark rows (see ``hdgt_jax.benchmark_metrics``); uses ``REQUIRED``.
      num_modes: the K values to score; each must be at most the predicted modes.
      miss_threshold_m: the FDE above which a target misses (m).

    Returns:
      {"{metric}_{K}": {"sum", "count"}, "num_skipped": int}.
    """
    dims = _common.check_rows(rows, REQUIRED)
    if max(num_modes) > dims["K"]:
        raise ValueError(f"K = {max(num_modes)} needs that many modes, rows have {dims['K']}")
    mask = np.asarray(rows["gt_mask"], bool)
    valid = mask[:, -1]
    prob = np.asarray(rows["prob"], np.float64)
    order = np.argsort(-prob, axis=-1, kind="stable")
    traj = np.take_along_axis(np.asarray(rows["traj"], np.float64), order[:, :, None, None], 1)
    prob = np.take_along_axis(prob, order, -1)
    dist = np.linalg.norm(traj - np.asarray(rows["gt"], np.float64)[:, None], axis=-1)
    ade = np.sum(np.where(mask[:, None], dist, 0.0), -1) / np.maximum(mask.sum(-1), 1)[:, None]
    fde = dist[..., -1]  # [N, K_all]
    acc: dict = {"num_skipped": int(np.sum(~valid))}
    for k in num_modes:
        best = np.argmin(fde[:, :k], axis=-1)[:, None]
        total = prob[:, :k].sum(-1)
        p_best = np.take_along_axis(prob, best, -1)[:, 0] / np.where(total > 0, total, 1.0)
        p_best = np.where(total > 0, p_best, 1.0 / k)
        min_fde = np.take_along_axis(fde, best, -1)[:, 0]
        per_target = {
            "minADE": np.take_along_axis(ade, best, -1)[:, 0],
            "minFDE": min_fde,
            "MR": min_fde > miss_threshold_m,
            "brier_minFDE": min_fde + (1.0 - p_best) ** 2,
        }
        acc.update({f"{m}_{k}": mean_leaf(v, valid) for m, v in per_target.items()})
    return acc


def finalize(acc: Mapping) -> dict[str, float | int]:
    """ "{metric}_{K}" means (NaN without targets), "num_targets" and "num_skipped"."""
    out: dict[str, float | int] = {k: leaf_mean(v) for k, v in acc.items() if k != "num_skipped"}
    counts = [v["count"] for k, v in acc.items() if k != "num_skipped"]
    out["num_targets"] = max(counts, default=0)
    out["num_skipped"] = acc["num_skipped"]
    return out
