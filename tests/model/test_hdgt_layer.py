"""Layer plans: what each HDGT layer computes so that everything built reaches the heads."""

from __future__ import annotations

import itertools

import pytest

from hdgt_jax.model.hdgt import layer_runs
from hdgt_jax.model.hdgt_layer import (
    EDGE_SOURCES,
    LANE_LANE_TYPES,
    build_relations,
    initial_edges,
    min_layers,
    plan_layers,
    unreachable_relations,
)

AGENT_RELATIONS = ("agent2agent", "lane2agent", "sign2agent")
SWITCHES = list(itertools.product([True, False], [True, False], [True, False]))


def test_the_papers_equations_need_three_layers_and_updated_sources_two():
    relations = build_relations(use_map=True, heterogeneous=True, merge_lane_edges=False)
    unreachable = unreachable_relations(relations, plan_layers(relations, 2, "previous"))
    assert unreachable == ["agent2lane", "agent2sign", *LANE_LANE_TYPES]
    assert min_layers(relations, "previous") == 3
    assert min_layers(relations, "updated") == 2
    no_map = build_relations(use_map=False, heterogeneous=True, merge_lane_edges=False)
    assert min_layers(no_map, "previous") == min_layers(no_map, "updated") == 1


def test_two_layer_plans():
    relations = build_relations(use_map=True, heterogeneous=True, merge_lane_edges=False)
    first, last = plan_layers(relations, 2, "updated")
    assert last.nodes == ("agent",) and last.aggregate == AGENT_RELATIONS
    assert last.update_edges == ()
    # Layer 0 updates lanes and signs because its own edge update into agents reads them.
    assert first.nodes == ("agent", "lane", "sign")
    assert set(first.aggregate) == {r.name for r in relations}
    assert first.update_edges == AGENT_RELATIONS
    first, last = plan_layers(relations, 2, "previous")
    assert first.nodes == ("agent",) and first.update_edges == AGENT_RELATIONS


@pytest.mark.parametrize("edge_source", EDGE_SOURCES)
@pytest.mark.parametrize("use_map,heterogeneous,merge", SWITCHES)
def test_plans_read_only_what_the_layer_before_wrote(edge_source, use_map, heterogeneous, merge):
    relations = build_relations(use_map, heterogeneous, merge)
    by_name = {r.name: r for r in relations}
    for depth in range(1, 7):
        plans = plan_layers(relations, depth, edge_source)
        assert plans[-1].nodes == ("agent",) and plans[-1].update_edges == ()
        assert set(initial_edges(plans)) <= set(by_name)
        for before, after in zip(plans[:-1], plans[1:], strict=True):
            # Every edge feature a layer reads was updated by the layer before it ...
            read_edges = set(after.aggregate) | set(after.update_edges)
            assert read_edges == set(before.update_edges)
            # ... and every node feature it reads was updated there too; with "updated" the
            # layer before also updates the sources its own edge update reads.
            read_nodes = set(after.nodes)
            if edge_source == "previous":
                read_nodes |= {s for e in after.update_edges for s in by_name[e].sources}
            else:
                read_nodes |= {s for e in before.update_edges for s in by_name[e].sources}
            assert read_nodes == set(before.nodes)
        for plan in plans:
            assert set(plan.update_edges) <= set(plan.aggregate)
            assert {by_name[e].dst for e in plan.aggregate} == set(plan.nodes)
        if depth >= min_layers(relations, edge_source):
            assert unreachable_relations(relations, plans) == []


@pytest.mark.parametrize("edge_source", EDGE_SOURCES)
@pytest.mark.parametrize("use_map,heterogeneous,merge", SWITCHES)
def test_target_plans_compute_at_target_rows_only_what_only_target_rows_read(
    edge_source, use_map, heterogeneous, merge
):
    """``plan_layers(targets=True)``: the same updates (and so parameters) as without; what
    a layer computes at the target rows only is read by the next layer at those rows only
    (never as an edge source, never by an every-row update)."""
    relations = build_relations(use_map, heterogeneous, merge)
    by_name = {r.name: r for r in relations}
    for depth in range(1, 7):
        full = plan_layers(relations, depth, edge_source)
        plans = plan_layers(relations, depth, edge_source, targets=True)
        assert [(p.nodes, p.aggregate, p.update_edges) for p in plans] == [
            (p.nodes, p.aggregate, p.update_edges) for p in full
        ]
        # Runs (parameter names) come from the target plans with and without the bound;
        # their full plans are equal within a run too.
        for start, stop in layer_runs(plans):
            assert len(set(full[start:stop])) == 1
        assert all(not p.target_nodes and not p.target_edges for p in full)
        assert plans[-1].target_nodes == ("agent",)
        if depth >= 2:
            assert set(plans[-2].target_edges) == {r.name for r in relations if r.dst == "agent"}
        for before, after in zip(plans[:-1], plans[1:], strict=True):
            sources = {s for e in after.update_edges for s in by_name[e].sources}
            if edge_source == "previous":
                assert not sources & set(before.target_nodes)
            else:
                assert not sources & set(after.target_nodes)
            assert set(before.target_nodes) <= set(after.target_nodes)
            every_row = {e for e in after.aggregate if by_name[e].dst not in after.target_nodes}
            every_row |= set(after.update_edges) - set(after.target_edges)
            assert not every_row & set(before.target_edges)
