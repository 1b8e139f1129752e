"""A second traffic simulator, written apart from ``synthetic`` so that a recipe tuned on one
can be checked on data it has never seen the like of.

``synthetic`` builds junctions, roundabouts and ramps from lane graphs and drives them with the
Intelligent Driver Model at 5 Hz decisions, interpolated. This one shares none of that code or
its models:

* **Roads**: one corridor whose heading follows a random curvature profile (knots every
  ``KNOT_M``; a third of the roads straight), 1-3 lanes forward and 0-2 backward of a random
  width, cut into pieces of ``PIECE_M`` at the same stations; sometimes an exit lane that
  leaves the rightmost forward lane and an entry lane that joins it (tangent at the joint).
  Signs: road borders, a double yellow centre line on two-way roads, broken white lines
  between lanes of one direction, all cut at the piece stations.
* **Vehicles and cyclists**: a kinematic bicycle model steered by pure pursuit towards a point
  ``LOOKAHEAD_S * v`` (at least ``MIN_LOOKAHEAD_M``) ahead on the route, each driver with a
  lateral bias; speed by a constant-time-gap controller behind whatever is ahead in the
  driver's own frame (not along the route), limited by the curvature ahead, plus
  Ornstein-Uhlenbeck acceleration noise. Routes take the exit at random and some change
  lanes once (the route switches to the neighbour lane and pure pursuit bridges the gap).
  New vehicles enter at the lane starts during the recording; those that run off the end of
  their route leave it: tracks are partial, as in recorded data.
* **Pedestrians** walk along the sidewalks with a slowly wandering offset.
* **Observation**: 10 Hz states with tracker-like noise on position, velocity and yaw.

Scenes have INTERACTION's timing (10 observed + 30 future steps of 0.1 s) and are moved by a
random rotation. Scene ``index`` of ``(split, seed)`` is a function of those alone.

  python -m hdgt_jax.commands.export_dataset --format interaction --simulator kinematic --out DIR
"""

from __future__ import annotations

import dataclasses

import numpy as np

from hdgt_jax.enums import AgentType, LaneType, SignType
from hdgt_jax.scene import Agents, Lane, Scene, Sign

SPLITS = ("train", "val", "test")
NUM_HISTORY, NUM_FUTURE, DT = 10, 30, 0.1
WARMUP_STEPS = 40  # simulated before the first recorded step
ROAD_M = 220.0
PIECE_M = 30.0
KNOT_M = 40.0
DS = 1.0  # m, spacing of the route polylines
MIN_LOOKAHEAD_M, LOOKAHEAD_S = 4.0, 0.7
MAX_AGENTS = 40
PATH_POINTS = 400  # route points per agent (DS apart); longer routes are cut
MAX_TARGETS = 8
_SPLIT_IDS = {s: i for i, s in enumerate(SPLITS)}


@dataclasses.dataclass
class KinematicSource:
    """Scenes ``0 .. num_scenes - 1`` of the stream ``(split, seed)`` (like
    ``datasets.synthetic.SyntheticSource``)."""

    split: str
    num_scenes: int
    seed: int

    def __post_init__(self):
        if self.split not in _SPLIT_IDS:
            raise ValueError(f"kinematic: unknown split {self.split!r}; known: {list(SPLITS)}")
        if self.num_scenes < 1:
            raise ValueError(f"kinematic: num_scenes must be >= 1, got {self.num_scenes}")

    def __len__(self) -> int:
        return self.num_scenes

    def __getitem__(self, index: int) -> Scene:
        if not 0 <= index < self.num_scenes:
            raise IndexError(index)
        return make_scene(index, self.split, self.seed)


