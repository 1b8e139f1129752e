"""Waymo Open Motion loader: TFRecord framing, the Scenario schema, Scenario -> Scene, splits.

Exact values are checked against an independent walk of the protobuf wire format
(``_fields`` below: tags, varints, length-delimited bytes), so a wrong field number in
``waymo_proto`` shows up as a mismatch.
"""

from __future__ import annotations

import collections
import json
import os
import pathlib
import pickle
import struct
import time

import numpy as np
import pytest

from hdgt_jax.data.datasets import tfrecord, waymo
from hdgt_jax.data.datasets import waymo_proto as wp
from hdgt_jax.data.graph import build_graph
from hdgt_jax.data.graph_config import GraphConfig
from hdgt_jax.enums import AgentType, SignType

FIXTURES = pathlib.Path(__file__).resolve().parents[3] / ".." / "shared" / "fixtures" / "waymo"
AV2 = "av2_0a1e6f0a.tfrecord"
REAL_A = "womd_real_scenario_a.tfrecord"
REAL_B = "womd_real_scenario_b.tfrecord"


def _fixture(name: str) -> pathlib.Path:
    if not FIXTURES.is_dir():
        pytest.skip(f"fixture folder {FIXTURES} is missing")
    return FIXTURES / name


def _graph_config(**overrides) -> GraphConfig:
    sizes = dict(max_agents=128, max_lanes=256, max_signs=128)
    return GraphConfig(
        num_history=waymo.NUM_HISTORY, num_future=waymo.NUM_FUTURE, **sizes | overrides
    )


# ----------------------------------------------------------------------------------------
# An independent reader: framing by hand, protobuf wire format by hand
# ----------------------------------------------------------------------------------------


