"""The type vocabularies shared by the scene, the graph and the model: agent, lane,
boundary, sign and light types, the edge types, the agent history channels."""

from __future__ import annotations

import enum


class AgentType(enum.IntEnum):
    VEHICLE = 0
    PEDESTRIAN = 1
    CYCLIST = 2
    OTHER = 3


class LaneType(enum.IntEnum):
    UNDEFINED = 0
    FREEWAY = 1
    SURFACE_STREET = 2
    BIKE_LANE = 3


class BoundaryType(enum.IntEnum):
    """The line along a lane's left or right side, as far as the map says (each loader maps
    its own line types onto these: README, Datasets, "Map attributes")."""

    UNKNOWN = 0  # the map does not say
    NONE = 1  # no painted line (virtual, implicit)
    BROKEN = 2  # a single broken line: lane change allowed
    SOLID = 3  # a single solid line
    DOUBLE_BROKEN = 4
    DOUBLE_SOLID = 5
    MIXED = 6  # a solid and a broken line side by side (passing allowed from one side)
    ROAD_EDGE = 7  # curb, road border, guard rail: the end of the road


class SignType(enum.IntEnum):
    """Non-drivable map elements (the paper's "traffic signs")."""

    CROSSWALK = 0  # polygon
    STOP_SIGN = 1  # polygon: a small square around the sign position, made by the loader
    SPEED_BUMP = 2  # polygon
    ROAD_EDGE = 3  # polyline: curb / end of road
    ROAD_EDGE_MEDIAN = 4  # polyline
    LINE_BROKEN_WHITE = 5  # polyline, lane change allowed
    LINE_SOLID_WHITE = 6
    LINE_DOUBLE_WHITE = 7
    LINE_BROKEN_YELLOW = 8
    LINE_SOLID_YELLOW = 9
    LINE_DOUBLE_YELLOW = 10
    LINE_OTHER = 11  # virtual / unknown painted lines
    DRIVEWAY = 12  # polygon
    STOP_LINE = 13  # polyline (Lanelet2 ``stop_line`` ways)
    PEDESTRIAN_MARKING = 14  # polyline: one edge of a painted crossing (Lanelet2 ways)

    @property
    def is_polygon(self) -> bool:
        return self in _POLYGON_SIGNS


_POLYGON_SIGNS = frozenset(
    {SignType.CROSSWALK, SignType.STOP_SIGN, SignType.SPEED_BUMP, SignType.DRIVEWAY}
)


class LightState(enum.IntEnum):
    """Traffic-light state of a lane at one step (Waymo's TrafficSignalLaneState.State)."""

    UNKNOWN = 0  # also: no traffic light controls this lane
    ARROW_STOP = 1
    ARROW_CAUTION = 2
    ARROW_GO = 3
    STOP = 4
    CAUTION = 5
    GO = 6
    FLASHING_STOP = 7
    FLASHING_CAUTION = 8


class EdgeType(str, enum.Enum):
    """Directed in-edge relations ``u -> v``, named ``{src}2{dst}`` (the same string everywhere).

    For the lane-lane relations the name says what the source is *to the destination*:
    ``lane_next`` edges come from a successor of v, ``lane_prev`` from a predecessor,
    ``lane_left`` / ``lane_right`` from v's left / right neighbour.
    ``agent2agent`` includes a self-loop (each agent is its own nearest neighbour).
    """

    AGENT2AGENT = "agent2agent"
    LANE2AGENT = "lane2agent"
    SIGN2AGENT = "sign2agent"
    AGENT2LANE = "agent2lane"
    AGENT2SIGN = "agent2sign"
    LANE_NEXT = "lane_next"
    LANE_PREV = "lane_prev"
    LANE_LEFT = "lane_left"
    LANE_RIGHT = "lane_right"

    @property
    def src(self) -> str:
        return _EDGE_ENDPOINTS[self][0]

    @property
    def dst(self) -> str:
        return _EDGE_ENDPOINTS[self][1]


_EDGE_ENDPOINTS = {
    EdgeType.AGENT2AGENT: ("agent", "agent"),
    EdgeType.LANE2AGENT: ("lane", "agent"),
    EdgeType.SIGN2AGENT: ("sign", "agent"),
    EdgeType.AGENT2LANE: ("agent", "lane"),
    EdgeType.AGENT2SIGN: ("agent", "sign"),
    EdgeType.LANE_NEXT: ("lane", "lane"),
    EdgeType.LANE_PREV: ("lane", "lane"),
    EdgeType.LANE_LEFT: ("lane", "lane"),
    EdgeType.LANE_RIGHT: ("lane", "lane"),
}

EDGE_TYPES: tuple[str, ...] = tuple(e.value for e in EdgeType)
NODE_TYPES: tuple[str, ...] = ("agent", "lane", "sign")

# Per-step agent history feature channels (agent frame), see SceneGraph.agent_hist.
AGENT_FEATURES: tuple[str, ...] = (
    "x",
    "y",
    "vx",
    "vy",
    "cos_h",
    "sin_h",
    "length",
    "width",
    "valid",
    "extrapolated",
)
