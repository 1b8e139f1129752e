"""The Scene IR every loader produces: ``Scene`` with ``Agents``, ``Lane``, ``Sign``, and its
validation (``Scene.validate``: shapes, dtypes, ids, degenerate geometry, each failure named by
scene, field and value).

Plain numpy, float64, variable sizes, global coordinates. Units: metres, seconds, radians
(counter-clockwise from the +x axis), m/s. Graph building (``hdgt_jax.data.graph``) turns a
``Scene`` into the padded ``hdgt_jax.batch.SceneGraph``; the type vocabularies are in
``hdgt_jax.enums``."""

from __future__ import annotations

import dataclasses
import math
import threading
import types
from collections.abc import Mapping
from typing import Any

import numpy as np

from hdgt_jax.enums import AgentType, BoundaryType, LaneType, LightState, SignType

# ----------------------------------------------------------------------------------------
# Scene IR
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Agents:
    """All tracked objects of a scene, one row per object, one column per step.

    Attributes (N agents, T steps; global frame, float64):
      ids: int64 [N]    dataset track ids, unique within the scene.
      types: int32 [N]  ``AgentType`` values.
      xy: [N, T, 2]     box-centre position, m.
      vel: [N, T, 2]    velocity, m/s.
      heading: [N, T]   yaw, rad (any range; wrapped where used).
      length: [N, T]    box length, m (0 where unknown, e.g. pedestrians).
      width: [N, T]     box width, m.
      valid: bool [N, T] whether the state at that step was observed. Values at invalid
                        steps are ignored (they may hold anything, including NaN).
      is_target: bool [N] prediction targets (must be valid at the current step).
      is_ego: bool [N] or None: the autonomous vehicle that recorded the scene (at most one,
                        valid at the current step), where the dataset says which it is.
                        The fixed-frame ablation centres the scene on it; None or all False
                        falls back to the first target.
    """

    ids: np.ndarray
    types: np.ndarray
    xy: np.ndarray
    vel: np.ndarray
    heading: np.ndarray
    length: np.ndarray
    width: np.ndarray
    valid: np.ndarray
    is_target: np.ndarray
    is_ego: np.ndarray | None = None

    @property
    def num(self) -> int:
        return int(self.ids.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.xy.shape[1]) if self.xy.ndim == 3 else 0


@dataclasses.dataclass(frozen=True)
class Lane:
    """A drivable lane centerline in the driving direction (global frame, metres).

    Attributes:
      id: map id, unique among the scene's lanes.
      centerline: float64 [P, 2], P >= 2 points.
      lane_type: ``LaneType`` value.
      left, right: ids of same-direction neighbour lanes on the left / right.
      prev, next: ids of predecessor / successor lanes.
      light: int32 [H] ``LightState`` per observed step (steps 0..current_step).
      stop_controlled: the lane is controlled by a stop sign.
      speed_limit: m/s; 0 where the map gives none.
      is_intersection: the lane lies inside an intersection (AV2 ``is_intersection``, Waymo
        ``interpolating``).
      left_boundary, right_boundary: the lines along the lane's sides, as ``(start_m, end_m,
        BoundaryType)`` stretches of arc length along the centerline from its first point;
        empty where the map says nothing (``BoundaryType.UNKNOWN`` everywhere).
      neighbor_spans: {neighbour id: (start_m, end_m, nbr_start_m, nbr_end_m)}, for
        neighbours of ``left`` / ``right`` whose adjacency the map limits to a stretch: the
        stretch along this lane and along the neighbour (arc length from each centerline's
        first point). A neighbour without an entry is adjacent wherever the two lanes lie
        side by side.
    """

    id: int
    centerline: np.ndarray
    lane_type: int = int(LaneType.SURFACE_STREET)
    left: tuple[int, ...] = ()
    right: tuple[int, ...] = ()
    prev: tuple[int, ...] = ()
    next: tuple[int, ...] = ()
    light: np.ndarray | None = None
    stop_controlled: bool = False
    speed_limit: float = 0.0
    is_intersection: bool = False
    left_boundary: tuple[tuple[float, float, int], ...] = ()
    right_boundary: tuple[tuple[float, float, int], ...] = ()
    neighbor_spans: Mapping[int, tuple[float, float, float, float]] = dataclasses.field(
        default_factory=dict
    )