def _raw_record(path: pathlib.Path) -> bytes:
    """The data of the first record, framing parsed by hand (CRCs not checked here)."""
    raw = path.read_bytes()
    (length,) = struct.unpack("<Q", raw[:8])
    return raw[12 : 12 + length]


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        byte = buf[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7


def _fields(buf: bytes) -> dict[int, list[tuple[int, object]]]:
    """field number -> [(wire type, value)]; value int (varint) or bytes."""
    out: dict[int, list] = collections.defaultdict(list)
    pos = 0
    while pos < len(buf):
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire == 1:
            value, pos = buf[pos : pos + 8], pos + 8
        elif wire == 2:
            n, pos = _varint(buf, pos)
            value, pos = buf[pos : pos + n], pos + n
        elif wire == 5:
            value, pos = buf[pos : pos + 4], pos + 4
        else:
            raise AssertionError(f"wire type {wire}")
        out[number].append((wire, value))
    return out


def _ints(entries) -> list[int]:
    """A repeated integer field, packed (wire type 2) or not."""
    values = []
    for wire, value in entries:
        if wire == 0:
            values.append(value)
        else:
            pos = 0
            while pos < len(value):
                v, pos = _varint(value, pos)
                values.append(v)
    return values


def _one(fields, number, default=0):
    entries = fields.get(number)
    return entries[-1][1] if entries else default


def _double(fields, number) -> float:
    value = _one(fields, number, None)
    return struct.unpack("<d", value)[0] if value is not None else 0.0


def _float(fields, number) -> float:
    value = _one(fields, number, None)
    return struct.unpack("<f", value)[0] if value is not None else 0.0


# MapFeature oneof field numbers (DATA_FORMATS.md section 2.3)
_FEATURE_FIELDS = {
    3: "lane",
    4: "road_line",
    5: "road_edge",
    7: "stop_sign",
    8: "crosswalk",
    9: "speed_bump",
    10: "driveway",
}


def _wire_scenario(path: pathlib.Path) -> dict:
    top = _fields(_raw_record(path))
    tracks = []
    for _, track_bytes in top[2]:
        t = _fields(track_bytes)
        states = [_fields(s) for _, s in t.get(3, [])]
        tracks.append(
            {
                "id": _one(t, 1),
                "type": _one(t, 2),
                "valid": np.array([bool(_one(s, 11)) for s in states]),
                "x": np.array([_double(s, 2) for s in states]),
                "y": np.array([_double(s, 3) for s in states]),
                "heading": np.array([_float(s, 8) for s in states]),
            }
        )
    features = collections.defaultdict(dict)
    for _, feature_bytes in top[8]:
        f = _fields(feature_bytes)
        fid = _one(f, 1)
        for number, kind in _FEATURE_FIELDS.items():
            if number in f:
                features[kind][fid] = _fields(_one(f, number))
    return {
        "scenario_id": _one(top, 5).decode(),
        "tracks": tracks,
        "to_predict": [_one(_fields(p), 1) for _, p in top.get(11, [])],
        "sdc": _one(top, 6, None),
        "features": features,
    }


def _scene(name: str):
    (scene,) = waymo.scenes_from_path(str(_fixture(name)))
    return scene


# ----------------------------------------------------------------------------------------
# TFRecord framing
# ----------------------------------------------------------------------------------------


def test_crc32c_check_value_and_mask():
    assert tfrecord.crc32c(b"123456789") == 0xE3069283
    crc = 0xE3069283
    expected = ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF
    assert tfrecord.masked_crc32c(b"123456789") == expected
    assert tfrecord.unmask_crc(expected) == crc
    for value in (0, 1, 0xFFFFFFFF, 0x12345678):
        assert tfrecord.unmask_crc(tfrecord.mask_crc(value)) == value


def test_writer_reader_round_trip(tmp_path):
    path = str(tmp_path / "x.tfrecord")
    records = [b"", b"a", os.urandom(1000), b"xyz" * 50]
    tfrecord.write_records(path, records)
    offsets = tfrecord.build_index(path)
    assert offsets.tolist() == [0, 16, 33, 1049]  # 16 bytes of framing per record
    assert list(tfrecord.iter_records(path)) == records
    assert [tfrecord.read_record(path, o) for o in offsets[::-1]] == records[::-1]


def test_fixture_framing_matches_hand_parse():
    path = _fixture(REAL_A)
    assert tfrecord.build_index(str(path)).tolist() == [0]
    assert list(tfrecord.iter_records(str(path))) == [_raw_record(path)]


def _bad_copy(tmp_path, edit) -> str:
    raw = bytearray(_fixture(AV2).read_bytes())
    path = tmp_path / "bad.tfrecord"
    path.write_bytes(bytes(edit(raw)))
    return str(path)


def _flip(position):
    def edit(raw):
        raw[position] ^= 0x01
        return raw

    return edit


@pytest.mark.parametrize(
    "edit, message, record",
    [
        (lambda raw: raw[:-10], "truncated file", 0),
        (lambda raw: raw + b"\x00" * 5, "truncated file", 1),  # a partial header at the end
        (_flip(8), "length CRC mismatch", 0),
        (_flip(3), "length CRC mismatch", 0),  # the length itself
        (_flip(5000), "data CRC mismatch", 0),
        (_flip(-1), "data CRC mismatch", 0),  # the stored data CRC
    ],
)
def test_bad_framing_names_file_record_and_offset(tmp_path, edit, message, record):
    path = _bad_copy(tmp_path, edit)
    offset = 0 if record == 0 else os.path.getsize(path) - 5
    where = f"{path}: TFRecord record {record} at byte offset {offset}: {message}"
    with pytest.raises(ValueError) as info:
        list(tfrecord.iter_records(path))
    assert str(info.value).startswith(where)
    with pytest.raises(ValueError) as info:
        list(waymo.scenes_from_path(path))
    assert str(info.value).startswith(where)
    if message != "data CRC mismatch":  # the index reads headers only
        with pytest.raises(ValueError) as info:
            tfrecord.build_index(path)
        assert str(info.value).startswith(where)


def test_truncated_second_record_names_its_number_and_offset(tmp_path):
    path = str(tmp_path / "two.tfrecord")
    tfrecord.write_records(path, [b"first", b"second"])
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) - 3)
    with pytest.raises(
        ValueError, match=r"two\.tfrecord: TFRecord record 1 at byte offset 21: trunc"
    ):
        tfrecord.build_index(path)
    # Reading on: the index stops at the bad record, whose read raises again.
    offsets = tfrecord.build_index(path, stop_at_error=True)
    assert offsets.tolist() == [0, 21]
    assert tfrecord.read_record(path, 0) == b"first"
    with pytest.raises(ValueError, match="record 1 at byte offset 21"):
        tfrecord.read_record(path, 21, record=1)


