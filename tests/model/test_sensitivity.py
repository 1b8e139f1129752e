"""Every input reaches the model: each input group, edge type and parameter changes the
targets' outputs, and padding and absent types change nothing.

The class of bug this guards against: an input that is computed, batched and fed to the
model, and then silently never reaches the outputs (a feature added to a copy that is then
dropped, an edge set never updated between layers, a relation whose parameters get no
gradient at the configured depth). Each check runs for every model that a file in
``configs/`` builds and for every ablation switch, on one small random batch in which every
node type, every edge type (with destinations of several real slots), every agent type among
the targets and padding of every kind are present.

What is *not* read is part of the specification too and is checked as strictly (exact
equality, exactly zero gradient): the relative model never reads reference poses or the ego
flag; the fixed-frame model never reads DeltaPoses; the map-free model never reads the map;
a one-layer model never reads the relations that cannot reach the heads at that depth.

Every model is compiled once: one jitted function returns the outputs, the edge features
entering each layer, and the gradients with respect to the parameters and the inputs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import glob
import importlib
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hdgt_jax import run_config
from hdgt_jax.batch import EdgeSet, SceneGraph
from hdgt_jax.enums import (
    AGENT_FEATURES,
    EDGE_TYPES,
    AgentType,
    BoundaryType,
    EdgeType,
    LaneType,
    LightState,
    SignType,
)
from hdgt_jax.model.hdgt import HDGT
from hdgt_jax.model.inputs import INPUT_GROUPS, NOT_INPUTS, InputGroup
from tests import graph_factory as gf

SIZES = gf.Sizes(
    agents=7,
    max_agents=9,
    lanes=5,
    max_lanes=7,
    signs=4,
    max_signs=5,
    slots={e: 3 for e in EDGE_TYPES},
)
# Real agents: one target of every agent type, three non-targets; the ego is a non-target.
AGENT_TYPES = [0, 1, 2, 3, 0, 1, 2]
NUM_TARGETS = len(AgentType)
EGO_ROW = 5
MAP_EDGE_TYPES = tuple(e for e in EDGE_TYPES if e != "agent2agent")
LANE_TOPOLOGY = ("lane_next", "lane_prev", "lane_left", "lane_right")

BASE = dict(gf.TINY_MODEL, num_future=SIZES.future)
SWITCHES = {
    "fixed_frame": {"frame": "fixed"},
    "no_map": {"use_map": False},
    "homogeneous": {"heterogeneous": False},
    # Two switches that touch different code (slot concatenation, aggregation) share one
    # model, which saves a compilation.
    "merged_lane_edges_gcn": {"merge_lane_edges": True, "aggregator": "gcn"},
    "paper_edges": {"num_layers": 3, "edge_source": "previous", "mlp_ratio": 4},
    # Lanes and signs as one map node type: one relation over the lane2agent and sign2agent
    # slots, shared map parameters; every input and edge type still matters.
    "one_map_node_type": {"typed_map_nodes": False},
    # The Relative Edge strategy: the encoders run per slot on the source's input moved by
    # the DeltaPose (which must still matter); padded slots must stay inert.
    "relative_edge": {"edge_features": "relative"},
    # A depth ablation: at one layer the lane topology and the agent -> map relations cannot
    # reach the heads (the model warns and builds nothing for them).
    "one_layer": {"num_layers": 1, "allow_unreachable": True},
}
CONFIG_FILES = sorted(
    os.path.splitext(os.path.basename(p))[0]
    for p in glob.glob(os.path.join(os.path.dirname(__file__), "..", "..", "configs", "*.py"))
    if not p.endswith("__init__.py")
)


def _config_model(name: str) -> dict:
    return importlib.import_module(f"configs.{name}").get_config().model.to_dict()


def _distinct_config_models() -> list[str]:
    """One name per distinct HDGT model section (config files that share a model share a
    probe), named after every file that uses it, e.g. ``config:argoverse2+waymo``. Configs of
    other models (``model.name``, e.g. the map-free MLP baseline) are not HDGT's inputs."""
    groups: dict[str, list[str]] = {}
    for name in CONFIG_FILES:
        model = _config_model(name)
        if model.get("name", "hdgt") != "hdgt":
            continue
        groups.setdefault(repr(sorted(model.items())), []).append(name)
    return ["config:" + "+".join(names) for names in groups.values()]


