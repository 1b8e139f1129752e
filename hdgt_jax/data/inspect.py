"""Inspect scenes and their graphs: one JSON line per scene, optionally a plot of one scene.

  python -m hdgt_jax.data.inspect --dataset synthetic --num-scenes 5
  python -m hdgt_jax.data.inspect --dataset synthetic --num-scenes 1 --plot scene.png

Each line holds scene_id, num_agents, num_targets, num_lanes (pieces after splitting),
num_signs, edges per type and truncation counts per kind.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

from hdgt_jax.data import synthetic
from hdgt_jax.data.graph import build_graph, graph_summary
from hdgt_jax.data.graph_config import GraphConfig

PRESETS = {"interaction": synthetic.INTERACTION_LIKE, "waymo": synthetic.WAYMO_LIKE}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hdgt_jax.data.inspect",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--dataset", default="synthetic", choices=["synthetic"])
    p.add_argument("--num-scenes", type=int, default=5)
    p.add_argument("--split", default="train")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic generator")
    p.add_argument("--preset", default="interaction", choices=list(PRESETS))
    p.add_argument("--max-agents", type=int, default=64)
    p.add_argument("--max-lanes", type=int, default=128)
    p.add_argument("--max-signs", type=int, default=32)
    p.add_argument("--plot", default=None, help="write a PNG of the first scene to this path")
    return p


def inspect_scenes(scenes, cfg: GraphConfig, out=None):
    """Builds each scene's graph, writes one JSON line per scene, returns the graphs."""
    out = out or sys.stdout
    graphs = []
    for i, scene in enumerate(scenes):
        graph = build_graph(scene, cfg, scene_index=i)
        out.write(json.dumps({"scene_id": scene.scene_id, **graph_summary(graph)}) + "\n")
        graphs.append(graph)
    return graphs


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    preset = PRESETS[args.preset]
    scenes = synthetic.generate(args.num_scenes, args.split, args.seed, preset)
    cfg = dataclasses.replace(
        GraphConfig(),
        max_agents=args.max_agents,
        max_lanes=args.max_lanes,
        max_signs=args.max_signs,
        num_history=preset.num_history,
        num_future=preset.num_future,
    )
    graphs = inspect_scenes(scenes, cfg)
    if args.plot and graphs:
        from hdgt_jax.viz import save_graph_plot

        save_graph_plot(args.plot, graphs[0], title=scenes[0].scene_id)


if __name__ == "__main__":
    main()