def test_gzip_file_gets_a_hint(tmp_path):
    path = tmp_path / "x.tfrecord.gz"
    path.write_bytes(b"\x1f\x8b" + os.urandom(40))
    with pytest.raises(ValueError, match="gzip"):
        tfrecord.build_index(str(path))


# ----------------------------------------------------------------------------------------
# Schema
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", [AV2, REAL_A, REAL_B])
def test_schema_matches_wire_walk(name):
    path = _fixture(name)
    wire = _wire_scenario(path)
    scenario = wp.Scenario()
    scenario.ParseFromString(_raw_record(path))
    assert scenario.scenario_id == wire["scenario_id"]
    assert [t.id for t in scenario.tracks] == [t["id"] for t in wire["tracks"]]
    assert [t.object_type for t in scenario.tracks] == [t["type"] for t in wire["tracks"]]
    assert [p.track_index for p in scenario.tracks_to_predict] == wire["to_predict"]
    assert scenario.sdc_track_index == wire["sdc"]
    track, raw = scenario.tracks[-1], wire["tracks"][-1]
    np.testing.assert_array_equal([s.valid for s in track.states], raw["valid"])
    np.testing.assert_array_equal([s.center_x for s in track.states], raw["x"])
    np.testing.assert_array_equal([s.heading for s in track.states], raw["heading"])
    lanes = {f.id: f.lane for f in scenario.map_features if f.HasField("lane")}
    assert lanes.keys() == wire["features"]["lane"].keys()
    for fid, fields in wire["features"]["lane"].items():
        assert list(lanes[fid].entry_lanes) == _ints(fields.get(9, []))
        assert list(lanes[fid].exit_lanes) == _ints(fields.get(10, []))


def test_schema_skips_unknown_fields_and_reads_packed_or_not():
    raw = _raw_record(_fixture(AV2))
    unknown = bytes([15 << 3 | 0, 7]) + bytes([3 << 3 | 2, 2]) + b"hi"  # fields 15, 3: unknown
    a, b = wp.Scenario(), wp.Scenario()
    a.ParseFromString(raw)
    b.ParseFromString(raw + unknown)
    assert a.scenario_id == b.scenario_id and len(a.tracks) == len(b.tracks)
    packed = bytes([9 << 3 | 2, 2, 5, 6])
    unpacked = bytes([9 << 3 | 0, 5, 9 << 3 | 0, 6])
    for encoding in (packed, unpacked):
        lane = wp.LaneCenter()
        lane.ParseFromString(encoding)
        assert list(lane.entry_lanes) == [5, 6]
    assert wp.MapFeature.DESCRIPTOR.oneofs_by_name["feature_data"].fields[0].name == "lane"


# ----------------------------------------------------------------------------------------
# Scenario -> Scene on the fixtures
# ----------------------------------------------------------------------------------------

