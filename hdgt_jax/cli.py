"""Shared behaviour of the command-line entry points: expected errors as one line."""

from __future__ import annotations

import contextlib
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
    """absl's flag parser (``app.run(main, flags_parser=cli.parse_flags)``), with an unknown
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
