"""The scaled-out scenario ieee123-50 follows deploy/experiments/scale_out.py's rule and is what
it writes."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from deploy.experiments.scale_out import layout, ring_with_chords, subset, with_case1_allowances
from deploy.scenario.model import Scenario, load_scenario
from dso_service.grid import load_grid
from dso_service.profiles import load_profiles

SCN = load_scenario("ieee123-50")
TEMPLATE = load_scenario("ieee123")


def _degrees(edges: list[tuple[str, str]]) -> Counter:
    return Counter(x for e in edges for x in e)


def test_fifty_agents_at_distinct_load_buses_with_the_papers_ten() -> None:
    grid = load_grid("ieee123")
    assert len(SCN.agents) == 50 and len(set(SCN.agent_ids)) == 50
    assert all(grid.p_load_mw[grid.bus_index(a)] > 0 for a in SCN.agent_ids)
    assert set(TEMPLATE.agent_ids) <= set(SCN.agent_ids)
    assert SCN.agent_ids == sorted(SCN.agent_ids, key=int)


def test_graph_is_connected_with_bounded_degree() -> None:
    # connected: load_scenario's validator rejects a disconnected graph
    assert max(_degrees(SCN.edges).values()) <= 3
    assert len({frozenset(e) for e in SCN.edges}) == len(SCN.edges)


@pytest.mark.parametrize("n", [2, 3, 5, 6, 7, 10, 20, 49, 50])
def test_subsets_keep_their_loads_over_a_connected_bounded_graph(n: int) -> None:
    sub = Scenario.model_validate(subset(SCN, n).model_dump())  # connected, sums consistent
    assert len(sub.agents) == n
    by_id = {a.agent_id: a for a in SCN.agents}
    assert all(a == by_id[a.agent_id] for a in sub.agents)
    assert sub.edges == ring_with_chords(sub.agent_ids)
    assert max(_degrees(sub.edges).values()) <= 3
    assert len({frozenset(e) for e in sub.edges}) == len(sub.edges)


def test_file_is_the_generators_layout_of_the_template() -> None:
    """Everything but the allowances is reproduced from ieee123.toml by the rule."""
    fresh = layout(TEMPLATE, 50, "ieee123-50")
    skip = {"allowance_t"}
    assert [a.model_dump(exclude=skip) for a in fresh.agents] == [
        a.model_dump(exclude=skip) for a in SCN.agents
    ]
    assert fresh.edges == [tuple(e) for e in SCN.edges]
    assert fresh.timing == SCN.timing
    # the feeder carries the template's total flexible load; marginal utility unchanged
    for field in ("p_a_max_mw", "p_tr_mw"):
        total = sum(getattr(a, field) for a in SCN.agents)
        assert total == pytest.approx(sum(getattr(a, field) for a in TEMPLATE.agents), rel=1e-3)
    by_id = {a.agent_id: a for a in SCN.agents}
    for t in TEMPLATE.agents:
        a = by_id[t.agent_id]
        assert a.profile == t.profile and a.delta_h == t.delta_h
        mu_full = a.util_b + 2 * a.util_a * a.p_a_max_mw
        assert mu_full == pytest.approx(t.util_b + 2 * t.util_a * t.p_a_max_mw, abs=0.5)


def test_case1_allowances_are_proportional_with_the_templates_margin() -> None:
    """The allowance rule on a cheap case (ieee33 scaled to 8 agents, two training days)."""
    from deploy.experiments.scale_out import case1_emission_t

    template = load_scenario("ieee33")
    days = np.asarray(load_profiles().train_days[:2], dtype=np.int64)
    scn = with_case1_allowances(layout(template, 8, "ieee33-8"), template, days)
    Scenario.model_validate(scn.model_dump())  # a valid scenario
    e = case1_emission_t(scn, days)
    allowance = np.array([a.allowance_t for a in scn.agents])
    assert allowance.sum() == pytest.approx(scn.allowance_total_t, abs=1e-6)
    np.testing.assert_allclose(allowance / e, scn.allowance_total_t / e.sum(), rtol=2e-3)
    ratio = template.allowance_total_t / case1_emission_t(template, days).sum()
    assert scn.allowance_total_t / e.sum() == pytest.approx(ratio, rel=5e-3)