# Raw counts from the fixture README; loaded counts measured (agents: tracks observed in the
# history; one lane and one road line of scenario a have a single point; the map attributes
# not read, ``unused_*``, are checked against the proto in test_waymo_map.py).
EXPECTED = {
    AV2: dict(
        tracks=54,
        raw_types={1: 32, 2: 12, 4: 10},
        targets=6,
        sdc=139703,
        agents=25,
        lanes=71,
        raw_features={"lane": 71, "road_line": 37, "crosswalk": 6, "road_edge": 2},
        signs=45,
        dropped_map={"unused_map_z": 116, "unused_neighbor_boundaries": 14},
    ),
    REAL_A: dict(
        tracks=83,
        raw_types={1: 70, 2: 10, 3: 3},
        targets=3,
        sdc=2406,
        agents=55,
        lanes=198,
        raw_features={
            "lane": 199,
            "road_line": 59,
            "road_edge": 28,
            "stop_sign": 8,
            "crosswalk": 4,
            "speed_bump": 3,
        },
        signs=101,
        dropped_map={
            "lane_too_few_points": 1,
            "road_line_too_few_points": 1,
            "unused_map_z": 301,
            "unused_neighbor_boundaries": 458,
            "unused_signal_stop_points": 132,
            "unused_future_signal_states": 960,
        },
    ),
    REAL_B: dict(
        tracks=257,
        raw_types={1: 189, 2: 68},
        targets=4,
        sdc=2893,
        agents=116,
        lanes=114,
        raw_features={
            "lane": 114,
            "road_edge": 75,
            "road_line": 12,
            "speed_bump": 6,
            "crosswalk": 4,
            "stop_sign": 4,
        },
        signs=101,
        dropped_map={"unused_map_z": 215, "unused_neighbor_boundaries": 119},
    ),
}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_fixture_counts(name):
    expected = EXPECTED[name]
    wire = _wire_scenario(_fixture(name))
    scene = _scene(name)
    a = scene.agents
    assert len(wire["tracks"]) == expected["tracks"]
    assert collections.Counter(t["type"] for t in wire["tracks"]) == expected["raw_types"]
    assert {k: len(v) for k, v in wire["features"].items()} == expected["raw_features"]
    assert scene.scene_id == wire["scenario_id"]
    assert (a.num, len(scene.lanes), len(scene.signs)) == (
        expected["agents"],
        expected["lanes"],
        expected["signs"],
    )
    assert scene.meta["num_dropped_agents"] == expected["tracks"] - expected["agents"]
    assert scene.meta["dropped"] == {"not_observed_in_history": expected["tracks"] - a.num}
    assert scene.meta["dropped_map"] == expected["dropped_map"]
    assert (scene.num_history, scene.num_future, scene.dt) == (11, 80, 0.1)
    assert a.ids[a.is_ego].tolist() == [expected["sdc"]] == [scene.meta["sdc_id"]]
    target_ids = {wire["tracks"][i]["id"] for i in wire["to_predict"]}
    assert set(a.ids[a.is_target].tolist()) == target_ids
    assert a.is_target.sum() == expected["targets"]
    assert scene.meta["file"] == name and scene.meta["record"] == 0
    assert json.loads(json.dumps(scene.meta)) == scene.meta  # JSON-able, stable keys
    # Every kept agent is a typed track observed in the history, in track order.
    by_id = {t["id"]: t for t in wire["tracks"]}
    observed = [t["id"] for t in wire["tracks"] if t["valid"][:11].any() and t["type"] != 0]
    assert a.ids.tolist() == observed
    names = {
        1: AgentType.VEHICLE,
        2: AgentType.PEDESTRIAN,
        3: AgentType.CYCLIST,
        4: AgentType.OTHER,
    }
    assert [int(t) for t in a.types] == [names[by_id[i]["type"]] for i in a.ids.tolist()]


