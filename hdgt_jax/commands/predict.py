"""Predict scenes from data files with a trained run: one row per (scene, agent, mode).

  python -m hdgt_jax.commands.predict --workdir W --dataset waymo FILE.tfrecord --out pred.parquet
  python -m hdgt_jax.commands.predict --workdir W --dataset interaction FILE.csv --map FILE.osm \\
      --out pred.csv --plot plots/
  hdgt-predict --workdir W --dataset synthetic --num-scenes 100 --out pred.csv

PATH is what ``python -m hdgt_jax.commands.inspect_data`` reads: for waymo a TFRecord file (or a
directory of them), for argoverse2 a scenario directory, a scenario parquet or a split
directory, for interaction a challenge-layout directory or a track CSV (``--map`` names its
.osm). ``--dataset synthetic`` generates ``--num-scenes`` scenes of the run's layout instead.

The output format follows the extension of ``--out`` (.parquet or .csv). Columns:
``scene_id, agent_id, agent_type`` (vehicle / pedestrian / cyclist / other), ``mode`` (0 is
the most likely), ``probability``, ``truncated`` (the run's padding cut part of the scene's
far field), then ``x_1 .. x_F`` and ``y_1 .. y_F``: the global-frame position t * dt seconds
after the last observed step (dt and the run are in the parquet schema metadata).
``--plot DIR`` draws one PNG per scene: map, histories, the K modes with their probabilities.
"""

from __future__ import annotations

import itertools
import json
import os
import sys
from collections.abc import Iterable, Iterator, Sequence
from typing import Any

import numpy as np

from hdgt_jax import files, viz
from hdgt_jax.commands import common
from hdgt_jax.data.datasets import registry
from hdgt_jax.data.datasets import synthetic as synthetic_dataset
from hdgt_jax.scene import Scene, map_problem

DATASETS = ("synthetic", *registry.DATASET_MODULES)
FORMATS = (".parquet", ".csv")


def _parser() -> common.FlagParser:
    p = common.FlagParser(
        prog="hdgt-predict",
        description=__doc__,
    )
    p.add_argument("paths", nargs="*", metavar="PATH", help="data files (not for synthetic)")
    p.add_argument("--workdir", required=True, help="the training run (train.py --workdir)")
    p.add_argument("--dataset", required=True, choices=DATASETS)
    p.add_argument("--out", required=True, help="output table, .parquet or .csv")
    p.add_argument("--plot", default=None, metavar="DIR", help="one PNG per scene here")
    p.add_argument("--checkpoint", default="latest", help="'latest', 'best' or a step number")
    p.add_argument("--batch-size", type=int, default=None, help="default: the run's eval batch")
    registry.add_path_options(p)  # e.g. --map: what a dataset's paths need beside themselves
    p.add_argument(
        "--num-scenes", type=int, default=None, help="at most this many (synthetic: required)"
    )
    p.add_argument("--split", default="test", help="synthetic: the generator's split")
    p.add_argument(
        "--skip-bad",
        action="store_true",
        help="go on past a file or scene that cannot be read or predicted; each one is named "
        "and counted (default: stop at the first)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--verbosity", type=int, default=0, help="1: tracebacks for errors")
    return p


