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