def test_real_scenario_a_difficulty_lights_and_stop_signs():
    scene = _scene(REAL_A)
    assert scene.meta["difficulty"] == {"2320": 1, "1676": 1, "1675": 2}
    lit = [lane for lane in scene.lanes if lane.light.any()]
    assert len(lit) == 6
    assert all(lane.light.shape == (11,) for lane in scene.lanes)
    assert sum(lane.stop_controlled for lane in scene.lanes) == 8
    stops = [s for s in scene.signs if s.sign_type == SignType.STOP_SIGN]
    assert len(stops) == 8
    side = np.ptp(stops[0].points, axis=0)
    np.testing.assert_allclose(side, [waymo.STOP_SIGN_SIZE_M] * 2)
    # The lane light equals the state given in dynamic_map_states at each observed step.
    scenario = wp.Scenario()
    scenario.ParseFromString(_raw_record(_fixture(REAL_A)))
    lane = lit[0]
    for step in range(11):
        states = [
            s.state for s in scenario.dynamic_map_states[step].lane_states if s.lane == lane.id
        ]
        assert lane.light[step] == (states[0] if states else 0)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_states_gated_on_valid_and_headings_wrapped(name):
    wire = _wire_scenario(_fixture(name))
    scene = _scene(name)
    a = scene.agents
    by_id = {t["id"]: t for t in wire["tracks"]}
    raw_valid = np.stack([by_id[i]["valid"] for i in a.ids.tolist()])
    raw_x = np.stack([by_id[i]["x"] for i in a.ids.tolist()])
    raw_h = np.stack([by_id[i]["heading"] for i in a.ids.tolist()]).astype(np.float64)
    np.testing.assert_array_equal(a.valid, raw_valid)
    np.testing.assert_array_equal(a.xy[..., 0][a.valid], raw_x[a.valid])
    for values in (a.xy, a.vel, a.heading, a.length, a.width):
        assert not values[~a.valid].any()  # 0 at every invalid step
    assert (a.heading >= -np.pi).all() and (a.heading < np.pi).all()
    np.testing.assert_allclose(np.cos(a.heading[a.valid]), np.cos(raw_h[a.valid]), atol=1e-9)
    np.testing.assert_allclose(np.sin(a.heading[a.valid]), np.sin(raw_h[a.valid]), atol=1e-9)
    if name == REAL_A:
        # Unwrapped headings in the file; its plausible values at invalid steps (5 tracks) lie
        # in tracks never observed in the history (see the edited test below).
        assert (np.abs(raw_h[raw_valid]) > np.pi).sum() > 0
        stray = [t["id"] for t in wire["tracks"] if (t["x"][~t["valid"]] != 0).any()]
        assert len(stray) == 5 and not set(stray) & set(a.ids.tolist())


def test_values_at_invalid_steps_are_ignored(tmp_path):
    def plausible_invalid(scenario):
        for track in scenario.tracks:
            for state in track.states[:11]:
                if not state.valid:
                    state.center_x, state.center_y, state.heading = 12.0, 34.0, 5.0
                    state.velocity_x, state.length, state.width = 3.0, 4.0, 2.0

    (scene,) = waymo.scenes_from_path(_edited_fixture(tmp_path, plausible_invalid))
    a = scene.agents
    assert (~a.valid[:, :11]).sum() > 0
    for values in (a.xy, a.vel, a.heading, a.length, a.width):
        assert not values[~a.valid].any()


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_lane_references_match_raw_proto(name):
    wire = _wire_scenario(_fixture(name))["features"]["lane"]
    scene = _scene(name)
    present = {lane.id for lane in scene.lanes}

    def expected(ids):
        return tuple(i for i in dict.fromkeys(ids) if i in present)

    dangling = collections.Counter()
    for lane in scene.lanes:
        f = wire[lane.id]
        raw = {
            "prev": _ints(f.get(9, [])),
            "next": _ints(f.get(10, [])),
            "left": [_one(_fields(n), 1) for _, n in f.get(11, [])],
            "right": [_one(_fields(n), 1) for _, n in f.get(12, [])],
        }
        for relation, ids in raw.items():
            assert getattr(lane, relation) == expected(ids), (lane.id, relation)
            dangling[relation] += len(set(ids) - present)
        centerline = [(_double(_fields(p), 1), _double(_fields(p), 2)) for _, p in f[8]]
        np.testing.assert_array_equal(lane.centerline, centerline)
    for relation in ("prev", "next", "left", "right"):
        assert scene.meta["dropped_references"][relation] == dangling[relation]
    if name == REAL_A:
        assert +dangling == {"next": 1}  # the exit of a lane into the one-point lane
        assert sum(len(lane.left) for lane in scene.lanes) == 191


def test_signs_types_and_polygons():
    scene = _scene(AV2)
    counts = collections.Counter(SignType(s.sign_type) for s in scene.signs)
    assert counts[SignType.CROSSWALK] == 6 and counts[SignType.ROAD_EDGE] == 2
    assert sum(v for k, v in counts.items() if k.name.startswith("LINE_")) == 37
    for sign in scene.signs:
        assert len(np.unique(sign.points, axis=0)) >= (3 if sign.is_polygon else 2)
        if sign.is_polygon:
            assert not np.array_equal(sign.points[0], sign.points[-1])
    ids = [s.id for s in scene.signs]
    assert len(set(ids)) == len(ids)


