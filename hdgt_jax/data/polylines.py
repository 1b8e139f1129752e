"""Polyline and polygon helpers for graph building (numpy, float64).

A polyline is an ``[N, 2]`` array of points in order; a polygon is an ``[N, 2]`` array of its
vertices, implicitly closed (the first vertex is not repeated).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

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


# ----------------------------------------------------------------------------------------
# Batches of 2-D polylines: every polyline of a scene in a few array operations. A batch is
# its points laid end to end, ``flat [T, 2]`` (float64), and the point count of each
# polyline, ``count [L]``. Each function gives, per polyline, the same floats as its
# one-polyline counterpart above (the same operations in the same order: a norm along a
# length-2 axis is sqrt(x * x + y * y)), so batching changes no graph.
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PolylineBatch:
    """Polylines laid end to end.

    Attributes:
      flat: [T, 2] the points of polyline 0, then of polyline 1, ...
      count: [L] points per polyline (>= 1).
      start: [L] index in ``flat`` of each polyline's first point.
      cum: [T] each point's arc length along its polyline (``arc_length`` per polyline).
    """

    flat: np.ndarray
    count: np.ndarray
    start: np.ndarray
    cum: np.ndarray

    @property
    def total(self) -> np.ndarray:
        """[L] the length of each polyline."""
        return self.cum[self.start + self.count - 1]


def batch(lines: Sequence[np.ndarray], offset=0.0) -> PolylineBatch:
    """The batch of ``lines`` (each ``[P, 2]``), translated by ``offset`` ([2] or 0)."""
    count = np.array([len(line) for line in lines], np.int64)
    start = np.cumsum(count) - count
    if not len(lines):
        return PolylineBatch(np.zeros((0, 2)), count, start, np.zeros(0))
    flat = np.concatenate(lines).astype(np.float64) + offset
    d = np.diff(flat, axis=0)
    seg = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
    # Per-polyline sums must add in the same order as np.cumsum of one polyline: segment
    # lengths go into a zero-padded [L, N] table whose rows are summed with np.cumsum.
    row, k = ragged_index(count)
    table = np.zeros((len(count), int(count.max())))
    inner = k > 0
    table[row[inner], k[inner]] = seg[np.flatnonzero(inner) - 1]
    cum = np.cumsum(table, axis=1)[row, k]
    return PolylineBatch(flat, count, start, cum)


def interpolate_rows(b: PolylineBatch, rows: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points ``[M, 2]`` at arc lengths ``s [M]`` along polylines ``rows [M]`` of a batch:
    what ``interpolate_at(line, s)`` gives for each row's polyline, bit for bit.

    Like ``interpolate_at``, repeated points are dropped and values are clamped to the ends;
    the segment search runs over all rows at once (keys ``row + 1j * arc length`` sort by row,
    then arc length) and the interpolation formula is ``np.interp``'s.
    """
    rows = np.asarray(rows, np.int64)
    s = np.asarray(s, np.float64)
    keep = np.ones(len(b.cum), bool)
    keep[1:] = b.cum[1:] > b.cum[:-1]
    keep[b.start] = True
    kept = np.add.reduceat(keep.astype(np.int64), b.start) if len(b.start) else b.count
    row_of = np.repeat(np.arange(len(b.count)), b.count)[keep]
    xp, fp = b.cum[keep], b.flat[keep]
    lo = (np.cumsum(kept) - kept)[rows]
    hi = lo + kept[rows] - 1
    j = np.searchsorted(row_of + 1j * xp, rows + 1j * s, side="right") - 1
    j = np.clip(j, lo, hi)
    nxt = np.minimum(j + 1, hi)
    held = (j == hi) | (xp[j] == s) | (s < xp[lo])
    dx = np.where(held, 1.0, xp[nxt] - xp[j])
    slope = (fp[nxt] - fp[j]) / dx[:, None]
    out = slope * (s - xp[j])[:, None] + fp[j]
    return np.where(held[:, None], fp[j], out)


