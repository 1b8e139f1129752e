"""Argoverse 2 single-agent metrics: minADE, minFDE, MR and brier-minFDE for K = 6 and 1.

The leaderboard convention on top of av2's ``eval/metrics.py`` (DATA_FORMATS.md §3.4).
Units: metres. For each K the K most likely modes are kept (K = 1: the most likely one),
and the *best* mode is the one with the smallest FDE (error at the last future step):

* minFDE_K = FDE of the best mode; minADE_K = ADE of that same mode (not the smallest ADE
  over the modes, which Waymo and INTERACTION use); MR_K: minFDE_K > 2.0 m;
* brier_minFDE_K = minFDE_K + (1 - p)^2, p the best mode's probability renormalised over
  the K kept modes (uniform when they carry no probability), so brier_minFDE_1 = minFDE_1.

Which tracks: the single-agent leaderboard scores the **focal track only** (one per
scenario, TrackCategory 3, DATA_FORMATS.md §3.2), and so do the ``{metric}_{K}`` keys
here: rows with ``is_focal`` (``evaluation.target_rows`` sets it from the scene's
``focal_track_id``). Training's targets also include the scored tracks (category 2); the
same metrics over every target row, focal and scored, are reported apart as
``scored_tracks/{metric}_{K}`` with their own ``scored_tracks/num_targets``: they are not
the leaderboard's numbers.

Only targets whose last future step is observed count; the others are counted in
``num_skipped`` (``scored_tracks/num_skipped``). ADE averages over the observed future
steps (scored AV2 tracks are fully observed, where this is the plain mean). A value
over no target is None; ``num_targets`` is the count every value of its group is over.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from hdgt_jax.leaderboard import _common
from hdgt_jax.leaderboard._common import leaf_value, mean_leaf, mean_zero

merge = _common.merge

METRICS: tuple[str, ...] = ("minADE", "minFDE", "MR", "brier_minFDE")
NUM_MODES: tuple[int, ...] = (6, 1)
GROUPS: tuple[str, ...] = ("focal", "scored_tracks")  # the leaderboard's, then all targets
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
    "minADE": "ADE of the mode with the smallest FDE (Argoverse rule); focal track only",
    "minFDE": "smallest FDE over the K most likely modes; focal track only",
    "MR": "minFDE > miss threshold (2 m); focal track only",
    "brier_minFDE": "minFDE + (1 - p)^2 of the smallest-FDE mode, p renormalised over K",
}
REQUIRED: tuple[str, ...] = ("traj", "prob", "gt", "gt_mask")  # and "is_focal" bool [N]


def zeros() -> dict:
    """The neutral element of ``merge`` (for the default K values)."""
    return {
        g: {**{f"{m}_{k}": mean_zero() for k in NUM_MODES for m in METRICS}, "num_skipped": 0}
        for g in GROUPS
    }


def _is_focal(rows: Mapping[str, np.ndarray], n: int) -> np.ndarray:
    if "is_focal" not in rows:
        raise KeyError(
            "argoverse2 metrics need rows['is_focal'] (the leaderboard scores the focal track "
            f"only); got {sorted(rows)}"
        )
    focal = np.asarray(rows["is_focal"], bool)
    if focal.shape != (n,):
        raise ValueError(f"rows['is_focal'] must have shape ({n},), got {focal.shape}")
    return focal


def accumulate(
    rows: Mapping[str, np.ndarray],
    *,
    num_modes: Sequence[int] = NUM_MODES,
    miss_threshold_m: float = 2.0,
) -> dict:
    """Metric sums and counts of one batch.

    Args:
      rows: the benchmark rows (see ``hdgt_jax.leaderboard``); uses ``REQUIRED`` and
        ``is_focal`` (bool [N]: the row is its scenario's focal track).
      num_modes: the K values to score; each must be at most the predicted modes.
      miss_threshold_m: the FDE above which a target misses (m).

    Returns:
      {group: {"{metric}_{K}": {"sum", "count"}, "num_skipped": int}} for the ``GROUPS``
      "focal" (the leaderboard's rows) and "scored_tracks" (every row).
    """
    dims = _common.check_rows(rows, REQUIRED)
    focal = _is_focal(rows, dims["N"])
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
    per_target = {}
    for k in num_modes:
        best = np.argmin(fde[:, :k], axis=-1)[:, None]
        total = prob[:, :k].sum(-1)
        p_best = np.take_along_axis(prob, best, -1)[:, 0] / np.where(total > 0, total, 1.0)
        p_best = np.where(total > 0, p_best, 1.0 / k)
        min_fde = np.take_along_axis(fde, best, -1)[:, 0]
        per_target[f"minADE_{k}"] = np.take_along_axis(ade, best, -1)[:, 0]
        per_target[f"minFDE_{k}"] = min_fde
        per_target[f"MR_{k}"] = min_fde > miss_threshold_m
        per_target[f"brier_minFDE_{k}"] = min_fde + (1.0 - p_best) ** 2
    selected = {"focal": focal, "scored_tracks": np.ones_like(focal)}
    return {
        g: {
            **{key: mean_leaf(v, valid & rows_of) for key, v in per_target.items()},
            "num_skipped": int(np.sum(rows_of & ~valid)),
        }
        for g, rows_of in selected.items()
    }


def finalize(acc: Mapping) -> dict[str, float | int | None]:
    """The focal track's ``{metric}_{K}`` means (the leaderboard's), ``num_targets`` and
    ``num_skipped``, then the same over every target row prefixed ``scored_tracks/``. A
    mean over no target is None."""
    out: dict[str, float | int | None] = {}
    for group in GROUPS:
        prefix = "" if group == "focal" else f"{group}/"
        leaves = {k: v for k, v in acc[group].items() if k != "num_skipped"}
        out.update({prefix + k: leaf_value(v) for k, v in leaves.items()})
        out[prefix + "num_targets"] = max((v["count"] for v in leaves.values()), default=0)
        out[prefix + "num_skipped"] = acc[group]["num_skipped"]
    return out


def focal_mask(
    scene: np.ndarray, agent_id: np.ndarray, scene_meta: Sequence[Mapping]
) -> np.ndarray:
    """bool [N]: agent ``agent_id[i]`` is the ``focal_track_id`` of scene ``scene[i]``'s meta
    (Argoverse 2, the track its single-agent benchmark scores); False without one."""
    pairs = zip(np.asarray(scene).tolist(), np.asarray(agent_id).tolist(), strict=True)
    return np.array([scene_meta[s].get("focal_track_id") == a for s, a in pairs], bool)


def write_submission(
    out: str,
    rows: Mapping[str, np.ndarray],
    scene_meta: Sequence[Mapping],
    *,
    header: Mapping[str, Any] | None = None,
    num_parameters: int | None = None,
    failed: Sequence[Mapping] = (),
    source: Any = None,
) -> list[str]:
    """The submission ``.parquet`` file from the target rows of a whole split
    (``evaluation.write_submission``): one track per scenario, its focal track (the
    single-agent benchmark scores it alone; av2 reads one probability vector per scenario).
    ``header``, ``num_parameters``, ``failed`` and ``source`` are unused."""
    del header, num_parameters, failed, source
    from hdgt_jax.data.datasets import argoverse2

    focal = focal_mask(rows["scene"], rows["agent_id"], scene_meta)
    rows = {k: np.asarray(v)[focal] for k, v in rows.items()}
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
