r"""Evaluates a trained run: ``python evaluate.py --workdir DIR [--checkpoint latest|best|STEP]
[--split val] [--config configs/X.py] [--submission OUT] [--baseline constant_velocity|mlp]``.

Without ``--config`` the configuration saved in ``DIR/config.json`` is used. Prints a metrics
table and writes ``DIR/eval/<split>_<checkpoint>.json`` and ``.npz`` (predictions).
``--baseline constant_velocity`` scores the constant-velocity baseline (K = 1, no checkpoint)
on the same split and targets; ``--baseline mlp`` a run of ``configs/mlp_baseline.py``; both
write ``DIR/eval/<split>_baseline_<name>.json`` / ``.npz`` with the same keys.

Waymo: ``--submission OUT.tar.gz`` writes the challenge's ``MotionChallengeSubmission``
shards, whose header comes from the ``--submission-*`` flags (``--submission-account`` and
``--submission-method`` are required), and next to it ``OUT_report.json`` (for
``OUT.tar.gz``): the scenarios and tracks it lacks.

Every target of every scene of the split is evaluated, whatever ``data.max_targets``. A scene
that could not be built (a damaged record, more targets than ``data.max_agents``) is named and
listed in the JSON's ``scenes_not_built``; ``--submission`` then refuses to write an incomplete
file unless ``--submission-allow-missing`` (a report next to it names what it lacks).
"""

from absl import app, flags
from ml_collections import config_flags

from hdgt_jax import evaluation, run_config
from hdgt_jax.commands import common

_WORKDIR = flags.DEFINE_string("workdir", None, "Directory of the training run.")
_CHECKPOINT = flags.DEFINE_string("checkpoint", "latest", "'latest', 'best' or a step number.")
_DISTRIBUTED = common.define_distributed_flags()
_SPLIT = flags.DEFINE_enum("split", "val", ["train", "val", "test"], "Split to evaluate.")
_SUBMISSION = flags.DEFINE_string(
    "submission",
    "",
    "Also write the benchmark's submission here (INTERACTION: a directory of CSVs; "
    "Argoverse 2: a .parquet file; Waymo: a .tar.gz); usually with --split test.",
)
# The header of a Waymo submission (MotionChallengeSubmission fields).
_SUBMISSION_HEADER = {
    "account_name": flags.DEFINE_string(
        "submission-account", "", "Waymo: the email of the account registered at waymo.com/open."
    ),
    "unique_method_name": flags.DEFINE_string(
        "submission-method", "", "Waymo: the method's short, unique name on the leaderboard."
    ),
    "authors": flags.DEFINE_multi_string(
        "submission-authors", [], "Waymo: the authors (comma-separated or repeated)."
    ),
    "affiliation": flags.DEFINE_string("submission-affiliation", "", "Waymo: the affiliation."),
    "description": flags.DEFINE_string(
        "submission-description", "", "Waymo: a brief description of the method."
    ),
    "method_link": flags.DEFINE_string(
        "submission-method-link", "", "Waymo: a link to the paper or code of the method."
    ),
    "uses_lidar_data": flags.DEFINE_bool(
        "submission-uses-lidar", False, "Waymo: the model uses the dataset's lidar data."
    ),
    "uses_camera_data": flags.DEFINE_bool(
        "submission-uses-camera", False, "Waymo: the model uses the dataset's camera data."
    ),
    "uses_public_model_pretraining": flags.DEFINE_bool(
        "submission-uses-public-pretraining",
        False,
        "Waymo: the model was pre-trained with public open-source models (LLM / VLM).",
    ),
    "public_model_names": flags.DEFINE_multi_string(
        "submission-public-model-names",
        [],
        "Waymo: the public models used, if any (comma-separated or repeated).",
    ),
}
_ALLOW_MISSING = flags.DEFINE_bool(
    "submission-allow-missing",
    False,
    "Write the submission even when scenes of the split could not be built (they are named, "
    "and listed in a report next to it); by default such a submission is refused.",
)
_BASELINE = flags.DEFINE_enum(
    "baseline",
    "",
    ["", *evaluation.BASELINES],
    "Score a baseline instead of the run's model: constant_velocity (no checkpoint needed) or "
    "mlp (the run must be a configs/mlp_baseline.py run).",
)
_CONFIG = config_flags.DEFINE_config_file(
    "config", None, "Configuration file (default: the run's config.json).", lock_config=True
)
flags.mark_flags_as_required(["workdir"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
    with common.one_line_errors(flags.FLAGS.verbosity >= 1):
        settings = common.distributed_settings(_DISTRIBUTED)
        run_config.setup_process(
            settings.pop("distributed"), flags.FLAGS["verbosity"].present, **settings
        )
        if _BASELINE.value == "constant_velocity" and flags.FLAGS["checkpoint"].present:
            raise ValueError(
                "--checkpoint: the constant_velocity baseline reads no checkpoint; drop the flag"
            )
        config = _CONFIG.value
        if config is None:
            config = run_config.load_run_config(run_config.check_workdir(_WORKDIR.value))
        evaluation.evaluate(
            config,
            _WORKDIR.value,
            checkpoint=_CHECKPOINT.value,
            split=_SPLIT.value,
            submission=_SUBMISSION.value,
            baseline=_BASELINE.value,
            submission_header={k: f.value for k, f in _SUBMISSION_HEADER.items()},
            allow_incomplete_submission=_ALLOW_MISSING.value,
        )


if __name__ == "__main__":
    common.run_absl(main)
