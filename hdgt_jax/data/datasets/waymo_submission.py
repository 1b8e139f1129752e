"""The Waymo Open Motion challenge submission: ``MotionChallengeSubmission`` files packed as
one ``.tar.gz`` (DATA_FORMATS.md section 2.6), without TensorFlow or ``waymo_open_dataset``.

Schema: ``motion_submission.proto`` (proto2, package ``waymo.open_dataset``) declared with
``waymo_proto.build_schema`` in the Scenario schema's private pool, field numbers as in
Waymo's file: ``MotionChallengeSubmission``, ``ChallengeScenarioPredictions`` (oneof
``prediction_set``), ``PredictionSet``, ``SingleObjectPrediction``, ``ScoredTrajectory``,
``Trajectory`` and the joint messages ``JointPrediction``, ``ScoredJointTrajectory``,
``ObjectTrajectory`` (declared so that the oneof is whole; the motion challenge uses
``single_predictions``). The bytes are Waymo's wire format, so the leaderboard's parser
reads them (``tests/data/datasets/test_waymo_submission.py`` walks them by hand).

What ``write`` puts in, following the official format:

* one ``ChallengeScenarioPredictions`` per scenario, ``scenario_id`` as in the Scenario, and
  in its ``PredictionSet`` one ``SingleObjectPrediction`` per ``tracks_to_predict`` entry,
  in that order, ``object_id`` = the track id (not the track index);
* per object at most ``MAX_TRAJECTORIES`` = 6 ``ScoredTrajectory`` (the leaderboard drops
  any beyond six), most likely first, ``confidence`` = the mode probability;
* each ``Trajectory`` 16 points at 2 Hz in the Scenario's (global) frame: the 10 Hz
  prediction at future steps 4, 9, ..., 79, i.e. Scenario steps 15, 20, ..., 90 (0.5 s ...
  8.0 s after the current step 10; the proto's comment: "steps 15, 20, 25, ... 85, 90");
* ``submission_type`` MOTION_PREDICTION and the header (account, method name, authors,
  ..., the three REQUIRED booleans always set, ``num_model_parameters`` as an integer with a
  K / M / B / T suffix, as the proto asks).

Sharding: a submission is usually split over several files, each a complete
``MotionChallengeSubmission`` with the same header and a part of the scenarios (one message
must stay far below protobuf's 2 GiB limit). Shards hold at most ``MAX_SHARD_BYTES`` of
scenario predictions and are named ``motion_submission.binproto-00000-of-00003``, the
naming (``.*\\.binproto(-\\d{5}-of-\\d{5})?``) of Waymo's challenge tutorial for sim agents,
flat in the archive. The default puts a whole WOMD test split (~45k scenarios of a few KB each)
into a handful of shards.

Nothing goes missing silently: a ``tracks_to_predict`` track without a prediction row (no
target row in the evaluation), a scenario none of whose tracks has one, and a scenario
that could not be built (``CachedSplit.failed``: its id and tracks read back from the raw
record where it parses) are named in a report, ``<OUT without .tar.gz>_report.json``,
counted and printed. The submission lacks them (nothing is made up for them), so the
leaderboard may score them as misses or refuse the file.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import tarfile
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from google.protobuf import descriptor_pb2
from google.protobuf.message import DecodeError

from hdgt_jax import files
from hdgt_jax.data.datasets import tfrecord
from hdgt_jax.data.datasets import waymo_proto as wp

MAX_TRAJECTORIES = 6
NUM_FUTURE = 80  # 10 Hz steps a prediction must cover (8 s)
STEPS_2HZ = np.arange(4, NUM_FUTURE, 5)  # future steps 4, 9, ..., 79: 0.5 s ... 8.0 s
MAX_SHARD_BYTES = 64 << 20  # serialized scenario predictions per shard file
SHARD_NAME = "motion_submission.binproto"
SUFFIX = ".tar.gz"

_F = descriptor_pb2.FieldDescriptorProto
_OPT, _REP = _F.LABEL_OPTIONAL, _F.LABEL_REPEATED
_MESSAGES: dict[str, list[tuple]] = {
    "Trajectory": [
        ("center_x", 2, _REP, "float", True),
        ("center_y", 3, _REP, "float", True),
    ],
    "ScoredTrajectory": [
        ("trajectory", 1, _OPT, "Trajectory"),
        ("confidence", 2, _OPT, "float"),
    ],
    "SingleObjectPrediction": [
        ("object_id", 1, _OPT, "int32"),
        ("trajectories", 2, _REP, "ScoredTrajectory"),
    ],
    "PredictionSet": [("predictions", 1, _REP, "SingleObjectPrediction")],
    "ObjectTrajectory": [
        ("object_id", 1, _OPT, "int32"),
        ("trajectory", 2, _OPT, "Trajectory"),
    ],
    "ScoredJointTrajectory": [
        ("trajectories", 2, _REP, "ObjectTrajectory"),
        ("confidence", 3, _OPT, "float"),
    ],
    "JointPrediction": [("joint_trajectories", 1, _REP, "ScoredJointTrajectory")],
    "ChallengeScenarioPredictions": [
        ("scenario_id", 1, _OPT, "string"),
        # oneof prediction_set (index 0)
        ("single_predictions", 2, _OPT, "PredictionSet"),
        ("joint_prediction", 3, _OPT, "JointPrediction"),
    ],
    "MotionChallengeSubmission": [
        ("account_name", 3, _OPT, "string"),
        ("unique_method_name", 4, _OPT, "string"),
        ("authors", 5, _REP, "string"),
        ("affiliation", 6, _OPT, "string"),
        ("description", 7, _OPT, "string"),
        ("method_link", 8, _OPT, "string"),
        ("submission_type", 2, _OPT, "enum:MotionChallengeSubmission.SubmissionType"),
        ("uses_lidar_data", 9, _OPT, "bool"),
        ("uses_camera_data", 10, _OPT, "bool"),
        ("uses_public_model_pretraining", 11, _OPT, "bool"),
        ("public_model_names", 13, _REP, "string"),
        ("num_model_parameters", 12, _OPT, "string"),
        ("scenario_predictions", 1, _REP, "ChallengeScenarioPredictions"),
    ],
}
_CLASSES = wp.build_schema(
    "hdgt_jax/waymo_motion_submission.proto",
    _MESSAGES,
    oneofs={
        "ChallengeScenarioPredictions": (
            "prediction_set",
            {"single_predictions", "joint_prediction"},
        )
    },
    enums={
        ("MotionChallengeSubmission", "SubmissionType"): [
            ("UNKNOWN", 0),
            ("MOTION_PREDICTION", 1),
            ("INTERACTION_PREDICTION", 2),
        ]
    },
)
Trajectory = _CLASSES["Trajectory"]
ScoredTrajectory = _CLASSES["ScoredTrajectory"]
SingleObjectPrediction = _CLASSES["SingleObjectPrediction"]
PredictionSet = _CLASSES["PredictionSet"]
ObjectTrajectory = _CLASSES["ObjectTrajectory"]
ScoredJointTrajectory = _CLASSES["ScoredJointTrajectory"]
JointPrediction = _CLASSES["JointPrediction"]
ChallengeScenarioPredictions = _CLASSES["ChallengeScenarioPredictions"]
MotionChallengeSubmission = _CLASSES["MotionChallengeSubmission"]

# Header field -> the evaluate.py flag that sets it (error messages name the flag).
HEADER_FLAGS: Mapping[str, str] = {
    "account_name": "--submission-account",
    "unique_method_name": "--submission-method",
    "authors": "--submission-authors",
    "affiliation": "--submission-affiliation",
    "description": "--submission-description",
    "method_link": "--submission-method-link",
    "uses_lidar_data": "--submission-uses-lidar",
    "uses_camera_data": "--submission-uses-camera",
    "uses_public_model_pretraining": "--submission-uses-public-pretraining",
    "public_model_names": "--submission-public-model-names",
}
# The leaderboard rejects a submission without these.
REQUIRED = ("account_name", "unique_method_name")
_EXAMPLES = ("you@example.com (the account registered at waymo.com/open)", "hdgt_jax")
_LISTS = ("authors", "public_model_names")
_BOOLS = ("uses_lidar_data", "uses_camera_data", "uses_public_model_pretraining")


# ----------------------------------------------------------------------------------------
# Checks that run before any work
# ----------------------------------------------------------------------------------------


def check_request(out: str, header: Mapping[str, Any] | None) -> dict[str, Any]:
    """The normalised header of a submission to ``out``: ``HEADER_FLAGS`` keys, lists split
    at commas, strings stripped (empty ones left out), the booleans always present.

    Raises:
      ValueError: naming the flag, when ``out`` does not end in ``.tar.gz`` or the account
        or method name is missing (before any work, so a long run does not end in a file
        the leaderboard rejects).
    """
    if not out.endswith(SUFFIX):
        raise ValueError(
            f"--submission={out!r}: a Waymo submission is one {SUFFIX} archive of "
            f"MotionChallengeSubmission shards; give a path ending in {SUFFIX}, e.g. "
            f"{out.rstrip('/')}{SUFFIX}"
        )
    header = dict(header or {})
    unknown = set(header) - set(HEADER_FLAGS)
    if unknown:
        raise ValueError(f"submission header: unknown fields {sorted(unknown)}")
    for key, example in zip(REQUIRED, _EXAMPLES, strict=True):
        if not str(header.get(key) or "").strip():
            raise ValueError(
                f"{HEADER_FLAGS[key]} is required for a Waymo submission (the leaderboard "
                f"rejects one without {key}); give it, e.g. {HEADER_FLAGS[key]}={example}"
            )
    normalised: dict[str, Any] = {}
    for key in HEADER_FLAGS:
        value = header.get(key)
        if key in _LISTS:
            items = [value] if isinstance(value, str) else list(value or ())
            normalised[key] = [p.strip() for item in items for p in item.split(",") if p.strip()]
        elif key in _BOOLS:
            normalised[key] = bool(value)  # REQUIRED fields: always set, False included
        elif str(value or "").strip():
            normalised[key] = str(value).strip()
    return normalised


def format_parameter_count(count: int) -> str:
    """A parameter count as ``num_model_parameters`` wants it, "an integer number followed
    by a multiplier suffix" (K, M, B, T): the largest unit that keeps three significant
    digits, e.g. 45678 -> "45678", 1234567 -> "1235K", 123456789 -> "123M"."""
    if count < 0:
        raise ValueError(f"parameter count {count} < 0")
    for power, suffix in ((4, "T"), (3, "B"), (2, "M"), (1, "K")):
        if count >= 100 * 1000**power:
            return f"{round(count / 1000**power)}{suffix}"
    return str(int(count))


# ----------------------------------------------------------------------------------------
# Building and writing
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Report:
    """What a submission holds and what it lacks.

    Attributes:
      num_scenarios: scenarios written; num_predictions: ``SingleObjectPrediction``s written.
      missing_scenarios: scenarios without any prediction: ``{"scenario_id", "reason",
        "tracks_to_predict", ...}`` (a scenario that failed to build also has ``index``,
        ``file``, ``record``, ``error``; its id / tracks are None when the record does not
        parse).
      missing_tracks: ``{"scenario_id", "track_id"}`` of each ``tracks_to_predict`` track of
        a written scenario that has no prediction.
      shards: the shard file names inside the archive.
    """

    num_scenarios: int
    num_predictions: int
    missing_scenarios: tuple[Mapping[str, Any], ...]
    missing_tracks: tuple[Mapping[str, Any], ...]
    shards: tuple[str, ...]

    @property
    def num_missing_tracks(self) -> int:
        """Tracks to predict without a prediction, in written and in missing scenarios
        (a failed record that does not parse counts none: its tracks are unknown)."""
        return len(self.missing_tracks) + sum(
            len(s["tracks_to_predict"] or ()) for s in self.missing_scenarios
        )

    def summary(self) -> str:
        line = (
            f"waymo submission: {self.num_scenarios} scenarios, {self.num_predictions} tracks "
            f"in {len(self.shards)} shards"
        )
        if not (self.missing_scenarios or self.missing_tracks):
            return line + "; every tracks_to_predict track is predicted"
        lines = [
            line + f"; NOT predicted: {len(self.missing_scenarios)} scenarios and "
            f"{self.num_missing_tracks} tracks to predict"
        ]
        for s in self.missing_scenarios[:10]:
            lines.append(f"  scenario {s['scenario_id']}: {s['reason']}")
        for t in self.missing_tracks[:10]:
            lines.append(f"  scenario {t['scenario_id']} track {t['track_id']}: no prediction")
        return "\n".join(lines)

    def to_json(self) -> dict[str, Any]:
        return {
            "num_scenarios": self.num_scenarios,
            "num_predictions": self.num_predictions,
            "num_missing_scenarios": len(self.missing_scenarios),
            "num_missing_tracks": self.num_missing_tracks,
            "missing_scenarios": [dict(s) for s in self.missing_scenarios],
            "missing_tracks": [dict(t) for t in self.missing_tracks],
            "shards": list(self.shards),
        }


def report_path(out: str) -> str:
    """Where ``write`` puts the report of the submission ``out``."""
    return out[: -len(SUFFIX)] + "_report.json"


def scenario_predictions(
    scenario_id: str,
    tracks_to_predict: Sequence[int],
    agent_ids: np.ndarray,
    traj: np.ndarray,
    prob: np.ndarray,
) -> tuple[Any, list[int]]:
    """One scenario's ``ChallengeScenarioPredictions`` and the tracks it lacks.

    Args:
      scenario_id: the Scenario's id.
      tracks_to_predict: track ids, in ``Scenario.tracks_to_predict`` order.
      agent_ids: int [N] the track ids of the prediction rows of the scenario.
      traj: [N, K, 80, 2] global-frame positions at 10 Hz, m; prob: [N, K] most likely first.

    Returns:
      (the message, the ids of ``tracks_to_predict`` without a row).
    """
    traj, prob = np.asarray(traj), np.asarray(prob)
    if traj.shape[2:] != (NUM_FUTURE, 2):
        raise ValueError(
            f"scenario {scenario_id}: trajectories of shape {traj.shape}; a Waymo submission "
            f"needs [N, K, {NUM_FUTURE}, 2] (8 s at 10 Hz)"
        )
    row_of = {int(a): i for i, a in enumerate(agent_ids)}
    extra = set(row_of) - {int(t) for t in tracks_to_predict}
    if extra:
        raise ValueError(
            f"scenario {scenario_id}: prediction rows for tracks {sorted(extra)} that are not "
            "in its tracks_to_predict; the cache's scene meta does not match the scenes "
            "(delete the cache to rebuild it)"
        )
    message = ChallengeScenarioPredictions(scenario_id=scenario_id)
    message.single_predictions.SetInParent()  # the motion challenge's side of the oneof
    predictions = message.single_predictions.predictions
    missing = []
    for track in tracks_to_predict:
        row = row_of.get(int(track))
        if row is None:
            missing.append(int(track))
            continue
        obj = predictions.add(object_id=int(track))
        for k in range(min(MAX_TRAJECTORIES, traj.shape[1])):
            points = traj[row, k, STEPS_2HZ]
            obj.trajectories.add(
                trajectory=Trajectory(center_x=points[:, 0], center_y=points[:, 1]),
                confidence=float(prob[row, k]),
            )
    return message, missing


def write(
    out: str,
    rows: Mapping[str, np.ndarray],
    scene_meta: Sequence[Mapping[str, Any]],
    header: Mapping[str, Any],
    *,
    num_parameters: int | None = None,
    failed: Sequence[Mapping[str, Any]] = (),
    source: Any = None,
    max_shard_bytes: int = MAX_SHARD_BYTES,
    log: Callable[[str], None] = print,
) -> tuple[list[str], Report]:
    """Writes the submission archive ``out`` (``.tar.gz``) and its report next to it.

    Args:
      out: the archive path; written atomically (a temporary file, then a rename).
      rows: the target rows of a whole split: ``scene`` (index into ``scene_meta``),
        ``agent_id``, ``traj`` [N, K, 80, 2] global frame at 10 Hz, ``prob`` [N, K] most
        likely first (``evaluation.target_rows``).
      scene_meta: ``Scene.meta`` of each built scene (``scenario_id``, ``tracks_to_predict``).
      header: ``HEADER_FLAGS`` fields (``check_request`` checks and normalises them).
      num_parameters: the model's parameter count, for ``num_model_parameters``.
      failed: the scenes that failed to build, ``{"index", "error"}`` (``CachedSplit.failed``).
      source: the split's ``WaymoSource``, to name a failed scene (file, record, its id and
        tracks to predict read from the raw record).
      max_shard_bytes: serialized scenario predictions per shard at most (a scenario is
        never split).
      log: where the summary goes.

    Returns:
      (the paths written: archive and report, the ``Report``).
    """
    fields = check_request(out, header)
    if num_parameters is not None:
        fields["num_model_parameters"] = format_parameter_count(num_parameters)
    scenes = np.asarray(rows["scene"], np.int64)
    order = np.argsort(scenes, kind="stable")
    bounds = np.searchsorted(scenes[order], np.arange(len(scene_meta) + 1))
    messages, missing_scenarios, missing_tracks = [], [], []
    for index, meta in enumerate(scene_meta):
        sel = order[bounds[index] : bounds[index + 1]]
        sid, tracks = str(meta["scenario_id"]), [int(t) for t in meta["tracks_to_predict"]]
        message, missing = scenario_predictions(
            sid, tracks, rows["agent_id"][sel], rows["traj"][sel], rows["prob"][sel]
        )
        if tracks and len(missing) == len(tracks):
            reason = "none of its tracks to predict has a prediction row"
            missing_scenarios.append(
                {"scenario_id": sid, "reason": reason, "tracks_to_predict": tracks}
            )
            continue
        messages.append(message)
        missing_tracks += [{"scenario_id": sid, "track_id": t} for t in missing]
    missing_scenarios += [_failed_scenario(f, source) for f in failed]
    shards = _shards(messages, fields, max_shard_bytes)
    names = [f"{SHARD_NAME}-{i:05d}-of-{len(shards):05d}" for i in range(len(shards))]
    report = Report(
        num_scenarios=len(messages),
        num_predictions=sum(len(m.single_predictions.predictions) for m in messages),
        missing_scenarios=tuple(missing_scenarios),
        missing_tracks=tuple(missing_tracks),
        shards=tuple(names),
    )
    _write_archive(out, dict(zip(names, shards, strict=True)))
    info = {**report.to_json(), "header": fields}
    _write_atomic(report_path(out), lambda f: f.write(json.dumps(info, indent=1).encode()))
    log(report.summary())
    return [out, report_path(out)], report


def _shards(messages: Sequence[Any], fields: Mapping[str, Any], max_bytes: int) -> list[bytes]:
    """Serialized ``MotionChallengeSubmission``s, each with the header and consecutive
    scenarios of at most ``max_bytes`` (at least one scenario; one empty shard for none)."""
    groups: list[list[Any]] = [[]]
    size = 0
    for message in messages:
        n = message.ByteSize()
        if groups[-1] and size + n > max_bytes:
            groups.append([])
            size = 0
        groups[-1].append(message)
        size += n
    return [
        MotionChallengeSubmission(
            submission_type=MotionChallengeSubmission.MOTION_PREDICTION,
            scenario_predictions=group,
            **fields,
        ).SerializeToString()
        for group in groups
    ]


def _failed_scenario(entry: Mapping[str, Any], source: Any) -> dict[str, Any]:
    """A scene that failed to build, named as far as its raw record allows."""
    out = {
        "scenario_id": None,
        "reason": "the scene failed to build",
        "tracks_to_predict": None,
        "index": int(entry["index"]),
        "error": str(entry["error"]),
    }
    if source is None:
        return out
    path, record, offset = source.locate(out["index"])
    out.update(file=os.path.basename(path), record=record)
    try:
        scenario = wp.Scenario.FromString(tfrecord.read_record(path, offset, record))
    except (OSError, ValueError, DecodeError):  # unreadable: the error says why
        return out
    tracks = scenario.tracks
    out["scenario_id"] = str(scenario.scenario_id)
    out["tracks_to_predict"] = [
        int(tracks[p.track_index].id)
        for p in scenario.tracks_to_predict
        if 0 <= p.track_index < len(tracks)
    ]
    return out


def _write_archive(out: str, files: Mapping[str, bytes]) -> None:
    """A ``.tar.gz`` of ``files`` (name -> bytes) at ``out``, flat, written atomically."""

    def write_tar(f) -> None:
        with tarfile.open(fileobj=f, mode="w:gz") as tar:
            for name, data in files.items():
                info = tarfile.TarInfo(name)
                info.size, info.mtime, info.mode = len(data), int(time.time()), 0o644
                tar.addfile(info, io.BytesIO(data))

    _write_atomic(out, write_tar)


def _write_atomic(path: str, write_to: Callable[[Any], None]) -> None:
    """Calls ``write_to(binary file)`` on a temporary file next to ``path``, then renames it
    to ``path``: a reader sees the old file or the whole new one, never a part."""
    with files.atomic_file(path, "wb") as f:
        write_to(f)


def read(path: str) -> dict[str, Any]:
    """The shards of a submission archive: {member name: parsed MotionChallengeSubmission}."""
    with tarfile.open(path, "r:gz") as tar:
        return {
            m.name: MotionChallengeSubmission.FromString(tar.extractfile(m).read())
            for m in tar.getmembers()
        }
