"""``hdgt-export-dataset --format interaction``: synthetic scenes written in the
INTERACTION challenge layout and read back by the INTERACTION loader (a round trip).

Precision of the round trip: the track CSVs hold 3 decimals, so positions, velocities, yaw and
box sizes come back within half a unit of the last place (5e-4). The OSM map holds lat/lon
with 11 decimals (about 1e-6 m). Lane centerlines are lanelet2's, derived from the bounds the
exporter writes half a lane width either side of every centerline vertex: a bound shared by
two neighbours, or a bound end shared by joined successors, is written once (at the first
lane's bound and at the mean of the ends), which moves the other lane's centerline by half
their disagreement: a few millimetres in these scenes (asserted below 1 cm).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os

import numpy as np
import pytest

from hdgt_jax.data.datasets import interaction, lanelet_map
from hdgt_jax.data.simulators import dataset_export, synthetic
from hdgt_jax.enums import AgentType, LaneType, SignType
from hdgt_jax.scene import Lane
from tests.conftest import run_script

NUM_TRAIN, NUM_VAL, NUM_SCENARIOS = 8, 3, 2
CSV_PRECISION = 5e-4 + 1e-9  # 3 decimals
OSM_PRECISION = 1e-5  # m; lat/lon with 11 decimals hold about 1e-6 m
CENTERLINE_TOLERANCE = 0.01  # m; see the module docstring


@pytest.fixture(scope="module", params=dataset_export.SIMULATORS)
def exported(request, tmp_path_factory, subprocess_env):
    """(directory, export.json) of a small export through the command line, of each
    simulator."""
    out = tmp_path_factory.mktemp("export") / "interaction"
    proc = run_script(
        "-m",
        "hdgt_jax.commands.export_dataset",
        "--format=interaction",
        f"--simulator={request.param}",
        f"--out={out}",
        f"--num-scenes={NUM_TRAIN}",
        f"--num-val-scenes={NUM_VAL}",
        f"--num-scenarios={NUM_SCENARIOS}",
        "--seed=0",
        env=subprocess_env,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"to {out}" in proc.stdout
    return out, json.loads((out / "export.json").read_text())


def _pairs(out, manifest, split: str):
    """(loaded scene, generated scene moved like the export, case) for every case of a split."""
    source = interaction.open_split(str(out), split, 0)
    stream = dataset_export.scene_source(
        manifest["simulator"],
        split,
        manifest["num_scenes"][split],
        manifest["seed"],
        manifest["preset"],
    )
    cases = {(c["scenario"], c["case_id"]): c for c in manifest["cases"] if c["split"] == split}
    assert len(source) == len(cases)
    for i in range(len(source)):
        scene = source[i]
        case = cases[(scene.meta["scenario"], scene.meta["case_id"])]
        generated = stream[case["scene_index"]]
        assert generated.scene_id == case["scene_id"]
        yield scene, dataset_export.translated(generated, np.asarray(case["offset"])), case


def test_layout_files_and_cases(exported):
    out, manifest = exported
    scenarios = [dataset_export.SCENARIO_NAME.format(j) for j in range(NUM_SCENARIOS)]
    assert sorted(os.listdir(out / "maps")) == [f"{s}.osm" for s in scenarios]
    for split in dataset_export.SPLITS:
        assert sorted(os.listdir(out / split)) == [f"{s}_{split}.csv" for s in scenarios]
        header = (out / split / f"{scenarios[0]}_{split}.csv").read_text().splitlines()[0]
        assert header.split(",") == list(dataset_export.CSV_COLUMNS)
    for scenario in scenarios:
        lanelet_map.load_map(str(out / "maps" / f"{scenario}.osm"))  # raises on lanelet2 errors
    written = {s: [c for c in manifest["cases"] if c["split"] == s] for s in dataset_export.SPLITS}
    num = {"train": NUM_TRAIN, "val": NUM_VAL}
    for split, cases in written.items():
        assert len(cases) + len(manifest["skipped"][split]) == num[split]
        for scenario in scenarios:
            ids = [c["case_id"] for c in cases if c["scenario"] == scenario]
            assert ids == list(range(1, len(ids) + 1))
    tiles = [(c["scenario"], c["tile"]) for c in manifest["cases"]]
    assert len(set(tiles)) == len(tiles)  # one tile per case, train and val alike


def test_tracks_round_trip_within_csv_precision(exported):
    out, manifest = exported
    for split in dataset_export.SPLITS:
        for scene, generated, _ in _pairs(out, manifest, split):
            got, want = scene.agents, generated.agents
            order = np.argsort(want.ids, kind="stable")
            np.testing.assert_array_equal(got.ids, want.ids[order])
            valid = want.valid[order]
            np.testing.assert_array_equal(got.valid, valid)
            vehicle = want.types[order] == AgentType.VEHICLE
            np.testing.assert_array_equal(
                got.types, np.where(vehicle, AgentType.VEHICLE, AgentType.PEDESTRIAN)
            )
            for name in ("xy", "vel"):
                np.testing.assert_allclose(
                    getattr(got, name)[valid],
                    getattr(want, name)[order][valid],
                    atol=CSV_PRECISION,
                    rtol=0,
                )
            cars = valid & vehicle[:, None]
            turn = np.angle(np.exp(1j * (got.heading - want.heading[order])))
            assert np.abs(turn[cars]).max() <= CSV_PRECISION
            for name in ("length", "width"):
                error = getattr(got, name)[cars] - getattr(want, name)[order][cars]
                assert np.abs(error).max() <= CSV_PRECISION
            # Pedestrians and cyclists: no yaw or size in the format (the loader's defaults).
            for i in np.flatnonzero(~vehicle):
                np.testing.assert_allclose(
                    got.heading[i],
                    interaction.heading_from_motion(got.xy[i], got.valid[i], 0.1, got.vel[i]),
                )
                assert (got.length[i][got.valid[i]] == interaction.PEDESTRIAN_SIZE[0]).all()
            # Train / val files name no targets: every vehicle seen in all 40 frames is one.
            np.testing.assert_array_equal(got.is_target, vehicle & valid.all(axis=1))
            assert got.is_ego is None


def test_map_round_trip_lanes_topology_and_signs(exported):
    out, manifest = exported
    assert manifest["lost_relations"] == {}
    written_signs = {int(t) for t in dataset_export.WAY_TAGS} | {int(SignType.CROSSWALK)}
    for split in dataset_export.SPLITS:
        for scene, generated, case in _pairs(out, manifest, split):
            base = dataset_export.tile_ids(case["tile"])
            lanes = {x.id - base: x for x in scene.lanes if base <= x.id < base + 50_000}
            assert sorted(lanes) == sorted(x.id for x in generated.lanes)
            for want in generated.lanes:
                got = lanes[want.id]
                bike = want.lane_type == LaneType.BIKE_LANE
                assert got.lane_type == (LaneType.BIKE_LANE if bike else LaneType.SURFACE_STREET)
                for name in ("next", "prev", "left", "right"):
                    assert sorted(o - base for o in getattr(got, name)) == sorted(
                        getattr(want, name)
                    ), (want.id, name)
                ends = np.linalg.norm(got.centerline[[0, -1]] - want.centerline[[0, -1]], axis=1)
                assert ends.max() < CENTERLINE_TOLERANCE
                far = max(
                    dataset_export._segment_distance(p, want.centerline) for p in got.centerline
                )
                near = max(
                    dataset_export._segment_distance(p, got.centerline) for p in want.centerline
                )
                assert max(far, near) < CENTERLINE_TOLERANCE, want.id
            signs = {x.id: x for x in scene.signs}
            for index, want in enumerate(generated.signs):
                sign_id = base + dataset_export.SIGN_ID_OFFSET + index
                if want.sign_type not in written_signs:
                    assert sign_id not in signs
                    continue
                got = signs[sign_id]
                median = want.sign_type == SignType.ROAD_EDGE_MEDIAN
                assert got.sign_type == (SignType.ROAD_EDGE if median else want.sign_type)
                np.testing.assert_allclose(got.points, want.points, atol=OSM_PRECISION, rtol=0)
    # What the format cannot hold is counted, not silently lost.
    assert set(manifest["not_written"]) <= {
        "lane_light_states",
        "stop_controlled_lanes",
        "agents:OTHER",
        *(f"sign:{SignType(t).name}" for t in SignType if int(t) not in written_signs),
    }


def test_track_to_predict_column_carries_the_generator_targets(tmp_path):
    manifest = dataset_export.export_interaction(
        str(tmp_path),
        num_scenes=3,
        num_val_scenes=1,
        num_scenarios=1,
        track_to_predict=True,
        progress=False,
    )
    header = (tmp_path / "train" / "SYN_Scenario0_train.csv").read_text().splitlines()[0]
    assert header.endswith(",track_to_predict")
    for scene, generated, _ in _pairs(tmp_path, manifest, "train"):
        order = np.argsort(generated.agents.ids, kind="stable")
        np.testing.assert_array_equal(scene.agents.is_target, generated.agents.is_target[order])


def test_bad_arguments_are_clear_errors(tmp_path, exported):
    out, _ = exported
    with pytest.raises(ValueError, match=r"already holds an export"):
        dataset_export.export_interaction(str(out), num_scenes=1, num_val_scenes=1)
    with pytest.raises(ValueError, match=r"--preset='waymo'.*11 \+ 80 steps.*10 \+ 30"):
        dataset_export.export_interaction(
            str(tmp_path / "w"), num_scenes=1, num_val_scenes=1, preset="waymo"
        )
    with pytest.raises(ValueError, match=r"unknown synthetic preset 'nope'"):
        dataset_export.export_interaction(
            str(tmp_path / "n"), num_scenes=1, num_val_scenes=1, preset="nope"
        )
    with pytest.raises(ValueError, match=r"--num-scenes, --num-val-scenes and --num-scenarios"):
        dataset_export.export_interaction(str(tmp_path / "z"), num_scenes=0, num_val_scenes=1)
    assert not os.path.exists(tmp_path / "w") and not os.path.exists(tmp_path / "n")


def test_relations_the_geometry_cannot_carry_are_listed_never_invented(tmp_path):
    """A neighbour whose bound does not run beside the lane (C starts 5 m later) and a
    successor that starts 0.5 m after its predecessor's end (D) cannot share bounds: the
    export lists them, lanelet2 relates only what is shared."""

    def lane(lane_id, x0, x1, y, **relations):
        points = np.stack([np.linspace(x0, x1, 11), np.full(11, y)], axis=1)
        return Lane(id=lane_id, centerline=points, **relations)

    lanes = (
        lane(1, 0, 20, 0.0, right=(2,), next=(4,)),
        lane(2, 0, 20, -3.5, left=(1,), right=(3,)),
        lane(3, 5, 20, -7.0, left=(2,)),
        lane(4, 20.5, 40, 0.0, prev=(1,)),
    )
    scene = dataclasses.replace(synthetic.make_scene(0), lanes=lanes, signs=())
    writer = dataset_export._MapWriter(itertools.count(dataset_export.tile_ids(1)))
    lost = dataset_export.add_tile(
        writer, scene, 0, {"lane_light_states": 0, "stop_controlled_lanes": 0}
    )
    assert sorted(lost) == [[1, "next", 4], [2, "right", 3], [3, "left", 2], [4, "prev", 1]]
    writer.write(str(tmp_path / "map.osm"))
    base = dataset_export.tile_ids(0)
    loaded = {x.id - base: x for x in lanelet_map.load_map(str(tmp_path / "map.osm")).lanes}
    relations = {
        k: {n: tuple(o - base for o in getattr(x, n)) for n in ("left", "right", "next", "prev")}
        for k, x in loaded.items()
    }
    assert relations == {
        1: {"left": (), "right": (2,), "next": (), "prev": ()},
        2: {"left": (1,), "right": (), "next": (), "prev": ()},
        3: {"left": (), "right": (), "next": (), "prev": ()},
        4: {"left": (), "right": (), "next": (), "prev": ()},
    }
    # Lane 2 shares lane 1's bound; both centerlines come back on their source lines.
    for lane_id, y in ((1, 0.0), (2, -3.5)):
        np.testing.assert_allclose(loaded[lane_id].centerline[:, 1], y, atol=OSM_PRECISION)
