"""Speed and size of HDGT on a fixed workload.

  hdgt-benchmark [--workload W|synthetic|CONFIG.py] [--layers N]
      [--batch-size B] [--repeats R] [--matmul-dtype float32|bfloat16|auto] [--json]

(also ``python -m hdgt_jax.commands.benchmark``). The workloads are described in
``hdgt_jax.timing.workload``, the numbers reported in ``hdgt_jax.timing.harness``;
``--json`` prints one JSON object instead of the table."""

from __future__ import annotations

import json
from collections.abc import Sequence

from hdgt_jax import run_config
from hdgt_jax.commands import common
from hdgt_jax.timing.harness import format_report, run


def main(argv: Sequence[str] | None = None) -> None:
    p = common.FlagParser(
        prog="hdgt-benchmark",
        description=__doc__,
    )
    p.add_argument("--workload", default="W", help="W, synthetic or a config file")
    p.add_argument("--layers", type=int, default=None, help="default: the workload's model")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--repeats", type=int, default=10, help="timed runs after a warm-up")
    p.add_argument(
        "--matmul-dtype",
        choices=("float32", "bfloat16", run_config.AUTO_MATMUL_DTYPE),
        default=None,
        help="the model's matmul_dtype (default: the workload's config)",
    )
    p.add_argument("--json", action="store_true", help="one JSON object instead of the table")
    p.add_argument("--verbosity", type=int, default=0, help="1: tracebacks for errors")
    args = p.parse_args(argv)
    with common.one_line_errors(args.verbosity >= 1):
        if args.batch_size < 1 or args.repeats < 1:
            raise ValueError("--batch-size and --repeats must be >= 1")
        result = run(
            args.workload,
            layers=args.layers,
            batch_size=args.batch_size,
            repeats=args.repeats,
            matmul_dtype=args.matmul_dtype,
        )
    print(json.dumps(result) if args.json else format_report(result))


if __name__ == "__main__":
    main()