@dataclasses.dataclass(frozen=True)
class Sign:
    """A non-drivable map element: polyline or polygon (global frame, metres).

    Attributes:
      id: map id, unique among the scene's signs.
      points: float64 [P, 2], P >= 2. Polygons are implicitly closed (do not repeat the
        first point).
      sign_type: ``SignType`` value; it decides whether ``points`` is a polygon.
    """

    id: int
    points: np.ndarray
    sign_type: int

    @property
    def is_polygon(self) -> bool:
        return SignType(self.sign_type).is_polygon


@dataclasses.dataclass(frozen=True)
class Scene:
    """One driving scene, dataset independent.

    Steps are ``dt`` seconds apart; steps ``0..current_step`` are observed (the history,
    H = current_step + 1 steps) and ``current_step + 1 .. T - 1`` are the future (F steps).

    ``meta`` holds JSON-able facts a loader knows beyond the arrays (kept in the cache
    manifest, used for submissions and reports). Keys every loader sets:
    ``num_dropped_agents`` (int, tracks read but not turned into agents) and ``dropped``
    ({reason: count}). Dataset-specific keys are documented in each loader.
    """

    scene_id: str
    dt: float
    current_step: int
    agents: Agents
    lanes: tuple[Lane, ...] = ()
    signs: tuple[Sign, ...] = ()
    meta: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def num_history(self) -> int:
        return self.current_step + 1

    @property
    def num_future(self) -> int:
        return self.agents.num_steps - self.current_step - 1

    def validate(self) -> Scene:
        """Raises ValueError naming the scene id, the field and the bad value."""
        _validate_scene(self)
        return self


# ``map_problem``: a scene whose map comes from a file of its own (``meta["map_file"]``) and
# none of whose targets is this close to a lane centerline is flagged: the map is most likely
# another scene's (another city, another scenario) or has no lanes.
MAP_NEAR_LANE_M = 20.0


def map_problem(scene: Scene, near_m: float = MAP_NEAR_LANE_M) -> str | None:
    """Why the scene's map seems not to be its own, or None.

    Checked for scenes whose loader read the map from a separate file (``meta["map_file"]``:
    INTERACTION's .osm, Argoverse 2's map JSON), where a wrong file is easy to give: the map
    has no lanes, or none of the targets' current positions lies within ``near_m`` metres of
    a lane centerline (the targets are outside the map's extent, or the lanes are somewhere
    else). Scenes without targets or without a map file pass.
    """
    map_file = scene.meta.get("map_file") if isinstance(scene.meta, Mapping) else None
    if not map_file:
        return None
    a = scene.agents
    targets = np.asarray(a.is_target, bool) & np.asarray(a.valid, bool)[:, scene.current_step]
    if not targets.any():
        return None
    where = f"scene {scene.scene_id!r}: map {map_file!r}"
    if not scene.lanes:
        return f"{where} has no lanes (0 lane-agent edges): is it the scene's map?"
    xy = np.asarray(a.xy, np.float64)[targets, scene.current_step]  # [N, 2]
    segments = _lane_segments(scene)
    nearest = np.inf
    for point in xy:  # one target near a lane settles it (the usual case): stop there
        nearest = min(nearest, float(_distance_to_segments(point[None], *segments)[0]))
        if nearest <= near_m:
            return None
    points = np.concatenate([np.asarray(lane.centerline, np.float64) for lane in scene.lanes])
    lo, hi = points.min(axis=0), points.max(axis=0)
    return (
        f"{where}: no target lies within {near_m:g} m of a lane (nearest {nearest:.0f} m; "
        f"targets around ({xy[0, 0]:.0f}, {xy[0, 1]:.0f}), lanes span x {lo[0]:.0f}..{hi[0]:.0f}, "
        f"y {lo[1]:.0f}..{hi[1]:.0f}): the map is most likely another scene's"
    )


