"""Repairs of degenerate geometry that real map and track files contain.

``Scene.validate`` rejects these cases (a scene built by hand gets a clear error); the
dataset loaders call ``repair_scene`` first and count every repair in
``scene.meta["repaired"]`` ({reason: count}), which the cache manifest keeps:

- ``zero_length_lane``: a lane whose centerline has no length (all points equal) is dropped,
  and the lanes that name it as a neighbour forget it.
- ``degenerate_polygon``: a polygon sign with fewer than 3 distinct points (no area) is
  dropped.
- ``negative_size``: a negative box length or width at a valid step becomes 0 ("unknown",
  as for pedestrians).
- ``self_relation``: a lane named as its own successor, predecessor or neighbour loses that
  entry.

and then completes the lane topology where a format stores both directions of a relation
(``complete_topology``): B in A.next implies A in B.prev and the reverse, B in A.left implies
A in B.right and the reverse (a neighbour span is mirrored with it). Argoverse 2 stores
predecessors that often miss a link its successors state (av2's own map API rebuilds them
from the successors). The links added are counted in ``scene.meta["added"]`` ({"lane_prev",
"lane_next", "lane_left", "lane_right": count}).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from hdgt_jax.scene import (
    Lane,
    Scene,
    Sign,
    num_distinct_points,
    remember_shared_map,
    shared_map_memo,
)

_RELATIONS = ("left", "right", "prev", "next")


def repair_scene(scene: Scene) -> Scene:
    """The scene with the degenerate geometry above repaired; counts in meta["repaired"]."""
    lanes, signs, map_counts, added = repair_map(scene.lanes, scene.signs)
    counts = dict(map_counts)
    agents = scene.agents
    sizes = {}
    for name in ("length", "width"):
        values = np.asarray(getattr(agents, name))
        negative = agents.valid & (values < 0)
        if negative.any():
            counts["negative_size"] = int(negative.sum())
            sizes[name] = np.where(negative, 0.0, values)
    if not counts and not any(added.values()):
        return scene
    meta = dict(scene.meta)
    for key, new_counts in (("repaired", counts), ("added", added)):
        total = dict(meta.get(key, {}))
        for reason, n in new_counts.items():
            if n:
                total[reason] = total.get(reason, 0) + n
        if total:
            meta[key] = total
    return dataclasses.replace(
        scene,
        agents=dataclasses.replace(agents, **sizes) if sizes else agents,
        lanes=lanes,
        signs=signs,
        meta=meta,
    )


def repair_map(
    lanes: Sequence[Lane], signs: Sequence[Sign]
) -> tuple[Sequence[Lane], Sequence[Sign], dict[str, int], dict[str, int]]:
    """The map part of ``repair_scene``: (lanes, signs, {reason: count} of the repairs, links
    added per relation). Nothing to repair returns the same ``lanes`` and ``signs`` objects.

    A read-only map shared by many scenes (``scene.freeze_map``, e.g. an INTERACTION
    scenario's) is repaired once: the same objects come back for every scene of it."""
    hit = shared_map_memo(_REPAIRED_MAPS, lanes, signs)
    if hit is not None:
        return hit
    counts: dict[str, int] = {}

    def count(reason: str, n: int = 1) -> None:
        if n:
            counts[reason] = counts.get(reason, 0) + int(n)

    zero = {lane.id for lane in lanes if is_zero_length(lane.centerline)}
    count("zero_length_lane", len(zero))
    kept_lanes = []
    for lane in lanes:
        if lane.id in zero:
            continue
        changes = {}
        for rel in _RELATIONS:
            ids = getattr(lane, rel)
            kept = tuple(i for i in ids if i != lane.id and i not in zero)
            count("self_relation", sum(i == lane.id for i in ids))
            if kept != tuple(ids):
                changes[rel] = kept
        if changes and lane.neighbor_spans:
            changes["neighbor_spans"] = {
                k: v for k, v in lane.neighbor_spans.items() if k != lane.id and k not in zero
            }
        kept_lanes.append(dataclasses.replace(lane, **changes) if changes else lane)
    kept_lanes, added = complete_topology(kept_lanes)
    kept_signs = tuple(s for s in signs if not (s.is_polygon and num_distinct_points(s.points) < 3))
    count("degenerate_polygon", len(signs) - len(kept_signs))
    if counts or any(added.values()):
        result = (tuple(kept_lanes), kept_signs, counts, added)
    else:
        result = (lanes, signs, counts, added)
    remember_shared_map(_REPAIRED_MAPS, lanes, signs, (), result)
    return result


_REPAIRED_MAPS: dict = {}  # read-only maps shared by scenes -> repair_map's result


# relation -> (its reverse, the name the added links are counted under)
_REVERSE = {"next": "prev", "prev": "next", "left": "right", "right": "left"}


def complete_topology(lanes: Sequence[Lane]) -> tuple[list[Lane], dict[str, int]]:
    """The lanes with every relation's reverse added (see the module docstring), and the
    count of links added per reverse relation ``{"lane_prev": n, ...}``. Added ids go after
    the stored ones, in lane order; a neighbour span is mirrored onto the added link."""
    by_id = {lane.id: i for i, lane in enumerate(lanes)}
    have = [{rel: set(getattr(lane, rel)) for rel in _RELATIONS} for lane in lanes]
    extra: list[dict[str, list[int]]] = [{} for _ in lanes]
    spans: list[dict[int, tuple]] = [{} for _ in lanes]
    added = {f"lane_{rel}": 0 for rel in ("prev", "next", "left", "right")}
    for lane in lanes:
        for rel, reverse in _REVERSE.items():
            for other in getattr(lane, rel):
                j = by_id.get(other)
                if j is None or lane.id in have[j][reverse]:
                    continue
                have[j][reverse].add(lane.id)
                extra[j].setdefault(reverse, []).append(lane.id)
                added[f"lane_{reverse}"] += 1
                span = lane.neighbor_spans.get(other) if lane.neighbor_spans else None
                if span is not None and lane.id not in lanes[j].neighbor_spans:
                    spans[j][lane.id] = (span[2], span[3], span[0], span[1])
    out = []
    for lane, more, mirrored in zip(lanes, extra, spans, strict=True):
        if not more:
            out.append(lane)
            continue
        changes: dict = {rel: tuple(getattr(lane, rel)) + tuple(ids) for rel, ids in more.items()}
        if mirrored:
            changes["neighbor_spans"] = {**lane.neighbor_spans, **mirrored}
        out.append(dataclasses.replace(lane, **changes))
    return out, added


def is_zero_length(points: np.ndarray) -> bool:
    """Whether a polyline has no length (every point the same)."""
    points = np.asarray(points, np.float64)
    return bool(np.all(np.abs(points - points[:1]) <= 1e-9))