MODELS = _distinct_config_models() + list(SWITCHES)


def build_model(name: str) -> HDGT:
    if name.startswith("config:"):
        first = name.split(":")[1].split("+")[0]
        # As a run builds it (``matmul_dtype="auto"`` resolved for this machine).
        model = importlib.import_module(f"configs.{first}").get_config().model
        return run_config.make_model(model, SIZES.future)
    return HDGT(**{**BASE, **SWITCHES[name]})


def inert_groups(model: HDGT) -> set[str]:
    """The specification of what a model does not read (everything else must matter)."""
    inert = set()
    if model.frame == "relative":
        inert |= {g.name for g in INPUT_GROUPS if g.frame == "fixed"}
    else:  # one shared frame: every DeltaPose is the identity
        inert |= {f"delta_pose/{e}" for e in EDGE_TYPES}
    if not model.use_map:
        inert |= {g.name for g in INPUT_GROUPS if g.name.startswith(("lane_", "sign_"))}
        inert |= {f"delta_pose/{e}" for e in MAP_EDGE_TYPES}
    if model.num_layers == 1 and model.use_map:
        inert |= {f"delta_pose/{e}" for e in (*LANE_TOPOLOGY, "agent2lane", "agent2sign")}
    return inert


def inert_edge_types(model: HDGT) -> set[str]:
    if not model.use_map:
        return set(MAP_EDGE_TYPES)
    if model.num_layers == 1:
        return {*LANE_TOPOLOGY, "agent2lane", "agent2sign"}
    return set()


# ----------------------------------------------------------------------------------------
# The probe batch and the compiled probe
# ----------------------------------------------------------------------------------------


def probe_graph() -> SceneGraph:
    graph = gf.random_graph(4, SIZES)
    types = np.asarray(graph.agent_type).copy()
    types[: SIZES.agents] = AGENT_TYPES
    real = np.arange(SIZES.max_agents) < SIZES.agents
    return graph.replace(
        agent_type=types.astype(np.int32),
        agent_is_target=np.arange(SIZES.max_agents) < NUM_TARGETS,
        agent_is_ego=real & (np.arange(SIZES.max_agents) == EGO_ROW),
    )


def _real(graph: SceneGraph, field: str) -> np.ndarray:
    """Which entries along the leading axes of ``field`` are real (rows, or slots)."""
    if field.startswith("edges/"):
        return np.asarray(graph.edges[field.split("/")[1]].mask)
    return np.asarray(graph.node_mask(field.split("_")[0]))


def _get(graph: SceneGraph, field: str) -> np.ndarray:
    if field.startswith("edges/"):
        _, name, part = field.split("/")
        return np.asarray(getattr(graph.edges[name], part))
    return np.asarray(getattr(graph, field))


def _set(graph: SceneGraph, field: str, value: np.ndarray) -> SceneGraph:
    if field.startswith("edges/"):
        _, name, part = field.split("/")
        es = dataclasses.replace(graph.edges[name], **{part: value})
        return graph.replace(edges={**graph.edges, name: es})
    return graph.replace(**{field: value})


_ID_COUNTS = {
    "agent_type": len(AgentType),
    "lane_type": len(LaneType),
    "lane_light": len(LightState),
    "lane_boundary": len(BoundaryType),
    "sign_type": len(SignType),
}


