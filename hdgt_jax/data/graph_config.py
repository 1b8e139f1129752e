"""Sizes and rules of graph building (plain arguments; built from the config's data section)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

from hdgt_jax.enums import EDGE_TYPES, AgentType

# In-edge slots per destination and edge type. Lane->lane relations need only a few; agent
# destinations need more (the authors cap at 32).
DEFAULT_MAX_IN_EDGES: Mapping[str, int] = {
    "agent2agent": 16,
    "lane2agent": 32,
    "sign2agent": 16,
    "agent2lane": 8,
    "agent2sign": 8,
    "lane_next": 4,
    "lane_prev": 4,
    "lane_left": 2,
    "lane_right": 2,
}

# eps_i = speed_i * future_horizon_s + buffer(type_i), metres (paper Sec. 4.1.3).
DEFAULT_RADIUS_BUFFER_M: Mapping[int, float] = {
    int(AgentType.VEHICLE): 30.0,
    int(AgentType.PEDESTRIAN): 10.0,
    int(AgentType.CYCLIST): 20.0,
    int(AgentType.OTHER): 10.0,
}


@dataclasses.dataclass(frozen=True)
class GraphConfig:
    """Everything that fixes the shapes and the edges of a padded ``SceneGraph``.

    Attributes:
      max_agents, max_lanes, max_signs: node slots per type (A, L, S).
      lane_points, sign_points: points per resampled lane piece (P) / sign (Q).
      lane_split_m: lanes (and long sign polylines) longer than this are cut into pieces of
        equal length <= lane_split_m.
      max_in_edges: in-edge slots per destination for each edge type (K_e).
      radius_buffer_m: per ``AgentType`` buffer of the adaptive radius.
      num_history, num_future: H and F; scenes must match.
      max_targets: at most this many prediction targets per scene (0: up to ``max_agents``);
        a scene with more is an error. The model then computes what only the targets read
        at their rows only (``HDGT.max_targets``, which the run passes on); it changes no
        graph. Runs set it for the training split only (``run_config.BOUNDED_SPLIT``): their
        val / test graphs and predictions have every target.
      semantic_edges: True: the typed radius / topology edges (paper Sec. 4.1.3). False: the
        paper's fully connected ablation (Table "Semantic"), within the same slot caps: every
        edge type's candidate sources are all real nodes of its source type (no radius, no
        buffers), kept nearest first up to ``max_in_edges``; a lane's lane-lane in-edges are
        its nearest other lanes whatever the topology, filling the ``lane_next``,
        ``lane_prev``, ``lane_left`` and ``lane_right`` slots in that order (run the model
        with ``merge_lane_edges=True`` so that they form one relation).
    """

    max_agents: int = 64
    max_lanes: int = 128
    max_signs: int = 32
    lane_points: int = 20
    sign_points: int = 20
    lane_split_m: float = 20.0
    num_history: int = 10
    num_future: int = 30
    max_in_edges: Mapping[str, int] = dataclasses.field(
        default_factory=lambda: dict(DEFAULT_MAX_IN_EDGES)
    )
    radius_buffer_m: Mapping[int, float] = dataclasses.field(
        default_factory=lambda: dict(DEFAULT_RADIUS_BUFFER_M)
    )
    semantic_edges: bool = True
    max_targets: int = 0

    def __post_init__(self):
        missing = set(EDGE_TYPES) - set(self.max_in_edges)
        if missing:
            raise ValueError(f"GraphConfig.max_in_edges: missing edge types {sorted(missing)}")
        for name in ("max_agents", "max_lanes", "max_signs", "num_history", "num_future"):
            if getattr(self, name) < 1:
                raise ValueError(f"GraphConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("lane_points", "sign_points"):
            if getattr(self, name) < 2:
                raise ValueError(f"GraphConfig.{name} must be >= 2, got {getattr(self, name)}")
        if not 0 <= self.max_targets <= self.max_agents:
            raise ValueError(
                f"GraphConfig.max_targets must be in [0, max_agents={self.max_agents}] "
                f"(0: no bound), got {self.max_targets}"
            )
        if not isinstance(self.semantic_edges, bool):
            raise ValueError(
                f"GraphConfig.semantic_edges must be a bool, got {self.semantic_edges!r}"
            )
        if not self.lane_split_m > 0:
            raise ValueError(f"GraphConfig.lane_split_m must be > 0, got {self.lane_split_m}")