def test_closed_polygon_loses_its_repeated_point_and_road_line_types():
    scenario = wp.Scenario()
    scenario.ParseFromString(_raw_record(_fixture(AV2)))
    crosswalk = next(f for f in scenario.map_features if f.HasField("crosswalk"))
    first = crosswalk.crosswalk.polygon[0]
    crosswalk.crosswalk.polygon.add(x=first.x, y=first.y, z=first.z)
    line = next(f for f in scenario.map_features if f.HasField("road_line"))
    line.road_line.type = wp.RoadLine.TYPE_PASSING_DOUBLE_YELLOW
    scene = waymo.scene_from_proto(scenario)
    signs = {s.id: s for s in scene.signs}
    assert len(signs[crosswalk.id].points) == 4
    assert signs[line.id].sign_type == SignType.LINE_DOUBLE_YELLOW


# ----------------------------------------------------------------------------------------
# Graph building
# ----------------------------------------------------------------------------------------


def test_real_scenario_graphs_and_agent_cut():
    scene = _scene(REAL_B)
    graph = build_graph(scene, _graph_config(max_agents=128))
    assert int(graph.num_truncated["agents"]) == 0  # 116 of the 257 tracks are observed
    assert int(graph.agent_mask.sum()) == scene.agents.num == 116
    cut = build_graph(scene, _graph_config(max_agents=64))
    assert int(cut.num_truncated["agents"]) == scene.agents.num - 64
    assert int(cut.agent_is_target.sum()) == 4  # targets are never cut
    graph_a = build_graph(_scene(REAL_A), _graph_config())
    assert int(graph_a.agent_is_target.sum()) == 3
    assert graph_a.edges["lane_next"].mask.any() and graph_a.edges["lane_left"].mask.any()


# ----------------------------------------------------------------------------------------
# Bad records
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("payload", [b"\xff" * 64, np.random.default_rng(0).bytes(300), b""])
def test_record_that_is_not_a_scenario(tmp_path, payload):
    path = str(tmp_path / "junk.tfrecord")
    tfrecord.write_records(path, [payload])
    with pytest.raises(ValueError, match=r"junk\.tfrecord: record 0: .*(Scenario|tracks)"):
        list(waymo.scenes_from_path(path))


def _edited_fixture(tmp_path, edit, name="edited.tfrecord") -> str:
    scenario = wp.Scenario()
    scenario.ParseFromString(_raw_record(_fixture(AV2)))
    edit(scenario)
    path = str(tmp_path / name)
    tfrecord.write_records(path, [scenario.SerializeToString()])
    return path


def _set_current(index):
    def edit(scenario):
        scenario.current_time_index = index

    return edit


def _drop_states(scenario):
    del scenario.tracks[3].states[50:]


def _drop_timestamps(scenario):
    del scenario.timestamps_seconds[50:]


@pytest.mark.parametrize(
    "edit, message",
    [
        (_set_current(9), "current_time_index: 9"),
        (_drop_states, r"Track \d+\.states: 50 states for 91"),
        (_drop_timestamps, "timestamps_seconds: 50 steps"),
    ],
)
def test_wrong_layout_names_file_and_record(tmp_path, edit, message):
    path = _edited_fixture(tmp_path, edit)
    with pytest.raises(ValueError, match=f"edited.tfrecord: record 0: .*{message}"):
        list(waymo.scenes_from_path(path))


def test_history_only_test_record_has_no_future(tmp_path):
    def history_only(scenario):
        del scenario.timestamps_seconds[11:]
        del scenario.dynamic_map_states[11:]
        for track in scenario.tracks:
            del track.states[11:]

    (tmp_path / "testing").mkdir()
    _edited_fixture(tmp_path, history_only, "testing/t.tfrecord-00000-of-00001")
    source = waymo.open_split(str(tmp_path), "test", 0)
    scene = source[0]
    assert scene.agents.num_steps == 91 and scene.num_future == 80
    assert not scene.agents.valid[:, 11:].any() and scene.meta["has_future"] is False
    assert scene.agents.is_target.sum() == 6
    build_graph(scene, _graph_config())