def main(argv: Sequence[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    with common.one_line_errors(args.verbosity >= 1):  # errors name the file, scene or value
        run(args)


def run(args: Any) -> None:
    """The CLI without argument parsing; ValueError on bad input."""
    from hdgt_jax.predictor import Predictor

    ext = os.path.splitext(args.out)[1].lower()
    if ext not in FORMATS:
        raise ValueError(f"--out {args.out!r}: the extension must be one of {FORMATS}")
    files.check_writable(args.out, "--out table")
    if args.plot:
        files.check_writable(os.path.join(args.plot, "x.png"), "--plot directory")
    _check_paths(args)
    predictor = Predictor.from_workdir(args.workdir, args.checkpoint, batch_size=args.batch_size)
    checked = _CheckedScenes(predictor, args.skip_bad)
    scenes, total = _scenes(args, predictor, checked)
    if args.plot:
        os.makedirs(args.plot, exist_ok=True)
    columns: list[dict[str, np.ndarray]] = []
    num_scenes, truncated, seen = 0, [], {}
    names = viz.UniqueNames()
    stream = predictor.predict_with_graphs(_progress(scenes, total, args.quiet))
    for prediction, graph in stream:
        num_scenes += 1
        sid = prediction.scene_id
        if sid in seen:
            print(
                f"warning: scene id {sid!r} again (scenes {seen[sid]} and {num_scenes}): its "
                "rows share the id",
                file=sys.stderr,
            )
        seen.setdefault(sid, num_scenes)
        columns.append(prediction_rows(prediction))
        if prediction.truncated:
            truncated.append(prediction.scene_id)
        if args.plot and graph is not None:
            stem, changed = names.stem(sid)
            path = save_plot(args.plot, prediction, graph, stem=stem)
            if changed:
                print(f"plot of scene {sid!r} written as {path}", file=sys.stderr)
    table = _concat(columns, predictor.num_future)
    metadata = {
        "dt": predictor.dt,
        "num_history": predictor.num_history,
        "num_future": predictor.num_future,
        "workdir": predictor.workdir,
        "checkpoint": str(args.checkpoint),
        "step": predictor.step,
    }
    write_table(args.out, table, metadata)
    rows = len(table["scene_id"])
    print(
        f"wrote {args.out}: {rows} rows ({num_scenes} scenes, {rows // predictor.num_modes} "
        f"targets, {predictor.num_modes} modes, x_t / y_t at t * {predictor.dt} s)"
        + (f"; plots in {args.plot}" if args.plot else ""),
        file=sys.stderr,
    )
    checked.report()
    if truncated:
        more = " ..." if len(truncated) > 5 else ""
        print(
            f"{len(truncated)} scene(s) did not fit the run's padding (far nodes / in-edges cut, "
            f"column 'truncated'): {', '.join(truncated[:5])}{more}",
            file=sys.stderr,
        )


def _check_paths(args: Any) -> None:
    if args.dataset == "synthetic":
        if args.paths:
            raise ValueError("--dataset synthetic generates its scenes: give no PATH")
        if not args.num_scenes or args.num_scenes < 1:
            raise ValueError("--dataset synthetic needs --num-scenes N (N >= 1)")
        return
    if not args.paths:
        raise ValueError(f"--dataset {args.dataset}: give at least one PATH")
    options = registry.path_kwargs(args.dataset, registry.given_path_options(args))
    for path in [*args.paths, *options.values()]:
        if not os.path.exists(path):
            raise ValueError(
                f"{path}: no such file or directory (PATH is a data file or directory of "
                f"dataset {args.dataset!r}; see python -m hdgt_jax.commands.predict --help)"
            )


class _CheckedScenes:
    """The scenes to predict, each checked before the predictor sees it (``Scene.validate``,
    the run's layout): a bad one stops the command, or with ``skip_bad`` is named on stderr,
    counted and left out; so is a file that cannot be read (``on_file_error``; ``report``
    says the totals). A scene whose map seems not to be its own
    (``hdgt_jax.scene.map_problem``) is predicted, with a warning, and counted."""

    def __init__(self, predictor: Any, skip_bad: bool):
        self.predictor, self.skip_bad = predictor, skip_bad
        self.skipped = {"file": 0, "scene": 0}
        self.wrong_maps = 0

    def scenes(self, scenes: Iterable[Scene]) -> Iterator[Scene]:
        for scene in scenes:
            try:
                scene.validate()
                self.predictor.check_scene(scene)
            except ValueError as e:
                self._bad(str(e), "scene")
                continue
            problem = map_problem(scene)
            if problem:
                self.wrong_maps += 1
                print(f"warning: {problem}", file=sys.stderr)
            yield scene

    def on_file_error(self, path: str, error: ValueError) -> None:
        message = str(error)
        self._bad(message if path in message else f"{path}: {message}", "file")

    def _bad(self, error: str, what: str) -> None:
        if not self.skip_bad:
            raise ValueError(f"{error} (--skip-bad goes on without the {what})")
        self.skipped[what] += 1
        print(f"skipping a {what}: {error}", file=sys.stderr)

    def report(self) -> None:
        if any(self.skipped.values()):
            print(
                f"skipped {self.skipped['file']} file(s) and {self.skipped['scene']} scene(s) "
                "that could not be read or predicted (--skip-bad; each is named above)",
                file=sys.stderr,
            )
        if self.wrong_maps:
            print(
                f"warning: {self.wrong_maps} scene(s) have a map that seems not to be theirs",
                file=sys.stderr,
            )


def _scenes(args: Any, predictor, checked: _CheckedScenes) -> tuple[Iterable[Scene], int | None]:
    """The scenes to predict (checked) and, where known, how many."""
    if args.dataset == "synthetic":
        data = predictor.config.data
        overrides = {
            **data.synthetic.to_dict(),
            "dt": predictor.dt,
            "num_history": predictor.num_history,
            "num_future": predictor.num_future,
        }
        source = synthetic_dataset.SyntheticSource(
            split=args.split,
            num_scenes=args.num_scenes,
            seed=predictor.config.seed,
            preset=data.preset,
            overrides=overrides,
        )
        return checked.scenes(source[i] for i in range(len(source))), len(source)
    scenes = registry.scenes_of_paths(
        args.dataset, args.paths, registry.given_path_options(args), on_error=checked.on_file_error
    )
    return itertools.islice(checked.scenes(scenes), args.num_scenes), args.num_scenes


def _progress(scenes: Iterable[Scene], total: int | None, quiet: bool) -> Iterator[Scene]:
    import tqdm

    yield from tqdm.tqdm(scenes, total=total, desc="predict", unit="scene", disable=quiet)


# ----------------------------------------------------------------------------------------
# Rows, files, plots
# ----------------------------------------------------------------------------------------


def prediction_rows(prediction) -> dict[str, np.ndarray]:
    """One row per (agent, mode) of a ``ScenePrediction``, as columns; trajectories stay
    ``[rows, F, 2]`` under "xy" until ``_concat`` spreads them."""
    n, k = prediction.probabilities.shape
    return {
        "scene_id": np.full(n * k, prediction.scene_id, dtype=object),
        "agent_id": np.repeat(prediction.agent_ids, k),
        "agent_type": np.repeat(np.asarray(prediction.type_names(), dtype=object), k),
        "mode": np.tile(np.arange(k, dtype=np.int32), n),
        "probability": prediction.probabilities.reshape(n * k),
        "truncated": np.full(n * k, prediction.truncated),
        "xy": prediction.trajectories.reshape(n * k, *prediction.trajectories.shape[2:]),
    }


def _concat(parts: list[dict[str, np.ndarray]], num_future: int) -> dict[str, np.ndarray]:
    if not parts:
        parts = [
            {
                "scene_id": np.zeros(0, object),
                "agent_id": np.zeros(0, np.int64),
                "agent_type": np.zeros(0, object),
                "mode": np.zeros(0, np.int32),
                "probability": np.zeros(0, np.float32),
                "truncated": np.zeros(0, bool),
                "xy": np.zeros((0, num_future, 2), np.float64),
            }
        ]
    merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    xy = merged.pop("xy")
    for axis, name in enumerate("xy"):
        for t in range(num_future):
            merged[f"{name}_{t + 1}"] = xy[:, t, axis]
    return merged


def write_table(path: str, columns: dict[str, np.ndarray], metadata: dict) -> None:
    """Writes the columns as Parquet or CSV (by the extension of ``path``)."""
    import pyarrow as pa

    table = pa.table(
        {k: pa.array(v.tolist() if v.dtype == object else v) for k, v in columns.items()}
    )
    # Whole or not at all: a failing write leaves a previous file of that name as it was.
    with files.atomic_file(path, "wb") as f:
        if path.lower().endswith(".parquet"):
            import pyarrow.parquet as pq

            table = table.replace_schema_metadata({"hdgt_jax": json.dumps(metadata)})
            pq.write_table(table, f)
        else:
            import pyarrow.csv as pcsv

            pcsv.write_csv(table, f, pcsv.WriteOptions(quoting_style="needed"))


def save_plot(directory: str, prediction, graph, stem: str | None = None) -> str:
    """``directory/<stem>.png`` (default stem: the scene id as a file name): map, histories,
    the K modes of every target (shaded and labelled by probability). Returns the path."""
    import matplotlib.pyplot as plt

    path = os.path.join(directory, (stem or viz.file_name(prediction.scene_id)) + ".png")
    slots = np.flatnonzero(graph.agent_is_target)
    a = graph.agent_mask.shape[0]
    origin = np.asarray(graph.scene_origin, np.float64)
    traj = np.zeros((a, *prediction.trajectories.shape[1:]))
    probs = np.zeros((a, prediction.probabilities.shape[1]))
    # The graph's targets among the prediction's (a scene cut into parts is drawn with its
    # first part's graph), drawn in its scene frame (global minus ``scene_origin``).
    rows = [int(np.flatnonzero(prediction.agent_ids == i)[0]) for i in graph.agent_id[slots]]
    traj[slots] = prediction.trajectories[rows] - origin
    probs[slots] = prediction.probabilities[rows]
    fig, ax = plt.subplots(figsize=(8, 8))
    note = ", padding truncated" if prediction.truncated else ""
    if len(slots) < prediction.num_targets:
        note += f", {len(slots)} of them drawn"
    title = (
        f"{prediction.scene_id}: {prediction.num_targets} targets, K={probs.shape[1]}{note}\n"
        f"metres from ({origin[0]:.1f}, {origin[1]:.1f})"
    )
    viz.draw_graph(ax, graph, trajectories=traj, probabilities=probs, title=title)
    for i in slots:
        for k in range(probs.shape[1]):
            end = traj[i, k, -1]
            ax.annotate(f"{probs[i, k]:.2f}", end, fontsize=6, color="tab:red", zorder=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


if __name__ == "__main__":
    main()
