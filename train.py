r"""Trains HDGT: ``python train.py --workdir DIR [--config configs/X.py] [--config.a.b=v]``.

Re-running the same command on the same workdir resumes from its latest checkpoint. See the
README for what the run prints and writes.
"""

import os

from absl import app, flags
from ml_collections import config_flags

from hdgt_jax import run_config, train_loop
from hdgt_jax.commands import common

_DEFAULT_CONFIG = os.path.join(os.path.dirname(os.path.abspath(__file__)), "configs", "default.py")

_WORKDIR = flags.DEFINE_string("workdir", None, "Directory for checkpoints, logs and plots.")
_DISTRIBUTED = common.define_distributed_flags()
_CONFIG = config_flags.DEFINE_config_file(
    "config", _DEFAULT_CONFIG, "Training configuration file.", lock_config=True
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
        train_loop.train_and_evaluate(_CONFIG.value, _WORKDIR.value)


if __name__ == "__main__":
    common.run_absl(main)