def _lane_segments(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every segment of the scene's lane centerlines: start [S, 2], direction [S, 2] and
    squared length [S] (once per shared map)."""
    hit = shared_map_memo(_LANE_SEGMENTS, scene.lanes, scene.signs)
    if hit is not None:
        return hit
    lines = [np.asarray(lane.centerline, np.float64) for lane in scene.lanes]
    start = np.concatenate([line[:-1] for line in lines])
    seg = np.concatenate([np.diff(line, axis=0) for line in lines])
    segments = (start, seg, np.maximum((seg**2).sum(-1), 1e-12))
    remember_shared_map(_LANE_SEGMENTS, scene.lanes, scene.signs, (), segments)
    return segments


def _distance_to_segments(
    xy: np.ndarray, start: np.ndarray, seg: np.ndarray, length2: np.ndarray
) -> np.ndarray:
    """float64 [N]: each point's distance to the nearest segment ``start + t * seg``."""
    rel = xy[:, None] - start[None]  # [N, S, 2]
    t = np.clip((rel * seg[None]).sum(-1) / length2, 0.0, 1.0)
    gap = rel - t[..., None] * seg[None]
    return np.sqrt((gap**2).sum(-1)).min(axis=1)


def _fail(scene: Scene, field: str, message: str) -> None:
    raise ValueError(f"scene {scene.scene_id!r}: field {field!r}: {message}")


def _validate_scene(scene: Scene) -> None:
    a = scene.agents
    if not (np.isfinite(scene.dt) and scene.dt > 0):
        _fail(scene, "dt", f"must be a positive number, got {scene.dt!r}")
    if a.ids.ndim != 1 or a.num == 0:
        _fail(scene, "agents.ids", f"a scene needs at least one agent, got shape {a.ids.shape}")
    n = a.num
    t = a.num_steps
    expected = {
        "agents.types": (n,),
        "agents.xy": (n, t, 2),
        "agents.vel": (n, t, 2),
        "agents.heading": (n, t),
        "agents.length": (n, t),
        "agents.width": (n, t),
        "agents.valid": (n, t),
        "agents.is_target": (n,),
    }
    for name, shape in expected.items():
        got = getattr(a, name.split(".")[1]).shape
        if got != shape:
            _fail(
                scene,
                name,
                f"shape {got} is inconsistent with {n} agents x {t} steps: expected {shape}",
            )
    _validate_agent_dtypes(scene)
    if not 0 <= scene.current_step < t:
        _fail(scene, "current_step", f"{scene.current_step} is outside the {t} steps")
    if len(np.unique(a.ids)) != n:
        ids, counts = np.unique(a.ids, return_counts=True)
        _fail(scene, "agents.ids", f"duplicate agent id {int(ids[counts > 1][0])}")
    known = {int(v) for v in AgentType}
    bad = [int(v) for v in a.types if int(v) not in known]
    if bad:
        _fail(scene, "agents.types", f"unknown agent type id {bad[0]}")
    if not a.is_target.any():
        _fail(scene, "agents.is_target", "no prediction target in the scene")
    not_current = a.is_target & ~a.valid[:, scene.current_step]
    if not_current.any():
        _fail(
            scene,
            "agents.is_target",
            f"target agent id {int(a.ids[not_current][0])} is not "
            f"valid at the current step {scene.current_step}",
        )
    if a.is_ego is not None:
        _validate_ego(scene)
    for name in ("xy", "vel", "heading", "length", "width"):
        values = getattr(a, name)
        finite = np.isfinite(values) if values.ndim == 2 else np.isfinite(values).all(-1)
        _check_valid_states(scene, name, ~finite, "non-finite value")
    for name in ("length", "width"):
        hint = f"; use 0 for unknown ({_REPAIR})"
        _check_valid_states(scene, name, getattr(a, name) < 0, "negative value", hint)

    key = (scene.num_history,)
    if shared_map_memo(_CHECKED_MAPS, scene.lanes, scene.signs, key) is None:
        _validate_lanes(scene)
        _validate_signs(scene)
        remember_shared_map(_CHECKED_MAPS, scene.lanes, scene.signs, key, True)


# ----------------------------------------------------------------------------------------
# One map, many scenes: per-map work done once
# ----------------------------------------------------------------------------------------
# A loader whose scenes share one map object (INTERACTION: every case of a scenario carries
# the lanes and signs of the one parsed .osm file) would otherwise validate, repair and
# measure the same ~1,000 lanes once per case. A memo keys its results by the identity of
# the ``lanes`` and ``signs`` tuples and holds them, so the key cannot be reused by other
# objects; it remembers a map only when every array in it is read-only (the loader marks
# them, ``freeze_map``), so that nothing can change the map after its check. Other maps
# (one per Waymo or Argoverse 2 scenario) are simply checked every time.
_SHARED_MAPS_KEPT = 4


def freeze_map(lanes: tuple[Lane, ...], signs: tuple[Sign, ...]) -> None:
    """Marks the map's arrays read-only, so that a memo may trust a check of it."""
    for lane in lanes:
        for value in (lane.centerline, lane.light):
            if isinstance(value, np.ndarray):
                value.flags.writeable = False
    for sign in signs:
        if isinstance(sign.points, np.ndarray):
            sign.points.flags.writeable = False


def _read_only(value) -> bool:
    return isinstance(value, np.ndarray) and not value.flags.writeable


def is_frozen_map(lanes, signs) -> bool:
    """Nothing in the map can change: tuples, read-only arrays, no mutable mapping."""
    if not (isinstance(lanes, tuple) and isinstance(signs, tuple)):
        return False
    for lane in lanes:
        if not _read_only(lane.centerline) or not (lane.light is None or _read_only(lane.light)):
            return False
        containers = (lane.left, lane.right, lane.prev, lane.next)
        if not all(isinstance(c, tuple) for c in containers + (lane.left_boundary,)):
            return False
        if not isinstance(lane.right_boundary, tuple) or (
            lane.neighbor_spans and not isinstance(lane.neighbor_spans, types.MappingProxyType)
        ):
            return False
    return all(_read_only(sign.points) for sign in signs)


def shared_map_memo(memo: dict, lanes, signs, key: tuple = ()) -> Any:
    """What ``remember_shared_map`` stored for these very ``lanes`` / ``signs`` objects and
    ``key``, or None."""
    hit = memo.get((id(lanes), id(signs), *key))
    if hit is None or hit[0] is not lanes or hit[1] is not signs:
        return None
    return hit[2]


def remember_shared_map(memo: dict, lanes, signs, key: tuple, value: Any) -> None:
    """Stores ``value`` for a read-only map (``freeze_map``); other maps are not kept. The
    oldest entries go first (loaders read a map's scenes one after another)."""
    if not (lanes or signs) or not is_frozen_map(lanes, signs):
        return
    with _MEMO_LOCK:  # graph building may run in threads (Beam's DirectRunner)
        memo[(id(lanes), id(signs), *key)] = (lanes, signs, value)
        while len(memo) > _SHARED_MAPS_KEPT:
            del memo[next(iter(memo))]


_MEMO_LOCK = threading.Lock()


_CHECKED_MAPS: dict = {}  # maps that passed ``_validate_lanes`` / ``_validate_signs``
_LANE_SEGMENTS: dict = {}  # maps -> ``_lane_segments``


# Where validation errors on degenerate geometry point: the loaders' repair pass.
_REPAIR = "hdgt_jax.data.repair.repair_scene repairs it and counts the repair"
# Expected numpy dtype kind per Agents field: a 0/1 integer mask would be read as row
# numbers by numpy indexing, so masks must be bool.
_AGENT_DTYPE_KINDS = {
    "ids": ("iu", "integer"),
    "types": ("iu", "integer"),
    "xy": ("f", "float"),
    "vel": ("f", "float"),
    "heading": ("f", "float"),
    "length": ("f", "float"),
    "width": ("f", "float"),
    "valid": ("b", "bool"),
    "is_target": ("b", "bool"),
}


def _check_valid_states(
    scene: Scene, name: str, bad: np.ndarray, what: str, hint: str = ""
) -> None:
    """Fails on the first valid state of ``agents.<name>`` where ``bad`` [N, T] holds."""
    bad = scene.agents.valid & bad
    if bad.any():
        i, s = np.argwhere(bad)[0]
        value = np.asarray(getattr(scene.agents, name)[i, s]).tolist()
        _fail(
            scene,
            f"agents.{name}",
            f"{what} {value!r} in a valid state (agent id {int(scene.agents.ids[i])}, "
            f"step {int(s)}){hint}",
        )


def _check_kind(scene: Scene, field: str, value: Any, kinds: str, name: str) -> None:
    dtype = np.asarray(value).dtype
    if dtype.kind not in kinds:
        hint = " (a 0/1 integer mask would be used as row numbers: pass .astype(bool))"
        _fail(
            scene,
            field,
            f"expected {'an' if name[0] in 'aeiou' else 'a'} {name} array, got dtype {dtype}"
            + (hint if name == "bool" else ""),
        )


def _validate_agent_dtypes(scene: Scene) -> None:
    for name, (kinds, what) in _AGENT_DTYPE_KINDS.items():
        value = getattr(scene.agents, name)
        if not isinstance(value, np.ndarray):
            _fail(scene, f"agents.{name}", f"expected a numpy array, got {type(value).__name__}")
        _check_kind(scene, f"agents.{name}", value, kinds, what)


def _validate_ego(scene: Scene) -> None:
    a = scene.agents
    is_ego = np.asarray(a.is_ego)
    if is_ego.shape != (a.num,) or is_ego.dtype != np.bool_:
        _fail(
            scene,
            "agents.is_ego",
            f"expected a bool array of shape ({a.num},), got {is_ego.dtype} {is_ego.shape}",
        )
    if is_ego.sum() > 1:
        _fail(scene, "agents.is_ego", f"at most one ego agent, got ids {a.ids[is_ego].tolist()}")
    if (is_ego & ~a.valid[:, scene.current_step]).any():
        _fail(
            scene,
            "agents.is_ego",
            f"ego agent id {int(a.ids[is_ego][0])} is not valid at the current step "
            f"{scene.current_step}",
        )


def num_distinct_points(points: np.ndarray) -> int:
    """Distinct points of a polyline / polygon ``[P, 2]`` (to 1e-9 m)."""
    return len(np.unique(np.round(np.asarray(points, np.float64), 9), axis=0))


def _validate_polyline(scene: Scene, field: str, points: np.ndarray) -> None:
    _check_kind(scene, field, points, "f", "float")
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 2:
        _fail(scene, field, f"expected [P, 2] points, got shape {points.shape}")
    if points.shape[0] < 2:
        _fail(scene, field, f"a polyline needs at least 2 points, got {points.shape[0]}")
    if not np.isfinite(points).all():
        _fail(scene, field, f"non-finite coordinate {points[~np.isfinite(points)][0]!r}")


def _validate_lanes(scene: Scene) -> None:
    ids = [lane.id for lane in scene.lanes]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        _fail(scene, "lanes.id", f"duplicate lane id {dup}")
    id_set = set(ids)
    lane_types = {int(v) for v in LaneType}
    light_states = {int(v) for v in LightState}
    if _lanes_pass(scene, id_set, lane_types, light_states):
        return
    # Some check fails: the lane-by-lane checks name the first failure.
    for lane in scene.lanes:
        field = f"lanes[{lane.id}]"
        _validate_polyline(scene, f"{field}.centerline", lane.centerline)
        centerline = np.asarray(lane.centerline, np.float64)
        if np.all(np.abs(centerline - centerline[:1]) <= 1e-9):
            _fail(scene, f"{field}.centerline", f"the lane has zero length ({_REPAIR})")
        if not isinstance(lane.stop_controlled, bool | np.bool_):
            _fail(
                scene,
                f"{field}.stop_controlled",
                f"expected a bool, got {type(lane.stop_controlled).__name__}",
            )
        for rel in ("left", "right", "prev", "next"):
            if lane.id in getattr(lane, rel):
                _fail(scene, f"{field}.{rel}", f"the lane names itself ({_REPAIR})")
        if int(lane.lane_type) not in lane_types:
            _fail(scene, f"lanes[{lane.id}].lane_type", f"unknown lane type id {lane.lane_type}")
        problem = _lane_attribute_problem(lane)
        if problem is not None:
            _fail(scene, f"{field}.{problem[0]}", problem[1])
        for rel in ("left", "right", "prev", "next"):
            for other in getattr(lane, rel):
                if other not in id_set:
                    _fail(scene, f"lanes[{lane.id}].{rel}", f"dangling lane id {other}")
        if lane.light is not None:
            light = np.asarray(lane.light)
            _check_kind(scene, f"lanes[{lane.id}].light", light, "iu", "integer")
            if light.shape != (scene.num_history,):
                _fail(
                    scene,
                    f"lanes[{lane.id}].light",
                    f"shape {light.shape} does not match the {scene.num_history} observed steps",
                )
            bad = [int(v) for v in light if int(v) not in light_states]
            if bad:
                _fail(scene, f"lanes[{lane.id}].light", f"unknown traffic-light state {bad[0]}")


_BOUNDARY_TYPES = frozenset(int(v) for v in BoundaryType)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(
        value, bool | np.bool_
    )


def _stretch_problem(values: Any, size: int) -> str | None:
    """Why ``values`` is not ``size`` finite numbers whose first two are a start <= end."""
    if not (isinstance(values, tuple | list) and len(values) == size):
        return f"expected {size} numbers, got {values!r}"
    if not all(_is_number(v) and np.isfinite(v) for v in values):
        return f"expected finite numbers, got {values!r}"
    if values[0] > values[1] or (size == 4 and values[2] > values[3]):
        return f"a stretch must start before it ends, got {values!r}"
    return None


def _lane_attribute_problem(lane: Lane) -> tuple[str, str] | None:
    """(field, message) of the first bad speed limit, intersection flag, boundary or
    neighbour span of ``lane``; None when they are all well-formed."""
    if not (_is_number(lane.speed_limit) and np.isfinite(lane.speed_limit)) or (
        lane.speed_limit < 0
    ):
        return (
            "speed_limit",
            f"expected a finite speed >= 0 m/s (0: unknown), got {lane.speed_limit!r}",
        )
    if not isinstance(lane.is_intersection, bool | np.bool_):
        return "is_intersection", f"expected a bool, got {type(lane.is_intersection).__name__}"
    for side in ("left_boundary", "right_boundary"):
        for stretch in getattr(lane, side):
            problem = _stretch_problem(stretch, 3)
            if problem is None and int(stretch[2]) not in _BOUNDARY_TYPES:
                problem = f"unknown boundary type id {stretch[2]!r}"
            if problem is not None:
                return side, problem
    neighbours = set(lane.left) | set(lane.right)
    for other, span in dict(lane.neighbor_spans).items():
        if other not in neighbours:
            return "neighbor_spans", f"lane {other!r} is not a left or right neighbour"
        problem = _stretch_problem(span, 4)
        if problem is not None:
            return "neighbor_spans", f"neighbour {other}: {problem}"
    return None


def _validate_signs(scene: Scene) -> None:
    ids = [sign.id for sign in scene.signs]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        _fail(scene, "signs.id", f"duplicate sign id {dup}")
    sign_types = {int(v) for v in SignType}
    if _signs_pass(scene, sign_types):
        return
    # Some check fails: the sign-by-sign checks name the first failure.
    for sign in scene.signs:
        if int(sign.sign_type) not in sign_types:
            _fail(scene, f"signs[{sign.id}].sign_type", f"unknown sign type id {sign.sign_type}")
        _validate_polyline(scene, f"signs[{sign.id}].points", sign.points)
        if sign.is_polygon and (distinct := num_distinct_points(sign.points)) < 3:
            _fail(
                scene,
                f"signs[{sign.id}].points",
                f"a polygon needs at least 3 distinct points, got {distinct} ({_REPAIR})",
            )


# Every map element at once: the checks of ``_validate_lanes`` / ``_validate_signs`` as a few
# array operations over all lanes / signs. They only say whether everything passes (any
# doubt, an exception included, is a no); when not, the element-by-element checks run and
# raise their message for the first failure.


def _polylines_pass(lines: list) -> bool:
    """Every polyline a finite float [P >= 2, 2] numpy array."""
    for points in lines:
        if not (
            isinstance(points, np.ndarray)
            and points.dtype.kind == "f"
            and points.ndim == 2
            and points.shape[0] >= 2
            and points.shape[1] == 2
        ):
            return False
    return not lines or bool(np.isfinite(np.concatenate(lines)).all())


def _lanes_pass(scene: Scene, id_set: set, lane_types: set, light_states: set) -> bool:
    try:
        lanes = scene.lanes
        lines = [lane.centerline for lane in lanes]
        if not _polylines_pass(lines):
            return False
        if lanes:
            # Zero length: every point within 1e-9 m of the first one.
            flat = np.concatenate(lines).astype(np.float64)
            count = np.array([len(c) for c in lines])
            start = np.cumsum(count) - count
            moved = (np.abs(flat - np.repeat(flat[start], count, axis=0)) > 1e-9).any(axis=1)
            if not np.logical_or.reduceat(moved, start).all():
                return False
        lights = []
        attributes: tuple[list, list] = ([], [])  # boundary stretches, neighbour spans
        for lane in lanes:
            if not isinstance(lane.stop_controlled, bool | np.bool_):
                return False
            for rel in (lane.left, lane.right, lane.prev, lane.next):
                if lane.id in rel or not id_set.issuperset(rel):
                    return False
            if int(lane.lane_type) not in lane_types:
                return False
            if not _lane_attributes_collect(lane, attributes):
                return False
            if lane.light is not None:
                light = lane.light
                if not (
                    isinstance(light, np.ndarray)
                    and light.dtype.kind in "iu"
                    and light.shape == (scene.num_history,)
                ):
                    return False
                lights.append(light)
        if not _stretches_pass(*attributes):
            return False
        return not lights or bool(np.isin(np.concatenate(lights), sorted(light_states)).all())
    except Exception:  # the lane-by-lane checks report it
        return False


# Exactly these types pass the fast check (``_is_number`` accepts their subclasses too, and
# the lane-by-lane check then decides).
_NUMBER_TYPES = frozenset(
    {int, float, np.float64, np.float32, np.float16, np.int64, np.int32, np.int16, np.int8}
    | {np.uint64, np.uint32, np.uint16, np.uint8}
)


def _lane_attributes_collect(lane: Lane, attributes: tuple[list, list]) -> bool:
    """The scalar checks of ``_lane_attribute_problem`` (False: some may fail); appends the
    lane's boundary stretches and neighbour spans to ``attributes`` for ``_stretches_pass``."""
    speed = lane.speed_limit
    if not (type(speed) in _NUMBER_TYPES and math.isfinite(speed) and speed >= 0):
        return False
    if type(lane.is_intersection) not in (bool, np.bool_):
        return False
    stretches, spans = attributes
    stretches += lane.left_boundary
    stretches += lane.right_boundary
    if lane.neighbor_spans:
        neighbours = set(lane.left) | set(lane.right)
        if not neighbours.issuperset(lane.neighbor_spans):
            return False
        spans += lane.neighbor_spans.values()
    return True


def _stretches_pass(stretches: list, spans: list) -> bool:
    """Every boundary stretch 3 numbers (start <= end, a known boundary type) and every
    neighbour span 4 (both starts <= their ends), all finite: ``_stretch_problem`` at once."""
    for items, size in ((stretches, 3), (spans, 4)):
        if not items:
            continue
        if not all(type(x) in (tuple, list) and len(x) == size for x in items):
            return False
        if not all(type(v) in _NUMBER_TYPES for x in items for v in x):
            return False
        values = np.array(items, np.float64)
        if not np.isfinite(values).all() or (values[:, 0] > values[:, 1]).any():
            return False
        if size == 4 and (values[:, 2] > values[:, 3]).any():
            return False
        if size == 3 and not np.isin(np.trunc(values[:, 2]), sorted(_BOUNDARY_TYPES)).all():
            return False
    return True


def _signs_pass(scene: Scene, sign_types: set) -> bool:
    try:
        signs = scene.signs
        if not all(int(sign.sign_type) in sign_types for sign in signs):
            return False
        if not _polylines_pass([sign.points for sign in signs]):
            return False
        polygons = [sign.points for sign in signs if sign.is_polygon]
        if not polygons:
            return True
        # At least 3 distinct points (to 1e-9 m) per polygon: sort each polygon's rounded
        # points and count those unlike their predecessor (equal values merge, as in
        # num_distinct_points).
        count = np.array([len(p) for p in polygons])
        owner = np.repeat(np.arange(len(polygons)), count)
        r = np.round(np.concatenate(polygons).astype(np.float64), 9)
        order = np.lexsort((r[:, 1], r[:, 0], owner))
        r, owner = r[order], owner[order]
        new = np.ones(len(r), bool)
        new[1:] = (owner[1:] != owner[:-1]) | (r[1:] != r[:-1]).any(axis=1)
        return bool((np.bincount(owner, weights=new, minlength=len(polygons)) >= 3).all())
    except Exception:  # the sign-by-sign checks report it
        return False
