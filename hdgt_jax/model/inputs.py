"""What the model reads: every ``SceneGraph`` field is a model input group or listed as
not one. tests/model/test_sensitivity.py checks both lists against the ``SceneGraph`` fields and
proves that every input group changes the targets' outputs (and that the inert ones do not)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

from hdgt_jax.enums import EDGE_TYPES

# ----------------------------------------------------------------------------------------
# What the model reads: every SceneGraph field is a model input group or listed as not one.
# tests/model/test_sensitivity.py checks both lists against the SceneGraph fields and proves that
# every input group changes the targets' outputs (and that the inert ones do not).
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class InputGroup:
    """One group of model inputs, perturbed together by the sensitivity tests.

    Attributes:
      name: group name.
      field: ``SceneGraph`` field, or ``edges/<edge type>/pose``.
      channels: names of the last-axis channels of ``field`` the group holds (history
        features of ``AGENT_FEATURES``); empty: the whole field.
      continuous: float values (also checked by a gradient); else ids or flags.
      frame: "any", or "fixed" for inputs that only the fixed-frame ablation reads (the
        relative model is invariant to them by construction).
    """

    name: str
    field: str
    channels: tuple[str, ...] = ()
    continuous: bool = True
    frame: str = "any"


INPUT_GROUPS: tuple[InputGroup, ...] = (
    InputGroup("agent_position", "agent_hist", ("x", "y")),
    InputGroup("agent_velocity", "agent_hist", ("vx", "vy")),
    InputGroup("agent_heading", "agent_hist", ("cos_h", "sin_h")),
    InputGroup("agent_size", "agent_hist", ("length", "width")),
    InputGroup("agent_validity", "agent_hist", ("valid", "extrapolated")),
    InputGroup("agent_type", "agent_type", continuous=False),
    InputGroup("lane_points", "lane_points"),
    InputGroup("lane_type", "lane_type", continuous=False),
    InputGroup("lane_light", "lane_light", continuous=False),
    InputGroup("lane_stop", "lane_stop", continuous=False),
    InputGroup("lane_boundary", "lane_boundary", continuous=False),
    InputGroup("lane_speed_limit", "lane_speed_limit"),
    InputGroup("lane_intersection", "lane_intersection", continuous=False),
    InputGroup("sign_points", "sign_points"),
    InputGroup("sign_type", "sign_type", continuous=False),
    *(InputGroup(f"delta_pose/{e}", f"edges/{e}/pose") for e in EDGE_TYPES),
    InputGroup("agent_reference", "agent_ref", frame="fixed"),
    InputGroup("lane_reference", "lane_ref", frame="fixed"),
    InputGroup("sign_reference", "sign_ref", frame="fixed"),
    InputGroup("ego_flag", "agent_is_ego", continuous=False, frame="fixed"),
)

# SceneGraph fields that are not model inputs, and why.
NOT_INPUTS: Mapping[str, str] = {
    "agent_mask": "structure: which agent rows are real",
    "lane_mask": "structure: which lane rows are real",
    "sign_mask": "structure: which sign rows are real",
    **{f"edges/{e}/src": "structure: the source of every slot" for e in EDGE_TYPES},
    **{f"edges/{e}/mask": "structure: which slots are real" for e in EDGE_TYPES},
    "agent_is_target": "which rows are scored (and the fixed frame's origin without an ego)",
    "agent_future": "label",
    "agent_future_mask": "label mask",
    "agent_future_state": "label (benchmark metrics)",
    "agent_id": "bookkeeping: dataset track id",
    "num_truncated": "bookkeeping: padding statistics",
    "scene_index": "bookkeeping: position in the split",
    "scene_origin": "bookkeeping: the scene frame in the global frame (host only)",
}