def test_unset_type_is_dropped_and_counted(tmp_path):
    def unset(scenario):
        scenario.tracks[0].object_type = wp.Track.TYPE_UNSET

    (scene,) = waymo.scenes_from_path(_edited_fixture(tmp_path, unset))
    assert scene.meta["dropped"]["type_unset"] == 1


# ----------------------------------------------------------------------------------------
# Splits: layout, random access, cached indexes
# ----------------------------------------------------------------------------------------


def _link_fixtures(root: pathlib.Path, folder: str) -> None:
    (root / folder).mkdir(parents=True)
    for name in (AV2, REAL_A, REAL_B):
        os.symlink(_fixture(name), root / folder / name)


@pytest.mark.parametrize("folder", ["validation", "uncompressed/scenario/validation", "val"])
def test_open_split_layouts_and_pickle(tmp_path, folder):
    _link_fixtures(tmp_path, folder)
    source = waymo.open_split(str(tmp_path), "val", 0)
    assert len(source) == 3
    assert (source.dt, source.num_history, source.num_future) == (0.1, 11, 80)
    clone = pickle.loads(pickle.dumps(source))
    assert clone[1].scene_id == "637f20cafde22ff8"  # file order: av2, real a, real b
    assert [f[0] for f in source.describe()["files"]] == [AV2, REAL_A, REAL_B]
    assert len(waymo.open_split(str(tmp_path), "val", 2)) == 2
    with pytest.raises(ValueError, match="no Waymo train files"):
        waymo.open_split(str(tmp_path), "train", 0)


def test_bad_file_fails_only_its_scene(tmp_path):
    _link_fixtures(tmp_path, "training")
    raw = bytearray(_fixture(AV2).read_bytes())
    raw[5000] ^= 1
    (tmp_path / "training" / "a_bad.tfrecord").write_bytes(bytes(raw))
    source = waymo.open_split(str(tmp_path), "train", 0)
    assert len(source) == 4
    with pytest.raises(ValueError, match=r"a_bad\.tfrecord: TFRecord record 0 .*data CRC"):
        source[0]
    assert source[1].scene_id == "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


def test_index_is_cached_and_reused(tmp_path, monkeypatch):
    split = tmp_path / "data" / "training"
    split.mkdir(parents=True)
    num_files, per_file = 200, 50
    for f in range(num_files):
        records = [f"{f}:{r}".encode() for r in range(per_file)]
        tfrecord.write_records(str(split / f"s.tfrecord-{f:05d}-of-{num_files:05d}"), records)
    builds = []
    real_build = tfrecord.build_index
    monkeypatch.setattr(
        tfrecord, "build_index", lambda path, **kw: builds.append(path) or real_build(path, **kw)
    )
    cache = str(tmp_path / "cache")
    first = waymo.open_split(str(tmp_path / "data"), "train", 0, cache_dir=cache)
    assert len(builds) == num_files and len(first) == num_files * per_file
    start = time.perf_counter()
    second = waymo.open_split(str(tmp_path / "data"), "train", 0, cache_dir=cache)
    elapsed = time.perf_counter() - start
    assert len(builds) == num_files  # no rebuild
    assert elapsed < 1.0
    assert len(second) == num_files * per_file
    assert second.describe() == first.describe()
    for index in (0, 49, 50, 5555, num_files * per_file - 1):
        path, record, offset = second.locate(index)
        assert record == index % per_file
        assert tfrecord.read_record(path, offset) == f"{index // per_file}:{record}".encode()
    with pytest.raises(IndexError):
        second.locate(num_files * per_file)
    # A changed file gets a new index; the first 120 scenes need only 3 files.
    tfrecord.write_records(str(split / "s.tfrecord-00000-of-00200"), [b"only"])
    third = waymo.open_split(str(tmp_path / "data"), "train", 120, cache_dir=cache)
    assert len(builds) == num_files + 1
    assert len(third) == 120 and len(third.files) == 4  # 1 + 50 + 50 + 19
