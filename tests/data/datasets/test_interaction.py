"""Tests of the INTERACTION loader on the two fixture pairs, a challenge layout built in
tmp_path, the bad inputs it must name, and the submission writer."""

from __future__ import annotations

import collections
import csv
import pathlib
import pickle
import re
import shutil

import numpy as np
import pytest

from hdgt_jax.data.datasets import interaction, interaction_csv, lanelet_map
from hdgt_jax.data.graph import build_graph
from hdgt_jax.data.graph_config import GraphConfig
from hdgt_jax.enums import AgentType, LaneType, SignType
from hdgt_jax.scene import map_problem

FIXTURES = pathlib.Path(__file__).resolve().parents[3] / ".." / "shared" / "fixtures"
DIR = FIXTURES / "interaction"
TEST_CSV = DIR / "TestScenarioForScripts_vehicle_tracks_000.csv"
TEST_OSM = DIR / "TestScenarioForScripts.osm"
AV2_CSV = DIR / "av2_0a1e6f0a.csv"
AV2_OSM = DIR / "av2_0a1e6f0a.osm"

if not DIR.is_dir():
    pytest.skip(f"fixtures missing: {DIR}", allow_module_level=True)


def _rows(path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _write(path, rows: list[dict[str, str]], fieldnames=None) -> pathlib.Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fieldnames = fieldnames or list(rows[0])
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fieldnames, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    return path


@pytest.fixture(scope="module")
def test_scenes():
    return list(interaction.scenes_from_path(str(TEST_CSV), map_path=str(TEST_OSM)))


@pytest.fixture(scope="module")
def av2_scene():
    (scene,) = interaction.scenes_from_path(str(AV2_CSV), map_path=str(AV2_OSM))
    return scene


# ----------------------------------------------------------------------------------------
# TestScenarioForScripts: the recording layout
# ----------------------------------------------------------------------------------------


def test_recording_windows(test_scenes):
    # Frames 1..100 -> windows 1-40, 41-80, 81-100; the last has no car seen in 40 frames.
    source = interaction.path_source(str(TEST_CSV), map_path=str(TEST_OSM))
    assert len(source) == 2 and source.skipped_windows == 1
    assert [s.scene_id for s in test_scenes] == [
        "TestScenarioForScripts/vehicle_tracks_000/1",
        "TestScenarioForScripts/vehicle_tracks_000/2",
    ]
    first, second = test_scenes
    assert first.meta["frame_ids"] == list(range(1, 41))
    assert second.meta["frame_ids"] == list(range(41, 81))
    assert second.meta["timestamps_ms"] == [100 * f for f in range(41, 81)]
    assert (
        first.meta["track_to_predict"] is False and first.meta["recording"] == "vehicle_tracks_000"
    )
    # Track 2 starts at frame 31: in window 1 it is seen for 10 frames, after the current step.
    np.testing.assert_array_equal(first.agents.ids, [1, 2])
    np.testing.assert_array_equal(first.agents.is_target, [True, False])
    np.testing.assert_array_equal(first.agents.valid.sum(1), [40, 10])
    np.testing.assert_array_equal(second.agents.is_target, [True, True])
    assert first.agents.is_ego is None
    for scene in test_scenes:
        assert scene.meta["num_dropped_agents"] == 0 and scene.meta["dropped"] == {}
        np.testing.assert_array_equal(scene.agents.types, [AgentType.VEHICLE] * 2)


def test_recording_values_equal_csv(test_scenes):
    raw = {(int(r["track_id"]), int(r["frame_id"])): r for r in _rows(TEST_CSV)}
    for scene in test_scenes:
        a = scene.agents
        for i, track in enumerate(a.ids):
            for step, frame in enumerate(scene.meta["frame_ids"]):
                row = raw.get((int(track), frame))
                assert a.valid[i, step] == (row is not None)
                if row is not None:
                    assert tuple(a.xy[i, step]) == (float(row["x"]), float(row["y"]))
                    assert a.heading[i, step] == pytest.approx(float(row["psi_rad"]))
                    assert (a.length[i, step], a.width[i, step]) == (4.0, 1.8)


def test_recording_map(test_scenes):
    scene = test_scenes[0]
    lanes = {lane.id: lane for lane in scene.lanes}
    assert sorted(lanes) == [20, 21]
    # Lanelet 20 runs +x at y = 2.5 (track 1), lanelet 21 -x at y = 5.5 (track 2, psi = pi).
    np.testing.assert_allclose(lanes[20].centerline[[0, -1]], [[1, 2.5], [101, 2.5]], atol=1e-5)
    np.testing.assert_allclose(lanes[21].centerline[[0, -1]], [[101, 5.5], [1, 5.5]], atol=1e-5)
    # They share way 11 but drive in opposite directions: lanelet2's RoutingGraph relates them
    # by nothing (no left/right, adjacentLeft/Right, following).
    for lane in lanes.values():
        assert (lane.left, lane.right, lane.prev, lane.next) == ((), (), (), ())
        assert lane.lane_type == LaneType.SURFACE_STREET
    signs = {s.id: SignType(s.sign_type) for s in scene.signs}
    assert signs == {
        10: SignType.ROAD_EDGE,
        11: SignType.LINE_BROKEN_WHITE,
        12: SignType.ROAD_EDGE,
    }
    assert scene.meta["map_dropped"] == {}


def test_recording_with_pedestrian_file(tmp_path):
    folder = tmp_path / "recorded_trackfiles" / "TestScenarioForScripts"
    folder.mkdir(parents=True)
    shutil.copy(TEST_CSV, folder / "vehicle_tracks_000.csv")
    # A pedestrian walking +y from frame 5 to 44 (0.1 m per frame), then standing still.
    peds = [
        {"track_id": "P1", "frame_id": str(f), "timestamp_ms": str(100 * f),
         "agent_type": "pedestrian/bicycle", "x": "50", "y": f"{0.1 * min(f, 30):.1f}",
         "vx": "0", "vy": "1" if f < 30 else "0"}
        for f in range(5, 45)
    ]  # fmt: skip
    _write(folder / "pedestrian_tracks_000.csv", peds)
    (tmp_path / "maps").mkdir()
    shutil.copy(TEST_OSM, tmp_path / "maps" / "TestScenarioForScripts.osm")
    # The map is found at ../../maps/<scenario>.osm; the scenario is the folder name.
    scenes = list(interaction.scenes_from_path(str(folder)))
    assert [s.scene_id for s in scenes] == [
        "TestScenarioForScripts/vehicle_tracks_000/1",
        "TestScenarioForScripts/vehicle_tracks_000/2",
    ]
    a = scenes[0].agents
    ped_id = interaction_csv.PEDESTRIAN_ID_OFFSET + 1
    assert a.ids.tolist() == [1, 2, ped_id]
    p = a.ids.tolist().index(ped_id)
    assert a.types[p] == AgentType.PEDESTRIAN and not a.is_target[p]
    assert np.flatnonzero(a.valid[p]).tolist() == list(range(4, 40))
    np.testing.assert_allclose(a.heading[p, 4:], np.pi / 2)  # walking north, then held
    assert a.xy[p, 10].tolist() == [50.0, 1.1]
    assert scenes[1].agents.valid[2].sum() == 4  # frames 41-44


def _way(way_id: int, nodes, **tags) -> str:
    refs = "".join(f'<nd ref="{n}"/>' for n in nodes)
    return f'<way id="{way_id}">{refs}{_tags(tags)}</way>'


def _tags(tags) -> str:
    return "".join(f'<tag k="{k}" v="{v}"/>' for k, v in tags.items())


def _lanelet(lanelet_id: int, left: int, right: int, subtype: str) -> str:
    return (
        f'<relation id="{lanelet_id}"><member type="way" ref="{left}" role="left"/>'
        f'<member type="way" ref="{right}" role="right"/>'
        f"{_tags({'type': 'lanelet', 'subtype': subtype, 'one_way': 'yes'})}</relation>"
    )


def test_map_element_types(tmp_path):
    """Every mapping rule of lanelet_map on a map built from the test map's six nodes."""
    text = TEST_OSM.read_text()
    nodes = "".join(line for line in text.splitlines() if "<node" in line)
    body = [
        _way(10, [1, 2], type="road_border"),
        _way(11, [3, 4], type="line_thin", subtype="dashed"),
        _way(12, [5, 6], type="road_border"),
        _way(13, [1, 3], type="stop_line"),
        _way(14, [2, 4], type="line_thick", subtype="solid", color="yellow"),
        _way(15, [3, 5], type="line_thin", subtype="solid_dashed"),
        _way(16, [1], type="curbstone"),
        _way(17, [4, 6], type="virtual"),
        _way(18, [2, 6], type="bike_marking"),
        _way(19, [1, 2, 6, 5, 1]),
        _lanelet(20, 11, 10, "road"),
        _lanelet(21, 11, 12, "highway"),
        _lanelet(22, 11, 10, "crosswalk"),
        _lanelet(23, 11, 10, "walkway"),
        '<relation id="30"><member type="way" ref="19" role="outer"/>'
        + _tags({"type": "multipolygon", "subtype": "crosswalk"})
        + "</relation>",
    ]
    path = tmp_path / "types.osm"
    path.write_text(f'<?xml version="1.0"?><osm version="0.6">{nodes}{"".join(body)}</osm>')
    lanes, signs, dropped = lanelet_map.load_map(str(path))
    assert {lane.id: lane.lane_type for lane in lanes} == {
        20: LaneType.SURFACE_STREET,
        21: LaneType.FREEWAY,
    }
    assert {s.id: SignType(s.sign_type) for s in signs} == {
        10: SignType.ROAD_EDGE,
        11: SignType.LINE_BROKEN_WHITE,
        12: SignType.ROAD_EDGE,
        13: SignType.STOP_LINE,
        14: SignType.LINE_SOLID_YELLOW,
        15: SignType.LINE_OTHER,
        22: SignType.CROSSWALK,  # the crosswalk lanelet's outline
        30: SignType.CROSSWALK,  # the crosswalk area
    }
    by_id = {s.id: s for s in signs}
    assert len(by_id[30].points) == 4  # the closed way, first vertex not repeated
    np.testing.assert_allclose(by_id[22].points, [[1, 4], [101, 4], [101, 1], [1, 1]], atol=1e-5)
    assert dropped == {
        "short_linestring": 1,
        "virtual": 1,
        "way_type:bike_marking": 1,
        "way_type:none": 1,
        "pedestrian_lanelet": 1,
    }


# ----------------------------------------------------------------------------------------
# av2_0a1e6f0a: one challenge-format case
# ----------------------------------------------------------------------------------------


def test_av2_agents(av2_scene):
    a = av2_scene.agents
    assert av2_scene.scene_id == "av2_0a1e6f0a/1"
    assert a.num == 32
    assert collections.Counter(a.types.tolist()) == {AgentType.VEHICLE: 23, AgentType.PEDESTRIAN: 9}
    assert a.is_target.sum() == 12
    assert a.valid[a.is_target].all()  # track_to_predict cars are seen in all 40 frames
    assert a.ids[a.is_ego].tolist() == [138951]
    meta = av2_scene.meta
    assert (meta["scenario"], meta["case_id"], meta["interesting_agent"]) == (
        "av2_0a1e6f0a",
        1,
        138951,
    )
    assert meta["track_to_predict"] is True
    assert meta["frame_ids"] == list(range(1, 41))
    assert meta["timestamps_ms"] == list(range(100, 4001, 100))


def test_av2_values_equal_csv(av2_scene):
    a = av2_scene.agents
    rows = _rows(AV2_CSV)
    assert a.valid.sum() == len(rows) == 795
    index = {int(t): i for i, t in enumerate(a.ids)}
    targets = {int(r["track_id"]) for r in rows if r["track_to_predict"] == "1"}
    assert set(a.ids[a.is_target].tolist()) == targets
    for r in rows:
        i, step = index[int(r["track_id"])], int(r["frame_id"]) - 1
        assert a.valid[i, step]
        assert tuple(a.xy[i, step]) == (float(r["x"]), float(r["y"]))
        assert tuple(a.vel[i, step]) == (float(r["vx"]), float(r["vy"]))
        if r["agent_type"] == "car":
            assert a.heading[i, step] == pytest.approx(float(r["psi_rad"]))
            assert (a.length[i, step], a.width[i, step]) == (float(r["length"]), float(r["width"]))
        else:
            assert np.isfinite(a.heading[i, step]) and -np.pi <= a.heading[i, step] < np.pi
            assert (a.length[i, step], a.width[i, step]) == interaction.PEDESTRIAN_SIZE
    # A walking pedestrian's heading follows its velocity.
    ped = a.types == AgentType.PEDESTRIAN
    speed = np.linalg.norm(a.vel, axis=-1)
    moving = ped[:, None] & a.valid & (speed > 0.5)
    assert moving.any()
    expected = np.arctan2(a.vel[..., 1], a.vel[..., 0])[moving]
    np.testing.assert_allclose(np.cos(a.heading[moving] - expected), 1.0, atol=1e-9)


def test_av2_map(av2_scene):
    lanes = av2_scene.lanes
    assert len(lanes) == 71
    types = collections.Counter(lane.lane_type for lane in lanes)
    assert types == {LaneType.SURFACE_STREET: 34, LaneType.BIKE_LANE: 37}
    by_id = {lane.id: lane for lane in lanes}
    # The vehicle and bicycle RoutingGraphs merged: 33 vehicle successors (README) and 46
    # between bicycle lanes, each mirrored as a predecessor; the 14 same-direction
    # neighbours as left/right.
    assert sum(len(lane.next) for lane in lanes) == 79
    assert sum(len(lane.prev) for lane in lanes) == 79
    assert sum(len(lane.left) + len(lane.right) for lane in lanes) == 14
    for lane in lanes:
        for nxt in lane.next:
            assert lane.id in by_id[nxt].prev
        for left in lane.left:
            assert lane.id in by_id[left].right
        if lane.lane_type == LaneType.BIKE_LANE:  # in the bicycle graph, without neighbours
            assert (lane.left, lane.right) == ((), ()) and (lane.prev or lane.next)
    signs = collections.Counter(SignType(s.sign_type) for s in av2_scene.signs)
    painted = {
        SignType.LINE_BROKEN_WHITE: 9,
        SignType.LINE_BROKEN_YELLOW: 14,
        SignType.LINE_SOLID_WHITE: 12,
        SignType.LINE_DOUBLE_YELLOW: 2,
    }
    assert sum(painted.values()) == 37
    assert signs == {**painted, SignType.PEDESTRIAN_MARKING: 12, SignType.ROAD_EDGE: 2}
    assert av2_scene.meta["map_dropped"] == {"virtual": 84}
    # Map and tracks share one frame: the interesting agent is on a lane at the current step.
    ego = av2_scene.agents.xy[av2_scene.agents.is_ego][0, av2_scene.current_step]
    gap = min(np.linalg.norm(lane.centerline - ego, axis=-1).min() for lane in lanes)
    assert gap < 2.0


def test_av2_graph(av2_scene):
    cfg = GraphConfig(num_history=10, num_future=30, max_agents=64, max_lanes=128, max_signs=128)
    graph = build_graph(av2_scene, cfg)
    # 9 agents (pedestrians) are not seen in the 10 observed frames: no node.
    assert int(graph.agent_mask.sum()) == 23
    assert int(graph.agent_is_target.sum()) == 12
    assert int(graph.sign_mask.sum()) >= 51
    assert int(graph.edges["lane_next"].mask.sum()) > 0
    assert int(graph.edges["lane_left"].mask.sum()) > 0


def test_heading_from_motion():
    xy = np.stack([np.arange(6.0), np.zeros(6)], -1)
    xy[3:] = xy[2]  # stops after step 2
    valid = np.array([True, True, True, True, False, True])
    heading = interaction.heading_from_motion(xy, valid, 0.1)
    np.testing.assert_allclose(heading, [0, 0, 0, 0, 0, 0], atol=1e-12)
    xy = np.stack([np.zeros(4), -np.arange(4.0)], -1)
    xy[2:] = xy[1]
    heading = interaction.heading_from_motion(xy, np.ones(4, bool), 0.1)
    np.testing.assert_allclose(heading, [-np.pi / 2] * 4)  # held while stationary
    assert (
        interaction.heading_from_motion(np.zeros((3, 2)), np.ones(3, bool), 0.1).tolist()
        == [0.0] * 3
    )


# ----------------------------------------------------------------------------------------
# Challenge layout in tmp_path
# ----------------------------------------------------------------------------------------


def _case(rows, case_id: str):
    return [{**r, "case_id": case_id} for r in rows]


@pytest.fixture()
def dataset(tmp_path):
    rows = _rows(AV2_CSV)
    for name in ("Alpha", "Beta"):
        (tmp_path / "maps").mkdir(exist_ok=True)
        shutil.copy(AV2_OSM, tmp_path / "maps" / f"{name}.osm")
    # Case ids written as 1.0 (as in the fixture) and as plain integers; Alpha's case 3 first.
    _write(tmp_path / "train" / "Beta_train.csv", _case(rows, "1.0") + _case(rows, "2"))
    _write(tmp_path / "train" / "Alpha_train.csv", _case(rows, "3") + _case(rows, "1"))
    _write(tmp_path / "val" / "Alpha_val.csv", _case(rows, "7"))
    observed = [r for r in rows if int(r["frame_id"]) <= 10]
    _write(tmp_path / "test_multi-agent" / "Beta_obs.csv", _case(observed, "4.0"))
    return tmp_path


def test_challenge_layout(dataset, tmp_path_factory):
    train = interaction.open_split(str(dataset), "train", 0)
    assert [e.scenario + f"/{e.key}" for e in train.entries] == [
        "Alpha/1",
        "Alpha/3",
        "Beta/1",
        "Beta/2",
    ]
    scenes = [train[i] for i in range(len(train))]
    assert [s.scene_id for s in scenes] == ["Alpha/1", "Alpha/3", "Beta/1", "Beta/2"]
    for scene in scenes:
        assert scene.agents.num == 32 and scene.agents.is_target.sum() == 12
        assert len(scene.lanes) == 71 and len(scene.signs) == 51
    assert scenes[2].meta["map_file"] == "Beta.osm"
    assert len(interaction.open_split(str(dataset), "train", 3)) == 3
    assert [interaction.open_split(str(dataset), "val", 0)[0].scene_id] == ["Alpha/7"]
    # describe(): names relative to the dataset root, sizes, mtimes; no parsing needed.
    files = {f[0] for f in train.describe()["files"]}
    assert files == {
        "train/Alpha_train.csv",
        "train/Beta_train.csv",
        "maps/Alpha.osm",
        "maps/Beta.osm",
    }
    # Picklable (spawned preprocessing workers) and the same scenes after a round trip.
    clone = pickle.loads(pickle.dumps(train))
    assert clone == train and clone[3].scene_id == "Beta/2"
    # The case-id index is kept in cache_dir and reused.
    cache = tmp_path_factory.mktemp("index")
    first = interaction.open_split(str(dataset), "train", 0, cache_dir=str(cache))
    assert len(list((cache / "interaction_index").glob("*.json"))) == 2
    assert interaction.open_split(str(dataset), "train", 0, cache_dir=str(cache)) == first


def test_test_split(dataset):
    # Only test_multi-agent/ exists: "test" reads it; its name reads it too.
    for split in ("test", "test_multi-agent"):
        source = interaction.open_split(str(dataset), split, 0)
        (scene,) = [source[i] for i in range(len(source))]
        assert scene.scene_id == "Beta/4"
        assert not scene.agents.valid[:, interaction.NUM_HISTORY :].any()  # future unknown
        assert scene.meta["frame_ids"] == list(range(1, 41))
        assert scene.agents.is_target.sum() == 12
    # With test_single-agent/ present too, "test" reads that one (TEST_FOLDERS order).
    shutil.copytree(dataset / "test_multi-agent", dataset / "test_single-agent")
    (dataset / "test_single-agent" / "Beta_obs.csv").rename(
        dataset / "test_single-agent" / "Alpha_obs.csv"
    )
    assert interaction.open_split(str(dataset), "test", 0)[0].scene_id == "Alpha/4"
    assert interaction.open_split(str(dataset), "test_multi-agent", 0)[0].scene_id == "Beta/4"


def test_scenes_from_path_directories(dataset):
    ids = [s.scene_id for s in interaction.scenes_from_path(str(dataset))]
    assert ids == ["Alpha/1", "Alpha/3", "Beta/1", "Beta/2", "Alpha/7", "Beta/4"]
    ids = [s.scene_id for s in interaction.scenes_from_path(str(dataset / "val"))]
    assert ids == ["Alpha/7"]


def test_frame_gap_and_timestamps(tmp_path):
    rows = _rows(AV2_CSV)
    gap = [r for r in rows if not (r["track_id"] == "138951" and r["frame_id"] == "20")]
    path = _write(tmp_path / "gap.csv", gap)
    (scene,) = interaction.scenes_from_path(str(path), map_path=str(AV2_OSM))
    ego = np.flatnonzero(scene.agents.ids == 138951)[0]
    assert np.flatnonzero(~scene.agents.valid[ego]).tolist() == [19]
    bad = [dict(r) for r in rows]
    bad[5]["timestamp_ms"] = "650"
    path = _write(tmp_path / "bad_time.csv", bad)
    with pytest.raises(ValueError, match=r"bad_time\.csv: line 7: column 'timestamp_ms'.*650"):
        list(interaction.scenes_from_path(str(path), map_path=str(AV2_OSM)))


# ----------------------------------------------------------------------------------------
# Bad inputs: every error names the file
# ----------------------------------------------------------------------------------------


def test_missing_column(tmp_path, dataset):
    rows = _rows(AV2_CSV)
    path = _write(tmp_path / "no_vy.csv", rows, [k for k in rows[0] if k != "vy"])
    with pytest.raises(ValueError, match=r"no_vy\.csv: missing required column 'vy'"):
        list(interaction.scenes_from_path(str(path), map_path=str(AV2_OSM)))
    # In a split: opening works; that file's scenes raise, the others load.
    _write(dataset / "train" / "Gamma_train.csv", rows, [k for k in rows[0] if k != "case_id"])
    source = interaction.open_split(str(dataset), "train", 0)
    assert len(source) == 5
    with pytest.raises(ValueError, match=r"Gamma_train\.csv: missing required column 'case_id'"):
        source[4]
    assert source[3].scene_id == "Beta/2"


def test_unknown_agent_type(tmp_path):
    rows = [dict(r) for r in _rows(AV2_CSV)]
    rows[40]["agent_type"] = "truck"
    path = _write(tmp_path / "truck.csv", rows)
    with pytest.raises(ValueError, match=r"truck\.csv: line 42: column 'agent_type'.*'truck'"):
        list(interaction.scenes_from_path(str(path), map_path=str(AV2_OSM)))


def test_bad_osm(tmp_path):
    garbage = tmp_path / "garbage.osm"
    garbage.write_text("this is not xml")
    with pytest.raises(ValueError, match=r"garbage\.osm: lanelet2 cannot load the map"):
        list(interaction.scenes_from_path(str(TEST_CSV), map_path=str(garbage)))
    broken = tmp_path / "broken.osm"
    broken.write_text(
        '<?xml version="1.0"?><osm version="0.6"><relation id="20">'
        '<member type="way" ref="99" role="left"/><member type="way" ref="98" role="right"/>'
        '<tag k="type" v="lanelet"/><tag k="subtype" v="road"/></relation></osm>'
    )
    with pytest.raises(ValueError, match=r"broken\.osm: lanelet2 reported .*nonexistent member 99"):
        list(interaction.scenes_from_path(str(TEST_CSV), map_path=str(broken)))


def test_missing_map(dataset):
    (dataset / "maps" / "Alpha.osm").unlink()
    source = interaction.open_split(str(dataset), "train", 0)  # opening does not parse maps
    expected = re.escape(str(dataset / "maps" / "Alpha.osm"))
    with pytest.raises(ValueError, match="scenario 'Alpha'.*no map file: expected " + expected):
        source[0]
    assert source[2].scene_id == "Beta/1"


# ----------------------------------------------------------------------------------------
# Submission files
# ----------------------------------------------------------------------------------------


def _submission_rows(num_modes: int = 6):
    t = np.arange(1, 31) * 0.1
    traj = np.zeros((3, num_modes, 30, 2))
    for k in range(num_modes):
        traj[:, k, :, 0] = 10.0 * t * (k + 1)  # +x
    traj[1, :, :, :] = np.stack([np.zeros(30), -5.0 * t], -1)  # -y
    traj[2, :, :, :] = np.stack([10.0 * t, 10.0 * t], -1)  # north-east ...
    traj[2, :, 10:, :] = traj[2, :, 9:10, :]  # ... and stops after 1 s
    frames = np.tile(np.arange(11, 41), (3, 1))
    # Yaws are the caller's (evaluation passes the collision metrics' own): any values.
    yaws = 0.01 * np.arange(30) + np.arange(num_modes)[:, None] + np.arange(3)[:, None, None]
    return {
        "scenario": np.array(["DR_A", "DR_A", "DR_B"]),
        "case_id": np.array([2, 1, 1]),
        "track_id": np.array([5, 7, 3]),
        "frame_ids": frames,
        "timestamps_ms": 100 * frames,
        "interesting_agent": np.array([False, True, False]),
        "trajectories": traj,
        "yaws": yaws,
    }


def test_write_submission_single_agent(tmp_path):
    rows = _submission_rows(num_modes=6)
    paths = interaction.write_submission(str(tmp_path), rows, multi_agent=False)
    assert [pathlib.Path(p).name for p in paths] == ["DR_A_sub.csv", "DR_B_sub.csv"]
    with open(paths[0], newline="") as f:
        read = list(csv.reader(f))
    header = ["case_id", "track_id", "frame_id", "timestamp_ms"]
    header += [f"{c}{k}" for k in range(1, 7) for c in ("x", "y")]
    assert read[0] == header and len(read) == 1 + 2 * 30
    first = read[1:31]  # case 1 first: track 7
    assert {r[0] for r in first} == {"1"} and {r[1] for r in first} == {"7"}
    assert [int(r[2]) for r in first] == list(range(11, 41))
    assert [int(r[3]) for r in first] == list(range(1100, 4001, 100))
    got = np.array([[float(v) for v in r[4:]] for r in first]).reshape(30, 6, 2)
    np.testing.assert_allclose(got, rows["trajectories"][1].transpose(1, 0, 2), atol=1e-4)
    got = np.array([[float(v) for v in r[4:]] for r in read[31:]]).reshape(30, 6, 2)
    np.testing.assert_allclose(got, rows["trajectories"][0].transpose(1, 0, 2), atol=1e-4)


def test_write_submission_multi_agent(tmp_path):
    rows = _submission_rows(num_modes=2)
    paths = interaction.write_submission(str(tmp_path), rows, multi_agent=True)
    with open(paths[0], newline="") as f:
        read = list(csv.DictReader(f))
    assert list(read[0]) == [
        "case_id", "track_id", "frame_id", "timestamp_ms", "interesting_agent",
        "x1", "y1", "psi_rad1", "x2", "y2", "psi_rad2",
    ]  # fmt: skip
    assert {r["interesting_agent"] for r in read[:30]} == {"1"}  # track 7 of case 1
    assert {r["interesting_agent"] for r in read[30:]} == {"0"}
    # psi_radK is the given yaw of mode K, row by row (track 7 is row 1, track 5 row 0).
    for i, part in ((1, read[:30]), (0, read[30:])):
        for m in (1, 2):
            got = [float(r[f"psi_rad{m}"]) for r in part]
            np.testing.assert_allclose(got, rows["yaws"][i, m - 1], atol=1e-4)
    np.testing.assert_allclose([float(r["y2"]) for r in read[:30]], -5.0 * np.arange(1, 31) * 0.1)
    for missing in ("interesting_agent", "yaws"):
        with pytest.raises(ValueError, match=missing):
            interaction.write_submission(
                str(tmp_path), {k: v for k, v in rows.items() if k != missing}, multi_agent=True
            )
    with pytest.raises(ValueError, match="yaws must have shape"):
        interaction.write_submission(
            str(tmp_path), {**rows, "yaws": rows["yaws"][:, :1]}, multi_agent=True
        )
    with pytest.raises(ValueError, match="trajectories must be"):
        interaction.write_submission(
            str(tmp_path),
            {**rows, "trajectories": rows["trajectories"][:, :, :29]},
            multi_agent=False,
        )


def test_a_flag_other_than_0_or_1_names_file_line_and_value(tmp_path):
    rows = _rows(AV2_CSV)
    rows[40]["track_to_predict"] = "2"
    path = _write(tmp_path / "flag.csv", rows)
    with pytest.raises(
        ValueError, match=r"flag\.csv: line 42: column 'track_to_predict': expected 0 or 1, got 2"
    ):
        list(interaction.scenes_from_path(str(path), map_path=str(AV2_OSM)))


def test_a_node_coordinate_that_is_not_a_number_names_file_node_and_value(tmp_path):
    text = TEST_OSM.read_text()
    node = re.search(r'<node id="(-?\d+)"[^>]*lon="([^"]+)"', text)
    damaged = tmp_path / "damaged.osm"
    damaged.write_text(text.replace(f'lon="{node.group(2)}"', 'lon="abc"', 1))
    with pytest.raises(
        ValueError, match=rf"damaged\.osm: node {node.group(1)}: field 'lon': 'abc' is not a number"
    ):
        list(interaction.scenes_from_path(str(TEST_CSV), map_path=str(damaged)))


def test_the_fast_coordinate_check_clears_real_maps_and_agrees_with_the_parse(tmp_path):
    """``_bad_coordinate``'s scan of the raw bytes clears both fixture maps (else their load
    would pay for the parse), and on every kind of file it cannot clear it leaves the verdict
    to the parse: the same result as the parse alone, a named node or None."""
    for osm in (TEST_OSM, AV2_OSM):
        assert lanelet_map._all_coordinates_finite(osm.read_bytes()), osm
    text = TEST_OSM.read_text()
    node = re.search(r'<node id="(-?\d+)"[^>]*lat="([^"]+)" lon="([^"]+)"', text)
    lat, lon = f'lat="{node.group(2)}"', f'lon="{node.group(3)}"'
    variants = {
        "nan": text.replace(lat, 'lat="nan"', 1),
        "inf": text.replace(lon, 'lon="-inf"', 1),
        "empty": text.replace(lon, 'lon=""', 1),
        "entity": text.replace(lon, f'lon="&#32;{node.group(3)}"', 1),  # a valid number
        "missing": text.replace(" " + lon, "", 1),
        "comment": text.replace(node.group(0), "<!-- <node lat='x' lon='y'/> -->" + node.group(0)),
        "single_quotes": text.replace(lat, f"lat='{node.group(2)}'", 1),
        "not_xml": "not a map",
    }
    verdicts = {}
    for name, content in variants.items():
        path = tmp_path / f"{name}.osm"
        path.write_text(content)
        verdicts[name] = lanelet_map._bad_coordinate(str(path))
        assert verdicts[name] == lanelet_map._bad_coordinate_parsed(str(path)), name
    named = {k for k, v in verdicts.items() if v is not None}
    assert named == {"nan", "inf", "empty", "missing"}, verdicts
    assert f"node {node.group(1)}: field 'lat': 'nan' is not a number" in verdicts["nan"]


def test_a_map_of_another_scenario_is_said_counted_and_refused_when_strict(tmp_path):
    """The challenge layout with another scenario's map under the scenario's name: the scene
    is kept with a warning and counted in the manifest; data.strict refuses it. A map
    without lanelets is said the same way."""
    from hdgt_jax.data.cache import build as cache_build
    from hdgt_jax.data.datasets import registry

    root = tmp_path / "data"
    (root / "maps").mkdir(parents=True)
    (root / "val").mkdir()
    shutil.copy(TEST_OSM, root / "maps" / "Converted.osm")  # another scenario's map
    shutil.copy(AV2_CSV, root / "val" / "Converted_val.csv")
    source = registry.load_scenes("interaction", "val", data_dir=str(root))
    cfg = GraphConfig(num_history=10, num_future=30)
    logs: list[str] = []
    cached = cache_build.preprocess(
        source, cfg, str(tmp_path / "cache"), split="val", log=logs.append, progress=False
    )
    assert len(cached) == 1 and not cached.failed
    ((problem,),) = [[p["problem"] for p in cached.map_problems]]
    assert "map 'Converted.osm': no target lies within 20 m of a lane" in problem
    assert "the map is most likely another scene's" in problem
    assert any("1 of 1 scenes have a map that seems not to be theirs" in line for line in logs)
    with pytest.raises(ValueError, match=r"another scene's \(data\.strict\)"):
        cache_build.preprocess(
            source, cfg, str(tmp_path / "strict"), split="val", strict=True, progress=False,
            log=logs.append,
        )  # fmt: skip
    # A map without lanelets: every lanelet relation removed.
    text = TEST_OSM.read_text()
    kept = re.sub(r"<relation\b.*?</relation>", "", text, flags=re.S)
    assert kept != text
    (root / "maps" / "Converted.osm").write_text(kept)
    source = registry.load_scenes("interaction", "val", data_dir=str(root))
    problem = map_problem(source[0])
    assert problem and "has no lanes" in problem
    shutil.copy(AV2_OSM, root / "maps" / "Converted.osm")  # its own map: nothing to say
    assert map_problem(registry.load_scenes("interaction", "val", data_dir=str(root))[0]) is None