def make_scene(index: int, split: str = "train", seed: int = 0) -> Scene:
    """Scene ``index`` of the ``(split, seed)`` stream; validated, global frame, float64."""
    if int(index) < 0:
        raise ValueError(f"scene index must be >= 0, got {index}")
    scene_id = f"kinematic-{split}-{seed}-{int(index):06d}"
    rng = np.random.default_rng(np.random.SeedSequence([7, _SPLIT_IDS[split], seed, int(index)]))
    for _ in range(20):  # a draw without a fully observed vehicle is drawn again
        road = _road(rng)
        agents = _simulate(rng, road)
        if agents is not None:
            break
    else:
        raise ValueError(f"{scene_id}: no fully observed vehicle in 20 draws")
    angle = rng.uniform(-np.pi, np.pi)
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    move = lambda p: p @ rot.T  # noqa: E731
    agents = dataclasses.replace(
        agents, xy=move(agents.xy), vel=move(agents.vel), heading=agents.heading + angle
    )
    lanes = tuple(dataclasses.replace(x, centerline=move(x.centerline)) for x in road.lanes)
    signs = tuple(dataclasses.replace(x, points=move(x.points)) for x in road.signs)
    meta = {"num_dropped_agents": 0, "dropped": {}, "simulator": "kinematic"}
    return Scene(scene_id, DT, NUM_HISTORY - 1, agents, lanes, signs, meta).validate()


# ----------------------------------------------------------------------------------------
# Roads
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Road:
    lanes: tuple[Lane, ...]
    signs: tuple[Sign, ...]
    routes: list[tuple[np.ndarray, np.ndarray]]  # (points [P, 2], alternative or None)
    sidewalks: list[np.ndarray]
    width: float


def _resample(points: np.ndarray, spacing: float = DS) -> np.ndarray:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.linspace(0.0, cum[-1], max(int(round(cum[-1] / spacing)), 1) + 1)
    return np.stack([np.interp(s, cum, points[:, 0]), np.interp(s, cum, points[:, 1])], axis=1)


def _hermite(p0, h0, p1, h1, num: int = 60) -> np.ndarray:
    t = np.linspace(0.0, 1.0, num)[:, None]
    scale = np.linalg.norm(np.subtract(p1, p0))
    d0 = scale * np.array([np.cos(h0), np.sin(h0)])
    d1 = scale * np.array([np.cos(h1), np.sin(h1)])
    return (
        (2 * t**3 - 3 * t**2 + 1) * p0
        + (t**3 - 2 * t**2 + t) * d0
        + (-2 * t**3 + 3 * t**2) * p1
        + (t**3 - t**2) * d1
    )


