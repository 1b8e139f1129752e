"""Polyline and polygon helpers for graph building (numpy, float64).

A polyline is an ``[N, 2]`` array of points in order; a polygon is an ``[N, 2]`` array of its
vertices, implicitly closed (the first vertex is not repeated).
"""

from __future__ import annotations

import dataclasses

import numpy as np


def arc_length(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length ``[N]`` of a polyline, starting at 0."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=-1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def interpolate_at(points: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points ``[M, D]`` at arc lengths ``s [M]`` along a polyline ``[N, D]`` (clamped to its
    ends; chordal arc length in all D dimensions)."""
    cum = arc_length(points)
    if cum[-1] <= 0.0:
        return np.repeat(points[:1], len(np.atleast_1d(s)), axis=0)
    keep = np.concatenate([[True], np.diff(cum) > 0])  # drop repeated points
    cum, pts = cum[keep], points[keep]
    return np.stack([np.interp(s, cum, pts[:, d]) for d in range(pts.shape[1])], axis=-1)


def resample_polyline(points: np.ndarray, num: int) -> np.ndarray:
    """``num`` points ``[num, D]`` equally spaced in arc length, first and last point kept."""
    total = arc_length(points)[-1]
    return interpolate_at(points, np.linspace(0.0, total, num))


def resample_polygon(points: np.ndarray, num: int) -> np.ndarray:
    """``num`` points equally spaced along the closed perimeter, starting at vertex 0."""
    closed = np.concatenate([points, points[:1]], axis=0)
    total = arc_length(closed)[-1]
    return interpolate_at(closed, np.linspace(0.0, total, num, endpoint=False))


@dataclasses.dataclass(frozen=True)
class Pieces:
    """A polyline cut into ``n = ceil(length / max_length)`` pieces of equal arc length
    (consecutive pieces share their cut point), each resampled and referenced in one
    interpolation over the whole polyline.

    Attributes:
      cuts: [n + 1] arc lengths of the cut points (0 ... total).
      points: [n, num, D] each piece resampled at ``num`` points equally spaced in arc length.
      first, last: [n, D] each piece's end points.
      reference: [n, 3] each piece's reference pose (x, y, theta): its arc-length middle
        point and the direction from its first to its last point (2-D polylines only).
    """

    cuts: np.ndarray
    points: np.ndarray
    first: np.ndarray
    last: np.ndarray
    reference: np.ndarray


def split_and_resample(points: np.ndarray, max_length: float, num: int) -> Pieces:
    """Cuts a polyline into pieces of at most ``max_length`` and resamples and references
    each at once: a piece is a sub-polyline, so its arc length is the parent's, shifted, and
    one interpolation over the whole polyline gives every sample."""
    total = arc_length(points)[-1]
    n = max(1, int(np.ceil(total / max_length - 1e-9)))
    cuts = np.linspace(0.0, total, n + 1)
    a, b = cuts[:-1], cuts[1:]
    along = a[:, None] + (b - a)[:, None] * np.linspace(0.0, 1.0, num)[None]
    s = np.concatenate([along.ravel(), (a + b) / 2, a, b])
    at = interpolate_at(points, s)
    samples = at[: n * num].reshape(n, num, -1)
    mid, first, last = (at[n * num + k * n : n * num + (k + 1) * n] for k in range(3))
    d = last - first
    reference = np.stack([mid[:, 0], mid[:, 1], np.arctan2(d[:, 1], d[:, 0])], axis=-1)
    return Pieces(cuts, samples, first, last, reference)


def polygon_reference(points: np.ndarray) -> np.ndarray:
    """Reference pose of a polygon: its area centroid and the direction of its longest edge.

    Ties between (near) equally long edges go to the first in vertex order, so that the
    choice does not depend on float round-off of a rotated copy.
    """
    # Relative to the first vertex: the shoelace products of map-scale coordinates (1e3-1e6 m)
    # would cancel catastrophically and move a small polygon's centroid by micrometres to
    # metres.
    origin = points[0]
    local = points - origin
    nxt = np.roll(local, -1, axis=0)
    edges = nxt - local
    lengths = np.linalg.norm(edges, axis=-1)
    longest = int(np.argmax(lengths >= lengths.max() - 1e-6))
    cross = local[:, 0] * nxt[:, 1] - nxt[:, 0] * local[:, 1]
    area = cross.sum() / 2
    if abs(area) > 1e-9:
        centroid = origin + ((local + nxt) * cross[:, None]).sum(0) / (6 * area)
    else:  # degenerate (collinear) polygon
        centroid = points.mean(0)
    e = edges[longest]
    return np.array([centroid[0], centroid[1], np.arctan2(e[1], e[0])])


def project_arc_length(points: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Arc length along ``points`` of the closest point to each query point ``[M, 2]``."""
    a, b = points[:-1], points[1:]
    ab = b - a
    denom = np.maximum((ab**2).sum(-1), 1e-12)
    t = np.clip(((query[:, None] - a[None]) * ab[None]).sum(-1) / denom, 0.0, 1.0)  # [M, S]
    closest = a[None] + t[..., None] * ab[None]
    d2 = ((closest - query[:, None]) ** 2).sum(-1)
    seg = np.argmin(d2, axis=1)
    cum = arc_length(points)
    seg_len = np.sqrt(denom)[seg]
    return cum[seg] + t[np.arange(len(query)), seg] * seg_len
