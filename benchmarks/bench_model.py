"""Parameter counts and CPU timings of the HDGT model.

Usage (from the repository root; the graphs come from ``tests/graph_factory.py``):
  PYTHONPATH=. python benchmarks/bench_model.py params            # hidden 128, 3/6 layers
  PYTHONPATH=. python benchmarks/bench_model.py params --hidden 64 --mlp-ratios 1,2,4
  PYTHONPATH=. python benchmarks/bench_model.py time [--layers 3] # forward / train step

Timings use random graphs with the default ``GraphConfig`` sizes (64 agents, 128 lanes,
32 signs, default in-edge caps: about 6,900 slots per scene, all of them real) so that every
slot costs what a real one costs. Quote medians and whether the machine was quiet.
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from hdgt_jax import training
from hdgt_jax.batch import collate
from hdgt_jax.data.graph_config import DEFAULT_MAX_IN_EDGES
from hdgt_jax.model.hdgt import HDGT
from tests import graph_factory as gf


def count_params(params) -> int:
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))


def param_table(hidden: int = 128, mlp_ratios=(1,), edge_source: str = "previous") -> None:
    """Parameter counts (no compilation: shapes only)."""
    for history, future in ((10, 30), (11, 80)):
        graph = gf.random_graph(0, gf.Sizes(history=history, future=future))
        for layers, ratio in ((n, r) for n in (3, 6) for r in mlp_ratios):
            model = HDGT(
                hidden=hidden,
                num_layers=layers,
                num_modes=6,
                num_future=future,
                edge_source=edge_source,
                mlp_ratio=ratio,
            )
            params = jax.eval_shape(model.init, jax.random.key(0), graph)["params"]
            parts = {k: count_params(v) for k, v in params.items()}
            layer_total = sum(v for k, v in parts.items() if k.startswith("layer_"))
            print(
                f"hidden {hidden}, {layers} layers, mlp_ratio {ratio}, {edge_source}, K=6, "
                f"F={future}: "
                f"{count_params(params) / 1e6:.2f} M  (layers {layer_total / 1e6:.2f} M, "
                f"agent encoder {parts['agent_encoder'] / 1e6:.2f} M, "
                f"heads {parts['heads'] / 1e6:.2f} M)"
            )


def _median_time(fn, *args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))  # compile + warm up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def time_model(layers: int, hidden: int, batch: int, repeats: int) -> None:
    sizes = gf.Sizes(
        agents=64,
        max_agents=64,
        lanes=128,
        max_lanes=128,
        signs=32,
        max_signs=32,
        history=11,
        future=80,
        lane_points=20,
        sign_points=20,
        slots=dict(DEFAULT_MAX_IN_EDGES),
    )
    graphs = [gf.random_graph(s, sizes) for s in range(batch)]
    for g in graphs:  # every slot real: the cost of a full graph
        for es in g.edges.values():
            es.mask[:] = True
    data = jax.device_put(collate(graphs))
    slots = sum(int(es.mask[0].sum()) for es in data.edges.values())
    model = HDGT(hidden=hidden, num_layers=layers, num_future=sizes.future)
    params = gf.random_params(model, graphs[0])
    forward = jax.jit(jax.vmap(model.apply, in_axes=(None, 0)))
    t_fwd = _median_time(forward, params, data, repeats=repeats)

    tx, _ = training.make_optimizer(5e-4, 1e-4, 10, 1000)
    state = training.TrainState.create(apply_fn=model.apply, params=params["params"], tx=tx)
    step = training.make_train_step()
    rng = jax.random.key(0)
    state, _ = step(state, data, rng)  # compile
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        state, out = step(state, data, rng)
        jax.block_until_ready(out)
        times.append(time.perf_counter() - start)
    print(
        f"hidden {hidden}, {layers} layers, batch {batch}, {slots} slots/scene: "
        f"forward {t_fwd * 1e3:.0f} ms, train step {statistics.median(times) * 1e3:.0f} ms "
        f"(medians of {repeats}; {jnp.zeros(()).devices()})"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=("params", "time"))
    parser.add_argument("--layers", type=int, default=3)
    parser.add_argument("--hidden", type=int, default=128)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--mlp-ratios", default="1", help="comma-separated, e.g. 1,2,4")
    parser.add_argument("--edge-source", default="previous", choices=("previous", "updated"))
    args = parser.parse_args()
    if args.what == "params":
        ratios = tuple(int(r) for r in args.mlp_ratios.split(","))
        param_table(args.hidden, ratios, args.edge_source)
    else:
        time_model(args.layers, args.hidden, args.batch, args.repeats)


if __name__ == "__main__":
    main()
