"""Seeded synthetic driving scenes: procedural road layouts and rule-based traffic.

The embedded default dataset of hdgt-jax (no download needed). Every scene is one of four
layouts, built in a layout frame centred on the origin and then moved by a random rigid
transform (any rotation, offsets of kilometres):

* ``road``: a straight or gently curved road, 2-3 lanes per direction, optional bike lanes,
  sidewalks and sometimes a mid-block crosswalk;
* ``intersection``: a 3- or 4-way junction, 1-2 lanes per arm, approach lanes branching into
  left / straight / right connectors, crosswalks on every arm, and either traffic lights (two
  phases, GO -> CAUTION -> STOP, left turns yield to oncoming traffic) or an all-way stop;
* ``roundabout``: a one-lane ring with 3-4 arms, entries yield to the ring;
* ``merge``: a highway with an on-ramp that yields to the right lane and an optional off-ramp.

Vehicles and cyclists follow random routes through the lane graph with the Intelligent Driver
Model: they keep their distance to whatever is ahead on their path (vehicles, cyclists,
pedestrians, crossing traffic), slow down for curves, stop at red lights, come to a full stop
at stop signs and wait at yield lines for a gap; a planned lane change happens only if the gap
in the target lane is safe. The route is drawn at random at every branch (turn, roundabout
exit, off-ramp, lane change), so one history has several futures. Pedestrians walk along
sidewalks and cross at crosswalks, some after waiting at the curb. Drivers decide every
``_DECISION_S``; the recorded steps in between are interpolated exactly.

Determinism: scene ``index`` of ``(split, seed)`` is a function of ``(index, split, seed, cfg)``
only. Nothing is written to disk.

Lane ids (the same scheme in every layout; see ``LaneRole``)::

    lane_id = 1000 * role + 100 * group + 10 * lane + piece

Junction arms are numbered by direction in the layout frame: arm ``k`` points along
``k * 90`` degrees before the random rotation, so an id names the same layout-relative lane in
every scene. ``lane`` counts from the median (0 = leftmost in the driving direction).
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable

import numpy as np

from hdgt_jax.enums import AgentType, LaneType, LightState, SignType
from hdgt_jax.scene import Agents, Lane, Scene, Sign

SPLITS: tuple[str, ...] = ("train", "val", "test")
LAYOUTS: tuple[str, ...] = ("road", "intersection", "roundabout", "merge")


class LaneRole(enum.IntEnum):
    """The thousands of a lane id (``lane_id // 1000``) and what the other digits mean."""

    APPROACH = 1  # towards a junction; group = arm; its end is the stop / yield line
    DEPARTURE = 2  # away from a junction; group = arm
    CONNECTOR = 3  # inside an intersection; group, lane = its approach lane; piece =
    #                (to_arm - from_arm) % 4: 1 right turn, 2 straight, 3 left turn
    RING = 4  # roundabout circle; group = segment, counter-clockwise
    ENTRY = 5  # approach -> ring; group = arm
    EXIT = 6  # ring -> departure; group = arm
    ROAD = 7  # through lane; group 0 forward / 1 backward; piece along the road
    RAMP = 8  # group 0 on-ramp, 1 off-ramp
    BIKE = 9  # bike lane; group 0 forward / 1 backward


def lane_id(role: LaneRole, group: int = 0, lane: int = 0, piece: int = 0) -> int:
    """The id of a synthetic lane (see the module docstring)."""
    return 1000 * int(role) + 100 * group + 10 * lane + piece


def lane_role(lane_id_: int) -> LaneRole:
    """The ``LaneRole`` encoded in a synthetic lane id."""
    return LaneRole(lane_id_ // 1000)


_COUNTS = ("num_history", "num_future", "max_agents", "max_targets")
_PROBABILITIES = (
    "cyclist_prob",
    "lane_change_prob",
    "missing_prob",
    "truncated_track_prob",
    "target_missing_prob",
)
_NON_NEGATIVE = (
    "warmup_s",
    "max_pedestrians",
    "position_noise_m",
    "heading_noise_rad",
    "velocity_noise_mps",
    "max_offset_m",
)


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """Knobs of the generator.

    Attributes:
      num_history: observed steps H (the current step is ``num_history - 1``).
      num_future: future steps F.
      dt: step length, s.
      warmup_s: simulated time before the first recorded step, s (traffic settles).
      layouts: ``(name, weight)`` pairs; names from ``LAYOUTS``, weights >= 0.
      max_agents: at most this many agents per scene (those nearest the layout centre).
      max_targets: 1..max_targets prediction targets per scene.
      target_types: ``AgentType`` values that may be targets.
      max_pedestrians: 0..max_pedestrians pedestrians where the layout has sidewalks.
      cyclist_prob: chance that an agent on a rightmost lane is a cyclist.
      lane_change_prob: chance that a vehicle's route contains a lane change.
      position_noise_m, heading_noise_rad, velocity_noise_mps: std of observation noise.
      missing_prob: chance that one step of a non-target agent is unobserved.
      truncated_track_prob: chance that a non-target track starts late or ends early.
      target_missing_prob: chance that one future step of a target is unobserved.
      max_offset_m: the layout is translated by up to this much along x and y.
    """

    num_history: int = 10
    num_future: int = 30
    dt: float = 0.1
    warmup_s: float = 1.5
    layouts: tuple[tuple[str, float], ...] = (
        ("road", 0.2),
        ("intersection", 0.4),
        ("roundabout", 0.2),
        ("merge", 0.2),
    )
    max_agents: int = 40
    max_targets: int = 8
    target_types: tuple[int, ...] = (int(AgentType.VEHICLE),)
    max_pedestrians: int = 6
    cyclist_prob: float = 0.05
    lane_change_prob: float = 0.3
    position_noise_m: float = 0.05
    heading_noise_rad: float = 0.01
    velocity_noise_mps: float = 0.05
    missing_prob: float = 0.03
    truncated_track_prob: float = 0.1
    target_missing_prob: float = 0.005
    max_offset_m: float = 3000.0

    def __post_init__(self):
        rules = [(name, "an integer >= 1", lambda v: v >= 1) for name in _COUNTS]
        rules += [(name, "in [0, 1]", lambda v: 0.0 <= v <= 1.0) for name in _PROBABILITIES]
        rules += [(name, ">= 0", lambda v: v >= 0) for name in _NON_NEGATIVE]
        rules += [("dt", "> 0", lambda v: v > 0)]
        for name, rule, ok in rules:
            if not ok(getattr(self, name)):
                raise ValueError(
                    f"SyntheticConfig.{name} must be {rule}, got {getattr(self, name)!r}"
                )
        unknown = [name for name, _ in self.layouts if name not in LAYOUTS]
        if unknown:
            raise ValueError(
                f"SyntheticConfig.layouts: unknown layout {unknown[0]!r}; known: {LAYOUTS}"
            )
        weights = [w for _, w in self.layouts]
        if not weights or min(weights) < 0 or sum(weights) <= 0:
            raise ValueError(
                f"SyntheticConfig.layouts: weights must be >= 0 with a positive sum, got {weights}"
            )
        known = {int(t) for t in AgentType}
        if not self.target_types or any(int(t) not in known for t in self.target_types):
            raise ValueError(
                f"SyntheticConfig.target_types: expected AgentType values, got {self.target_types}"
            )

    @property
    def num_steps(self) -> int:
        return self.num_history + self.num_future

    @property
    def map_radius_m(self) -> float:
        """Half the size of a layout: long horizons get longer roads."""
        return max(55.0, 10.0 * self.num_future * self.dt)


INTERACTION_LIKE = SyntheticConfig()
WAYMO_LIKE = SyntheticConfig(
    num_history=11,
    num_future=80,
    max_agents=64,
    target_types=(int(AgentType.VEHICLE), int(AgentType.PEDESTRIAN), int(AgentType.CYCLIST)),
    max_pedestrians=10,
    cyclist_prob=0.12,
)


def split_seed(split: str, seed: int) -> int:
    """The root seed of ``(split, seed)``; distinct splits never share a value."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
    if int(seed) < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    return len(SPLITS) * int(seed) + SPLITS.index(split)


def make_scene(
    index: int, split: str = "train", seed: int = 0, cfg: SyntheticConfig = INTERACTION_LIKE
) -> Scene:
    """Scene ``index`` of the ``(split, seed)`` stream; validated, global frame, float64."""
    if int(index) < 0:
        raise ValueError(f"scene index must be >= 0, got {index}")
    rng = np.random.default_rng(np.random.SeedSequence([split_seed(split, seed), int(index)]))
    scene_id = f"synthetic-{split}-{seed}-{int(index):06d}"
    # A draw can (rarely) leave no agent that may be a target; the next draw of the same
    # stream is used then, which keeps the scene a function of its index.
    for _ in range(_MAX_DRAWS):
        scene = _draw_scene(rng, cfg, scene_id)
        if scene is not None:
            return scene.validate()
    raise ValueError(
        f"{scene_id}: no scene with a prediction target in {_MAX_DRAWS} draws; "
        f"cfg.target_types={cfg.target_types} may exclude every agent"
    )


def generate(
    num_scenes: int, split: str = "train", seed: int = 0, cfg: SyntheticConfig = INTERACTION_LIKE
) -> list[Scene]:
    """Scenes ``0 .. num_scenes - 1`` of the ``(split, seed)`` stream."""
    if num_scenes < 0:
        raise ValueError(f"num_scenes must be >= 0, got {num_scenes}")
    return [make_scene(i, split, seed, cfg) for i in range(num_scenes)]


# ----------------------------------------------------------------------------------------
# Constants of the traffic model
# ----------------------------------------------------------------------------------------

_MAX_DRAWS = 20
_DS = 1.0  # m, spacing of lane centerlines and of the agents' path samples
_A_LAT = 3.0  # m/s^2, lateral acceleration drivers accept in curves
_B_ENVELOPE = 2.0  # m/s^2, deceleration with which drivers anticipate curves
_B_COMFORT = 2.0  # m/s^2, IDM comfortable deceleration
_S0 = 2.0  # m, IDM standstill gap (also to stop lines)
_A_MIN = -9.0  # m/s^2, hardest braking
_LOOKAHEAD = 16  # path samples searched for a leader
_DECISION_S = 0.2  # s, how often drivers update their acceleration (reaction time)
_STOP_DWELL_S = 1.0  # full stop at a stop sign before going
_STOP_CLEARANCE_S = 2.5  # s: a vehicle let into a junction blocks its lane's crossings
_CROSSWALK_WIDTH = 3.0  # m
_YIELD_GAP_S = 5.0  # s: at a yield line, accepted time gap to priority traffic
_YIELD_CLEARANCE = 3.2  # m: yield lines are where a lane is this far from the priority lanes

_LIGHT, _STOP, _YIELD = 1, 2, 3  # controls at a lane end


# ----------------------------------------------------------------------------------------
# Polylines
# ----------------------------------------------------------------------------------------


def _unit(angle) -> np.ndarray:
    return np.stack([np.cos(angle), np.sin(angle)], axis=-1)


def _cumlen(points: np.ndarray) -> np.ndarray:
    """Arc length at every point of a polyline [P, 2] -> [P]."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def _interp(points: np.ndarray, cum: np.ndarray, s) -> np.ndarray:
    """Points at arc lengths ``s [...]`` along a polyline with arc lengths ``cum``."""
    return np.stack([np.interp(s, cum, points[:, 0]), np.interp(s, cum, points[:, 1])], axis=-1)


def _resample(points: np.ndarray, spacing: float) -> np.ndarray:
    """Evenly spaced points (at most ``spacing`` apart), keeping both ends exactly."""
    cum = _cumlen(points)
    n = max(2, int(np.ceil(cum[-1] / spacing)) + 1)
    return _interp(points, cum, np.linspace(0.0, cum[-1], n))


def _offset(points: np.ndarray, d: float) -> np.ndarray:
    """The polyline shifted sideways by ``d`` metres (positive: to the left)."""
    tangent = np.gradient(points, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    return points + d * np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)


def _hermite(p0, h0: float, p1, h1: float) -> np.ndarray:
    """A smooth curve from ``p0`` (heading ``h0``) to ``p1`` (heading ``h1``), 1 m spacing."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    chord = np.linalg.norm(p1 - p0)
    # Tangents of 1.17 chords make a quarter turn close to a circular arc.
    m0, m1 = 1.17 * chord * _unit(h0), 1.17 * chord * _unit(h1)
    u = np.linspace(0.0, 1.0, max(8, int(2 * chord)))[:, None]
    pts = (
        (2 * u**3 - 3 * u**2 + 1) * p0
        + (u**3 - 2 * u**2 + u) * m0
        + (-2 * u**3 + 3 * u**2) * p1
        + (u**3 - u**2) * m1
    )
    return _resample(pts, _DS)


def _arc(radius: float, a0: float, a1: float) -> np.ndarray:
    """Circle points around the origin from angle ``a0`` to ``a1`` (rad), ~1 m apart."""
    n = max(2, int(np.ceil(radius * abs(a1 - a0) / _DS)) + 1)
    return radius * _unit(np.linspace(a0, a1, n))


def _spine(length: float, curvature: float) -> np.ndarray:
    """A road axis through the origin along +x: straight or of constant curvature."""
    s = np.linspace(-length / 2, length / 2, int(np.ceil(length / _DS)) + 1)
    if curvature == 0.0:
        return np.stack([s, np.zeros_like(s)], axis=1)
    theta = s * curvature
    return np.stack([np.sin(theta), 1.0 - np.cos(theta)], axis=1) / curvature


def _cut(points: np.ndarray, gaps: list[tuple[float, float]]) -> list[np.ndarray]:
    """The parts of a polyline outside the arc-length intervals ``gaps``."""
    cum = _cumlen(points)
    keep = np.ones(len(points), bool)
    for a, b in gaps:
        keep &= (cum < a) | (cum > b)
    breaks = np.flatnonzero(np.diff(keep.astype(int)) != 0) + 1
    return [
        p
        for p, k in zip(np.split(points, breaks), np.split(keep, breaks), strict=True)
        if k[0] and len(p) >= 2
    ]


# ----------------------------------------------------------------------------------------
# Maps (layout frame)
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass
class _LaneSpec:
    """A lane of a map under construction; ``control`` acts at its end."""

    id: int
    points: np.ndarray
    lane_type: int = int(LaneType.SURFACE_STREET)
    left: list[int] = dataclasses.field(default_factory=list)
    right: list[int] = dataclasses.field(default_factory=list)
    prev: list[int] = dataclasses.field(default_factory=list)
    next: list[int] = dataclasses.field(default_factory=list)
    control: int = 0  # _LIGHT / _STOP / _YIELD, 0 for none
    light_group: int = -1  # signal group of the lane (connectors: of their approach)
    junction: bool = False  # inside an intersection
    setback: float = 0.0  # m: vehicles stop this far before the lane end
    conflict_point: np.ndarray | None = None  # yield: where the priority stream passes
    priority: tuple[int, ...] = ()  # yield: lanes whose vehicles have the right of way
    cum: np.ndarray = dataclasses.field(init=False)  # arc length at each point, m

    def __post_init__(self):
        self.cum = _cumlen(self.points)

    @property
    def length(self) -> float:
        return float(self.cum[-1])

    def at(self, s) -> np.ndarray:
        return _interp(self.points, self.cum, s)


@dataclasses.dataclass
class _Map:
    """Lanes, signs and pedestrian paths of one layout, plus its traffic rules."""

    speed_range: tuple[float, float]  # desired speeds of vehicles, m/s
    lane_width: float
    lanes: dict[int, _LaneSpec] = dataclasses.field(default_factory=dict)
    signs: list[tuple[np.ndarray, int]] = dataclasses.field(default_factory=list)
    # Pedestrian paths and the arc length of their curb point (where some wait); inf: none.
    ped_paths: list[tuple[np.ndarray, float]] = dataclasses.field(default_factory=list)
    light_timing: tuple[float, float, float, float] | None = None  # green, yellow, red, offset
    num_light_groups: int = 0
    cyclists: bool = True  # cyclists share the vehicle lanes

    def add_lane(self, lid: int, points: np.ndarray, **fields) -> _LaneSpec:
        lane = _LaneSpec(lid, _resample(points, _DS), **fields)
        self.lanes[lid] = lane
        return lane

    def link(self, a: int, b: int) -> None:
        self.lanes[a].next.append(b)
        self.lanes[b].prev.append(a)

    def add_sign(self, points, sign_type: SignType) -> None:
        self.signs.append((np.asarray(points, float), int(sign_type)))

    def dense_index(self) -> dict[int, int]:
        """Lane id -> position in ``lanes`` (the lane index of the simulation's tables)."""
        return {lid: i for i, lid in enumerate(self.lanes)}

    def sources(self, bike: bool) -> list[int]:
        """Lanes where traffic enters the map (no predecessor)."""
        return [
            lane.id
            for lane in self.lanes.values()
            if not lane.prev and (lane.lane_type == LaneType.BIKE_LANE) == bike
        ]


def _add_lanes(
    m: _Map,
    spine: np.ndarray,
    n: int,
    width: float,
    forward: bool,
    role: LaneRole,
    group: int,
    piece: int = 0,
    offset0: float = 0.0,
    lane_type: int = int(LaneType.SURFACE_STREET),
) -> list[int]:
    """``n`` parallel lanes beside a spine: forward lanes on its right in its direction,
    backward lanes on its left against it; lane 0 is next to the spine."""
    side = -1.0 if forward else 1.0
    ids: list[int] = []
    for j in range(n):
        pts = _offset(spine, side * (offset0 + (j + 0.5) * width))
        lane = m.add_lane(
            lane_id(role, group, j, piece), pts if forward else pts[::-1], lane_type=lane_type
        )
        if ids:
            m.lanes[ids[-1]].right.append(lane.id)
            lane.left.append(ids[-1])
        ids.append(lane.id)
    return ids


def _add_lines(
    m: _Map,
    spine: np.ndarray,
    n_fwd: int,
    n_bwd: int,
    width: float,
    median: SignType,
    bike_width: float = 0.0,
    edge_sides=(-1, 1),
) -> None:
    """Painted lines and road edges of a road along ``spine`` (see ``_add_lanes``)."""
    if n_fwd and n_bwd:
        m.add_sign(spine, median)
    for n, side in ((n_fwd, -1), (n_bwd, 1)):
        for j in range(1, n):
            m.add_sign(_offset(spine, side * j * width), SignType.LINE_BROKEN_WHITE)
        if bike_width:
            m.add_sign(_offset(spine, side * n * width), SignType.LINE_SOLID_WHITE)
        if side in edge_sides:
            m.add_sign(_offset(spine, side * (n * width + bike_width)), SignType.ROAD_EDGE)


def _add_crosswalk(m: _Map, center, across, along, lo: float, hi: float) -> None:
    """A crosswalk over ``[lo, hi]`` metres along ``across`` from ``center``, and the two
    pedestrian paths over it (each comes 10 m along the sidewalk, waits at the curb)."""
    c, a, t = np.asarray(center, float), np.asarray(across, float), np.asarray(along, float)
    half = _CROSSWALK_WIDTH / 2
    m.add_sign(
        [
            c + (lo - 0.5) * a - half * t,
            c + (hi + 0.5) * a - half * t,
            c + (hi + 0.5) * a + half * t,
            c + (lo - 0.5) * a + half * t,
        ],
        SignType.CROSSWALK,
    )
    for start, end in ((hi + 0.8, lo - 0.8), (lo - 0.8, hi + 0.8)):
        out0, out1 = np.sign(start) * 1.5, np.sign(end) * 1.5
        path = np.array(
            [
                c + (start + out0) * a + 10 * t,
                c + (start + out0) * a,
                c + start * a,
                c + end * a,
                c + (end + out1) * a,
                c + (end + out1) * a + 10 * t,
            ]
        )
        m.ped_paths.append((path, float(_cumlen(path)[2])))


def _arm_point(phi: float, rho: float, lateral: float) -> np.ndarray:
    """A point of junction arm ``phi``: ``rho`` m out from the centre, ``lateral`` m to the
    left of the outward direction."""
    return rho * _unit(phi) + lateral * _unit(phi + np.pi / 2)


def _add_arm(
    m: _Map, k: int, phi: float, rho0: float, length: float, n: int, width: float, median: SignType
) -> None:
    """Arm ``k`` of a junction: ``n`` approach and ``n`` departure lanes, lines and edges."""
    spine = _resample(np.stack([rho0 * _unit(phi), (rho0 + length) * _unit(phi)]), _DS)
    _add_lanes(m, spine, n, width, True, LaneRole.DEPARTURE, k)
    _add_lanes(m, spine, n, width, False, LaneRole.APPROACH, k)
    _add_lines(m, spine, n, n, width, median)


def _clearance(m: _Map, points: np.ndarray, others: list[int]) -> np.ndarray:
    """Distance (m) from each point [P, 2] to the nearest point of the lanes ``others``."""
    other = np.vstack([m.lanes[lid].points for lid in others])
    return np.linalg.norm(points[:, None, :] - other[None, :, :], axis=-1).min(axis=1)


def _yield_setback(points: np.ndarray, clearance: np.ndarray) -> float:
    """Distance from the end of a yielding lane back to where it first comes closer than
    ``_YIELD_CLEARANCE`` to the priority lanes: a vehicle waiting there is out of the way."""
    close = np.flatnonzero(clearance < _YIELD_CLEARANCE)
    cum = _cumlen(points)
    return float(cum[-1] - cum[max(close[0] - 1, 0)]) if len(close) else 0.0


def _pick_arms(rng: np.random.Generator) -> list[int]:
    """Four arms, or three (a T-junction) a quarter of the time."""
    arms = [0, 1, 2, 3]
    if rng.random() < 0.25:
        arms.pop(int(rng.integers(4)))
    return arms


def _build_road(rng: np.random.Generator, radius: float) -> _Map:
    width = rng.uniform(3.2, 3.8)
    n_fwd, n_bwd = (int(n) for n in rng.integers(2, 4, size=2))
    curvature = 0.0 if rng.random() < 0.5 else rng.uniform(-1.0, 1.0) / 300.0
    bike = 1.6 if rng.random() < 0.4 else 0.0
    spine = _spine(2 * radius, curvature)
    m = _Map(speed_range=(10.0, 16.0), lane_width=width)
    _add_lanes(m, spine, n_fwd, width, True, LaneRole.ROAD, 0)
    _add_lanes(m, spine, n_bwd, width, False, LaneRole.ROAD, 1)
    if bike:
        bike_lane = int(LaneType.BIKE_LANE)
        _add_lanes(
            m, spine, 1, bike, True, LaneRole.BIKE, 0, offset0=n_fwd * width, lane_type=bike_lane
        )
        _add_lanes(
            m, spine, 1, bike, False, LaneRole.BIKE, 1, offset0=n_bwd * width, lane_type=bike_lane
        )
    median = SignType.LINE_DOUBLE_YELLOW if rng.random() < 0.5 else SignType.LINE_SOLID_YELLOW
    _add_lines(m, spine, n_fwd, n_bwd, width, median, bike)
    for n, side in ((n_fwd, -1), (n_bwd, 1)):
        walk = _offset(spine, side * (n * width + bike + 2.5))
        m.ped_paths += [(walk, np.inf), (walk[::-1].copy(), np.inf)]
    if rng.random() < 0.5:
        i = int(rng.uniform(0.3, 0.7) * len(spine))
        tangent = spine[i + 1] - spine[i]
        tangent /= np.linalg.norm(tangent)
        normal = np.array([-tangent[1], tangent[0]])
        _add_crosswalk(m, spine[i], normal, tangent, -(n_fwd * width + bike), n_bwd * width + bike)
    return m


def _build_intersection(rng: np.random.Generator, radius: float) -> _Map:
    width = rng.uniform(3.2, 3.7)
    arms = _pick_arms(rng)
    phi = {k: k * np.pi / 2 + rng.uniform(-0.08, 0.08) for k in arms}
    # Opposite arms are one road: the same number of lanes, so straight connectors never merge.
    axis_lanes = rng.integers(1, 3, size=2)
    lanes = {k: int(axis_lanes[k % 2]) for k in arms}
    r_box = max(lanes.values()) * width + 2.5
    r_stop = r_box + _CROSSWALK_WIDTH + 0.5
    m = _Map(speed_range=(8.0, 13.0), lane_width=width)
    signalised = rng.random() < 0.7
    if signalised:
        green = rng.uniform(8.0, 16.0)
        # Two phases: arms 0 and 2, then arms 1 and 3 (left turns yield to oncoming traffic).
        m.light_timing = (green, 3.0, 1.5, rng.uniform(0.0, 2 * (green + 4.5)))
        m.num_light_groups = 2
    for k in arms:
        _add_arm(
            m, k, phi[k], r_stop, radius - r_stop, lanes[k], width, SignType.LINE_DOUBLE_YELLOW
        )
        for i in range(lanes[k]):
            approach = m.lanes[lane_id(LaneRole.APPROACH, k, i)]
            approach.control = _LIGHT if signalised else _STOP
            approach.light_group = k % 2
        lat_in, lat_out = lanes[k] * width, -lanes[k] * width
        _add_crosswalk(
            m,
            (r_box + _CROSSWALK_WIDTH / 2) * _unit(phi[k]),
            _unit(phi[k] + np.pi / 2),
            _unit(phi[k]),
            lat_out,
            lat_in,
        )
        if not signalised:
            c = _arm_point(phi[k], r_stop + 1.0, lat_in + 1.0)
            m.add_sign(c + 0.3 * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]), SignType.STOP_SIGN)
    _add_connectors(m, arms, phi, lanes)
    if signalised:
        _add_left_turn_yields(m, arms, lanes)
    _add_corner_curbs(m, arms, phi, lanes, width, r_stop)
    return m


def _turns(i: int, n: int) -> tuple[int, ...]:
    """Turns (1 right, 2 straight, 3 left) allowed from approach lane ``i`` of ``n``."""
    if n == 1:
        return (1, 2, 3)
    return (2, 3) if i == 0 else (1, 2)


def _add_connectors(m: _Map, arms: list[int], phi: dict, lanes: dict) -> None:
    for k in arms:
        for i in range(lanes[k]):
            approach = m.lanes[lane_id(LaneRole.APPROACH, k, i)]
            for turn in _turns(i, lanes[k]):
                to = (k + turn) % 4
                if to not in arms:
                    continue
                j = {1: lanes[to] - 1, 2: i, 3: 0}[turn]  # departure lane
                departure = m.lanes[lane_id(LaneRole.DEPARTURE, to, j)]
                pts = _hermite(approach.points[-1], phi[k] + np.pi, departure.points[0], phi[to])
                c = m.add_lane(
                    lane_id(LaneRole.CONNECTOR, k, i, turn),
                    pts,
                    junction=True,
                    light_group=approach.light_group,
                )
                m.link(approach.id, c.id)
                m.link(c.id, departure.id)


def _add_left_turn_yields(m: _Map, arms: list[int], lanes: dict) -> None:
    """Permissive left turns: a left-turn connector yields (inside the junction, before it
    crosses) to oncoming traffic going straight or turning right into the same lane."""
    for k in arms:
        oncoming = (k + 2) % 4
        left = m.lanes.get(lane_id(LaneRole.CONNECTOR, k, 0, 3))
        if oncoming not in arms or left is None:
            continue
        approaches = [lane_id(LaneRole.APPROACH, oncoming, i) for i in range(lanes[oncoming])]
        conflicting = [
            c
            for a in approaches
            for c in m.lanes[a].next
            if c % 10 == 2 or (c % 10 == 1 and m.lanes[c].next == left.next)
        ]
        clearance = _clearance(m, left.points, conflicting)
        left.control = _YIELD
        left.setback = _yield_setback(left.points, clearance)
        left.conflict_point = left.points[np.argmin(clearance)]  # where the paths cross
        left.priority = (*approaches, *conflicting)


def _add_corner_curbs(
    m: _Map, arms: list[int], phi: dict, lanes: dict, width: float, r_stop: float
) -> None:
    """Road edges around the junction box, from each arm to the next one counter-clockwise
    (across the mouth of a missing arm)."""
    for idx, k in enumerate(arms):
        nxt = arms[(idx + 1) % len(arms)]
        p = _arm_point(phi[k], r_stop, lanes[k] * width)
        q = _arm_point(phi[nxt], r_stop, -lanes[nxt] * width)
        if nxt == (k + 1) % 4:
            m.add_sign(_hermite(p, phi[k] + np.pi, q, phi[nxt]), SignType.ROAD_EDGE)
        else:
            corners = [
                r_stop * (_unit(a * np.pi / 2) + _unit((a + 1) * np.pi / 2))
                for a in range(k, k + (nxt - k) % 4)
            ]
            m.add_sign(np.array([p, *corners, q]), SignType.ROAD_EDGE)


def _build_roundabout(rng: np.random.Generator, radius: float) -> _Map:
    width = rng.uniform(3.4, 4.0)
    ring_r = rng.uniform(14.0, 22.0)
    delta = rng.uniform(0.35, 0.5)  # rad between an arm's axis and its entry / exit node
    arms = _pick_arms(rng)
    phi = {k: k * np.pi / 2 + rng.uniform(-0.1, 0.1) for k in arms}
    rho0 = ring_r + 12.0
    m = _Map(speed_range=(7.0, 11.0), lane_width=width)
    # Ring nodes counter-clockwise: each arm's exit, then its entry.
    nodes = sorted(
        [(phi[k] - delta, "exit", k) for k in arms] + [(phi[k] + delta, "entry", k) for k in arms]
    )
    seg_ids = [lane_id(LaneRole.RING, i) for i in range(len(nodes))]
    for i, (a, _, _) in enumerate(nodes):
        b = nodes[(i + 1) % len(nodes)][0] + (2 * np.pi if i + 1 == len(nodes) else 0.0)
        m.add_lane(seg_ids[i], _arc(ring_r, a, b))
    for i in range(len(nodes)):
        m.link(seg_ids[i - 1], seg_ids[i])
    for i, (a, kind, k) in enumerate(nodes):
        if kind == "entry":
            pts = _hermite(
                _arm_point(phi[k], rho0, width / 2),
                phi[k] + np.pi,
                ring_r * _unit(a),
                a + np.pi / 2,
            )
            priority = (seg_ids[i - 1], seg_ids[i - 2])
            entry = m.add_lane(
                lane_id(LaneRole.ENTRY, k),
                pts,
                control=_YIELD,
                setback=_yield_setback(pts, _clearance(m, pts, [*priority, seg_ids[i]])),
                conflict_point=ring_r * _unit(a),
                priority=priority,
            )
            m.link(entry.id, seg_ids[i])
        else:
            departure_start = _arm_point(phi[k], rho0, -width / 2)
            exit_ = m.add_lane(
                lane_id(LaneRole.EXIT, k),
                _hermite(ring_r * _unit(a), a + np.pi / 2, departure_start, phi[k]),
            )
            m.link(seg_ids[i - 1], exit_.id)
    for k in arms:
        _add_arm(m, k, phi[k], rho0, radius - rho0, 1, width, SignType.LINE_SOLID_YELLOW)
        m.link(lane_id(LaneRole.APPROACH, k), lane_id(LaneRole.ENTRY, k))
        m.link(lane_id(LaneRole.EXIT, k), lane_id(LaneRole.DEPARTURE, k))
        _add_crosswalk(
            m, (rho0 + 4.0) * _unit(phi[k]), _unit(phi[k] + np.pi / 2), _unit(phi[k]), -width, width
        )
    m.add_sign(_arc(ring_r - width / 2 - 1.0, 0.0, 2 * np.pi), SignType.ROAD_EDGE_MEDIAN)
    outer = ring_r + width / 2 + 1.0
    for idx, k in enumerate(arms):
        nxt = arms[(idx + 1) % len(arms)]
        b = phi[nxt] + (2 * np.pi if idx + 1 == len(arms) else 0.0)
        a0, a1 = phi[k] + delta + 0.3, b - delta - 0.3
        m.add_sign(
            np.vstack(
                [
                    _hermite(
                        _arm_point(phi[k], rho0, width),
                        phi[k] + np.pi,
                        outer * _unit(a0),
                        a0 + np.pi / 2,
                    ),
                    _arc(outer, a0, a1),
                    _hermite(
                        outer * _unit(a1),
                        a1 + np.pi / 2,
                        _arm_point(phi[nxt], rho0, -width),
                        phi[nxt],
                    ),
                ]
            ),
            SignType.ROAD_EDGE,
        )
    return m


def _build_merge(rng: np.random.Generator, radius: float) -> _Map:
    width = rng.uniform(3.4, 3.8)
    n_fwd = int(rng.integers(2, 4))
    n_bwd = 2 if rng.random() < 0.5 else 0
    spine = _spine(2.6 * radius, 0.0 if rng.random() < 0.6 else rng.uniform(-1.0, 1.0) / 400.0)
    cum = _cumlen(spine)
    s_merge = rng.uniform(0.3, 0.4) * cum[-1]
    s_diverge = rng.uniform(0.6, 0.7) * cum[-1] if rng.random() < 0.7 else None
    cuts = [0.0, s_merge, *([s_diverge] if s_diverge else []), cum[-1]]
    m = _Map(speed_range=(13.0, 20.0), lane_width=width, cyclists=False)
    for p in range(len(cuts) - 1):
        piece = spine[(cum >= cuts[p] - 1e-9) & (cum <= cuts[p + 1] + 1e-9)]
        piece = _resample(
            np.vstack([_interp(spine, cum, cuts[p]), piece, _interp(spine, cum, cuts[p + 1])]), _DS
        )
        _add_lanes(m, piece, n_fwd, width, True, LaneRole.ROAD, 0, piece=p)
        for j in range(n_fwd if p else 0):
            m.link(lane_id(LaneRole.ROAD, 0, j, p - 1), lane_id(LaneRole.ROAD, 0, j, p))
    _add_lanes(m, spine, n_bwd, width, False, LaneRole.ROAD, 1)
    median = SignType.ROAD_EDGE_MEDIAN if rng.random() < 0.5 else SignType.LINE_DOUBLE_YELLOW
    _add_lines(m, spine, n_fwd, n_bwd, width, median, edge_sides=(1,) if n_bwd else ())
    if not n_bwd:
        m.add_sign(spine, SignType.ROAD_EDGE)
    gaps = [(s_merge - 55.0, s_merge)] + ([(s_diverge, s_diverge + 55.0)] if s_diverge else [])
    for part in _cut(_offset(spine, -n_fwd * width), gaps):
        m.add_sign(part, SignType.ROAD_EDGE)

    right = n_fwd - 1
    _add_ramp(
        m,
        lane_id(LaneRole.ROAD, 0, right, 1),
        width,
        on=True,
        priority=(lane_id(LaneRole.ROAD, 0, right, 0),),
    )
    if s_diverge:
        _add_ramp(m, lane_id(LaneRole.ROAD, 0, right, 1), width, on=False)
    return m


def _add_ramp(m: _Map, road: int, width: float, on: bool, priority: tuple[int, ...] = ()) -> None:
    """An on-ramp joining the start of lane ``road`` from the right (yielding to the lanes
    ``priority``), or an off-ramp leaving its end to the right; with its road edges."""
    lane = m.lanes[road]
    end = lane.points[0] if on else lane.points[-1]
    step = lane.points[1] - lane.points[0] if on else lane.points[-1] - lane.points[-2]
    h = float(np.arctan2(step[1], step[0]))
    # 55 m along the road and 10 m to its right, 25 m of straight lane beyond that.
    far = end + (-55.0 if on else 55.0) * _unit(h) - 10.0 * _unit(h + np.pi / 2)
    slant = h + 0.18 if on else h - 0.18
    if on:
        pts = _resample(np.vstack([far - 25.0 * _unit(slant), _hermite(far, slant, end, h)]), _DS)
        clearance = _clearance(m, pts, [*priority, road])
        ramp = m.add_lane(
            lane_id(LaneRole.RAMP, 0),
            pts,
            control=_YIELD,
            setback=_yield_setback(pts, clearance),
            conflict_point=end,
            priority=priority,
        )
        m.link(ramp.id, road)
    else:
        pts = np.vstack([_hermite(end, h, far, slant), far + 25.0 * _unit(slant)])
        ramp = m.add_lane(lane_id(LaneRole.RAMP, 1), pts)
        m.link(road, ramp.id)
    # The edge between ramp and road stops where they meet.
    m.add_sign(_offset(ramp.points, -width / 2), SignType.ROAD_EDGE)
    near_road = (ramp.length - 30.0, np.inf) if on else (0.0, 30.0)
    for part in _cut(_offset(ramp.points, width / 2), [near_road]):
        m.add_sign(part, SignType.ROAD_EDGE)


_BUILDERS: dict[str, Callable[[np.random.Generator, float], _Map]] = {
    "road": _build_road,
    "intersection": _build_intersection,
    "roundabout": _build_roundabout,
    "merge": _build_merge,
}


def _light_states(m: _Map, times: np.ndarray) -> np.ndarray:
    """``LightState`` of every signal group at ``times`` (s) -> int32 [max(G, 1), T].

    The groups get GO one after the other, each followed by CAUTION and an all-red time.
    """
    if m.light_timing is None:
        return np.full((1, len(times)), int(LightState.UNKNOWN), np.int32)
    green, yellow, red, offset = m.light_timing
    slot = green + yellow + red
    cycle = slot * m.num_light_groups
    local = (times[None, :] + offset - slot * np.arange(m.num_light_groups)[:, None]) % cycle
    return np.where(
        local < green,
        int(LightState.GO),
        np.where(local < green + yellow, int(LightState.CAUTION), int(LightState.STOP)),
    ).astype(np.int32)


# ----------------------------------------------------------------------------------------
# Routes and paths
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Seg:
    """A stretch ``[s0, s1]`` of one lane; with ``to`` set, a lane change that blends into
    stretch ``[b0, b1]`` of lane ``to``."""

    lane: int
    s0: float
    s1: float
    to: int = -1
    b0: float = 0.0
    b1: float = 0.0


@dataclasses.dataclass
class _Path:
    """An actor's path sampled every ``_DS`` metres (M samples) and what lies along it."""

    xy: np.ndarray  # [M, 2]
    heading: np.ndarray  # [M] rad, unwrapped
    v_allow: np.ndarray  # [M] m/s: curve speed limit, anticipated with _B_ENVELOPE
    map_length: float  # m of the path on the map (the rest is a straight extension)
    controls: list[tuple[float, int, int]] = dataclasses.field(default_factory=list)
    seg_end: list[float] = dataclasses.field(default_factory=list)  # m, end of each lane
    seg_lane: list[int] = dataclasses.field(default_factory=list)  # lane id of each stretch

    def seg_at(self, s: float) -> int:
        """Index of the route stretch at ``s``; ``len(seg_end)`` on the extension."""
        return int(np.searchsorted(self.seg_end, s, side="right"))


def _random_route(
    rng: np.random.Generator,
    m: _Map,
    start: int,
    min_length: float,
    window: tuple[float, float],
    lane_change: bool,
) -> tuple[list[_Seg], list[_Seg] | None]:
    """A random route from the start of lane ``start``, at least ``min_length`` m unless the
    map ends: a uniform choice at every branch and, if ``lane_change``, one lane change
    starting inside ``window`` (m along the route). With a lane change, also returns the route
    that keeps the lane instead; both are identical up to the start of the change."""
    segs = _walk(rng, m, m.lanes[start], 0.0, 0.0, min_length, window, lane_change)
    change = _change_index(segs)
    if change is None:
        return segs, None
    before = segs[change - 1]  # the stretch of the old lane up to the change
    travelled = sum(seg.s1 - seg.s0 for seg in segs[: change - 1])
    keep = segs[: change - 1] + _walk(
        rng, m, m.lanes[before.lane], before.s0, travelled, min_length, window, False
    )
    return segs, keep


def _change_index(segs: list[_Seg]) -> int | None:
    """Index of the lane-change stretch of a route, if any."""
    return next((r for r, seg in enumerate(segs) if seg.to >= 0), None)


def _walk(
    rng: np.random.Generator,
    m: _Map,
    lane: _LaneSpec,
    s0: float,
    travelled: float,
    min_length: float,
    window: tuple[float, float],
    lane_change: bool,
) -> list[_Seg]:
    """Continues a random route from arc length ``s0`` of ``lane``, ``travelled`` m in."""
    segs: list[_Seg] = []
    while True:
        change = (
            _lane_change(rng, m, lane, s0, window[0] - travelled, window[1] - travelled)
            if lane_change
            else None
        )
        if change is not None:
            segs += change
            travelled += change[1].s1 - s0
            lane, s0, lane_change = m.lanes[change[1].to], change[1].b1, False
            continue
        segs.append(_Seg(lane.id, s0, lane.length))
        travelled += lane.length - s0
        if travelled >= min_length or not lane.next:
            return segs
        lane, s0 = m.lanes[int(rng.choice(lane.next))], 0.0


def _lane_change(
    rng: np.random.Generator, m: _Map, lane: _LaneSpec, s0: float, lo: float, hi: float
) -> tuple[_Seg, _Seg] | None:
    """A lane change to a random neighbour starting in ``[lo, hi]`` (m from ``s0``)."""
    neighbours = lane.left + lane.right
    if not neighbours:
        return None
    target = m.lanes[int(rng.choice(neighbours))]
    span = rng.uniform(30.0, 55.0)
    a, b = max(s0 + 1.0, s0 + lo), min(lane.length - span - 2.0, s0 + hi)
    if b <= a:
        return None
    s = rng.uniform(a, b)
    # Neighbours are offsets of one spine with aligned ends: arc lengths scale.
    scale = target.length / lane.length
    return (
        _Seg(lane.id, s0, s),
        _Seg(lane.id, s, s + span, target.id, s * scale, (s + span) * scale),
    )


def _seg_points(m: _Map, seg: _Seg) -> np.ndarray:
    n = max(2, int(np.ceil((seg.s1 - seg.s0) / _DS)) + 1)
    pts = m.lanes[seg.lane].at(np.linspace(seg.s0, seg.s1, n))
    if seg.to < 0:
        return pts
    u = np.linspace(0.0, 1.0, n)[:, None]
    blend = u**3 * (10 - 15 * u + 6 * u**2)  # quintic: no lateral jerk at either end
    return (1 - blend) * pts + blend * m.lanes[seg.to].at(np.linspace(seg.b0, seg.b1, n))


def _route_path(
    m: _Map, segs: list[_Seg], lateral: float, extend: float, index: dict[int, int]
) -> _Path:
    """The path along a route, shifted ``lateral`` m to the left, with its controls.

    A control's reference is its light group (lights), the dense ``index`` of the yielding
    lane (yield lines) or of the lane taken after the line (stop signs)."""
    pieces = [_seg_points(m, seg) for seg in segs]
    lengths = np.cumsum([_cumlen(p)[-1] for p in pieces])
    pts = np.vstack(pieces)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6])
    pts = pts[keep]
    if lateral:
        pts = _offset(pts, lateral)
    path = _sample_path(pts, extend)
    for r, (seg, end) in enumerate(zip(segs, lengths, strict=True)):
        lane = m.lanes[seg.lane]
        path.seg_end.append(float(end))
        path.seg_lane.append(seg.lane)
        if lane.control and seg.to < 0 and seg.s1 >= lane.length - 1e-6:
            after = segs[r + 1].lane if r + 1 < len(segs) else lane.id
            ref = {_LIGHT: lane.light_group, _YIELD: index[lane.id], _STOP: index[after]}
            path.controls.append((float(end) - lane.setback, lane.control, ref[lane.control]))
    return path


