"""The benchmark's reference workload W has exactly the real counts it claims (no timings
here: speed numbers come from ``python -m hdgt_jax.commands.benchmark``)."""

import ctypes
import gc
import sys

import numpy as np
import pytest

from hdgt_jax import host_memory
from hdgt_jax.batch import collate
from hdgt_jax.enums import AgentType, EdgeType
from hdgt_jax.timing import harness, workload
from tests import graph_factory as gf


def test_w_scene_has_the_reference_node_and_edge_counts_within_its_padding():
    cfg = workload.w_graph_config()
    g = workload.w_graph(0, cfg)
    g.validate()
    assert int(g.agent_mask.sum()) == 64 and int(g.agent_is_target.sum()) == 8
    types = g.agent_type[g.agent_mask]
    assert {t: int((types == t).sum()) for t in workload.W_AGENTS} == workload.W_AGENTS
    assert int(g.lane_mask.sum()) == 200 and int(g.sign_mask.sum()) == 40
    assert g.agent_hist.shape[-2] == 11 and g.agent_future.shape[-2] == 80
    for name, count in workload.W_EDGES.items():
        es = g.edges[name]
        assert int(es.mask.sum()) == count, name
        et = EdgeType(name)
        n_src = int(getattr(g, f"{et.src}_mask").sum())
        assert (es.src[es.mask] < n_src).all(), name  # sources are real nodes
        # Padding ~10 % above the mean in-degree: nothing is cut.
        assert int(g.num_truncated[name]) == 0, name
    assert sum(workload.W_EDGES.values()) == 7278
    a2a = g.edges["agent2agent"]
    assert (a2a.src[:64, 0] == np.arange(64)).all()  # the self-loops
    assert cfg.max_agents >= 64 and cfg.max_lanes >= 200 and cfg.max_signs >= 40
    assert int(AgentType.VEHICLE) in {int(t) for t in types}


def test_padding_efficiency_counts_real_over_padded_slots():
    batch = collate([workload.w_graph(s) for s in range(2)])
    eff = harness.padding_efficiency(batch)
    assert eff["real_edges_per_scene"] == 7278
    cfg = workload.w_graph_config()
    assert eff["agent"] == pytest.approx(64 / cfg.max_agents)
    assert eff["lane2agent"] == pytest.approx(
        1886 / (cfg.max_agents * cfg.max_in_edges["lane2agent"])
    )


def test_unknown_workload_is_a_clear_error():
    with pytest.raises(ValueError, match="not W, synthetic or an existing config file"):
        workload.workload("nope.py")


def test_train_step_flops_count_every_scanned_layer():
    """XLA's cost analysis counts a scanned body once; the benchmark counts the unrolled
    layers, so 4 layers (2 of them scanned) cost more than 3 and less than twice 3."""
    config = workload.workload("synthetic").model_config.copy_and_resolve_references()
    config.hidden, config.num_heads = 16, 2
    batch = gf.random_batch([0, 1])
    flops = {}
    for layers in (3, 4):
        config.num_layers = layers
        flops[layers] = harness.train_step_flops(config, gf.Sizes().future, batch)
    assert flops[3] < flops[4] < 2 * flops[3]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc_trim")
def test_release_freed_memory_returns_a_fragmented_heap_to_the_os():
    """What a finished compilation leaves: many freed heap blocks below a live one. They stay
    resident until ``release_freed_memory`` hands them back."""
    blocks = [ctypes.create_string_buffer(64 * 1024) for _ in range(3000)]  # ~190 MB
    for b in blocks:
        ctypes.memset(b, 1, len(b))  # touch every page
    keep = blocks[-1]
    del blocks
    gc.collect()
    before = host_memory.current_rss_mb()
    assert host_memory.release_freed_memory()
    after = host_memory.current_rss_mb()
    assert before - after > 100, (before, after)
    del keep


def test_compile_options_choose_the_classic_emitters_on_the_cpu_unless_xla_flags_do(
    monkeypatch,
):
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
    assert host_memory.compile_options() == {"xla_cpu_use_fusion_emitters": False}
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true")
    assert host_memory.compile_options() == {}
