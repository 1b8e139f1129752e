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
"""

from __future__ import annotations

import dataclasses

import numpy as np

from hdgt_jax.types import Scene, num_distinct_points

_RELATIONS = ("left", "right", "prev", "next")


def repair_scene(scene: Scene) -> Scene:
    """The scene with the degenerate geometry above repaired; counts in meta["repaired"]."""
    counts: dict[str, int] = {}

    def count(reason: str, n: int = 1) -> None:
        if n:
            counts[reason] = counts.get(reason, 0) + int(n)

    zero = {lane.id for lane in scene.lanes if is_zero_length(lane.centerline)}
    count("zero_length_lane", len(zero))
    lanes = []
    for lane in scene.lanes:
        if lane.id in zero:
            continue
        changes = {}
        for rel in _RELATIONS:
            ids = getattr(lane, rel)
            kept = tuple(i for i in ids if i != lane.id and i not in zero)
            count("self_relation", sum(i == lane.id for i in ids))
            if kept != tuple(ids):
                changes[rel] = kept
        lanes.append(dataclasses.replace(lane, **changes) if changes else lane)
    signs = tuple(
        s for s in scene.signs if not (s.is_polygon and num_distinct_points(s.points) < 3)
    )
    count("degenerate_polygon", len(scene.signs) - len(signs))
    agents = scene.agents
    sizes = {}
    for name in ("length", "width"):
        values = np.asarray(getattr(agents, name))
        negative = agents.valid & (values < 0)
        count("negative_size", int(negative.sum()))
        if negative.any():
            sizes[name] = np.where(negative, 0.0, values)
    if not counts:
        return scene
    meta = dict(scene.meta)
    repaired = dict(meta.get("repaired", {}))
    for reason, n in counts.items():
        repaired[reason] = repaired.get(reason, 0) + n
    meta["repaired"] = repaired
    return dataclasses.replace(
        scene,
        agents=dataclasses.replace(agents, **sizes) if sizes else agents,
        lanes=tuple(lanes),
        signs=signs,
        meta=meta,
    )


def is_zero_length(points: np.ndarray) -> bool:
    """Whether a polyline has no length (every point the same)."""
    points = np.asarray(points, np.float64)
    return bool(np.all(np.abs(points - points[:1]) <= 1e-9))
