"""Export a trained run's inference program (``hdgt_jax.export``).

  hdgt-export --workdir W --out DIR [--checkpoint latest|best|STEP] [--batch-size B]
      [--platforms cpu,cuda]

(also ``python -m hdgt_jax.commands.export``). ``hdgt_jax.export.load(DIR)`` runs it without the
model code."""

from __future__ import annotations

from collections.abc import Sequence

from hdgt_jax import files
from hdgt_jax.commands import common
from hdgt_jax.export import PARAMS_FILE, PROGRAM_FILE, SIGNATURE_FILE, export

# ----------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> None:
    p = common.FlagParser(
        prog="hdgt-export",
        description=__doc__,
    )
    p.add_argument("--workdir", required=True, help="the training run (train.py --workdir)")
    p.add_argument("--out", required=True, help="directory to write the program into")
    p.add_argument("--checkpoint", default="latest", help="'latest', 'best' or a step number")
    p.add_argument("--batch-size", type=int, default=None, help="default: the run's eval batch")
    p.add_argument(
        "--platforms", default="", help="comma-separated, e.g. cpu,cuda (default: this machine)"
    )
    p.add_argument("--verbosity", type=int, default=0, help="1: tracebacks for errors")
    args = p.parse_args(argv)
    from hdgt_jax.predictor import Predictor

    with common.one_line_errors(args.verbosity >= 1):
        files.check_writable(args.out, "--out export directory")
        predictor = Predictor.from_workdir(
            args.workdir, args.checkpoint, batch_size=args.batch_size
        )
        platforms = [s for s in args.platforms.split(",") if s] or None
        sig = export(predictor, args.out, platforms=platforms)
    print(
        f"wrote {args.out}: {PROGRAM_FILE} (batch {sig['batch_size']}, {sig['platforms']}), "
        f"{PARAMS_FILE} ({len(sig['params'])} arrays), {SIGNATURE_FILE}"
    )


if __name__ == "__main__":
    main()
