"""Generation speed of the synthetic scene generator (one process, one core).

Usage:
  python benchmarks/bench_synthetic.py [--interaction 1000] [--waymo 200] [--seed 0]

Prints, per preset, the number of scenes, wall and CPU seconds, scenes per second and the
mean number of agents and targets per scene. Quote whether the machine was quiet.
"""

from __future__ import annotations

import argparse
import time

from hdgt_jax.data.simulators import synthetic


def bench(name: str, cfg: synthetic.SyntheticConfig, num_scenes: int, seed: int) -> None:
    """Generates ``num_scenes`` train scenes of ``cfg`` and prints the timing line."""
    wall, cpu = time.perf_counter(), time.process_time()
    scenes = synthetic.generate(num_scenes, "train", seed, cfg)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    agents = sum(s.agents.num for s in scenes) / num_scenes
    targets = sum(int(s.agents.is_target.sum()) for s in scenes) / num_scenes
    print(
        f"{name}: {num_scenes} scenes in {wall:.2f} s wall ({cpu:.2f} s cpu), "
        f"{num_scenes / wall:.1f} scenes/s; {agents:.1f} agents, {targets:.1f} targets per scene"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--interaction", type=int, default=1000, help="INTERACTION_LIKE scenes")
    parser.add_argument("--waymo", type=int, default=200, help="WAYMO_LIKE scenes")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    for name, cfg, n in (
        ("INTERACTION_LIKE", synthetic.INTERACTION_LIKE, args.interaction),
        ("WAYMO_LIKE", synthetic.WAYMO_LIKE, args.waymo),
    ):
        if n > 0:
            bench(name, cfg, n, args.seed)


if __name__ == "__main__":
    main()