def perturb(graph: SceneGraph, group: InputGroup, where: np.ndarray, seed: int) -> SceneGraph:
    """The graph with ``group`` changed at the leading-axis entries ``where`` only."""
    value = _get(graph, group.field).copy()
    rng = np.random.default_rng(seed)
    sel = where.reshape(where.shape + (1,) * (value.ndim - where.ndim))
    if group.channels:
        channel = np.zeros(value.shape[-1], bool)
        channel[[AGENT_FEATURES.index(c) for c in group.channels]] = True
        sel = sel & channel
    if group.continuous:
        new = value + rng.normal(0.0, 0.5, value.shape).astype(value.dtype)
    elif value.dtype == np.bool_:
        new = ~value
    else:
        new = ((value + 1) % _ID_COUNTS[group.field]).astype(value.dtype)
    return _set(graph, group.field, np.where(sel, new, value))


@dataclasses.dataclass
class Probe:
    model: HDGT
    params: dict
    graph: SceneGraph
    fn: object  # jitted (params, graph) -> ((value, (traj, logits, edges)), (dparams, dgraph))

    def outputs(self, graph: SceneGraph) -> tuple[np.ndarray, np.ndarray]:
        (_, (traj, logits, _)), _ = self.fn(self.params, graph)
        return np.asarray(traj)[:NUM_TARGETS], np.asarray(logits)[:NUM_TARGETS]


@functools.cache
def probe(name: str) -> Probe:
    # The depth ablation warns (every time flax re-creates the module, i.e. while building,
    # initialising and tracing: all of which happen here).
    warns = name == "one_layer"
    with pytest.warns(UserWarning, match="cannot reach") if warns else contextlib.nullcontext():
        return _compiled_probe(name)


def _compiled_probe(name: str) -> Probe:
    model = build_model(name)
    graph = probe_graph()
    params = gf.random_params(model, graph, seed=1)
    rng = np.random.default_rng(2)
    a, k, f = SIZES.max_agents, model.num_modes, SIZES.future
    proj_traj = rng.normal(size=(a, k, f, 2)).astype(np.float32)
    proj_logits = rng.normal(size=(a, k)).astype(np.float32)

    def objective(p, g):
        (traj, logits), state = model.apply(p, g, mutable="intermediates")
        target = g.agent_is_target
        value = jnp.sum(jnp.where(target[:, None, None, None], traj * proj_traj, 0.0))
        value += jnp.sum(jnp.where(target[:, None], logits * proj_logits, 0.0))
        return value, (traj, logits, state["intermediates"]["edges"])

    fn = jax.jit(jax.value_and_grad(objective, argnums=(0, 1), has_aux=True, allow_int=True))
    fn(params, graph)  # compile now
    return Probe(model, params, graph, fn)


def changed(got, expected) -> bool:
    """Any difference at all: the program is deterministic, so an input that does not reach
    the outputs leaves them bitwise equal (which the inert checks assert). Effects through
    several hops of a randomly initialised model can be small."""
    return bool(np.any(np.asarray(got) != np.asarray(expected)))


# ----------------------------------------------------------------------------------------
# The tests
# ----------------------------------------------------------------------------------------


def test_every_graph_field_is_an_input_group_or_listed_as_not_one():
    fields = set()
    for field in dataclasses.fields(SceneGraph):
        if field.name == "edges":
            fields |= {f"edges/{e}/{p}" for e in EDGE_TYPES for p in ("src", "mask", "pose")}
        else:
            fields.add(field.name)
    grouped = [g.field for g in INPUT_GROUPS]
    assert set(grouped) | set(NOT_INPUTS) == fields
    assert not set(grouped) & set(NOT_INPUTS)
    # Every history channel is in exactly one group; other fields are in one group each.
    channels = [c for g in INPUT_GROUPS if g.field == "agent_hist" for c in g.channels]
    assert sorted(channels) == sorted(AGENT_FEATURES)
    others = [g.field for g in INPUT_GROUPS if g.field != "agent_hist"]
    assert len(others) == len(set(others))
    assert len({g.name for g in INPUT_GROUPS}) == len(INPUT_GROUPS)


