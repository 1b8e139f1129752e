"""Tests of the Argoverse 2 loader on the real AV2 fixture (shared/fixtures/argoverse2).

Counts come from the fixture README; values are checked against independent reads of the
raw parquet / JSON (pyarrow, json) and an independent copy of av2's ``interp_arc``.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import pathlib
import pickle
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from hdgt_jax.data.datasets import argoverse2 as av2
from hdgt_jax.data.graph import build_graph, graph_summary
from hdgt_jax.data.graph_config import GraphConfig
from hdgt_jax.data.repair import repair_scene
from hdgt_jax.enums import AgentType, BoundaryType, LaneType, SignType
from hdgt_jax.scene import Agents, Scene
from tests.scene_factory import transform_scene

FIXTURES = pathlib.Path(__file__).resolve().parents[3] / ".." / "shared" / "fixtures"
AV2_DIR = FIXTURES / "argoverse2"
SID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
SCENARIO_DIR = AV2_DIR / SID
PARQUET = SCENARIO_DIR / f"scenario_{SID}.parquet"
MAP_JSON = SCENARIO_DIR / f"log_map_archive_{SID}.json"
MAPS_ONLY = {
    "log_map_archive_3b3570b4-7b0b-3268-a571-b0889dbf40b6____MIA_city_47894.json": 150,
    "log_map_archive_3bffdcff-c3a7-38b6-a0f2-64196d130958____PIT_city_71109.json": 211,
}
FOCAL_ID = 138951
CFG = GraphConfig(num_history=50, num_future=60, max_agents=64, max_lanes=128, max_signs=64)

if not AV2_DIR.is_dir():
    pytest.skip(f"fixture folder {AV2_DIR} is missing", allow_module_level=True)


@pytest.fixture(scope="module")
def scene():
    return av2.read_scenario_dir(str(SCENARIO_DIR))


@pytest.fixture(scope="module")
def raw_rows() -> dict[str, list]:
    return pq.read_table(PARQUET).to_pydict()


@pytest.fixture(scope="module")
def raw_map() -> dict:
    return json.loads(MAP_JSON.read_text())


def _xyz(points) -> np.ndarray:
    return np.array([[p["x"], p["y"], p["z"]] for p in points], np.float64)


def _av2_interp_arc(t: int, points: np.ndarray) -> np.ndarray:
    """av2.geometry.interpolate.interp_arc, rewritten from its description (chordal)."""
    n = len(points)
    eq = np.linspace(0, 1, t)
    chord = np.linalg.norm(np.diff(points, axis=0), axis=1)
    chord = chord / chord.sum()
    cum = np.concatenate([[0.0], np.cumsum(chord)])
    bins = np.digitize(eq, bins=cum).astype(int)
    bins[(bins <= 0) | (eq <= 0)] = 1
    bins[(bins >= n) | (eq >= 1)] = n - 1
    s = (eq - cum[bins - 1]) / chord[bins - 1]
    return points[bins - 1] + (points[bins] - points[bins - 1]) * s[:, None]


# ----------------------------------------------------------------------------------------
# Agents
# ----------------------------------------------------------------------------------------


def test_tracks_types_categories_and_targets_match_the_readme(scene):
    a = scene.agents
    meta = scene.meta
    assert a.num == 58 and a.num_steps == 110 and scene.current_step == 49
    assert meta["object_types"] == {
        "vehicle": 32,
        "pedestrian": 12,
        "static": 8,
        "riderless_bicycle": 4,
        "background": 2,
    }
    types = {t: int((a.types == t).sum()) for t in AgentType}
    assert types == {
        AgentType.VEHICLE: 32,
        AgentType.PEDESTRIAN: 12,
        AgentType.CYCLIST: 0,
        AgentType.OTHER: 14,  # static + riderless_bicycle + background, kept as context
    }
    assert meta["track_categories"] == {"focal": 1, "scored": 1, "unscored": 5, "fragment": 51}
    assert meta["num_dropped_agents"] == 0 and meta["dropped"] == {}
    scored = meta["scored_track_ids"]
    assert len(scored) == 1
    assert set(a.ids[a.is_target].tolist()) == {FOCAL_ID, scored[0]}
    assert meta["focal_track_id"] == FOCAL_ID
    assert meta["scenario_id"] == SID == scene.scene_id and meta["city"] == "austin"
    assert meta["has_future"] is True
    assert a.valid.sum() == 2434
    assert int((a.valid.all(axis=1)).sum()) == 7  # focal, AV and 5 others span all steps


def test_av_gets_largest_numeric_id_plus_one_and_is_the_ego(scene, raw_rows):
    a = scene.agents
    largest = max(int(t) for t in raw_rows["track_id"] if t != "AV")
    assert largest + 1 == 139703
    assert scene.meta["track_names"] == {"139703": "AV"}
    assert a.ids[a.is_ego].tolist() == [139703]
    assert av2.track_name(scene.meta, 139703) == "AV"
    assert av2.track_name(scene.meta, FOCAL_ID) == str(FOCAL_ID)
    assert json.loads(json.dumps(scene.meta)) == scene.meta  # JSON-able


def test_states_equal_the_raw_parquet_and_headings_are_wrapped(scene, raw_rows):
    a = scene.agents
    row_of = {int(i): k for k, i in enumerate(a.ids)}
    names = scene.meta["track_names"]
    inverse = {name: int(i) for i, name in names.items()}
    seen = np.zeros_like(a.valid)
    for k, track in enumerate(raw_rows["track_id"]):
        i = row_of[inverse.get(track, None) or int(track)]
        t = raw_rows["timestep"][k]
        seen[i, t] = True
        assert a.xy[i, t, 0] == raw_rows["position_x"][k]
        assert a.xy[i, t, 1] == raw_rows["position_y"][k]
        assert a.vel[i, t, 0] == raw_rows["velocity_x"][k]
        assert a.vel[i, t, 1] == raw_rows["velocity_y"][k]
        d = a.heading[i, t] - raw_rows["heading"][k]
        assert abs(np.arctan2(np.sin(d), np.cos(d))) < 1e-12
    np.testing.assert_array_equal(seen, a.valid)
    h = a.heading[a.valid]
    assert (h >= -np.pi).all() and (h < np.pi).all()
    vehicles = a.valid & (a.types == AgentType.VEHICLE)[:, None]
    assert np.all(a.length[vehicles] == 4.7) and np.all(a.width[vehicles] == 2.0)
    peds = a.valid & (a.types == AgentType.PEDESTRIAN)[:, None]
    assert np.all(a.length[peds] == 0.7) and np.all(a.width[peds] == 0.7)


# ----------------------------------------------------------------------------------------
# Map
# ----------------------------------------------------------------------------------------


def test_lane_topology_matches_the_raw_json(scene, raw_map):
    segs = {int(k): v for k, v in raw_map["lane_segments"].items()}
    lanes = {lane.id: lane for lane in scene.lanes}
    assert len(lanes) == 71 == len(segs)
    assert sum(lane.lane_type == LaneType.SURFACE_STREET for lane in scene.lanes) == 34
    assert sum(lane.lane_type == LaneType.BIKE_LANE for lane in scene.lanes) == 37
    # README: 8 of 87 successor and 9 of 88 predecessor references leave the map.
    for key, rel, total, outside in (
        ("successors", "next", 87, 8),
        ("predecessors", "prev", 88, 9),
    ):
        refs = [(i, r) for i, s in segs.items() for r in s[key]]
        assert len(refs) == total
        inside = {(i, r) for i, r in refs if r in segs}
        assert len(inside) == total - outside
        assert {(i, r) for i, lane in lanes.items() for r in getattr(lane, rel)} == inside
        assert scene.meta["map_dropped"][key] == outside
    # Same-direction neighbours: the shared boundary in the same order in both lanes.
    same = set()
    for i, s in segs.items():
        for side, facing in (("left", "right"), ("right", "left")):
            j = s[f"{side}_neighbor_id"]
            if j is None:
                continue
            mine = _xyz(s[f"{side}_lane_boundary"])
            theirs = _xyz(segs[j][f"{facing}_lane_boundary"])
            if mine.shape == theirs.shape and np.array_equal(mine[:, :2], theirs[:, :2]):
                same.add((i, side, j))
    got = {
        (i, side, j)
        for i, lane in lanes.items()
        for side in ("left", "right")
        for j in getattr(lane, side)
    }
    assert len(same) == 14 and got == same
    assert scene.meta["opposite_neighbours"] == 28


def test_centerlines_follow_av2s_rule(raw_map, scene):
    segs = {int(k): v for k, v in raw_map["lane_segments"].items()}
    for lane in scene.lanes:
        left = _xyz(segs[lane.id]["left_lane_boundary"])
        right = _xyz(segs[lane.id]["right_lane_boundary"])
        n = len(lane.centerline)
        longest = max(np.linalg.norm(np.diff(b, axis=0), axis=1).sum() for b in (left, right))
        assert n == (10 if longest <= 18.0 else int(np.ceil(longest / 2.0)) + 1)
        want = (_av2_interp_arc(n, left) + _av2_interp_arc(n, right)) / 2
        np.testing.assert_allclose(lane.centerline, want[:, :2], atol=1e-6, rtol=0)
    assert sum(len(lane.centerline) == 10 for lane in scene.lanes) == 27


def test_signs_crosswalks_painted_lines_and_road_edges(scene, raw_map):
    ids = [s.id for s in scene.signs]
    assert len(ids) == len(set(ids))
    crosswalks = [s for s in scene.signs if s.sign_type == SignType.CROSSWALK]
    assert len(crosswalks) == 6
    for s in crosswalks:
        raw = raw_map["pedestrian_crossings"][str(s.id)]
        e1, e2 = _xyz(raw["edge1"])[:, :2], _xyz(raw["edge2"])[:, :2]
        np.testing.assert_array_equal(s.points, np.concatenate([e1, e2[::-1]]))
    edges = [s for s in scene.signs if s.sign_type == SignType.ROAD_EDGE]
    assert len(edges) == 2
    for s in edges:
        outline = _xyz(raw_map["drivable_areas"][str(s.id)]["area_boundary"])[:, :2]
        np.testing.assert_array_equal(s.points, np.concatenate([outline, outline[:1]]))
    # Painted boundaries: every non-NONE mark, shared boundaries once (independent count).
    painted = {}
    for seg in raw_map["lane_segments"].values():
        for side in ("left", "right"):
            if seg[f"{side}_lane_mark_type"] not in ("NONE", "UNKNOWN"):
                pts = _xyz(seg[f"{side}_lane_boundary"])[:, :2]
                key = min(pts.tobytes(), pts[::-1].copy().tobytes())
                painted.setdefault(key, seg[f"{side}_lane_mark_type"])
    lines = [
        s for s in scene.signs if SignType.LINE_BROKEN_WHITE <= s.sign_type <= SignType.LINE_OTHER
    ]
    assert len(lines) == len(painted) == 37  # the Waymo conversion's 37 road lines
    mark_of = {
        SignType.LINE_BROKEN_WHITE: "DASHED_WHITE",
        SignType.LINE_SOLID_WHITE: "SOLID_WHITE",
        SignType.LINE_BROKEN_YELLOW: "DASHED_YELLOW",
        SignType.LINE_DOUBLE_YELLOW: "DOUBLE_SOLID_YELLOW",
    }
    for s in lines:
        key = min(s.points.tobytes(), s.points[::-1].copy().tobytes())
        assert painted[key] == mark_of[SignType(s.sign_type)]
    largest = max(int(k) for part in raw_map.values() for k in part)
    assert sorted(s.id for s in lines) == list(range(largest + 1, largest + 38))
    assert len(scene.signs) == 45


@pytest.mark.parametrize("name, num_lanes", sorted(MAPS_ONLY.items()))
def test_maps_only_archives_parse(name, num_lanes):
    path = str(AV2_DIR / "maps_only" / name)
    local = av2.read_map(path)
    assert av2.read_map(path) is local  # parsed once per process
    assert len(local.lanes) == num_lanes
    raw = json.loads(pathlib.Path(path).read_text())
    assert len([s for s in local.signs if s.sign_type == SignType.CROSSWALK]) == len(
        raw["pedestrian_crossings"]
    )
    ids = {lane.id for lane in local.lanes}
    for lane in local.lanes:
        assert len(lane.centerline) >= 10
        for rel in ("left", "right", "prev", "next"):
            assert set(getattr(lane, rel)) <= ids
    if "PIT" in name:  # Pittsburgh has bike lanes and one bus lane (mapped to surface street)
        assert sum(lane.lane_type == LaneType.BIKE_LANE for lane in local.lanes) == 37
        assert sum(lane.lane_type == LaneType.SURFACE_STREET for lane in local.lanes) == 174


# ----------------------------------------------------------------------------------------
# Graphs, splits, paths
# ----------------------------------------------------------------------------------------


def test_fixture_scene_goes_through_graph_building(scene):
    g = build_graph(scene, CFG)
    g.validate()
    summary = graph_summary(g)
    assert summary["num_agents"] == 38  # tracks observed in the history
    assert summary["truncated"]["agents_unobserved"] == 20
    assert summary["num_targets"] == 2
    assert int(g.agent_is_ego.sum()) == 1
    assert summary["edges"]["lane_next"] > 0 and summary["edges"]["lane_left"] > 0
    np.testing.assert_array_equal(g.agent_future_mask[g.agent_is_target], True)
    # Rigid-transform invariance of the features and edges (float64 graphs).
    g0 = build_graph(scene, CFG, float_dtype=np.float64)
    g1 = build_graph(transform_scene(scene, 0.7, (-250.0, 90.0)), CFG, float_dtype=np.float64)
    for field in ("agent_hist", "agent_future", "lane_points", "sign_points"):
        np.testing.assert_allclose(getattr(g1, field), getattr(g0, field), atol=1e-6)
    for name, es in g0.edges.items():
        np.testing.assert_array_equal(g1.edges[name].src, es.src)
        np.testing.assert_allclose(g1.edges[name].pose, es.pose, atol=1e-6)


def _copy_scenario(dst: pathlib.Path, table: pa.Table | None = None) -> pathlib.Path:
    dst.mkdir(parents=True)
    shutil.copy(MAP_JSON, dst / MAP_JSON.name)
    if table is None:
        shutil.copy(PARQUET, dst / PARQUET.name)
    else:
        pq.write_table(table, dst / PARQUET.name)
    return dst


def test_open_split_lists_sorted_scenarios_and_describes_them(tmp_path):
    _copy_scenario(tmp_path / "train" / SID)
    bad = tmp_path / "train" / "ffff-bad"
    _copy_scenario(bad)
    (bad / MAP_JSON.name).rename(bad / "log_map_archive_ffff-bad.json")
    (bad / PARQUET.name).rename(bad / "scenario_ffff-bad.parquet")
    (bad / "log_map_archive_ffff-bad.json").write_text("{not json")
    source = av2.open_split(str(tmp_path), "train", 0)
    assert len(source) == 2 and source.scenario_ids == (SID, "ffff-bad")
    assert (source.dt, source.num_history, source.num_future) == (0.1, 50, 60)
    assert source[0].scene_id == SID
    with pytest.raises(ValueError, match="ffff-bad.json.*not valid JSON"):
        source[1]  # one bad scene fails alone
    desc = source.describe()
    assert json.loads(json.dumps(desc)) == desc
    assert desc["dataset"] == "argoverse2" and desc["num_scenes"] == 2
    assert av2.open_split(str(tmp_path), "train", 1).describe() != desc
    assert pickle.loads(pickle.dumps(source)) == source
    with pytest.raises(ValueError, match="val"):
        av2.open_split(str(tmp_path), "val", 0)
    with pytest.raises(ValueError, match="split"):
        av2.open_split(str(tmp_path), "dev", 0)


def test_test_split_has_only_the_observed_steps(tmp_path, scene):
    table = pq.read_table(PARQUET)
    observed = table.filter(pa.compute.less(table.column("timestep"), 50))
    _copy_scenario(tmp_path / "test" / SID, observed)
    test_scene = av2.open_split(str(tmp_path), "test", 0)[0]
    a = test_scene.agents
    assert a.num_steps == 110 and not a.valid[:, 50:].any()
    assert test_scene.meta["has_future"] is False
    # Tracks seen only in the future have no rows in a test file.
    full = scene.agents
    assert a.num == int(full.valid[:, :50].any(axis=1).sum()) == 38
    # AV = largest numeric id *of the file* + 1: the test file lacks the future-only tracks.
    av_id = int(a.ids[a.is_ego][0])
    assert av_id == int(a.ids[~a.is_ego].max()) + 1 == 139615
    assert test_scene.meta["track_names"] == {str(av_id): "AV"}
    full_ids = np.where(a.is_ego, 139703, a.ids)
    rows = np.searchsorted(full.ids, full_ids)
    np.testing.assert_array_equal(full.ids[rows], full_ids)
    np.testing.assert_array_equal(a.is_target, full.is_target[rows])
    np.testing.assert_array_equal(a.is_ego, full.is_ego[rows])
    np.testing.assert_array_equal(a.xy[:, :50], full.xy[rows, :50])
    g = build_graph(test_scene, CFG)
    assert int(g.agent_is_target.sum()) == 2 and not g.agent_future_mask.any()


def test_scenes_from_path_takes_a_directory_or_a_parquet_file(tmp_path):
    from_dir = list(av2.scenes_from_path(str(SCENARIO_DIR)))
    from_file = list(av2.scenes_from_path(str(PARQUET)))
    assert [s.scene_id for s in from_dir] == [s.scene_id for s in from_file] == [SID]
    _copy_scenario(tmp_path / SID)
    assert [s.scene_id for s in av2.scenes_from_path(str(tmp_path))] == [SID]  # split dir
    with pytest.raises(ValueError, match="no such file"):
        list(av2.scenes_from_path(str(tmp_path / "nope")))


# ----------------------------------------------------------------------------------------
# Bad inputs: each error names the file and the problem
# ----------------------------------------------------------------------------------------


def _bad_table(case: str) -> pa.Table:
    table = pq.read_table(PARQUET)
    if case == "missing column":
        return table.drop_columns(["heading"])
    if case == "wrong type":
        i = table.schema.get_field_index("position_x")
        as_text = pa.array([str(v) for v in table.column(i).to_pylist()], pa.string())
        return table.set_column(i, "position_x", as_text)
    i = table.schema.get_field_index("object_type")
    types = table.column(i).to_pylist()
    types[5] = "spaceship"
    return table.set_column(i, "object_type", pa.array(types, pa.string()))


@pytest.mark.parametrize(
    "case, message",
    [
        ("missing column", r"column 'heading' is missing \(expected Arrow type double\)"),
        ("wrong type", r"column 'position_x' has Arrow type string, expected double"),
        ("unknown object_type", r"column 'object_type': unknown value 'spaceship'"),
    ],
)
def test_bad_parquet_names_file_column_and_value(tmp_path, case, message):
    directory = _copy_scenario(tmp_path / SID, _bad_table(case))
    path = str(directory / PARQUET.name)
    with pytest.raises(ValueError, match=message) as err:
        av2.read_scenario_dir(str(directory))
    assert path in str(err.value)


def test_missing_and_broken_map_json_name_the_file(tmp_path):
    directory = _copy_scenario(tmp_path / SID)
    (directory / MAP_JSON.name).unlink()
    with pytest.raises(ValueError, match=r"map JSON.*log_map_archive_") as err:
        av2.read_scenario_dir(str(directory))
    assert str(directory) in str(err.value)
    broken = directory / MAP_JSON.name
    broken.write_text(MAP_JSON.read_text()[:5000])
    with pytest.raises(ValueError, match="not valid JSON") as err:
        av2.read_scenario_dir(str(directory))
    assert str(broken) in str(err.value)


def _mutate_lane(raw: dict, case: str) -> None:
    seg = raw["lane_segments"][min(raw["lane_segments"])]
    if case == "lane_type":
        seg["lane_type"] = "HOVERCRAFT"
    elif case == "left_lane_mark_type":
        seg["left_lane_mark_type"] = "GLITTER"
    else:
        del seg[case]


@pytest.mark.parametrize(
    "case, message",
    [
        ("lane_type", r"lane segment \d+: field 'lane_type': unknown value 'HOVERCRAFT'"),
        ("left_lane_mark_type", r"field 'left_lane_mark_type': unknown value 'GLITTER'"),
        ("right_lane_boundary", r"lane segment \d+: field 'right_lane_boundary' is missing"),
    ],
)
def test_bad_map_records_name_file_record_and_field(tmp_path, raw_map, case, message):
    raw = json.loads(json.dumps(raw_map))
    _mutate_lane(raw, case)
    path = tmp_path / f"log_map_archive_{case}.json"
    path.write_text(json.dumps(raw))
    with pytest.raises(ValueError, match=message) as err:
        av2.read_map(str(path))
    assert str(path) in str(err.value)


def test_missing_parquet_names_the_directory(tmp_path):
    directory = _copy_scenario(tmp_path / SID)
    (directory / PARQUET.name).unlink()
    with pytest.raises(ValueError, match="scenario parquet") as err:
        av2.read_scenario_dir(str(directory))
    assert str(directory) in str(err.value)


# ----------------------------------------------------------------------------------------
# Submission
# ----------------------------------------------------------------------------------------


def _rows(n=2, k=3, seed=0) -> av2.SubmissionRows:
    """Two tracks of one scenario as joint worlds: one probability vector, shared."""
    rng = np.random.default_rng(seed)
    return av2.SubmissionRows(
        scenario_ids=np.array([SID, SID])[:n],
        track_names=np.array(["138951", "AV"])[:n],
        trajectories=rng.normal(size=(n, k, 60, 2)) * 10,
        probabilities=np.tile(rng.uniform(0.1, 1.0, size=k), (n, 1)),
    )


def test_submission_round_trip(tmp_path):
    rows = _rows()
    path = tmp_path / "submission.parquet"
    av2.write_submission(str(path), rows)
    table = pq.read_table(path)
    assert table.schema.field("scenario_id").type == pa.string()
    assert table.schema.field("track_id").type == pa.string()
    assert table.schema.field("probability").type == pa.float64()
    assert table.schema.field("predicted_trajectory_x").type == pa.list_(pa.float64())
    back = table.to_pydict()
    assert len(back["scenario_id"]) == 6
    assert back["track_id"] == ["138951"] * 3 + ["AV"] * 3
    prob = np.array(back["probability"]).reshape(2, 3)
    np.testing.assert_allclose(prob.sum(1), 1.0)
    np.testing.assert_allclose(prob, rows.probabilities / rows.probabilities.sum(1, keepdims=True))
    x = np.array(back["predicted_trajectory_x"]).reshape(2, 3, 60)
    y = np.array(back["predicted_trajectory_y"]).reshape(2, 3, 60)
    np.testing.assert_array_equal(np.stack([x, y], -1), rows.trajectories)
    # A plain mapping of the same arrays writes the same table.
    as_dict = av2.write_submission(str(tmp_path / "b.parquet"), dataclasses.asdict(rows))
    assert as_dict.equals(table)
    with pytest.raises(
        ValueError, match=r"lack \['track_names', 'trajectories', 'probabilities'\]"
    ):
        av2.write_submission(str(tmp_path / "c.parquet"), {"scenario_ids": [SID]})


@pytest.mark.parametrize(
    "change, message",
    [
        ({"trajectories": np.zeros((2, 3, 30, 2))}, "trajectories must have shape"),
        ({"trajectories": np.zeros((2, 3, 60))}, "trajectories must have shape"),
        ({"probabilities": np.ones((2, 4))}, "probabilities must have shape"),
        ({"track_names": np.array(["1"])}, "track_names must have shape"),
        ({"probabilities": np.array([[1.0, -0.5, 0.5], [1, 1, 1]])}, ">= 0"),
        ({"track_names": np.array(["AV", "AV"])}, "more than once"),
        ({"probabilities": np.array([[1, 2, 3], [3, 2, 1]])}, "one probability vector per"),
    ],
)
def test_bad_submission_rows_raise(tmp_path, change, message):
    path = str(tmp_path / "sub.parquet")
    with pytest.raises(ValueError, match=message) as err:
        av2.write_submission(path, dataclasses.replace(_rows(), **change))
    assert path in str(err.value)
    assert not (tmp_path / "sub.parquet").exists()


def _av2_reader_probabilities(path) -> dict[str, tuple[set[str], list[float]]]:
    """What av2's ``ChallengeSubmission.from_parquet`` reads back: rows sorted by descending
    probability, grouped by scenario, then by track; the probability vector of a scenario
    is the one of the last track group (DATA_FORMATS.md §3.4)."""
    table = pq.read_table(path).to_pydict()
    out: dict[str, tuple[set[str], list[float]]] = {}
    order = sorted(range(len(table["probability"])), key=lambda i: -table["probability"][i])
    for sid in sorted(set(table["scenario_id"])):
        rows = [i for i in order if table["scenario_id"][i] == sid]
        tracks = sorted({table["track_id"][i] for i in rows})
        last = [table["probability"][i] for i in rows if table["track_id"][i] == tracks[-1]]
        out[sid] = (set(tracks), last)
    return out


def test_benchmark_and_submission_take_the_focal_track_only(tmp_path):
    """The fixture has a focal and a scored target: the leaderboard metrics count 1 target
    and the submission holds one track, the focal one, read back with its own
    probabilities (not the scored track's)."""
    from hdgt_jax import evaluation
    from hdgt_jax.batch import Prediction, collate
    from hdgt_jax.leaderboard import argoverse2 as av2_metrics

    scene = av2.read_scenario(str(PARQUET), str(MAP_JSON))
    batch = collate([build_graph(scene, CFG)])
    targets = np.asarray(batch.agent_is_target)
    a, k = targets.shape[1], 6
    prob = np.zeros((1, a, k))
    prob[0, :] = [0.3, 0.25, 0.2, 0.1, 0.1, 0.05]
    prob[0, np.asarray(batch.agent_id[0]) == FOCAL_ID] = [0.5, 0.2, 0.1, 0.1, 0.05, 0.05]
    traj = np.zeros((1, a, k, 60, 2))
    pred = Prediction(trajectories=traj, probabilities=prob, target_mask=targets)
    rows = evaluation.target_rows(batch, pred, [scene.meta])
    assert len(rows["agent_id"]) == 2 and rows["is_focal"].tolist().count(True) == 1
    res = av2_metrics.finalize(av2_metrics.accumulate(rows))
    assert res["num_targets"] == 1 and res["scored_tracks/num_targets"] == 2

    path = tmp_path / "sub.parquet"
    evaluation.write_submission("argoverse2", str(path), rows, [scene.meta])
    table = pq.read_table(path).to_pydict()
    assert set(table["track_id"]) == {str(FOCAL_ID)} and len(table["track_id"]) == k
    tracks, probabilities = _av2_reader_probabilities(path)[SID]
    assert tracks == {str(FOCAL_ID)}
    np.testing.assert_allclose(probabilities, [0.5, 0.2, 0.1, 0.1, 0.05, 0.05])


# ----------------------------------------------------------------------------------------
# What the map says beyond the geometry: implicit predecessors, intersections, mark types
# ----------------------------------------------------------------------------------------


def _map_scene(lanes) -> Scene:
    """A one-agent scene around a map's lanes, through the loaders' repair pass."""
    agents = Agents(
        ids=np.array([1]),
        types=np.zeros(1, np.int32),
        xy=np.tile(lanes[0].centerline[0], (1, 110, 1)),
        vel=np.zeros((1, 110, 2)),
        heading=np.zeros((1, 110)),
        length=np.full((1, 110), 4.0),
        width=np.full((1, 110), 2.0),
        valid=np.ones((1, 110), bool),
        is_target=np.ones(1, bool),
    )
    return repair_scene(Scene("map", 0.1, 49, agents, tuple(lanes))).validate()


@pytest.mark.parametrize("name, missing", list(zip(sorted(MAPS_ONLY), (80, 117), strict=True)))
def test_predecessors_are_rebuilt_from_the_successors(name, missing):
    """av2's map API derives predecessors from the successor graph: on these real maps 80 /
    117 successor links have no stored predecessor. The repair pass adds them and counts
    them, and the graph then has as many lane_prev as lane_next edges."""
    path = AV2_DIR / "maps_only" / name
    segs = json.loads(path.read_text())["lane_segments"]
    stored = {(int(i), p) for i, s in segs.items() for p in s["predecessors"] if str(p) in segs}
    implied = {(n, int(i)) for i, s in segs.items() for n in s["successors"] if str(n) in segs}
    assert len(implied - stored) == missing  # independent of the loader
    scene = _map_scene(av2.read_map(str(path)).lanes)
    assert scene.meta["added"] == {"lane_prev": missing}
    got = {(lane.id, p) for lane in scene.lanes for p in lane.prev}
    assert got == stored | implied
    for lane in scene.lanes:  # prev and next now agree both ways
        by_id = {x.id: x for x in scene.lanes}
        assert all(lane.id in by_id[n].prev for n in lane.next)
        assert all(lane.id in by_id[p].next for p in lane.prev)
    cfg = dataclasses.replace(CFG, max_lanes=512, lane_split_m=1e6)  # one piece per lane
    summary = graph_summary(build_graph(scene, cfg))
    # Edges kept plus those beyond the slot cap (a lane with 5 successors on one map).
    links = {r: summary["edges"][r] + summary["truncated"][r] for r in ("lane_prev", "lane_next")}
    assert links["lane_prev"] == links["lane_next"] == len(stored | implied)


def test_intersections_and_mark_types_reach_the_lanes_and_the_graph(scene, raw_map):
    segs = {int(k): v for k, v in raw_map["lane_segments"].items()}
    for lane in scene.lanes:
        seg = segs[lane.id]
        assert lane.is_intersection is seg["is_intersection"]
        length = float(np.linalg.norm(np.diff(lane.centerline, axis=0), axis=-1).sum())
        for side in ("left", "right"):
            ((start, end, kind),) = getattr(lane, f"{side}_boundary")
            assert start == 0.0 and end == pytest.approx(length, abs=1e-9)
            assert kind == av2.BOUNDARY_TYPES[seg[f"{side}_lane_mark_type"]]
    assert sum(lane.is_intersection for lane in scene.lanes) == 32
    kinds = collections.Counter(
        k for lane in scene.lanes for side in (lane.left_boundary, lane.right_boundary)
        for _, _, k in side
    )  # fmt: skip
    assert kinds == {
        BoundaryType.NONE: 92,
        BoundaryType.BROKEN: 33,
        BoundaryType.SOLID: 13,
        BoundaryType.DOUBLE_SOLID: 4,
    }
    g = build_graph(scene, CFG)
    real = np.asarray(g.lane_mask)
    by_id = {lane.id: lane for lane in scene.lanes}
    # Every piece carries its lane's flags (pieces keep their lane's order: check by count).
    pieces = [by_id[i] for i in _piece_lane_ids(scene)]
    np.testing.assert_array_equal(
        np.asarray(g.lane_intersection)[real], [lane.is_intersection for lane in pieces]
    )
    np.testing.assert_array_equal(
        np.asarray(g.lane_boundary)[real],
        [[lane.left_boundary[0][2], lane.right_boundary[0][2]] for lane in pieces],
    )
    np.testing.assert_array_equal(np.asarray(g.lane_speed_limit), 0.0)  # AV2 has none


def _piece_lane_ids(scene) -> list[int]:
    from hdgt_jax.data import polylines as pl

    lines = pl.batch([lane.centerline for lane in scene.lanes])
    pieces = pl.split_and_resample_many(lines, CFG.lane_split_m, CFG.lane_points)
    return [scene.lanes[i].id for i in pieces.owner]


def test_scored_tracks_missing_at_the_current_step_are_counted(tmp_path, scene):
    table = pq.read_table(PARQUET)
    rows = table.to_pydict()
    scored = next(
        t for t, c in zip(rows["track_id"], rows["object_category"], strict=True) if c == 2
    )
    keep = [
        not (t == scored and s == 49)
        for t, s in zip(rows["track_id"], rows["timestep"], strict=True)
    ]
    directory = _copy_scenario(tmp_path / SID, table.filter(pa.array(keep)))
    changed = av2.read_scenario_dir(str(directory))
    assert scene.meta["dropped_targets"] == {"scored_not_observed_at_current_step": 0}
    assert changed.meta["dropped_targets"] == {"scored_not_observed_at_current_step": 1}
    assert changed.agents.is_target.sum() == 1  # the focal track alone


def test_track_ids_beyond_int32_stay_exact_in_the_graph(tmp_path):
    table = pq.read_table(PARQUET)
    rows = table.to_pydict()
    big = "5000000000"  # wraps to 705032704 as int32
    rows["track_id"] = [big if t == str(FOCAL_ID) else t for t in rows["track_id"]]
    rows["focal_track_id"] = [big] * len(rows["track_id"])
    directory = _copy_scenario(tmp_path / SID, pa.Table.from_pydict(rows, schema=table.schema))
    scene = av2.read_scenario_dir(str(directory))
    assert scene.meta["focal_track_id"] == 5_000_000_000
    g = build_graph(scene, CFG)
    g.validate()
    assert g.agent_id.dtype == np.int64
    assert 5_000_000_000 in set(np.asarray(g.agent_id)[np.asarray(g.agent_is_target)].tolist())


def test_a_map_of_another_city_under_the_scenarios_name_is_said(scene, tmp_path):
    """The AV2 fixture's parquet beside a Miami map named as its own: 0 lane-agent edges
    before; now ``map_problem`` names the map and the distance."""
    from hdgt_jax.scene import map_problem

    assert map_problem(scene) is None
    shutil.copy(PARQUET, tmp_path / PARQUET.name)
    shutil.copy(AV2_DIR / "maps_only" / sorted(MAPS_ONLY)[0], tmp_path / MAP_JSON.name)
    wrong = av2.read_scenario_dir(str(tmp_path))
    problem = map_problem(wrong)
    assert problem and f"map '{MAP_JSON.name}': no target lies within 20 m of a lane" in problem
    assert int(graph_summary(build_graph(wrong, CFG))["edges"]["agent2lane"]) == 0
