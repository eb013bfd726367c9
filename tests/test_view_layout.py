"""The one-line diagram's bus positions (deploy.view.layout): a layered layout of the tree."""

from __future__ import annotations

import numpy as np
import pytest

from deploy.scenario.model import load_scenario
from deploy.view.feeder import feeder_of
from deploy.view.layout import children_of, one_line_layout
from dso_service.grid import load_grid


def _check_layered(n_bus: int, f: list[int], t: list[int]) -> np.ndarray:
    pos = one_line_layout(n_bus, f, t)
    assert pos.shape == (n_bus, 2)
    assert tuple(pos[0]) == (0.0, 0.0)
    for a, b in zip(f, t, strict=True):
        assert pos[b, 0] == pos[a, 0] + 1, (a, b)  # x is the depth
    assert len({tuple(p) for p in pos}) == n_bus  # no two buses in one place
    for row in np.unique(pos[:, 1]):  # each row is one path: consecutive depths, joined
        on_row = np.flatnonzero(pos[:, 1] == row)
        depths = sorted(pos[on_row, 0])
        assert depths == list(np.arange(depths[0], depths[0] + len(depths)))
    return pos


def test_a_chain_is_one_straight_row() -> None:
    pos = _check_layered(4, [0, 1, 2], [1, 2, 3])
    assert pos.tolist() == [[0, 0], [1, 0], [2, 0], [3, 0]]


def test_the_longest_path_is_the_main_line_and_laterals_take_new_rows() -> None:
    # 0-1-2-3 main line, a lateral 1-4, and a lateral 4-5 off... 4 continues to 5
    pos = _check_layered(6, [0, 1, 2, 1, 4], [1, 2, 3, 4, 5])
    assert pos[[0, 1, 2, 3], 1].tolist() == [0, 0, 0, 0]
    assert pos[4].tolist() == [2, 1] and pos[5].tolist() == [3, 1]


@pytest.mark.parametrize("network", ["ieee33", "ieee123"])
def test_the_networks_are_laid_out_in_layers(network: str) -> None:
    g = load_grid(network)
    f, t = g.from_bus.tolist(), g.to_bus.tolist()
    pos = _check_layered(g.n_bus, f, t)
    assert pos[:, 1].max() < g.n_bus
    np.testing.assert_array_equal(pos, one_line_layout(g.n_bus, f, t))  # a pure function


@pytest.mark.parametrize(
    ("n_bus", "f", "t", "match"),
    [
        (3, [0, 1], [1, 5], "branch 1: \\(1, 5\\)"),
        (3, [0, 0, 1], [1, 2, 2], "branch 2: bus 2 already has an upstream bus"),
        (3, [1, 2], [2, 1], "buses \\[1, 2\\] not reached"),
        (4, [0, 2], [1, 3], "buses \\[2, 3\\] not reached"),
        (2, [0], [0], "branch 0"),
        (0, [], [], "n_bus"),
        (2, [0, 1], [1], "from_bus/to_bus: 2 and 1"),
    ],
)
def test_a_network_that_is_not_a_tree_from_bus_0_is_refused(
    n_bus: int, f: list[int], t: list[int], match: str
) -> None:
    with pytest.raises(ValueError, match=match):
        children_of(n_bus, f, t)


def test_the_feeder_marks_each_agent_at_its_bus_with_its_allowance() -> None:
    scn = load_scenario("ieee33")
    f = feeder_of(scn)
    assert [f.bus_names[b] for b in f.agent_bus] == scn.agent_ids == f.agent_ids
    assert f.allowance_t == [a.allowance_t for a in scn.agents]
    g = load_grid("ieee33")
    assert len(f.x) == len(f.y) == g.n_bus and len(f.branches) == g.n_line
