"""The independent kinematic simulator (``hdgt_jax.data.simulators.kinematic``): reproducible
streams,
valid scenes, consistent lane topology and physically plausible tracks. Its export in the
INTERACTION layout round-trips in ``test_data_export.py``."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from hdgt_jax.data.simulators import kinematic
from hdgt_jax.enums import AgentType

NUM = 24


@functools.cache
def scenes():
    return [kinematic.make_scene(i, "train", 0) for i in range(NUM)]


def test_streams_are_reproducible_and_distinct():
    a, b = kinematic.make_scene(5, "val", 3), kinematic.make_scene(5, "val", 3)
    np.testing.assert_array_equal(a.agents.xy, b.agents.xy)
    assert [x.id for x in a.lanes] == [x.id for x in b.lanes]
    for other in (
        kinematic.make_scene(6, "val", 3),
        kinematic.make_scene(5, "train", 3),
        kinematic.make_scene(5, "val", 4),
    ):
        assert other.agents.xy.shape != a.agents.xy.shape or not np.allclose(
            other.agents.xy, a.agents.xy
        )
    source = kinematic.KinematicSource("val", 7, 3)
    assert len(source) == 7 and source[5].scene_id == a.scene_id
    with pytest.raises(IndexError):
        source[7]
    with pytest.raises(ValueError, match="unknown split 'dev'"):
        kinematic.KinematicSource("dev", 1, 0)


def test_lane_topology_is_symmetric_and_pieces_meet():
    for scene in scenes():
        lanes = {x.id: x for x in scene.lanes}
        for lane in scene.lanes:
            for other in lane.next:
                assert lane.id in lanes[other].prev
                gap = np.linalg.norm(lane.centerline[-1] - lanes[other].centerline[0])
                assert gap < 1e-9, (scene.scene_id, lane.id, other)
            for other in lane.left:
                assert lane.id in lanes[other].right
    ids = {x.id for s in scenes() for x in s.lanes}
    assert 3000 in ids and 4000 in ids  # exits and entries occur


def test_tracks_are_plausible_and_varied():
    types, partial, moving = set(), 0, 0
    for scene in scenes():
        a = scene.agents
        assert a.is_target.any()
        assert (a.valid[a.is_target]).all()
        assert (a.types[a.is_target] == AgentType.VEHICLE).all()
        types |= set(a.types.tolist())
        partial += int((~a.valid.all(axis=1)).sum())
        both = a.valid[:, 1:] & a.valid[:, :-1]
        step = np.diff(a.xy, axis=1) / scene.dt
        assert speed_of(a)[a.valid].max() < 20.0
        # Finite differences of the noisy positions agree with the reported velocities.
        err = np.linalg.norm(step - (a.vel[:, 1:] + a.vel[:, :-1]) / 2, axis=-1)[both]
        assert np.median(err) < 0.6
        # Vehicles drive forward: their velocity points along their yaw.
        cars = a.valid & (a.types == AgentType.VEHICLE)[:, None] & (speed_of(a) > 2.0)
        along = np.cos(np.arctan2(a.vel[..., 1], a.vel[..., 0]) - a.heading)[cars]
        assert along.min() > 0.9
        moving += int(cars.any(axis=1).sum())
    assert types == {int(AgentType.VEHICLE), int(AgentType.PEDESTRIAN), int(AgentType.CYCLIST)}
    assert partial > NUM  # agents enter and leave during the recording
    assert moving > 5 * NUM


def speed_of(agents) -> np.ndarray:
    return np.linalg.norm(agents.vel, axis=-1)