def _spine(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Points [S, 2] every DS m and headings [S] of a corridor of ``ROAD_M``."""
    s = np.arange(0.0, ROAD_M + DS / 2, DS)
    knots = np.arange(0.0, ROAD_M + KNOT_M, KNOT_M)
    kappa = np.zeros_like(knots) if rng.random() < 1 / 3 else rng.uniform(-1, 1, knots.size) / 70
    heading = np.concatenate([[0.0], np.cumsum(np.interp(s[:-1], knots, kappa) * DS)])
    step = np.stack([np.cos(heading[:-1]), np.sin(heading[:-1])], axis=1) * DS
    return np.concatenate([np.zeros((1, 2)), np.cumsum(step, axis=0)]), heading


def _road(rng: np.random.Generator) -> _Road:
    spine, heading = _spine(rng)
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=1)  # left of the spine
    width = rng.uniform(3.0, 3.8)
    n_fwd, n_bwd = int(rng.integers(1, 4)), int(rng.integers(0, 3))
    gap = 0.3 if n_bwd else 0.0  # between the two directions
    cuts = np.arange(0, spine.shape[0], int(PIECE_M / DS))
    cuts[-1] = spine.shape[0] - 1
    lanes: dict[int, Lane] = {}
    routes: list[tuple[np.ndarray, np.ndarray | None]] = []
    full: dict[tuple[int, int], np.ndarray] = {}
    for direction, count in ((1, n_fwd), (2, n_bwd)):
        for k in range(count):  # k = 0 beside the centre line
            side = -1.0 if direction == 1 else 1.0
            line = spine + side * (gap / 2 + (k + 0.5) * width) * normal
            stations = cuts if direction == 1 else cuts[::-1]
            if direction == 2:
                line = line[::-1]
                stations = line.shape[0] - 1 - stations
            full[direction, k] = line
            for j in range(len(stations) - 1):
                lane_id = 1000 * direction + 100 * k + j
                lanes[lane_id] = Lane(
                    id=lane_id,
                    centerline=line[stations[j] : stations[j + 1] + 1],
                    lane_type=int(LaneType.SURFACE_STREET),
                    left=(lane_id - 100,) if k > 0 else (),
                    right=(lane_id + 100,) if k + 1 < count else (),
                    prev=(lane_id - 1,) if j > 0 else (),
                    next=(lane_id + 1,) if j + 2 < len(stations) else (),
                )
    right = full[1, n_fwd - 1]
    pieces = len(cuts) - 1
    if rng.random() < 0.5:  # an exit from the end of a middle piece of the rightmost lane
        j = int(rng.integers(3, pieces - 1))  # ends after the entry joins (cuts 1-2)
        at = cuts[j + 1]
        h = heading[at] - rng.uniform(0.35, 0.7)
        end = right[at] + rng.uniform(45, 65) * np.array([np.cos(h), np.sin(h)])
        curve = _hermite(right[at], heading[at], end, h)
        tail = end + np.outer(np.linspace(0, 30, 16)[1:], [np.cos(h), np.sin(h)])
        exit_line = _resample(np.concatenate([curve, tail]))
        main = 1000 + 100 * (n_fwd - 1) + j
        lanes[3000] = Lane(id=3000, centerline=exit_line, prev=(main,))
        lanes[main] = dataclasses.replace(lanes[main], next=(*lanes[main].next, 3000))
        routes.append((np.concatenate([right[: at + 1], exit_line[1:]]), None))
    if rng.random() < 0.4:  # an entry joining the start of an early piece of that lane
        j = int(rng.integers(1, 3))
        at = cuts[j]
        h = heading[at] + rng.uniform(0.3, 0.6)
        start = right[at] - rng.uniform(40, 60) * np.array([np.cos(h), np.sin(h)])
        entry_line = _resample(_hermite(start, h, right[at], heading[at]))
        main = 1000 + 100 * (n_fwd - 1) + j
        lanes[4000] = Lane(id=4000, centerline=entry_line, next=(main,))
        lanes[main] = dataclasses.replace(lanes[main], prev=(*lanes[main].prev, 4000))
        routes.append((np.concatenate([entry_line, right[at + 1 :]]), None))
    for (direction, k), line in full.items():
        neighbour = full.get((direction, k + 1))
        routes.append((line, neighbour))
    signs: list[np.ndarray] = []
    types: list[int] = []

    def add(line: np.ndarray, sign_type: SignType) -> None:
        for j in range(len(cuts) - 1):
            signs.append(line[cuts[j] : cuts[j + 1] + 1])
            types.append(int(sign_type))

    outer_right = -(gap / 2 + n_fwd * width + 0.3)
    outer_left = gap / 2 + n_bwd * width + 0.3 if n_bwd else 0.3
    add(spine + outer_right * normal, SignType.ROAD_EDGE)
    add(spine + outer_left * normal, SignType.ROAD_EDGE)
    if n_bwd:
        add(spine, SignType.LINE_DOUBLE_YELLOW)
    for k in range(1, n_fwd):
        add(spine - (gap / 2 + k * width) * normal, SignType.LINE_BROKEN_WHITE)
    for k in range(1, n_bwd):
        add(spine + (gap / 2 + k * width) * normal, SignType.LINE_BROKEN_WHITE)
    sidewalks = [spine + (outer_right - 2.0) * normal, spine + (outer_left + 2.0) * normal]
    return _Road(
        lanes=tuple(lanes[k] for k in sorted(lanes)),
        signs=tuple(
            Sign(id=i, points=p, sign_type=t)
            for i, (p, t) in enumerate(zip(signs, types, strict=True))
        ),
        routes=routes,
        sidewalks=sidewalks,
        width=width,
    )


# ----------------------------------------------------------------------------------------
# Traffic
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Agent:
    kind: int
    path: np.ndarray  # [PATH_POINTS, 2], DS apart, padded with its last point
    kappa: np.ndarray  # [PATH_POINTS]: the largest curvature over the next 30 m, 1/m
    end: int  # the path's last real point
    index: int  # nearest path point
    state: np.ndarray  # x, y, heading, speed
    v_des: float
    headway: float
    min_gap: float
    gain: float
    a_lat: float
    bias: float
    wheelbase: float
    length: float
    width: float
    noise: float = 0.0
    born: int = 0
    gone: int = 1 << 30


def _lane_change(line: np.ndarray, other: np.ndarray, at: int) -> np.ndarray:
    """``line`` up to point ``at``, then ``other`` from 20 m on (pure pursuit bridges it)."""
    return np.concatenate([line[: at + 1], other[min(at + 20, other.shape[0] - 1) :]])


def _padded(path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(path padded to PATH_POINTS, curvature over the next 30 m at each point)."""
    path = path[:PATH_POINTS]
    d = np.diff(path, axis=0)
    h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    turn = np.abs(np.diff(h)) / DS  # [P - 2]
    turn = np.concatenate([turn, np.zeros(PATH_POINTS + 32 - turn.size)])
    ahead = np.lib.stride_tricks.sliding_window_view(turn, 31)[:PATH_POINTS].max(axis=1)
    pad = np.repeat(path[-1:], PATH_POINTS - path.shape[0], axis=0)
    return np.concatenate([path, pad]), ahead


def _vehicle(rng, path, index, kind, born) -> _Agent:
    cyclist = kind == AgentType.CYCLIST
    v_des = rng.uniform(3.5, 6.5) if cyclist else rng.uniform(7.0, 17.0)
    d = path[min(index + 1, path.shape[0] - 1)] - path[max(index - 1, 0)]
    padded, kappa = _padded(path)
    return _Agent(
        kind=int(kind),
        path=padded,
        kappa=kappa,
        end=min(path.shape[0], PATH_POINTS) - 1,
        index=index,
        state=np.array([*path[index], np.arctan2(d[1], d[0]), v_des * rng.uniform(0.6, 1.0)]),
        v_des=v_des,
        headway=rng.uniform(0.9, 2.0),
        min_gap=rng.uniform(2.0, 4.0),
        gain=rng.uniform(0.3, 0.8),
        a_lat=rng.uniform(1.8, 3.2),
        bias=rng.uniform(-0.6, -0.3) if cyclist else rng.normal(0.0, 0.2),
        wheelbase=1.1 if cyclist else rng.uniform(2.5, 3.0),
        length=1.8 if cyclist else rng.uniform(3.8, 5.2),
        width=0.6 if cyclist else rng.uniform(1.7, 2.0),
        born=born,
    )


def _spawn_route(rng, road: _Road, start_only: bool) -> tuple[np.ndarray, int]:
    line, alternative = road.routes[int(rng.integers(len(road.routes)))]
    index = 0 if start_only else int(rng.integers(0, max(line.shape[0] - 60, 1)))
    if alternative is not None and alternative.shape == line.shape and rng.random() < 0.2:
        at = int(rng.integers(index + 10, index + 80))
        if at + 30 < line.shape[0]:
            line = _lane_change(line, alternative, at)
    return line, index


def _simulate(rng: np.random.Generator, road: _Road) -> Agents | None:
    steps = NUM_HISTORY + NUM_FUTURE
    agents: list[_Agent] = []
    for _ in range(int(rng.integers(8, 24))):
        path, index = _spawn_route(rng, road, start_only=False)
        kind = AgentType.CYCLIST if rng.random() < 0.08 else AgentType.VEHICLE
        agents.append(_vehicle(rng, path, index, kind, born=-WARMUP_STEPS))
    for _ in range(int(rng.integers(0, 5))):
        walk = road.sidewalks[int(rng.integers(2))]
        walk = walk if rng.random() < 0.5 else walk[::-1]
        a = _vehicle(rng, walk, int(rng.integers(0, walk.shape[0] - 40)), AgentType.CYCLIST, 0)
        a.kind, a.v_des, a.bias, a.wheelbase = (
            int(AgentType.PEDESTRIAN),
            rng.uniform(0.8, 1.6),
            0.0,
            0.3,
        )
        a.length = a.width = 0.6
        a.state[3] = a.v_des
        a.born = -WARMUP_STEPS
        agents.append(a)
    agents = _separate(agents)
    record = np.full((MAX_AGENTS, steps, 4), np.nan)
    for t in range(-WARMUP_STEPS, steps):
        live = [a for a in agents if a.born <= t < a.gone]
        _step(rng, live)
        for a in live:
            if a.index >= a.end - 2:
                a.gone = t + 1
        if t >= 0:
            for i, a in enumerate(agents[:MAX_AGENTS]):
                if a.born <= t < a.gone:
                    record[i, t] = a.state
        if len(agents) < MAX_AGENTS and rng.random() < 0.06:  # traffic entering the road
            path, _ = _spawn_route(rng, road, start_only=True)
            if all(np.linalg.norm(b.state[:2] - path[0]) > 15 for b in agents if b.gone > t):
                agents.append(_vehicle(rng, path, 0, AgentType.VEHICLE, born=t + 1))
    agents = agents[:MAX_AGENTS]
    n = len(agents)
    record = record[:n]
    valid = ~np.isnan(record[..., 0])
    keep = valid.any(axis=1)
    full = valid.all(axis=1) & np.array([a.kind == AgentType.VEHICLE for a in agents])
    if not full.any():
        return None
    record, valid, full = record[keep], valid[keep], full[keep]
    agents = [a for a, k in zip(agents, keep, strict=True) if k]
    n = len(agents)
    heading = record[..., 2] + rng.normal(0.0, 0.01, valid.shape)
    speed = record[..., 3]
    vel = speed[..., None] * np.stack([np.cos(record[..., 2]), np.sin(record[..., 2])], -1)
    vel = vel + rng.normal(0.0, 0.05, vel.shape)
    xy = record[..., :2] + rng.normal(0.0, 0.03, vel.shape)
    is_target = np.zeros(n, bool)
    is_target[np.flatnonzero(full)[:MAX_TARGETS]] = True
    sizes = np.array([[a.length, a.width] for a in agents])
    zero = lambda x: np.where(valid, x, 0.0)  # noqa: E731
    return Agents(
        ids=np.arange(1, n + 1, dtype=np.int64),
        types=np.array([a.kind for a in agents], np.int32),
        xy=np.where(valid[..., None], xy, 0.0),
        vel=np.where(valid[..., None], vel, 0.0),
        heading=zero(heading),
        length=zero(np.broadcast_to(sizes[:, :1], valid.shape)),
        width=zero(np.broadcast_to(sizes[:, 1:], valid.shape)),
        valid=valid,
        is_target=is_target,
    )


def _separate(agents: list[_Agent]) -> list[_Agent]:
    """Drops agents that start within 8 m of an earlier one on a similar heading."""
    kept: list[_Agent] = []
    for a in agents:
        if all(
            np.linalg.norm(a.state[:2] - b.state[:2])
            > (8.0 if a.kind != AgentType.PEDESTRIAN else 1.5)
            or abs(np.angle(np.exp(1j * (a.state[2] - b.state[2])))) > 1.0
            for b in kept
        ):
            kept.append(a)
    return kept


def _step(rng: np.random.Generator, live: list[_Agent]) -> None:
    """One DT of every live agent, vectorised over agents."""
    if not live:
        return
    x = np.stack([a.state for a in live])  # [N, 4]
    pos, heading, speed = x[:, :2], x[:, 2], x[:, 3]
    param = {
        name: np.array([getattr(a, name) for a in live], float)
        for name in ("length", "v_des", "headway", "min_gap", "gain", "a_lat", "bias")
    }
    wheelbase = np.array([a.wheelbase for a in live])
    # Leaders in each agent's own frame.
    d = pos[None, :, :] - pos[:, None, :]  # [i, j]
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    ahead = c * d[..., 0] + s * d[..., 1]
    side = -s * d[..., 0] + c * d[..., 1]
    same = np.cos(heading[None, :] - heading[:, None]) > 0.5
    road_user = np.array([a.kind != AgentType.PEDESTRIAN for a in live])
    blocks = (ahead > 0) & (np.abs(side) < 1.8) & same & road_user[None, :] & road_user[:, None]
    np.fill_diagonal(blocks, False)
    length = param["length"]
    gap = np.where(blocks, ahead - (length[:, None] + length[None, :]) / 2, np.inf)
    lead = np.argmin(gap, axis=1)
    rows = np.arange(len(live))
    lead_gap = gap[rows, lead]
    lead_speed = speed[lead] * np.cos(heading[lead] - heading)
    # Pure pursuit on each route.
    paths = np.stack([a.path for a in live])  # [N, P, 2]
    kappa = np.stack([a.kappa for a in live])  # [N, P]
    last = paths.shape[1] - 1
    index = np.array([a.index for a in live])
    window = np.minimum(index[:, None] + np.arange(20), last)
    near = np.linalg.norm(paths[rows[:, None], window] - pos[:, None], axis=-1)
    index = window[rows, np.argmin(near, axis=1)]
    look = np.maximum(MIN_LOOKAHEAD_M, LOOKAHEAD_S * speed)
    j = np.minimum(index + np.round(look / DS).astype(int), last)
    tangent = paths[rows, np.minimum(j + 1, last)] - paths[rows, j]
    norm = np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1) / norm
    target = paths[rows, j] + param["bias"][:, None] * normal - pos
    alpha = np.arctan2(target[:, 1], target[:, 0]) - heading
    dist = np.maximum(np.linalg.norm(target, axis=1), 1e-3)
    steer = np.clip(np.arctan2(2 * wheelbase * np.sin(alpha), dist), -0.6, 0.6)
    # Speed: the curvature over the next 30 m, then the gap to the leader, then noise.
    v_curve = np.sqrt(param["a_lat"] / np.maximum(kappa[rows, index], 1e-4))
    accel = param["gain"] * (np.minimum(param["v_des"], v_curve) - speed)
    follow = 0.25 * (lead_gap - param["min_gap"] - param["headway"] * speed) + 0.6 * (
        lead_speed - speed
    )
    accel = np.where(lead_gap < 60, np.minimum(accel, follow), accel)
    noise = np.array([a.noise for a in live])
    noise = noise - noise / 2.0 * DT + 0.4 * np.sqrt(DT) * rng.normal(size=len(live))
    accel = np.clip(accel + noise, -7.0, 2.5)
    v = np.maximum(speed + accel * DT, 0.0)
    new = np.stack(
        [
            pos[:, 0] + v * np.cos(heading) * DT,
            pos[:, 1] + v * np.sin(heading) * DT,
            heading + v / wheelbase * np.tan(steer) * DT,
            v,
        ],
        axis=1,
    )
    wander = rng.normal(0.0, 0.05, size=len(live))
    for i, a in enumerate(live):
        a.state, a.index, a.noise = new[i], int(index[i]), float(noise[i])
        if a.kind == AgentType.PEDESTRIAN:  # a slowly wandering offset from the walkway
            a.bias = float(np.clip(a.bias + wander[i], -1.0, 1.0))
