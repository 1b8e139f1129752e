"""Inspect scenes and their graphs: one JSON line per scene, optionally a plot per scene.

  python -m hdgt_jax.commands.inspect_data --dataset synthetic --num-scenes 5
  python -m hdgt_jax.commands.inspect_data --dataset waymo FILE.tfrecord --plot plots/
  python -m hdgt_jax.commands.inspect_data --dataset argoverse2 SCENARIO_DIR
  python -m hdgt_jax.commands.inspect_data --dataset interaction DATASET_DIR
  python -m hdgt_jax.commands.inspect_data --dataset interaction FILE.csv --map FILE.osm

PATH is, for waymo, a TFRecord file of Scenario records; for argoverse2, a scenario directory
holding ``scenario_<id>.parquet`` and ``log_map_archive_*.json``; for interaction, a dataset
directory in the challenge layout, or a track CSV together with ``--map``.

Each line holds scene_id, num_agents, num_targets, num_lanes (pieces after splitting),
num_signs, edges per type, truncation counts per kind, num_dropped_agents (tracks the
loader read but did not turn into agents) and what the loader ``added`` (e.g. Argoverse 2
predecessor links rebuilt from the successors), ``repaired`` and ``dropped`` ({reason:
count} each; ``loader_counts``). ``--plot`` takes a ``.png`` path (the first scene)
or a directory (one PNG per scene).

``--config configs/X.py`` builds the graphs with that config's padding (instead of the
``--max-*`` flags) and ``--coverage`` ends with a table: per node and edge type, the share of
real nodes and in-edges the padding keeps, over all scenes read.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import sys
from collections.abc import Iterable, Iterator
from typing import Any

from hdgt_jax.commands import common
from hdgt_jax.data.datasets import registry
from hdgt_jax.data.graph import build_graph, graph_summary
from hdgt_jax.data.graph_config import GraphConfig
from hdgt_jax.data.simulators import synthetic
from hdgt_jax.scene import Scene, map_problem

PRESETS = {"interaction": synthetic.INTERACTION_LIKE, "waymo": synthetic.WAYMO_LIKE}
DATASETS = ("synthetic", *registry.DATASET_MODULES)


def _parser() -> common.FlagParser:
    p = common.FlagParser(
        prog="hdgt-inspect",
        description=__doc__,
    )
    p.add_argument("paths", nargs="*", metavar="PATH", help="data files (not for synthetic)")
    p.add_argument("--dataset", default="synthetic", choices=DATASETS)
    registry.add_path_options(p)  # e.g. --map: what a dataset's paths need beside themselves
    p.add_argument(
        "--num-scenes", type=int, default=None, help="at most this many (synthetic: 5, files: all)"
    )
    p.add_argument("--split", default="train", help="synthetic split")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic generator")
    p.add_argument("--preset", default="interaction", choices=list(PRESETS))
    p.add_argument("--max-agents", type=int, default=64)
    p.add_argument("--max-lanes", type=int, default=128)
    p.add_argument("--max-signs", type=int, default=32)
    p.add_argument("--plot", default=None, help="a .png path (first scene) or a directory")
    p.add_argument("--config", default=None, help="a config file whose padding to use")
    p.add_argument("--coverage", action="store_true", help="print the padding coverage table")
    p.add_argument("--verbosity", type=int, default=0, help="1: tracebacks for errors")
    return p


def inspect_scenes(scenes: Iterable[Scene], cfg: GraphConfig, out=None):
    """Builds each scene's graph, writes one JSON line per scene, returns (scene, graph)s."""
    out = out or sys.stdout
    built, wrong_maps = [], 0
    for i, scene in enumerate(scenes):
        graph = build_graph(scene, cfg, scene_index=i)
        problem = map_problem(scene)
        row = {
            "scene_id": scene.scene_id,
            **graph_summary(graph),
            "num_dropped_agents": int(scene.meta.get("num_dropped_agents", 0)),
            **loader_counts(scene.meta),
            "map_problem": problem,
        }
        out.write(json.dumps(row) + "\n")
        if problem:
            wrong_maps += 1
            print(f"warning: {problem}", file=sys.stderr)
        built.append((scene, graph))
    if wrong_maps:
        print(
            f"warning: {wrong_maps} of {len(built)} scenes have a map that seems not to be theirs",
            file=sys.stderr,
        )
    return built


