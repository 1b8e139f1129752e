"""Write synthetic scenes in a dataset's file layout (``hdgt_jax.data.simulators.dataset_export``).

  hdgt-export-dataset --format interaction --out DIR [--num-scenes 512 --num-val-scenes 128
      --num-scenarios 4 --seed 0 --preset interaction --simulator synthetic|kinematic
      --track-to-predict]

(also ``python -m hdgt_jax.commands.export_dataset``)."""

from __future__ import annotations

from collections.abc import Sequence

from hdgt_jax.data.simulators.dataset_export import FORMATS, SIMULATORS, SPLITS, export_interaction

# ----------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> None:
    from hdgt_jax.commands import common

    parser = common.FlagParser(
        prog="hdgt-export-dataset",
        description="Writes synthetic scenes in a dataset's file layout.",
    )
    parser.add_argument("--format", required=True, choices=FORMATS)
    parser.add_argument("--out", required=True, help="Directory to write (new or empty).")
    parser.add_argument("--num-scenes", type=int, default=512, help="Train scenes to draw.")
    parser.add_argument("--num-val-scenes", type=int, default=128, help="Val scenes to draw.")
    parser.add_argument("--num-scenarios", type=int, default=4, help="Scenarios (maps).")
    parser.add_argument("--seed", type=int, default=0, help="Synthetic stream seed.")
    parser.add_argument("--preset", default="interaction", help="Synthetic generator preset.")
    parser.add_argument(
        "--simulator",
        default="synthetic",
        choices=SIMULATORS,
        help="synthetic: the training generator; kinematic: an independent simulator.",
    )
    parser.add_argument(
        "--track-to-predict",
        action="store_true",
        help="Add a track_to_predict column with the generator's targets.",
    )
    parser.add_argument("--verbosity", type=int, default=0, help="1: tracebacks on errors.")
    args = parser.parse_args(argv)
    with common.one_line_errors(args.verbosity >= 1):
        manifest = export_interaction(
            args.out,
            num_scenes=args.num_scenes,
            num_val_scenes=args.num_val_scenes,
            num_scenarios=args.num_scenarios,
            seed=args.seed,
            preset=args.preset,
            track_to_predict=args.track_to_predict,
            simulator=args.simulator,
        )
        written = {s: sum(c["split"] == s for c in manifest["cases"]) for s in SPLITS}
        print(
            f"wrote {written['train']} train and {written['val']} val cases in "
            f"{args.num_scenarios} scenarios to {args.out}"
        )
        for split, ids in manifest["skipped"].items():
            if ids:
                print(f"skipped {len(ids)} {split} scenes without a prediction target")
        num_lost = sum(len(v) for v in manifest["lost_relations"].values())
        if num_lost:
            print(f"{num_lost} lane relations the Lanelet2 geometry cannot carry (export.json)")
        if manifest["not_written"]:
            print(f"not in the INTERACTION format: {manifest['not_written']}")


if __name__ == "__main__":
    main()
