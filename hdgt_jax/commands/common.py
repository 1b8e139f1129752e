"""Shared behaviour of the command-line entry points: expected errors as one line, absl flag
parsing with one-line errors, and the repository's ``configs`` package on ``sys.path`` (a
config file such as ``configs/waymo.py`` imports ``configs.default``, also when a command runs
as a console script from another directory)."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator

from hdgt_jax.workdir_lock import WorkdirInUseError

# Errors that mean "the input is wrong", not "the program is wrong": a bad path, config,
# dataset file, checkpoint, or a workdir in use. Each message names the culprit.
EXPECTED_ERRORS = (ValueError, OSError, WorkdirInUseError, FloatingPointError)


@contextlib.contextmanager
def one_line_errors(verbose: bool) -> Iterator[None]:
    """Turns an expected error into ``error: <message>`` on stderr and exit status 1; with
    ``verbose`` (``--verbosity=1``) the traceback is shown instead."""
    try:
        yield
    except EXPECTED_ERRORS as e:
        if verbose:
            raise
        print(
            f"error: {e or type(e).__name__} (--verbosity=1 shows the traceback)", file=sys.stderr
        )
        sys.exit(1)


def parse_flags(argv: list[str]) -> list[str]:
    """absl's flag parser (``app.run(main, flags_parser=common.parse_flags)``), with an unknown
    ``--config.a.b`` field reported in one line instead of ml_collections' traceback (absl
    already reports bad flag values in one line)."""
    from absl import app

    try:
        return app.parse_flags_with_usage(argv)
    except (AttributeError, KeyError) as e:
        if any(a.startswith("--verbosity") and not a.endswith("=0") for a in argv):
            raise
        overrides = [a.split("=", 1)[0] for a in argv[1:] if a.startswith("--config.")]
        print(
            f"error: the config has no field {str(e).strip(chr(34))} (overrides given: "
            f"{', '.join(overrides) or 'none'}); configs/default.py lists every field "
            "(--verbosity=1 shows the traceback)",
            file=sys.stderr,
        )
        sys.exit(1)


# The repository root: the parent of the ``hdgt_jax`` package (an editable install).
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def configs_importable() -> None:
    """Puts the repository root on ``sys.path`` (once), so that config files can import the
    ``configs`` package whatever the working directory."""
    if os.path.isdir(os.path.join(REPO, "configs")) and REPO not in sys.path:
        sys.path.insert(0, REPO)


def run_absl(main) -> None:
    """``app.run(main)`` with ``parse_flags`` and ``configs`` importable: the entry point of
    every absl command (``train.py``, ``evaluate.py``, ``hdgt-prepare``, ``hdgt-ablations``)."""
    from absl import app

    configs_importable()
    app.run(main, flags_parser=parse_flags)
