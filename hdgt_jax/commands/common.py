"""Shared behaviour of the command-line entry points: one flag style, one error style.

* Flags: every command parses absl flags (``--name=value`` or ``--name value``, ``--[no]bool``,
  ``--flagfile``). ``train.py``, ``evaluate.py``, ``hdgt-prepare`` and ``hdgt-ablations``
  define them on absl's global ``FLAGS`` (for ``--config`` files and ``--config.a.b=v``
  overrides: ``run_absl``); the other commands on a ``FlagParser`` of their own, so that they
  can also be called in-process (``main(argv)``) any number of times.
* Errors: an expected error (a bad flag value, path, config, dataset file, checkpoint, or a
  workdir in use) is one line ``error: <message>`` on stderr and exit status 1
  (``one_line_errors``); ``--verbosity=1`` shows the traceback instead.
* The repository's ``configs`` package is importable (a config file such as
  ``configs/waymo.py`` imports ``configs.default``), also when a command runs as a console
  script from another directory.
"""

from __future__ import annotations

import contextlib
import os
import sys
import types
from collections.abc import Iterator, Sequence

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
    from absl import flags

    try:
        return flags.FLAGS(argv)
    except flags.Error as e:
        print(f"error: {e} (--helpshort lists the flags)", file=sys.stderr)
        sys.exit(1)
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


class FlagParser:
    """absl flags with an ``argparse``-like front: ``add_argument`` then ``parse_args``.

    Each parser defines its flags on a ``FlagValues`` of its own (no global state). Supported:
    one positional list (``add_argument("paths", nargs="*")``), ``--name`` flags with
    ``type=int`` / ``float``, ``choices`` (an enum), ``action="store_true"`` (a boolean),
    ``default``, ``required`` and ``help``. ``parse_args`` returns a namespace whose
    attributes are the flag names with ``_`` for ``-``; a bad flag is ``error: ...`` and exit
    status 1, ``--help`` prints the description and the flags.
    """

    def __init__(self, prog: str, description: str = ""):
        from absl import flags

        self.prog, self.description = prog, description
        self._values = flags.FlagValues()
        self._names: list[str] = []
        self._required: list[str] = []
        self._positional: str | None = None

    def add_argument(self, name: str, *, default=None, help: str = "", type=str, choices=None,
                     action=None, required=False, nargs=None, metavar=None) -> None:  # fmt: skip
        from absl import flags

        del metavar
        if not name.startswith("--"):
            if nargs != "*":
                raise ValueError(f"positional {name!r}: only nargs='*' is supported")
            self._positional = name
            return
        flag = name[2:]
        kwargs = {"flag_values": self._values}
        if action == "store_true":
            flags.DEFINE_boolean(flag, bool(default), help, **kwargs)
        elif choices is not None:
            flags.DEFINE_enum(flag, default, [str(c) for c in choices], help, **kwargs)
        elif type is int:
            flags.DEFINE_integer(flag, default, help, **kwargs)
        elif type is float:
            flags.DEFINE_float(flag, default, help, **kwargs)
        else:
            flags.DEFINE_string(flag, default, help, **kwargs)
        self._names.append(flag)
        if required:
            self._required.append(flag)

    def format_help(self) -> str:
        flags_help = self._values.get_help(include_special_flags=False)
        return f"usage: {self.prog} [flags]\n\n{self.description.strip()}\n\nflags:{flags_help}"

    def parse_args(self, argv: Sequence[str] | None = None) -> types.SimpleNamespace:
        from absl import flags

        configs_importable()  # a --config file may import the configs package
        argv = list(sys.argv[1:] if argv is None else argv)
        if "--help" in argv or "-h" in argv or "--helpshort" in argv:
            print(self.format_help())
            sys.exit(0)
        try:
            rest = self._values([self.prog, *argv])[1:]
        except flags.Error as e:
            _usage_error(self.prog, str(e))
        missing = [f"--{n}" for n in self._required if self._values[n].value is None]
        if missing:
            _usage_error(self.prog, f"the flag {missing[0]} is required")
        if rest and self._positional is None:
            _usage_error(self.prog, f"unexpected arguments {rest}")
        args = types.SimpleNamespace(
            **{n.replace("-", "_"): self._values[n].value for n in self._names}
        )
        if self._positional is not None:
            setattr(args, self._positional, rest)
        return args


def _usage_error(prog: str, message: str) -> None:
    print(f"error: {message} (see {prog} --help)", file=sys.stderr)
    sys.exit(1)


def define_distributed_flags() -> dict:
    """``--distributed`` and the explicit settings of ``jax.distributed.initialize`` on absl's
    global flags (``train.py``, ``evaluate.py``); returns the flag holders by name. Without
    the explicit settings JAX detects them from the cluster launcher (SLURM, Open MPI,
    Kubernetes, Cloud TPU); see the README's section on several processes."""
    from absl import flags

    return {
        "distributed": flags.DEFINE_bool(
            "distributed",
            False,
            "Run as one of several processes (jax.distributed.initialize() first).",
        ),
        "coordinator_address": flags.DEFINE_string(
            "coordinator_address",
            None,
            "--distributed: host:port of process 0's coordination service (default: from "
            "the cluster launcher or JAX_COORDINATOR_ADDRESS).",
        ),
        "num_processes": flags.DEFINE_integer(
            "num_processes", None, "--distributed: how many processes (default: detected)."
        ),
        "process_id": flags.DEFINE_integer(
            "process_id", None, "--distributed: this process's index (default: detected)."
        ),
        "heartbeat_timeout": flags.DEFINE_integer(
            "heartbeat_timeout",
            60,
            "--distributed: seconds without a heartbeat after which a lost process fails "
            "the others.",
        ),
    }


def distributed_settings(holders: dict) -> dict:
    """The values of ``define_distributed_flags``' flags, for ``run_config.setup_process``."""
    return {name: holder.value for name, holder in holders.items()}