@dataclasses.dataclass(frozen=True)
class PieceBatch:
    """``split_and_resample`` of every polyline of a batch, the pieces concatenated in
    polyline order (n pieces in all).

    Attributes:
      num_pieces: [L] pieces per polyline.
      owner: [n] the polyline of each piece.
      start, end: [n] arc lengths of each piece's cut points along its polyline (the
        ``cuts[:-1]`` and ``cuts[1:]`` of ``Pieces``).
      points, first, last, reference: as in ``Pieces``, [n, ...].
    """

    num_pieces: np.ndarray
    owner: np.ndarray
    start: np.ndarray
    end: np.ndarray
    points: np.ndarray
    first: np.ndarray
    last: np.ndarray
    reference: np.ndarray

    @property
    def first_piece(self) -> np.ndarray:
        """[L] index of each polyline's first piece."""
        return np.cumsum(self.num_pieces) - self.num_pieces


def split_and_resample_many(b: PolylineBatch, max_length: float, num: int) -> PieceBatch:
    """``split_and_resample(line, max_length, num)`` of every polyline of a batch, in one
    interpolation."""
    total = b.total
    num_pieces = np.maximum(1, np.ceil(total / max_length - 1e-9).astype(np.int64))
    owner, k = ragged_index(num_pieces)
    step = total[owner] / num_pieces[owner]  # np.linspace(0, total, n + 1): k * step, then total
    start = k * step
    end = np.where(k + 1 == num_pieces[owner], total[owner], (k + 1) * step)
    along = start[:, None] + (end - start)[:, None] * np.linspace(0.0, 1.0, num)[None]
    m = len(owner)
    s = np.concatenate([along.ravel(), (start + end) / 2, start, end])
    rows = np.concatenate([np.repeat(owner, num), owner, owner, owner])
    at = interpolate_rows(b, rows, s)
    samples = at[: m * num].reshape(m, num, 2)
    mid, first, last = (at[m * num + i * m : m * num + (i + 1) * m] for i in range(3))
    d = last - first
    reference = np.stack([mid[:, 0], mid[:, 1], np.arctan2(d[:, 1], d[:, 0])], axis=-1)
    return PieceBatch(num_pieces, owner, start, end, samples, first, last, reference)


def resample_polygons(polygons: Sequence[np.ndarray], num: int) -> np.ndarray:
    """``resample_polygon`` of each polygon (``[P, 2]`` float64), ``[L, num, 2]``."""
    if not len(polygons):
        return np.zeros((0, num, 2))
    b = batch([np.concatenate([p, p[:1]]) for p in polygons])
    # np.linspace(0, total, num, endpoint=False): i * (total / num).
    s = np.arange(num)[None] * (b.total / num)[:, None]
    rows = np.repeat(np.arange(len(polygons)), num)
    return interpolate_rows(b, rows, s.ravel()).reshape(len(polygons), num, 2)


def polygon_references(polygons: Sequence[np.ndarray]) -> np.ndarray:
    """``polygon_reference`` of each polygon, ``[L, 3]``: polygons with the same vertex count
    are stacked (no padding, so every sum adds the same terms in the same order)."""
    out = np.zeros((len(polygons), 3))
    sizes = np.array([len(p) for p in polygons], np.int64)
    for size in np.unique(sizes):
        idx = np.flatnonzero(sizes == size)
        points = np.stack([np.asarray(polygons[i], np.float64) for i in idx])
        origin = points[:, :1]
        local = points - origin
        nxt = np.roll(local, -1, axis=1)
        edges = nxt - local
        lengths = np.linalg.norm(edges, axis=-1)
        longest = np.argmax(lengths >= lengths.max(axis=1, keepdims=True) - 1e-6, axis=1)
        cross = local[..., 0] * nxt[..., 1] - nxt[..., 0] * local[..., 1]
        area = cross.sum(axis=1) / 2
        flat = np.abs(area) <= 1e-9
        safe = np.where(flat, 1.0, area)
        weighted = ((local + nxt) * cross[..., None]).sum(axis=1)
        centroid = np.where(
            flat[:, None], points.mean(axis=1), origin[:, 0] + weighted / (6 * safe)[:, None]
        )
        e = edges[np.arange(len(idx)), longest]
        out[idx] = np.stack([centroid[:, 0], centroid[:, 1], np.arctan2(e[:, 1], e[:, 0])], -1)
    return out


_CHUNK = 6  # segments per bounding box in project_arc_length_rows


