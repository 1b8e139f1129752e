"""Helpers shared by the benchmark metric modules: row checks, mean leaves, merging, frames.

Accumulator convention (all three benchmarks): a nested dict whose leaves are either

* scalars (python ``float`` sums, python ``int`` counts): ``merge`` adds them, or
* 1-D numpy arrays (per-sample lists, e.g. mAP (score, true-positive) entries): ``merge``
  concatenates them.

A mean metric is a ``{"sum": float, "count": int}`` leaf pair, so evaluation can merge the
accumulators of batches and hosts in any order and divide once at the end.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

Rows = Mapping[str, np.ndarray]

# Trailing shape of every row field; "N", "K" and "F" are bound from the first field that
# names them, so every field must agree.
ROW_SHAPES: dict[str, tuple[str | int, ...]] = {
    "scene": ("N",),
    "agent_type": ("N",),
    "traj": ("N", "K", "F", 2),
    "prob": ("N", "K"),
    "gt": ("N", "F", 2),
    "gt_mask": ("N", "F"),
    "gt_heading": ("N", "F"),
    "gt_vel": ("N", "F", 2),
    "cur_xy": ("N", 2),
    "cur_heading": ("N",),
    "cur_vel": ("N", 2),
    "length": ("N",),
    "width": ("N",),
    "is_ego": ("N",),
}


def check_rows(rows: Rows, required: Iterable[str]) -> dict[str, int]:
    """Checks that ``rows`` has the ``required`` fields with consistent shapes.

    Returns:
      {"N": targets, "K": modes, "F": future steps} for the letters the fields use.

    Raises:
      KeyError: a required field is missing. ValueError: a field has the wrong shape.
    """
    dims: dict[str, int] = {}
    for name in required:
        if name not in rows:
            raise KeyError(f"benchmark metrics need rows[{name!r}]; got {sorted(rows)}")
        shape = np.shape(rows[name])
        spec = ROW_SHAPES[name]
        if len(shape) != len(spec):
            raise ValueError(f"rows[{name!r}] must have shape {spec}, got {shape}")
        for size, want in zip(shape, spec, strict=True):
            if isinstance(want, int):
                ok = size == want
            else:
                ok = dims.setdefault(want, size) == size
            if not ok:
                raise ValueError(f"rows[{name!r}] has shape {shape}, expected {spec} with {dims}")
    return dims


def mean_leaf(values: np.ndarray, mask: np.ndarray) -> dict[str, float | int]:
    """{"sum": sum of ``values[mask]``, "count": number of true ``mask`` entries}."""
    mask = np.asarray(mask, bool)
    return {"sum": float(np.sum(values, where=mask)), "count": int(np.sum(mask))}


def mean_zero() -> dict[str, float | int]:
    """The neutral ``mean_leaf``."""
    return {"sum": 0.0, "count": 0}


def leaf_mean(leaf: Mapping[str, float | int]) -> float:
    """sum / count of a ``mean_leaf``; NaN when nothing was counted."""
    return leaf["sum"] / leaf["count"] if leaf["count"] > 0 else float("nan")


def nanmean(values: Iterable[float]) -> float:
    """Mean of the finite values; NaN when there is none (no warning, unlike np.nanmean)."""
    finite = [v for v in values if np.isfinite(v)]
    return float(np.mean(finite)) if finite else float("nan")


def merge(a: Any, b: Any) -> Any:
    """Merges two accumulators: scalars add, 1-D arrays concatenate, dicts merge by key.

    A key present on one side only is kept as is, so an accumulator built with other
    options (extra horizons, another K) still merges with ``zeros()``.
    """
    if isinstance(a, Mapping):
        return {
            k: merge(a[k], b[k]) if k in a and k in b else a.get(k, b.get(k)) for k in {**a, **b}
        }
    if isinstance(a, np.ndarray) and a.ndim >= 1:
        return np.concatenate([a, b])
    return a + b


def to_frame(dxy: np.ndarray, heading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotates displacements into a heading frame.

    Args:
      dxy: float [..., 2] displacement in the global frame (m); heading: float [...] rad,
        broadcastable against ``dxy[..., 0]``.

    Returns:
      (longitudinal, lateral): float [...] in metres, along and left of the heading.
    """
    c, s = np.cos(heading), np.sin(heading)
    return c * dxy[..., 0] + s * dxy[..., 1], -s * dxy[..., 0] + c * dxy[..., 1]


def speed_ramp(
    speed: np.ndarray, v_low: float, v_high: float, low: float, high: float
) -> np.ndarray:
    """``low`` below ``v_low``, ``high`` above ``v_high``, linear in between (float [...])."""
    return np.interp(speed, [v_low, v_high], [low, high])


def leaf_value(leaf: Mapping[str, float | int]) -> float | None:
    """sum / count of a ``mean_leaf``; None when nothing was counted (a missing value, not
    a number: it stays out of every mean and is written as JSON null)."""
    return leaf["sum"] / leaf["count"] if leaf["count"] > 0 else None