def _sample_path(points: np.ndarray, extend: float) -> _Path:
    """Samples a polyline (plus a straight extension of ``extend`` m) every ``_DS`` m."""
    d = points[-1] - points[-2]
    pts = np.vstack([points, points[-1] + extend * d / np.linalg.norm(d)])
    cum = _cumlen(pts)
    grid = np.arange(int(cum[-1] // _DS) + 1) * _DS
    xy = _interp(pts, cum, grid)
    step = np.diff(xy, axis=0)
    heading = np.unwrap(np.arctan2(step[:, 1], step[:, 0]))
    heading = np.append(heading, heading[-1])
    curvature = np.convolve(np.gradient(heading) / _DS, np.ones(5) / 5, mode="same")
    v_cap = np.minimum(np.sqrt(_A_LAT / np.maximum(np.abs(curvature), 1e-6)), 40.0)
    # v_allow(s) = min over s' >= s of sqrt(v_cap(s')^2 + 2 b (s' - s)): a suffix minimum.
    g = v_cap**2 + 2 * _B_ENVELOPE * grid
    v_allow = np.sqrt(
        np.maximum(np.minimum.accumulate(g[::-1])[::-1] - 2 * _B_ENVELOPE * grid, 0.0)
    )
    return _Path(xy, heading, v_allow, float(cum[-2]))


# ----------------------------------------------------------------------------------------
# Actors
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Actor:
    type: int
    length: float
    width: float
    path: _Path
    s: float  # m along the path at the start of the simulation
    v: float  # m/s
    v_des: float
    a_max: float = 1.5
    headway: float = 1.5  # s
    curb_s: float = np.inf  # pedestrians: wait point along the path
    release_t: float = 0.0  # pedestrians: s of simulated time before crossing
    # A planned lane change starts at ``decide_s`` m along the path if the gap in the target
    # lane (on the ``side``: +1 left, -1 right) is safe then; else the actor takes
    # ``keep_path``, which is identical up to that point.
    keep_path: _Path | None = None
    decide_s: float = np.inf
    side: float = 0.0


def _draw_style(rng: np.random.Generator, m: _Map, cyclist: bool) -> dict:
    """Size and driving style of a vehicle or cyclist."""
    if cyclist:
        return dict(
            type=int(AgentType.CYCLIST),
            length=rng.uniform(1.6, 1.9),
            width=rng.uniform(0.5, 0.7),
            v_des=rng.uniform(3.0, 6.0),
            a_max=rng.uniform(0.8, 1.2),
            headway=rng.uniform(1.0, 1.5),
        )
    v_des = rng.uniform(*m.speed_range)
    if rng.random() < 0.07:  # trucks and buses
        return dict(
            type=int(AgentType.VEHICLE),
            length=rng.uniform(7.0, 12.0),
            width=rng.uniform(2.3, 2.6),
            v_des=0.85 * v_des,
            a_max=rng.uniform(0.7, 1.0),
            headway=rng.uniform(1.5, 2.2),
        )
    return dict(
        type=int(AgentType.VEHICLE),
        length=float(np.clip(rng.normal(4.6, 0.3), 3.8, 5.4)),
        width=float(np.clip(rng.normal(1.85, 0.08), 1.6, 2.1)),
        v_des=v_des,
        a_max=rng.uniform(1.5, 2.5),
        headway=rng.uniform(1.0, 1.8),
    )


def _spawn_followers(
    rng: np.random.Generator,
    m: _Map,
    cfg: SyntheticConfig,
    budget: float,
    index: dict[int, int],
) -> list[_Actor]:
    """Platoons entering at every source lane, spread along their routes over the map."""
    spacing = rng.uniform(10.0, 35.0)  # m, mean free gap in this scene
    actors: list[_Actor] = []
    paths: dict[tuple, _Path] = {}  # many vehicles share a route

    def path_of(segs: list[_Seg], lateral: float) -> _Path:
        key = (tuple(segs), lateral)
        if key not in paths:
            paths[key] = _route_path(m, segs, lateral, budget, index)
        return paths[key]

    for src in m.sources(bike=False) + m.sources(bike=True):
        s = rng.uniform(0.0, spacing)
        while (actor := _follower_at(rng, m, cfg, src, s, budget, path_of)) is not None:
            actors.append(actor)
            s += actor.length + 3.0 + rng.exponential(spacing)
    return actors


def _follower_at(
    rng: np.random.Generator,
    m: _Map,
    cfg: SyntheticConfig,
    src: int,
    s: float,
    budget: float,
    path_of: Callable[[list[_Seg], float], _Path],
) -> _Actor | None:
    """A vehicle or cyclist ``s`` m along a random route from lane ``src``; None where that
    route has left the map."""
    bike = m.lanes[src].lane_type == LaneType.BIKE_LANE
    rightmost = not m.lanes[src].right
    cyclist = bike or (m.cyclists and rightmost and rng.random() < cfg.cyclist_prob)
    style = _draw_style(rng, m, cyclist)
    lane_change = not cyclist and rng.random() < cfg.lane_change_prob
    segs, keep = _random_route(rng, m, src, s + budget, (s + 3.0, s + 0.6 * budget), lane_change)
    # Cyclists sharing a lane keep to its right side.
    path = path_of(segs, -(m.lane_width / 2 - 0.6) if cyclist and not bike else 0.0)
    if s > path.map_length - 3.0:
        return None
    actor = _Actor(path=path, s=s, v=style["v_des"] * rng.uniform(0.7, 1.0), **style)
    change = _change_index(segs)
    if keep is not None and s < path.seg_end[change - 1]:
        actor.keep_path = path_of(keep, 0.0)
        actor.decide_s = path.seg_end[change - 1]
        actor.side = 1.0 if segs[change].to in m.lanes[segs[change].lane].left else -1.0
    return actor


def _spawn_pedestrians(
    rng: np.random.Generator, m: _Map, cfg: SyntheticConfig, budget: float
) -> list[_Actor]:
    """Walkers along the map's pedestrian paths; some stand still (on the sidewalk), some wait
    at the curb before crossing."""
    if not m.ped_paths or cfg.max_pedestrians == 0:
        return []
    actors = []
    for _ in range(int(rng.integers(0, cfg.max_pedestrians + 1))):
        points, curb = m.ped_paths[int(rng.integers(len(m.ped_paths)))]
        path = _sample_path(points, budget)
        standing = rng.random() < 0.15
        waiting = np.isfinite(curb) and (standing or rng.random() < 0.6)
        s = rng.uniform(0.0, curb) if waiting else rng.uniform(0.0, 0.8 * path.map_length)
        v_des = 0.0 if standing else rng.uniform(1.0, 1.6)
        release = rng.uniform(0.0, 8.0) if rng.random() < 0.5 else 0.0
        actors.append(
            _Actor(
                type=int(AgentType.PEDESTRIAN),
                length=0.5,
                width=0.5,
                path=path,
                s=s,
                v=v_des,
                v_des=v_des,
                curb_s=curb,
                release_t=release,
            )
        )
    return actors


def _pose_of(actor: _Actor) -> tuple[np.ndarray, float]:
    k = min(int(actor.s / _DS), len(actor.path.xy) - 2)
    f = actor.s / _DS - k
    return (
        (1 - f) * actor.path.xy[k] + f * actor.path.xy[k + 1],
        float((1 - f) * actor.path.heading[k] + f * actor.path.heading[k + 1]),
    )


def _admit(m: _Map, followers: list[_Actor], lights0: np.ndarray) -> list[_Actor]:
    """Drops followers that would start halfway past a yield line, or inside a junction their
    signal does not let them into (stop signs: one vehicle at a time)."""
    admitted, stop_junction_taken = [], False
    go = (int(LightState.GO), int(LightState.CAUTION))
    for actor in followers:
        front = actor.s + actor.length / 2
        r = actor.path.seg_at(front)
        lane = m.lanes[actor.path.seg_lane[r]] if r < len(actor.path.seg_lane) else None
        if lane is None:
            admitted.append(actor)
            continue
        if lane.control == _YIELD and front > actor.path.seg_end[r] - lane.setback - _S0:
            continue
        if lane.junction and m.light_timing is not None:
            if int(lights0[lane.light_group]) not in go:
                continue
        elif lane.junction:
            if stop_junction_taken:
                continue
            stop_junction_taken = True
        admitted.append(actor)
    return admitted


def _slow_for_control(actor: _Actor, lights0: np.ndarray) -> None:
    """Start slow enough to stop at the next red light / stop / yield line."""
    front = actor.s + actor.length / 2
    for s_c, kind, ref in actor.path.controls:
        if s_c < front:
            continue
        if kind != _LIGHT or int(lights0[ref]) != int(LightState.GO):
            actor.v = min(actor.v, np.sqrt(2 * 3.0 * max(s_c - front - _S0, 0.0)))
        return


def _spawn(
    rng: np.random.Generator,
    m: _Map,
    cfg: SyntheticConfig,
    budget: float,
    lights0: np.ndarray,
    index: dict[int, int],
) -> list[_Actor]:
    """Followers (vehicles, cyclists) then pedestrians; no two start overlapping."""
    followers = _admit(m, _spawn_followers(rng, m, cfg, budget, index), lights0)
    for a in followers:
        _slow_for_control(a, lights0)
    # Keep the followers nearest the centre (a margin above max_agents: some leave the map).
    dist = np.array([np.linalg.norm(_pose_of(a)[0]) for a in followers])
    followers = [followers[i] for i in np.argsort(dist)[: int(1.3 * cfg.max_agents)]]
    actors = followers + _spawn_pedestrians(rng, m, cfg, budget)
    if not actors:
        return []
    poses = [_pose_of(a) for a in actors]
    xy = np.array([p[0] for p in poses])
    heading = np.array([p[1] for p in poses])
    # Inflated boxes: nobody starts bumper to bumper.
    length = np.array([a.length for a in actors]) + 4.0
    width = np.array([a.width for a in actors]) + 0.4
    keep = _greedy_disjoint(xy, heading, length, width, rng.permutation(len(actors)))
    return [a for a, k in zip(actors, keep, strict=True) if k]


# ----------------------------------------------------------------------------------------
# Boxes
# ----------------------------------------------------------------------------------------


def _box_corners(xy, heading, length, width) -> np.ndarray:
    """Corners [N, 4, 2] of oriented boxes."""
    f = _unit(heading) * (length / 2)[:, None]
    s = _unit(heading + np.pi / 2) * (width / 2)[:, None]
    return np.stack([xy + f + s, xy - f + s, xy - f - s, xy + f - s], axis=1)


def _overlaps(xy, heading, length, width) -> np.ndarray:
    """bool [N, N]: box i and box j intersect (separating-axis test); False on the diagonal."""
    corners = _box_corners(xy, heading, length, width)
    axes = np.stack([_unit(heading), _unit(heading + np.pi / 2)], axis=1)  # [N, 2, 2]
    proj = np.einsum("akd,bcd->akbc", axes, corners)  # axes of box a, corners of box b
    lo, hi = proj.min(-1), proj.max(-1)  # [N(a), 2, N(b)]
    sep = (hi[:, :, :, None] < lo[:, :, None, :]) | (hi[:, :, None, :] < lo[:, :, :, None])
    n = len(xy)
    own = sep[np.arange(n), :, np.arange(n), :].any(1)  # separated on an axis of box i
    return ~(own | own.T) & ~np.eye(n, dtype=bool)


def _greedy_disjoint(xy, heading, length, width, order) -> np.ndarray:
    """bool [N]: keeps boxes in ``order`` unless they overlap a box already kept."""
    hit = _overlaps(xy, heading, length, width)
    keep = np.zeros(len(xy), bool)
    for i in order:
        keep[i] = not (hit[i] & keep).any()
    return keep


# ----------------------------------------------------------------------------------------
# Simulation
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass
class _World:
    """Stacked actor arrays (N actors, the F followers first), their paths (P >= N rows: every
    actor's own path, then the lane-keeping alternatives) and the map's rule tables."""

    types: np.ndarray  # int [N]
    length: np.ndarray  # [N] m
    width: np.ndarray  # [N] m
    s0: np.ndarray  # [N] m
    v0: np.ndarray  # [N] m/s
    v_des: np.ndarray  # [N] m/s
    a_max: np.ndarray  # [F] m/s^2
    headway: np.ndarray  # [F] s
    decide_s: np.ndarray  # [F] m, where a planned lane change starts (inf: none)
    keep_row: np.ndarray  # int [F] path row that keeps the lane instead
    side: np.ndarray  # [F] +1 / -1: lane change to the left / right
    curb_s: np.ndarray  # [N - F] m
    release_t: np.ndarray  # [N - F] s
    path_xy: np.ndarray  # [P, M, 2]
    path_h: np.ndarray  # [P, M]
    v_allow: np.ndarray  # [P, M] m/s
    ctrl_s: np.ndarray  # [P, C] m, inf for padding
    ctrl_kind: np.ndarray  # int [P, C]
    ctrl_ref: np.ndarray  # int [P, C] light group / yield index
    seg_end: np.ndarray  # [P, R] m, inf for padding
    seg_lane: np.ndarray  # int [P, R + 1] dense lane index, num_lanes past the end
    lights: np.ndarray  # int [G, steps] LightState per signal group and simulated step
    yield_point: np.ndarray  # [num_lanes, 2] of yielding lanes
    yield_priority: np.ndarray  # bool [num_lanes, num_lanes + 1]: lane i yields to lane j
    conflicts: np.ndarray  # bool [num_lanes + 1, num_lanes + 1]: junction lanes that cross
    lane_width: float
    num_followers: int


def _pad(rows: list, width: int, fill) -> np.ndarray:
    out = np.full((len(rows), max(width, 1)), fill, dtype=np.result_type(fill))
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
    return out


def _world(actors: list[_Actor], m: _Map, lights: np.ndarray, index: dict[int, int]) -> _World:
    followers = [a for a in actors if a.type != AgentType.PEDESTRIAN]
    peds = [a for a in actors if a.type == AgentType.PEDESTRIAN]
    actors = followers + peds
    changers = [a for a in followers if a.keep_path is not None]
    paths = [a.path for a in actors] + [a.keep_path for a in changers]
    keep_row = np.arange(len(followers))
    keep_row[[followers.index(a) for a in changers]] = len(actors) + np.arange(len(changers))
    num_lanes = len(index)
    samples = max(len(p.xy) for p in paths)

    def stack(get):
        # Paths end in a straight extension: repeating the last sample never matters.
        return np.stack(
            [
                np.concatenate([get(p), np.repeat(get(p)[-1:], samples - len(get(p)), 0)])
                for p in paths
            ]
        )

    n_ctrl = max(len(p.controls) for p in paths)
    n_seg = max(len(p.seg_end) for p in paths)
    priority = np.zeros((num_lanes, num_lanes + 1), bool)
    points = np.zeros((num_lanes, 2))
    for lane in m.lanes.values():
        if lane.control == _YIELD:
            points[index[lane.id]] = lane.conflict_point
            priority[index[lane.id], [index[p] for p in lane.priority]] = True
    return _World(
        types=np.array([a.type for a in actors]),
        length=np.array([a.length for a in actors]),
        width=np.array([a.width for a in actors]),
        s0=np.array([a.s for a in actors]),
        v0=np.array([a.v for a in actors]),
        v_des=np.array([a.v_des for a in actors]),
        a_max=np.array([a.a_max for a in followers]),
        headway=np.array([a.headway for a in followers]),
        decide_s=np.array([a.decide_s for a in followers]),
        keep_row=keep_row,
        side=np.array([a.side for a in followers]),
        curb_s=np.array([a.curb_s for a in peds]),
        release_t=np.array([a.release_t for a in peds]),
        path_xy=stack(lambda p: p.xy),
        path_h=stack(lambda p: p.heading),
        v_allow=stack(lambda p: p.v_allow),
        ctrl_s=_pad([[c[0] for c in p.controls] for p in paths], n_ctrl, np.inf),
        ctrl_kind=_pad([[c[1] for c in p.controls] for p in paths], n_ctrl, 0),
        ctrl_ref=_pad([[c[2] for c in p.controls] for p in paths], n_ctrl, 0),
        seg_end=_pad([p.seg_end for p in paths], n_seg, np.inf),
        seg_lane=_pad([[index[lid] for lid in p.seg_lane] for p in paths], n_seg + 1, num_lanes),
        lights=lights,
        yield_point=points,
        yield_priority=priority,
        conflicts=_connector_conflicts(m, index),
        lane_width=m.lane_width,
        num_followers=len(followers),
    )


def _connector_conflicts(m: _Map, index: dict[int, int]) -> np.ndarray:
    """bool [L + 1, L + 1]: junction lanes (of a stop-sign junction) whose paths come closer
    than 2.5 m, except those leaving the same lane (their vehicles queue instead)."""
    out = np.zeros((len(index) + 1, len(index) + 1), bool)
    stop = any(lane.control == _STOP for lane in m.lanes.values())
    junction = [lane for lane in m.lanes.values() if lane.junction] if stop else []
    for a in junction:
        for b in junction:
            if a.prev != b.prev and _clearance(m, a.points, [b.id]).min() < 2.5:
                out[index[a.id], index[b.id]] = True
    return out


def _pose(w: _World, row: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions [N, ..., 2] and headings [N, ...] at arc lengths ``s [N, ...]`` of the paths
    ``row [N]``."""
    u = s / _DS
    k = np.minimum(u.astype(int), w.path_xy.shape[1] - 2)  # arc lengths are >= 0
    f = np.minimum(u - k, 1.0)
    row = row.reshape((-1,) + (1,) * (s.ndim - 1))
    xy = (1 - f)[..., None] * w.path_xy[row, k] + f[..., None] * w.path_xy[row, k + 1]
    return xy, (1 - f) * w.path_h[row, k] + f * w.path_h[row, k + 1]


def _idm(w: _World, v, v_free, gap, closing) -> np.ndarray:
    """Intelligent Driver Model acceleration of the followers (gap inf: free road)."""
    s_star = _S0 + np.maximum(
        0.0, v * w.headway + v * closing / (2 * np.sqrt(w.a_max * _B_COMFORT))
    )
    return w.a_max * (1 - (v / v_free) ** 4 - (s_star / np.maximum(gap, 0.1)) ** 2)


@dataclasses.dataclass
class _State:
    """What changes during a simulation (N actors, F followers, C controls per path)."""

    s: np.ndarray  # [N] m along the path
    v: np.ndarray  # [N] m/s
    row: np.ndarray  # int [N] path row
    passed: np.ndarray  # bool [F, C] controls behind (or released)
    decide_s: np.ndarray  # [F] m, pending lane-change decisions
    stopped_for: np.ndarray  # [F] s at a stop sign so far
    went: np.ndarray  # int [F] lane a stop sign let the follower into (num_lanes: none)
    went_t: np.ndarray  # [F] s, when


def _leader(w: _World, st: _State, xy, heading) -> tuple[np.ndarray, np.ndarray]:
    """Gap (m, front bumper to rear) to what is ahead on each follower's path, and its speed
    along the path; inf gap where the path is free."""
    f = w.num_followers
    s, v = st.s, st.v
    reach = 10.0 + 3.5 * v[:f]
    stride = np.ceil(reach / (_LOOKAHEAD * _DS))
    start = (s[:f] + w.length[:f] / 2) / _DS
    idx = np.minimum(
        (start[:, None] + stride[:, None] * np.arange(_LOOKAHEAD)).astype(int),
        w.path_xy.shape[1] - 1,
    )  # [F, K]
    rows = st.row[:f, None]
    q = w.path_xy[rows, idx]  # [F, K, 2]
    dx = xy[None, :, None, 0] - q[:, None, :, 0]  # [F, N, K]
    dy = xy[None, :, None, 1] - q[:, None, :, 1]
    sample = np.take_along_axis(idx, np.argmin(dx * dx + dy * dy, axis=2), 1)  # nearest [F, N]
    near = xy[None, :, :] - w.path_xy[rows, sample]  # [F, N, 2]
    h = w.path_h[rows, sample]
    c, sn = np.cos(h), np.sin(h)
    ahead = (sample - start[:, None]) * _DS + c * near[..., 0] + sn * near[..., 1]
    lateral = np.abs(c * near[..., 1] - sn * near[..., 0])
    align = np.cos(heading[None, :] - h)
    is_ped = w.types == AgentType.PEDESTRIAN
    # Whatever is on the path counts, crossing traffic included (at its speed along the path).
    hit = (
        (lateral < (w.width[:f, None] + w.width[None, :]) / 2 + 0.3)
        & (ahead > 0)
        & (ahead < reach[:, None])
    )
    hit[np.arange(f), np.arange(f)] = False
    gap = np.where(hit, ahead - w.length[None, :] / 2, np.inf)
    j = np.argmin(gap, axis=1)
    rows = np.arange(f)
    return gap[rows, j], np.where(is_ped[j], 0.0, v[j] * np.maximum(align[rows, j], 0.0))


def _yield_conflict(w: _World, ref, xy, v, heading, lane) -> np.ndarray:
    """bool [F]: a vehicle with the right of way approaches the follower's yield point."""
    to_point = w.yield_point[ref][:, None, :] - xy[None, :, :]  # [F, N, 2]
    dist = np.linalg.norm(to_point, axis=-1)
    approaching = np.einsum("fnd,nd->fn", to_point, _unit(heading)) > 0
    prio = w.yield_priority[ref][:, lane]  # [F, N]
    return (prio & approaching & (dist < 8.0 + _YIELD_GAP_S * v[None, :])).any(axis=1)


def _decide_lane_changes(w: _World, st: _State, xy, heading, dt: float) -> None:
    """Followers about to start a planned lane change check the target lane; with a vehicle
    too close ahead or behind there they keep their lane (switch to the keeping path)."""
    f = w.num_followers
    deciding = np.flatnonzero(st.s[:f] + st.v[:f] * dt >= st.decide_s)
    if not len(deciding):
        return
    st.decide_s[deciding] = np.inf
    rel = xy[None, :f] - xy[deciding, None]  # [D, F, 2]
    c, sn = np.cos(heading[deciding, None]), np.sin(heading[deciding, None])
    along = c * rel[..., 0] + sn * rel[..., 1]
    across = (c * rel[..., 1] - sn * rel[..., 0]) * w.side[deciding, None]
    in_target = (across > 1.0) & (across < 1.5 * w.lane_width)
    half = (w.length[deciding, None] + w.length[None, :f]) / 2
    front_margin = half + 2.0 + 0.5 * st.v[deciding, None]
    rear_margin = half + 2.0 + 1.0 * st.v[None, :f]
    blocked = (in_target & (along < front_margin) & (along > -rear_margin)).any(axis=1)
    keep = deciding[blocked]
    st.row[keep] = w.keep_row[keep]
    st.passed[keep] = ~np.isfinite(w.ctrl_s[st.row[keep]])


def _stop_gaps(w: _World, st: _State, t: int, dt: float, xy, heading, lane) -> np.ndarray:
    """Gap (m) from each follower's front bumper to the nearest line it must stop at now (inf:
    none): red or stoppable CAUTION lights, stop signs until released, yield lines with
    traffic. Every control ahead counts, not just the next one (a yield line can follow a
    green light closely)."""
    f = w.num_followers
    row = st.row[:f]
    v = st.v[:f, None]
    front = st.s[:f] + w.length[:f] / 2
    st.passed |= w.ctrl_s[row] < front[:, None]
    kind = np.where(st.passed, 0, w.ctrl_kind[row])  # [F, C]
    ref = w.ctrl_ref[row]
    gap = w.ctrl_s[row] - front[:, None]
    light = w.lights[np.minimum(ref, len(w.lights) - 1), t]
    # CAUTION: stop if that takes less than 4 m/s^2, else commit to going through.
    committed = (kind == _LIGHT) & (light == LightState.CAUTION) & (v**2 >= 8.0 * gap)
    st.passed |= committed
    red = (kind == _LIGHT) & ~committed & (light != LightState.GO)
    must_yield = np.zeros_like(red)
    for c in np.flatnonzero((kind == _YIELD).any(axis=0)):
        must_yield[:, c] = (kind[:, c] == _YIELD) & _yield_conflict(
            w, ref[:, c], xy, st.v, heading, lane
        )
    stop_sign = kind == _STOP
    if stop_sign.any():
        _release_at_stop_signs(w, st, t * dt, dt, stop_sign, gap, ref, lane)
    return np.where(red | stop_sign | must_yield, gap, np.inf).min(axis=1)


def _release_at_stop_signs(
    w: _World, st: _State, now: float, dt: float, stop_sign, gap, ref, lane
) -> None:
    """Stop signs: after a full stop, a vehicle goes (its stop sign is released) once no
    vehicle is on, or was just let into, a junction lane that crosses the one it takes;
    the longest waiting goes first."""
    f = w.num_followers
    c = np.argmax(stop_sign, axis=1)  # first stop sign ahead
    rows = np.arange(f)
    at_line = stop_sign[rows, c] & (gap[rows, c] < _S0 + 2.0) & (st.v[:f] < 0.3)
    st.stopped_for = np.where(at_line, st.stopped_for + dt, 0.0)
    ready = np.flatnonzero(at_line & (st.stopped_for >= _STOP_DWELL_S))
    busy = np.concatenate([lane[:f], st.went[now - st.went_t < _STOP_CLEARANCE_S]])
    for i in ready[np.argsort(-st.stopped_for[ready])]:
        into = ref[i, c[i]]
        if not w.conflicts[into, busy].any():
            st.passed[i, c[i]] = True
            stop_sign[i, c[i]] = False
            st.went[i], st.went_t[i] = into, now
            busy = np.append(busy, into)


def _simulate(w: _World, dt: float, num_steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arc length (m) and speed (m/s) of every actor at every step (2 x [N, num_steps]) and
    the path row each actor ends on ([N]; paths agree wherever an actor was before a switch).

    Followers hold their acceleration for a step, pedestrians their speed."""
    f, n = w.num_followers, len(w.s0)
    st = _State(
        s=w.s0.copy(),
        v=w.v0.copy(),
        row=np.arange(n),
        passed=~np.isfinite(w.ctrl_s[:f]),
        decide_s=w.decide_s.copy(),
        stopped_for=np.zeros(f),
        went=np.full(f, len(w.conflicts) - 1),
        went_t=np.full(f, -np.inf),
    )
    # Platoons from different sources can start close: nobody starts faster than it can stop
    # behind what is ahead of it.
    gap, v_lead = _leader(w, st, *_pose(w, st.row, st.s))
    st.v[:f] = np.minimum(st.v[:f], v_lead + np.sqrt(6.0 * np.maximum(gap - _S0, 0.0)))
    track, speeds = np.empty((n, num_steps)), np.empty((n, num_steps))
    for t in range(num_steps):
        track[:, t], speeds[:, t] = st.s, st.v
        xy, heading = _pose(w, st.row, st.s)
        _decide_lane_changes(w, st, xy, heading, dt)
        lane = w.seg_lane[st.row, (st.s[:, None] >= w.seg_end[st.row]).sum(axis=1)]
        gap_stop = _stop_gaps(w, st, t, dt, xy, heading, lane)
        vf, row = st.v[:f], st.row[:f]
        k = np.minimum((st.s[:f] / _DS).astype(int), w.v_allow.shape[1] - 1)
        v_free = np.maximum(np.minimum(w.v_des[:f], w.v_allow[row, k]), 0.5)
        gap_lead, v_lead = _leader(w, st, xy, heading)
        a = np.minimum(
            _idm(w, vf, v_free, gap_lead, vf - v_lead), _idm(w, vf, v_free, gap_stop, vf)
        )
        v_new = np.maximum(vf + np.maximum(a, _A_MIN) * dt, 0.0)
        st.s[:f] += 0.5 * (vf + v_new) * dt
        st.v[:f] = v_new
        # Pedestrians walk at their pace, some wait at the curb until their release time.
        sp = st.s[f:].copy()
        hold = (t * dt < w.release_t) & (sp <= w.curb_s)
        moved = sp + w.v_des[f:] * dt
        st.s[f:] = np.where(hold, np.minimum(moved, np.maximum(sp, w.curb_s)), moved)
        st.v[f:] = (st.s[f:] - sp) / dt
    return track, speeds, st.row


def _upsample(
    s: np.ndarray, v: np.ndarray, h: float, factor: int, num_followers: int
) -> np.ndarray:
    """Arc lengths ``s [N, J]`` at ``factor`` times the rate -> [N, (J - 1) * factor + 1].

    Followers: cubic Hermite from positions and speeds, exact under the constant acceleration
    of a simulation step. Pedestrians: linear (constant speed).
    """
    u = np.arange(factor) / factor
    s0, s1 = s[:, :-1, None], s[:, 1:, None]
    cubic = (
        (2 * u**3 - 3 * u**2 + 1) * s0
        + (u**3 - 2 * u**2 + u) * h * v[:, :-1, None]
        + (-2 * u**3 + 3 * u**2) * s1
        + (u**3 - u**2) * h * v[:, 1:, None]
    )
    linear = s0 + u * (s1 - s0)
    fine = np.where(np.arange(len(s))[:, None, None] < num_followers, cubic, linear)
    return np.concatenate([fine.reshape(len(s), -1), s[:, -1:]], axis=1)


# ----------------------------------------------------------------------------------------
# Observation
# ----------------------------------------------------------------------------------------


def _pick_targets(
    rng: np.random.Generator, types, valid, xy, speed, to_branch, cfg: SyntheticConfig
) -> np.ndarray | None:
    """bool [N]: 1..max_targets moving agents observed throughout; None if no agent qualifies.

    Like the datasets' selection of interesting agents, moving vehicles near the layout centre
    and close to a branch point of the lane graph (``to_branch`` [N], m) are favoured."""
    current = cfg.num_history - 1
    allowed = np.isin(types, cfg.target_types) & valid[:, current]
    moved = np.linalg.norm(xy[:, -1] - xy[:, current], axis=-1)
    moving = (speed[:, current] > 1.0) | (np.nan_to_num(moved) > 2.0)
    candidates = allowed & valid.all(axis=1) & moving
    if not candidates.any():
        candidates = allowed & moving
    if not candidates.any():
        return None
    dist = np.linalg.norm(xy[:, current], axis=-1)
    weight = np.where(candidates, np.exp(-dist / 25.0) * (1.0 + 6.0 * np.exp(-to_branch / 10.0)), 0)
    weight *= np.where(speed[:, current] > 2.0, 1.0, 0.3)
    weight *= np.where(types == AgentType.VEHICLE, 1.0, 0.5)
    n = min(int(rng.integers(1, cfg.max_targets + 1)), int(candidates.sum()))
    chosen = rng.choice(len(types), size=n, replace=False, p=weight / weight.sum())
    is_target = np.zeros(len(types), bool)
    is_target[chosen] = True
    return is_target


def _to_branch(w: _World, m: _Map, row: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Distance (m) from arc length ``s [N]`` of paths ``row [N]`` to the nearest branch point
    on the path, ahead or behind (the end of a lane with several successors; inf: none)."""
    branches = np.array([len(lane.next) > 1 for lane in m.lanes.values()] + [False])
    ends = w.seg_end[row]  # [N, R]
    at_branch = branches[w.seg_lane[row, :-1]] & np.isfinite(ends)
    return np.where(at_branch, np.abs(ends - s[:, None]), np.inf).min(axis=1)


def _drop_steps(rng: np.random.Generator, valid, is_target, cfg: SyntheticConfig) -> np.ndarray:
    """Unobserved steps: random drop-outs and truncated tracks for non-targets, rare future
    drop-outs for targets (targets stay observed at the current step)."""
    n, t = valid.shape
    current = cfg.num_history - 1
    steps = np.arange(t)[None, :]
    drop = rng.random((n, t)) < cfg.missing_prob
    first = rng.integers(1, current + 1, n)[:, None] if current else np.zeros((n, 1), int)
    last = rng.integers(current + 1, t + 1, n)[:, None]
    late = rng.random(n)[:, None] < 0.5
    truncated = (rng.random(n) < cfg.truncated_track_prob)[:, None] & np.where(
        late, steps < first, steps >= last
    )
    lost = (drop | truncated) & ~is_target[:, None]
    lost |= (rng.random((n, t)) < cfg.target_missing_prob) & is_target[:, None] & (steps > current)
    return valid & ~lost


def _draw_scene(rng: np.random.Generator, cfg: SyntheticConfig, scene_id: str) -> Scene | None:
    """One draw: a map, its traffic and their observation; None if no agent can be a target."""
    names = [name for name, _ in cfg.layouts]
    weights = np.array([weight for _, weight in cfg.layouts], float)
    layout = names[int(rng.choice(len(names), p=weights / weights.sum()))]
    m = _BUILDERS[layout](rng, cfg.map_radius_m * rng.uniform(0.9, 1.2))
    warmup = int(round(cfg.warmup_s / cfg.dt))
    traffic = _run_traffic(rng, m, cfg, warmup)
    if traffic is None:
        return None
    obs = _observe(rng, m, cfg, *traffic)
    is_target = _pick_targets(
        rng, obs["types"], obs["valid"], obs["xy"], obs["speed"], obs["to_branch"], cfg
    )
    if is_target is None:
        return None
    valid = _drop_steps(rng, obs["valid"], is_target, cfg)
    agents = Agents(
        ids=np.cumsum(rng.integers(1, 20, len(valid))).astype(np.int64),
        types=obs["types"].astype(np.int32),
        **{name: _hide(obs[name], valid) for name in ("xy", "vel", "heading", "length", "width")},
        valid=valid,
        is_target=is_target,
    )
    history_lights = _light_states(m, (warmup + np.arange(cfg.num_history)) * cfg.dt)
    return _to_scene(rng, cfg, scene_id, m, history_lights, agents)


def _hide(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``values [N, T, ...]`` with NaN where ``valid [N, T]`` is False."""
    return np.where(valid.reshape(valid.shape + (1,) * (values.ndim - 2)), values, np.nan)


def _run_traffic(
    rng: np.random.Generator, m: _Map, cfg: SyntheticConfig, warmup: int
) -> tuple[_World, np.ndarray, np.ndarray] | None:
    """Spawns and simulates the traffic of a map: the world, every actor's arc length at the
    recorded steps ([N, T], after ``warmup`` steps) and its final path row ([N])."""
    # Drivers decide every ~_DECISION_S; recorded steps in between are interpolated.
    factor = max(1, int(round(_DECISION_S / cfg.dt)))
    num_sim = -(-(warmup + cfg.num_steps - 1) // factor) + 1
    sim_dt = factor * cfg.dt
    lights = _light_states(m, np.arange(num_sim) * sim_dt)
    budget = 1.2 * m.speed_range[1] * num_sim * sim_dt + 20.0  # m, longest possible travel
    index = m.dense_index()
    actors = _spawn(rng, m, cfg, budget, lights[:, 0], index)
    if not actors:
        return None
    w = _world(actors, m, lights, index)
    s, v, row = _simulate(w, sim_dt, num_sim)
    s = _upsample(s, v, sim_dt, factor, w.num_followers)[:, warmup : warmup + cfg.num_steps]
    return w, s, row


def _observe(
    rng: np.random.Generator, m: _Map, cfg: SyntheticConfig, w: _World, s, row
) -> dict[str, np.ndarray]:
    """Noisy observations of the actors that are on the map: no two vehicle boxes overlapping
    at the current step, at most ``cfg.max_agents`` (nearest the centre first), shuffled.

    Returns arrays over the kept agents (N) and steps (T): types [N], xy [N, T, 2],
    heading [N, T], vel [N, T, 2], speed [N, T], length / width [N, T], valid [N, T] (on the
    map) and to_branch [N] (see ``_to_branch``)."""
    current = cfg.num_history - 1
    xy, heading = _pose(w, row, s)
    speed = np.gradient(s, cfg.dt, axis=1)
    vel = speed[..., None] * _unit(heading)
    extent = max(float(np.linalg.norm(lane.points, axis=1).max()) for lane in m.lanes.values())
    valid = np.linalg.norm(xy, axis=-1) < extent + 5.0
    xy = xy + rng.normal(0.0, cfg.position_noise_m, xy.shape)
    heading = heading + rng.normal(0.0, cfg.heading_noise_rad, heading.shape)
    vel = vel + rng.normal(0.0, cfg.velocity_noise_mps, vel.shape)
    keep = valid.any(axis=1) & _no_overlap_now(w, xy, heading, valid, current)
    dist = np.where(valid[:, current], np.linalg.norm(xy[:, current], axis=-1), np.inf)
    keep[np.argsort(np.where(keep, dist, np.inf))[cfg.max_agents :]] = False
    keep = rng.permutation(np.flatnonzero(keep))
    steps = s.shape[1]
    return {
        "types": w.types[keep],
        "xy": xy[keep],
        "heading": heading[keep],
        "vel": vel[keep],
        "speed": speed[keep],
        "length": np.repeat(w.length[keep, None], steps, axis=1),
        "width": np.repeat(w.width[keep, None], steps, axis=1),
        "valid": valid[keep],
        "to_branch": _to_branch(w, m, row, s[:, current])[keep],
    }


def _no_overlap_now(w: _World, xy, heading, valid, current: int) -> np.ndarray:
    """bool [N]: drops vehicles and cyclists whose observed boxes overlap at the current step
    (the one nearer the layout centre stays)."""
    keep = np.ones(len(xy), bool)
    boxes = np.flatnonzero((w.types != AgentType.PEDESTRIAN) & valid[:, current])
    order = np.argsort(np.linalg.norm(xy[boxes, current], axis=-1))
    keep[boxes] = _greedy_disjoint(
        xy[boxes, current], heading[boxes, current], w.length[boxes], w.width[boxes], order
    )
    return keep


def _to_scene(
    rng: np.random.Generator,
    cfg: SyntheticConfig,
    scene_id: str,
    m: _Map,
    history_lights: np.ndarray,
    agents: Agents,
) -> Scene:
    """Moves the layout frame to a random global frame and assembles the ``Scene``."""
    theta = rng.uniform(-np.pi, np.pi)
    offset = rng.uniform(-cfg.max_offset_m, cfg.max_offset_m, 2)
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])

    def place(points):
        return points @ rot.T + offset

    unknown = np.zeros(cfg.num_history, np.int32)
    lanes = tuple(
        Lane(
            id=lane.id,
            centerline=place(lane.points),
            lane_type=lane.lane_type,
            left=tuple(lane.left),
            right=tuple(lane.right),
            prev=tuple(lane.prev),
            next=tuple(lane.next),
            light=history_lights[lane.light_group].copy()
            if lane.control == _LIGHT
            else unknown.copy(),
            stop_controlled=lane.control == _STOP,
        )
        for lane in m.lanes.values()
    )
    signs = tuple(
        Sign(id=i, points=place(points), sign_type=sign_type)
        for i, (points, sign_type) in enumerate(m.signs)
    )
    agents = dataclasses.replace(
        agents, xy=place(agents.xy), vel=agents.vel @ rot.T, heading=agents.heading + theta
    )
    return Scene(
        scene_id=scene_id,
        dt=float(cfg.dt),
        current_step=cfg.num_history - 1,
        agents=agents,
        lanes=lanes,
        signs=signs,
    )