def project_arc_length_rows(b: PolylineBatch, rows: np.ndarray, query: np.ndarray) -> np.ndarray:
    """``project_arc_length(line, query)`` with one polyline per query point: arc length
    along polyline ``rows[i]`` of a batch of the point closest to ``query[i]`` ([M, 2]).

    The polylines' segments are grouped in runs of ``_CHUNK`` with a bounding box each. A
    query evaluates only the runs whose box is not farther than its nearest run-start vertex
    (plus a margin far above float round-off): every other segment is strictly farther than
    the nearest one, so the result (including ``np.argmin``'s first-minimum tie rule) is the
    one over all segments.
    """
    rows = np.asarray(rows, np.int64)
    query = np.asarray(query, np.float64)
    # The segments of all polylines, polyline after polyline (none between two of them).
    segs = b.count - 1
    line, k = ragged_index(segs)
    i = b.start[line] + k  # segment -> its first point
    x, y = b.flat[:, 0], b.flat[:, 1]
    ax, ay = x[i], y[i]
    abx, aby = x[i + 1] - ax, y[i + 1] - ay  # as np.diff: b - a
    denom = np.maximum(abx**2 + aby**2, 1e-12)
    seg_cum = b.cum[i]
    # Runs: run j of polyline r holds its segments j * _CHUNK ... (+ _CHUNK); runs tile the
    # segments, so reduceat over the run starts gives each run's bounding box.
    runs = -(-segs // _CHUNK)
    run_line, run_k = ragged_index(runs)
    run_first = (np.cumsum(segs) - segs)[run_line] + run_k * _CHUNK
    run_len = np.minimum(_CHUNK, segs[run_line] - run_k * _CHUNK)
    bx, by = x[i + 1], y[i + 1]
    box = [
        np.minimum.reduceat(np.minimum(ax, bx), run_first) if len(run_first) else ax,
        np.maximum.reduceat(np.maximum(ax, bx), run_first) if len(run_first) else ax,
        np.minimum.reduceat(np.minimum(ay, by), run_first) if len(run_first) else ay,
        np.maximum.reduceat(np.maximum(ay, by), run_first) if len(run_first) else ay,
    ]
    # Stage 1, every (query, run of its polyline): a lower bound of the distance (the box)
    # and an upper bound of the nearest one (the run's first vertex).
    n_runs = runs[rows]
    pair_start = np.cumsum(n_runs) - n_runs
    q, j = ragged_index(n_runs)
    r = (np.cumsum(runs) - runs)[rows][q] + j
    qx, qy = query[q, 0], query[q, 1]
    gx = np.maximum(np.maximum(box[0][r] - qx, 0.0), qx - box[1][r])
    gy = np.maximum(np.maximum(box[2][r] - qy, 0.0), qy - box[3][r])
    vx, vy = ax[run_first[r]] - qx, ay[run_first[r]] - qy
    upper = np.minimum.reduceat(vx * vx + vy * vy, pair_start) if len(q) else np.zeros(0)
    scale = 1.0 + float(np.abs(b.flat).max(initial=0.0)) ** 2
    near = gx * gx + gy * gy <= upper[q] * (1.0 + 1e-9) + 1e-18 * scale
    # Stage 2: every segment of the runs kept, in segment order per query.
    q, r = q[near], r[near]
    pair, k = ragged_index(run_len[r])
    q, i = q[pair], run_first[r][pair] + k
    qx, qy = query[q, 0], query[q, 1]
    a_x, a_y, ab_x, ab_y = ax[i], ay[i], abx[i], aby[i]
    t = np.clip(((qx - a_x) * ab_x + (qy - a_y) * ab_y) / denom[i], 0.0, 1.0)
    d2 = (a_x + t * ab_x - qx) ** 2 + (a_y + t * ab_y - qy) ** 2
    # First minimum per query (np.argmin's tie rule): pairs are grouped by query, in order.
    first_pair = np.searchsorted(q, np.arange(len(rows)))
    best = np.minimum.reduceat(d2, first_pair) if len(q) else np.zeros(0)
    first = np.flatnonzero(d2 == best[q])
    pick = first[np.searchsorted(first, first_pair)]
    return seg_cum[i[pick]] + t[pick] * np.sqrt(denom[i[pick]])


def ragged_index(sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For groups of ``sizes [G]`` items laid end to end: each item's group and its index
    within the group (both [sum(sizes)])."""
    sizes = np.asarray(sizes, np.int64)
    group = np.repeat(np.arange(len(sizes)), sizes)
    return group, np.arange(len(group)) - (np.cumsum(sizes) - sizes)[group]