def test_the_probe_batch_has_every_type_and_padding_of_every_kind():
    g = probe_graph()
    g.validate()
    assert set(np.asarray(g.agent_type)[np.asarray(g.agent_is_target)]) == set(map(int, AgentType))
    for name, es in g.edges.items():
        mask = np.asarray(es.mask)
        # Real slots, destinations that attend over several of them, and padded slots.
        assert mask.sum(1).max() >= 2, name
        assert (~mask).any(), name
    for node_type in ("agent", "lane", "sign"):
        assert not np.asarray(g.node_mask(node_type)).all(), node_type


@pytest.mark.parametrize("name", MODELS)
def test_every_input_group_changes_the_targets_outputs(name):
    p = probe(name)
    base = p.outputs(p.graph)
    (_, _), (dparams, dgraph) = p.fn(p.params, p.graph)
    assert np.isfinite(base[0]).all() and np.isfinite(base[1]).all(), name
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(dparams)), name
    inert = inert_groups(p.model)
    for i, group in enumerate(INPUT_GROUPS):
        moved = p.outputs(perturb(p.graph, group, _real(p.graph, group.field), seed=i))
        grad = _get(dgraph, group.field) if group.continuous else None
        if group.channels and grad is not None:
            grad = grad[..., [AGENT_FEATURES.index(c) for c in group.channels]]
        if group.name in inert:
            for got, expected in zip(moved, base, strict=True):
                np.testing.assert_array_equal(got, expected, err_msg=f"{name}: {group.name}")
            assert grad is None or not np.any(grad), f"{name}: gradient into {group.name}"
        else:
            assert changed(moved[0], base[0]) or changed(moved[1], base[1]), (
                f"{name}: perturbing {group.name} does not change the targets' outputs"
            )
            if grad is not None:
                assert np.any(grad != 0), f"{name}: no gradient into {group.name}"


@pytest.mark.parametrize("name", MODELS)
def test_every_edge_type_matters_and_every_edge_set_read_is_updated(name):
    p = probe(name)
    base = p.outputs(p.graph)
    for e in EDGE_TYPES:
        es = p.graph.edges[e]
        cut = EdgeSet(src=es.src, mask=np.zeros_like(es.mask), pose=es.pose)
        moved = p.outputs(p.graph.replace(edges={**p.graph.edges, e: cut}))
        if e in inert_edge_types(p.model):
            np.testing.assert_array_equal(moved[0], base[0], err_msg=f"{name}: {e}")
        else:
            assert changed(moved[0], base[0]), f"{name}: removing every {e} edge changes nothing"
    # Edge features entering layer i (i >= 1) differ from those entering layer i - 1: no edge
    # set a layer reads is left un-updated by the layer before it.
    (_, (_, _, edges)), _ = p.fn(p.params, p.graph)
    assert len(edges) == p.model.num_layers + 1
    for i, plan in enumerate(p.model.plans):
        read = set(plan.aggregate) | set(plan.update_edges)
        assert read <= set(edges[i]), (name, i)
        if i == 0:
            continue
        for r in read:
            mask = _relation_mask(p, r)
            before, after = np.asarray(edges[i - 1][r]), np.asarray(edges[i][r])
            assert changed(after[mask], before[mask]), f"{name}: {r} not updated by layer {i - 1}"


def _relation_mask(p: Probe, relation: str) -> np.ndarray:
    (rel,) = [r for r in p.model.relations if r.name == relation]
    return np.concatenate([np.asarray(p.graph.edges[part].mask) for part in rel.parts], axis=1)


def _per_type_leaves(tree, prefix):
    """Leaves of per-AgentType parameter sets: heads (leading axis) and type embeddings."""
    out = []
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        keys = [str(getattr(k, "key", k)) for k in path]
        if keys[1] == "heads" or (keys[1] == "agent_encoder" and keys[2] == "type_embed"):
            out.append((prefix + "/".join(keys), leaf))
    return out


