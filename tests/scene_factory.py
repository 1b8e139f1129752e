"""Random but valid ``Scene``s for property tests (numpy, seeded)."""

from __future__ import annotations

import dataclasses

import numpy as np

from hdgt_jax.enums import AgentType, LightState, SignType
from hdgt_jax.scene import Agents, Lane, Scene, Sign


def random_scene(
    seed: int,
    num_agents: int = 12,
    num_lanes: int = 8,
    num_signs: int = 6,
    num_history: int = 10,
    num_future: int = 30,
    extent_m: float = 80.0,
    missing_prob: float = 0.1,
) -> Scene:
    """A scene with random agents, lanes with random topology and signs, all in a
    ``extent_m`` box. Lanes come in pairs of parallel neighbours (left/right set)."""
    rng = np.random.default_rng(seed)
    t = num_history + num_future
    start = rng.uniform(-extent_m / 2, extent_m / 2, (num_agents, 1, 2))
    heading0 = rng.uniform(-np.pi, np.pi, (num_agents, 1))
    speed = rng.uniform(0.0, 12.0, (num_agents, 1))
    turn = rng.normal(0.0, 0.05, (num_agents, 1))
    steps = np.arange(t)[None, :] * 0.1
    heading = heading0 + turn * steps
    vel = np.stack([np.cos(heading), np.sin(heading)], -1) * speed[..., None]
    xy = start + np.cumsum(vel * 0.1, axis=1)
    valid = rng.random((num_agents, t)) > missing_prob
    is_target = np.zeros(num_agents, bool)
    is_target[rng.choice(num_agents, size=max(1, num_agents // 4), replace=False)] = True
    valid[is_target, num_history - 1] = True
    xy = np.where(valid[..., None], xy, np.nan)
    agents = Agents(
        ids=rng.permutation(10_000)[:num_agents].astype(np.int64),
        types=rng.choice([int(a) for a in AgentType], num_agents).astype(np.int32),
        xy=xy,
        vel=vel,
        heading=heading,
        length=np.full((num_agents, t), 4.5),
        width=np.full((num_agents, t), 1.9),
        valid=valid,
        is_target=is_target,
    )
    lanes = []
    for pair in range(num_lanes // 2):
        origin = rng.uniform(-extent_m / 2, extent_m / 2, 2)
        direction = rng.uniform(-np.pi, np.pi)
        length = rng.uniform(5.0, 70.0)
        n_pts = int(rng.integers(2, 30))
        s = np.sort(np.concatenate([[0.0, length], rng.uniform(0, length, n_pts - 2)]))
        bend = rng.normal(0, 0.002) * s**2
        base = np.stack([s, bend], -1)
        for side in (0, 1):
            pts = base + np.array([0.0, 3.5 * side])
            c, sn = np.cos(direction), np.sin(direction)
            pts = pts @ np.array([[c, sn], [-sn, c]]) + origin
            lane_id = 2 * pair + side
            lanes.append(
                Lane(
                    id=lane_id,
                    centerline=pts,
                    lane_type=int(rng.integers(0, 4)),
                    left=(lane_id + 1,) if side == 0 else (),
                    right=(lane_id - 1,) if side else (),
                    light=rng.choice([int(v) for v in LightState], num_history).astype(np.int32),
                    stop_controlled=bool(rng.random() < 0.2),
                )
            )
    ids = [lane.id for lane in lanes]
    lanes = [
        dataclasses.replace(
            lane,
            next=tuple(
                int(j) for j in rng.choice(ids, size=int(rng.integers(0, 3))) if j != lane.id
            ),
        )
        for lane in lanes
    ]
    prev = {lane.id: [] for lane in lanes}
    for lane in lanes:
        for j in set(lane.next):
            prev[j].append(lane.id)
    lanes = [
        dataclasses.replace(
            lane, next=tuple(sorted(set(lane.next))), prev=tuple(sorted(prev[lane.id]))
        )
        for lane in lanes
    ]
    signs = []
    for k in range(num_signs):
        sign_type = SignType(int(rng.integers(0, len(SignType))))
        center = rng.uniform(-extent_m / 2, extent_m / 2, 2)
        if sign_type.is_polygon:
            w, h = rng.uniform(1.0, 12.0, 2)
            pts = np.array([[-w, -h], [w, -h], [w, h], [-w, h]]) / 2
        else:
            n_pts = int(rng.integers(2, 15))
            pts = np.cumsum(rng.normal(0, 4.0, (n_pts, 2)), axis=0)
        a = rng.uniform(-np.pi, np.pi)
        c, sn = np.cos(a), np.sin(a)
        signs.append(
            Sign(
                id=100 + k,
                points=pts @ np.array([[c, sn], [-sn, c]]) + center,
                sign_type=int(sign_type),
            )
        )
    return Scene(
        scene_id=f"random-{seed}",
        dt=0.1,
        current_step=num_history - 1,
        agents=agents,
        lanes=tuple(lanes),
        signs=tuple(signs),
    )


def transform_scene(scene: Scene, rotation: float, translation) -> Scene:
    """The same scene after one rigid transform (rotate about the origin, then translate)."""
    c, s = np.cos(rotation), np.sin(rotation)
    rot = np.array([[c, -s], [s, c]])
    move = lambda p: np.asarray(p) @ rot.T + np.asarray(translation)
    a = scene.agents
    agents = dataclasses.replace(
        a, xy=move(a.xy), vel=np.asarray(a.vel) @ rot.T, heading=a.heading + rotation
    )
    lanes = tuple(
        dataclasses.replace(lane, centerline=move(lane.centerline)) for lane in scene.lanes
    )
    signs = tuple(dataclasses.replace(sign, points=move(sign.points)) for sign in scene.signs)
    return dataclasses.replace(scene, agents=agents, lanes=lanes, signs=signs)
