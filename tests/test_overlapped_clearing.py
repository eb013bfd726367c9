"""Overlapped clearing (docs/design.md#overlapped-clearing), the pure parts: groups of days,
the bid book's slots, the codec's group checks, and a learner stepping groups apart.

The protocol over the bus is tested with the rest of the deployment (test_deployment: a
grouped run is reproducible from its seed; test_fault_behaviours: a stopped agent costs one
bid deadline with groups too); ``lcdm verify`` re-clears a grouped recording slot by slot.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bus_schema import Bid, EpisodeStart, SchemaError, decode, encode, keys
from dso_service.market import BidBook, groups_of
from load_agent.learner_kind import LearnerSpec, make_learner
from load_agent.observation import PublicInputs
from tests.harness import N_RES, SyntheticGrid, harness_loads

RUN = "tover"


def test_groups_are_consecutive_as_equal_as_can_be_and_at_most_e() -> None:
    assert groups_of(8, 2) == [(0, 4), (4, 4)]
    assert groups_of(7, 3) == [(0, 3), (3, 2), (5, 2)]
    assert groups_of(8, 1) == [(0, 8)]
    assert groups_of(2, 5) == [(0, 1), (1, 1)]


def test_the_book_takes_bids_for_two_open_slots_and_imputes_each_groups_days() -> None:
    book = BidBook(["a", "b"], n_envs=4, horizon=2)
    book.open_hour(0, 0, 2)
    book.open_hour(0, 2, 2)
    assert book.offer("a", np.array([1.0, 2.0]), 0, 2)  # the second group's bid first
    assert book.offer("a", np.array([3.0, 4.0]), 0, 0)
    assert book.offer("b", np.array([5.0, 6.0]), 0, 0)
    assert not book.offer("a", np.array([9.0, 9.0]), 0, 0)  # duplicate
    assert book.has("a", 0, 0) and not book.has("b", 0, 2)
    demand, imputed = book.close_hour(0, 0)
    np.testing.assert_array_equal(demand, [[3.0, 5.0], [4.0, 6.0]])
    assert not imputed.any() and not book.is_open(0, 0) and book.is_open(0, 2)
    demand, imputed = book.close_hour(0, 2)  # b never bid for days 2-3: nothing to impute from
    np.testing.assert_array_equal(demand, [[1.0, 0.0], [2.0, 0.0]])
    np.testing.assert_array_equal(imputed, [[False, True], [False, True]])
    book.open_hour(1, 0, 2)
    demand, imputed = book.close_hour(1, 0)  # a's last bid of days 0-1, not of days 2-3
    np.testing.assert_array_equal(demand, [[3.0, 5.0], [4.0, 6.0]])
    assert imputed.all()


def test_the_codec_checks_a_bid_against_its_group() -> None:
    groups = {0: 3, 3: 2}
    key = keys.bid_key(RUN, "12")

    def bid(start: int, n: int) -> bytes:
        return encode(Bid(run=RUN, episode=0, t=0, start=start, demand_mw=np.ones(n)))

    assert decode(key, bid(3, 2), groups=groups).start == 3
    with pytest.raises(SchemaError) as info:
        decode(key, bid(1, 2), groups=groups)
    assert info.value.field == "start"
    with pytest.raises(SchemaError) as info:
        decode(key, bid(0, 2), groups=groups)
    assert info.value.field == "demand_mw"
    with pytest.raises(ValueError, match="group_sizes"):
        EpisodeStart(run=RUN, episode=0, split="train", days=[1, 2, 3], seed=0, group_sizes=[1, 1])
    start = EpisodeStart(run=RUN, episode=0, split="train", days=[1, 2, 3], seed=0)
    assert start.groups == [(0, 3)]


def _rows(inp: PublicInputs, sl: slice) -> PublicInputs:
    return dataclasses.replace(
        inp, **{f.name: getattr(inp, f.name)[sl] for f in dataclasses.fields(inp)[1:]}
    )


def test_a_learner_stepping_two_groups_apart_acts_and_learns_as_on_all_days() -> None:
    """Deterministic acting, so no sampling stream differs: the same demands day by day, and
    the same update from the E days stacked in day order."""
    loads = harness_loads()[:1]
    grid = SyntheticGrid(harness_loads())
    days = grid.sample_days(np.random.default_rng(1), 4)
    spec = LearnerSpec(algo="cmacpo", seed=3)
    whole, split = (make_learner(spec, loads, 5, N_RES) for _ in range(2))
    groups = [slice(0, 1), slice(1, 4)]
    uc = days.uc_mw[:, :, :1]
    whole.begin_episode(uc, train=True, seed=7)
    split.begin_episode(uc, train=True, seed=7, group_sizes=[1, 3])
    last = None
    valid = np.ones((4, 1), dtype=bool)
    for t in range(24):
        inp = grid.inputs(days, t, last)
        demand = np.zeros((4, 5))
        demand[:, :1] = whole.act(inp, deterministic=True)
        parts = [split.act(_rows(inp, sl), True, group=g) for g, sl in enumerate(groups)]
        np.testing.assert_array_equal(np.concatenate(parts), demand[:, :1])
        last = grid.clear(days, t, demand)
        whole.settle(last.dlmp_usd_per_mwh[:, :1], last.ci_t_per_mwh[:, :1], valid)
        for g, sl in enumerate(groups):
            split.settle(
                last.dlmp_usd_per_mwh[sl, :1], last.ci_t_per_mwh[sl, :1], valid[sl], group=g
            )
    assert whole.update() == split.update()
    np.testing.assert_array_equal(whole.critic_vector(), split.critic_vector())