# Parameter leaves allowed to get no gradient on the probe batch, with the reason. Empty:
# every parameter of every model is used.
EXEMPT_LEAVES: dict[str, str] = {}


@pytest.mark.parametrize("name", MODELS)
def test_every_parameter_gets_a_gradient(name):
    p = probe(name)
    (_, _), (dparams, _) = p.fn(p.params, p.graph)
    unused = [
        jax.tree_util.keystr(path)
        for path, leaf in jax.tree_util.tree_leaves_with_path(dparams)
        if not np.any(np.asarray(leaf) != 0)
    ]
    assert [u for u in unused if u not in EXEMPT_LEAVES] == [], name
    # Every agent type's own parameter set (heads, type embedding row) is used too.
    for path, leaf in _per_type_leaves(dparams, f"{name}:"):
        leaf = np.asarray(leaf)
        rows = leaf.reshape(leaf.shape[0], -1)
        assert np.all(np.any(rows != 0, axis=1)), f"{path}: an agent type gets no gradient"


@pytest.mark.parametrize("name", MODELS)
def test_padding_and_absent_types_are_inert(name):
    p = probe(name)
    base = p.outputs(p.graph)
    (_, _), (_, dgraph) = p.fn(p.params, p.graph)
    # Padded rows and slots: any content, no effect, exactly zero gradient.
    junk = p.graph
    for i, group in enumerate(INPUT_GROUPS):
        junk = perturb(junk, group, ~_real(p.graph, group.field), seed=100 + i)
        if group.continuous:
            grad = _get(dgraph, group.field)
            assert not np.any(grad[~_real(p.graph, group.field)]), f"{name}: {group.name}"
    rng = np.random.default_rng(0)
    for e in EDGE_TYPES:  # padded slots pointing anywhere
        es = junk.edges[e]
        n_src = np.asarray(junk.node_mask(EdgeType(e).src)).shape[0]
        src = np.where(es.mask, es.src, rng.integers(0, n_src, es.src.shape)).astype(np.int32)
        junk = junk.replace(edges={**junk.edges, e: dataclasses.replace(es, src=src)})
    for got, expected in zip(p.outputs(junk), base, strict=True):
        np.testing.assert_array_equal(got, expected, err_msg=f"{name}: padding")

    # An agent type absent from the scene: its parameter sets get exactly zero gradient and
    # changing them changes nothing.
    types = np.asarray(p.graph.agent_type).copy()
    cyclist, vehicle = int(AgentType.CYCLIST), int(AgentType.VEHICLE)
    types[types == cyclist] = vehicle
    no_cyclist = p.graph.replace(agent_type=types)
    (_, _), (dparams, _) = p.fn(p.params, no_cyclist)
    per_type = _per_type_leaves(dparams, "")
    if p.model.heterogeneous:
        assert any(path.startswith("params/heads") for path, _ in per_type)
    for path, leaf in per_type:
        if path.startswith("params/heads") and np.asarray(leaf).shape[0] == 1:
            continue  # one shared head set (heterogeneous=False)
        assert not np.any(np.asarray(leaf)[cyclist]), f"{name}: {path}"
    bumped = jax.tree_util.tree_map_with_path(lambda path, x: _bump_row(path, x, cyclist), p.params)
    np.testing.assert_array_equal(
        Probe(p.model, bumped, no_cyclist, p.fn).outputs(no_cyclist)[0],
        p.outputs(no_cyclist)[0],
    )


def _bump_row(path, leaf, row):
    keys = [str(getattr(k, "key", k)) for k in path]
    per_type = keys[1] == "heads" or (keys[1] == "agent_encoder" and keys[2] == "type_embed")
    leaf = np.asarray(leaf)
    if not per_type or leaf.shape[0] <= row:
        return leaf
    leaf = leaf.copy()
    leaf[row] += 1.0
    return leaf