def loader_counts(meta) -> dict[str, dict[str, int]]:
    """What the loader added, repaired and dropped, from a scene's meta: ``added`` and
    ``repaired`` as the loader counted them ({reason: count}); ``dropped`` merges every
    ``{reason: count}`` dict of a meta key that names a drop (``dropped``, ``dropped_*``,
    ``*_dropped``) as ``"<key>/<reason>"``, nonzero counts only."""
    dropped = {}
    for key, value in meta.items():
        if not (key == "dropped" or key.startswith("dropped_") or key.endswith("_dropped")):
            continue
        if isinstance(value, dict):
            for reason, n in value.items():
                if isinstance(n, int) and n:
                    dropped[f"{key}/{reason}"] = n
    return {
        "added": {k: int(v) for k, v in meta.get("added", {}).items() if v},
        "repaired": {k: int(v) for k, v in meta.get("repaired", {}).items() if v},
        "dropped": dropped,
    }


def _file_scenes(args) -> tuple[Iterator[Scene], int, int]:
    """Scenes of the PATHs of a file-based dataset, with its history / future lengths."""
    if not args.paths:
        raise ValueError(f"--dataset {args.dataset}: give at least one PATH")
    module = registry.dataset_module(args.dataset)
    options = registry.given_path_options(args)
    registry.path_kwargs(args.dataset, options)  # a misplaced option fails before any read
    scenes = registry.scenes_of_paths(args.dataset, args.paths, options)
    return scenes, module.NUM_HISTORY, module.NUM_FUTURE


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    if args.num_scenes is not None and args.num_scenes < 1:
        raise SystemExit(f"error: --num-scenes must be >= 1, got {args.num_scenes}")
    with common.one_line_errors(args.verbosity >= 1):
        _inspect(args)


def _inspect(args: Any) -> None:
    if args.dataset == "synthetic":
        if args.paths:
            raise ValueError("--dataset synthetic generates its scenes: no PATH")
        preset = PRESETS[args.preset]
        count = 5 if args.num_scenes is None else args.num_scenes
        scenes = iter(synthetic.generate(count, args.split, args.seed, preset))
        num_history, num_future = preset.num_history, preset.num_future
    else:
        scenes, num_history, num_future = _file_scenes(args)
    if args.config:
        cfg = _config_graph(args.config, num_history, num_future)
    else:
        cfg = dataclasses.replace(
            GraphConfig(),
            max_agents=args.max_agents,
            max_lanes=args.max_lanes,
            max_signs=args.max_signs,
            num_history=num_history,
            num_future=num_future,
        )
    built = inspect_scenes(itertools.islice(scenes, args.num_scenes), cfg)
    if args.coverage:
        print(format_coverage(coverage([g for _, g in built])))
    if args.plot and built:
        _plot(args.plot, built)


def _config_graph(path: str, num_history: int, num_future: int) -> GraphConfig:
    import importlib.util

    from hdgt_jax import run_config

    spec = importlib.util.spec_from_file_location("inspected_config", path)
    if spec is None or spec.loader is None:
        raise ValueError(f"--config {path!r}: not a Python file")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return run_config.graph_config(module.get_config().data, num_history, num_future)


def coverage(graphs) -> dict[str, dict[str, int]]:
    """Per node type ("agents", "lanes", "signs") and edge type: real items kept by the
    padding and real items in all (kept + truncated), summed over ``graphs``."""
    out: dict[str, dict[str, int]] = {}
    for graph in graphs:
        summary = graph_summary(graph)
        kept = {
            "agents": summary["num_agents"],
            "lanes": summary["num_lanes"],
            "signs": summary["num_signs"],
            **summary["edges"],
        }
        for name, count in kept.items():
            row = out.setdefault(name, {"kept": 0, "total": 0})
            row["kept"] += count
            row["total"] += count + summary["truncated"][name]
    return out


def format_coverage(table: dict[str, dict[str, int]]) -> str:
    lines = [f"{'padding coverage':<18}{'kept':>9}{'real':>9}{'share':>9}"]
    for name, row in table.items():
        share = row["kept"] / row["total"] if row["total"] else 1.0
        lines.append(f"{name:<18}{row['kept']:>9d}{row['total']:>9d}{share:>9.1%}")
    return "\n".join(lines)


def _plot(target: str, built) -> None:
    from hdgt_jax.viz import UniqueNames, save_graph_plot

    if target.endswith(".png"):
        built = built[:1]
        paths = [target]
    else:
        os.makedirs(target, exist_ok=True)
        names = UniqueNames()  # two scene ids never write one file
        paths = [os.path.join(target, names.stem(s.scene_id)[0] + ".png") for s, _ in built]
    for (scene, graph), path in zip(built, paths, strict=True):
        save_graph_plot(path, graph, title=scene.scene_id)
        print(f"wrote {path}", file=sys.stderr)


if __name__ == "__main__":
    main()
