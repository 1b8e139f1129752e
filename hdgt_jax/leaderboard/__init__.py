"""Benchmark metrics and submission files: INTERACTION, Waymo and Argoverse 2, one module per
benchmark (a dataset module names its own: ``LEADERBOARD``; ``registry.leaderboard_module``).

Every module is pure numpy (it runs on host copies of the predictions gathered per eval
batch) and exposes the same accumulator interface as ``hdgt_jax.metrics``:

* ``accumulate(rows, **thresholds) -> acc`` for one batch, ``merge(a, b)``, ``zeros()``
  and ``finalize(acc) -> {metric: float | None | dict}``: None where nothing was counted
  (never NaN, and never a sentinel such as the -1 of Waymo's op), next to the number of
  targets each value is over. Accumulators are nested dicts of sums and counts (which add)
  and arrays of per-target values or mAP samples (which concatenate), so batches and hosts
  merge in any order.
* Waymo's overlap rate also needs every object of the rows' scenes, not only the targets:
  ``waymo.accumulate(rows, objects=...)`` with ``waymo.scene_objects(scene, index)`` of
  each scene (evaluation reads them again from the dataset: ``evaluation.scene_objects``).
* ``SELECTION``: the mode-selection rule of each metric (e.g. Waymo / INTERACTION minADE is
  the min over modes of ADE, Argoverse 2 minADE is the ADE of the smallest-FDE mode);
  ``HEADLINE``: the keys to print first.

Rows: one per target agent of one batch, all in one global frame, modes sorted by
probability (most likely first); N targets, K modes, F future steps at 0.1 s:

* "scene": int [N] scene index (joint metrics group by it; a scene's rows share a batch)
* "agent_type": int [N] ``hdgt_jax.enums.AgentType``
* "traj": float [N, K, F, 2] m; "prob": float [N, K] (sums to 1)
* "gt": float [N, F, 2] m; "gt_mask": bool [N, F]; "gt_heading": float [N, F] rad;
  "gt_vel": float [N, F, 2] m/s
* "cur_xy": [N, 2] m, "cur_heading": [N] rad, "cur_vel": [N, 2] m/s (the current step);
  "length", "width": [N] m
* "is_ego": bool [N] (INTERACTION's interesting agent)
* "agent_id": int [N] the dataset's track id (Waymo's overlap rate: the target's object)
* "is_focal": bool [N] (Argoverse 2's focal track: the single-agent benchmark scores it
  alone)

Each module checks the fields it uses (its ``REQUIRED``) and their shapes, and offers
``write_submission(out, rows, scene_meta, ...)``: the benchmark's submission file(s) from the
target rows of a whole split (``evaluation.write_submission``).
"""
