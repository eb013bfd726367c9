"""The view's state from the DSO's public messages (deploy.view.state.ViewState), pure."""

from __future__ import annotations

import numpy as np
import pytest

from bus_schema import BusResults, EpisodeStart, Signal, buses_key, encode, episode_key, signal_key
from deploy.view.state import ViewState, position

RUN = "rv"
AGENTS = ["12", "17"]
H = 3


def _start(episode: int, attempt: int = 0, days: tuple[int, ...] = (4,), split: str = "train"):
    msg = EpisodeStart(
        run=RUN, episode=episode, attempt=attempt, split=split, days=np.array(days), seed=1,
        horizon=H,
    )  # fmt: skip
    return episode_key(RUN), encode(msg)


def _signal(episode: int, t: int, attempt: int = 0, e: int = 1, void: bool = False, **over):
    """Signal(t) whose cleared hour t-1 has DLMP 10 t + a, intensity 0.1 (a + 1), demand 2."""
    a = len(AGENTS)
    cleared = None
    if t > 0:
        cleared = {
            "dlmp_usd_per_mwh": np.tile(10.0 * t + np.arange(a), (e, 1)),
            "ci_t_per_mwh": np.tile(0.1 * (np.arange(a) + 1), (e, 1)),
            "demand_mw": np.full((e, a), 2.0),
            "imputed": np.zeros((e, a), bool),
            "not_cleared": np.zeros(e, bool),
            "shed_mw": np.zeros((e, a)),
            "v_pu_min": np.full(e, 0.95),
            **over,
        }
    forecast = None
    if t < H:
        forecast = {
            "hour_of_day": t,
            "price_usd_per_mwh": np.full(e, 40.0),
            "grid_ci_t_per_mwh": np.full(e, 0.5),
            "res_avail_mw": np.zeros((e, 0)),
        }
    msg = Signal(
        run=RUN, episode=episode, attempt=attempt, t=t, horizon=H, agent_ids=AGENTS,
        cleared=cleared, forecast=forecast, void=void,
    )  # fmt: skip
    return signal_key(RUN), encode(msg)


def _episode(state: ViewState, episode: int, attempt: int = 0, void: bool = False) -> None:
    state.apply(*_start(episode, attempt))
    for t in range(H + 1):
        state.apply(*_signal(episode, t, attempt, void=void and t == H))


def test_the_last_cleared_hour_its_prices_and_the_emission_so_far() -> None:
    s = ViewState(RUN, AGENTS)
    assert s.snapshot().hour is None and s.snapshot().dlmp_usd_per_mwh == [None, None]
    s.apply(*_start(0))
    for t in range(3):
        s.apply(*_signal(0, t))
    snap = s.snapshot()
    assert (snap.episode, snap.attempt, snap.split, snap.days) == (0, 0, "train", [4])
    assert snap.hour == 1 and snap.hours_cleared == 2  # Signal(2) cleared hour 1
    assert snap.dlmp_usd_per_mwh == [20.0, 21.0]
    assert snap.ci_t_per_mwh == pytest.approx([0.1, 0.2])
    assert snap.demand_mw == [2.0, 2.0]
    assert snap.emission_t == pytest.approx([2 * 2.0 * 0.1, 2 * 2.0 * 0.2])  # two hours
    assert snap.v_pu_min == 0.95
    assert snap.episodes == []


def test_a_repeated_signal_counts_once_and_a_rejected_payload_is_counted() -> None:
    s = ViewState(RUN, AGENTS)
    s.apply(*_start(0))
    for _ in range(3):
        s.apply(*_signal(0, 1))
    s.apply(signal_key(RUN), b"\x93not a signal")
    snap = s.snapshot()
    assert snap.hours_cleared == 1 and snap.emission_t == pytest.approx([0.2, 0.4])
    assert snap.rejected == 1


def test_a_finished_episode_is_a_row_and_a_newer_attempt_replaces_one_in_progress() -> None:
    s = ViewState(RUN, AGENTS)
    _episode(s, 0)
    s.apply(*_start(1))
    s.apply(*_signal(1, 0))
    s.apply(*_signal(1, 1))
    s.apply(*_start(1, attempt=1))  # a restarted DSO: the interrupted attempt is dropped
    assert s.snapshot().hour is None and s.snapshot().emission_t == [0.0, 0.0]
    s.apply(*_signal(1, 1, attempt=0))  # a late Signal of the old attempt
    assert s.snapshot().hours_cleared == H + 1
    s.apply(*_start(0))  # an older EpisodeStart (a duplicate)
    assert s.snapshot().episode == 1
    for t in range(H + 1):
        s.apply(*_signal(1, t, attempt=1))
    rows = s.snapshot().episodes
    assert [(r.episode, r.attempt, r.void) for r in rows] == [(0, 0, False), (1, 1, False)]
    assert rows[0].emission_t == pytest.approx(H * 2.0 * (0.1 + 0.2))
    s.set_returns({0: -12.5, 1: -3.0})
    assert [r.return_usd for r in s.snapshot().episodes] == [-12.5, -3.0]


def test_a_void_attempt_is_marked_and_the_next_attempt_replaces_its_row() -> None:
    s = ViewState(RUN, AGENTS)
    _episode(s, 0, void=True)
    assert [(r.attempt, r.void) for r in s.snapshot().episodes] == [(0, True)]
    _episode(s, 0, attempt=1)
    assert [(r.attempt, r.void) for r in s.snapshot().episodes] == [(1, False)]


def test_a_view_that_joins_mid_episode_follows_from_the_next_signal() -> None:
    s = ViewState(RUN, AGENTS)
    s.apply(*_signal(3, 2, e=2))
    snap = s.snapshot()
    assert (snap.episode, snap.hour, snap.split) == (3, 1, None)
    assert snap.dlmp_usd_per_mwh == [20.0, 21.0]


def test_a_day_not_cleared_is_no_value_and_no_emission() -> None:
    s = ViewState(RUN, AGENTS)
    s.apply(*_start(0, days=(4, 5)))
    nc = np.array([False, True])
    dlmp = np.array([[10.0, 11.0], [0.0, 0.0]])
    s.apply(*_signal(0, 1, e=2, not_cleared=nc, dlmp_usd_per_mwh=dlmp))
    snap = s.snapshot()
    assert snap.dlmp_usd_per_mwh == [10.0, 11.0]  # the cleared day only
    assert snap.emission_t == pytest.approx([2.0 * 0.1 / 2, 2.0 * 0.2 / 2])  # mean over days


def test_a_new_phase_counts_episodes_again_and_keeps_the_finished_ones() -> None:
    s = ViewState(RUN, AGENTS)
    _episode(s, 0)
    s.new_phase("rv-eval")
    s.apply(*_start(0, split="eval"))
    assert s.snapshot().episode == 0 and s.snapshot().run == "rv-eval"
    assert [r.split for r in s.snapshot().episodes] == ["train"]


def _buses(episode: int, t: int, attempt: int = 0, n_bus: int = 4, e: int = 1, **over):
    """Hour t at bus b of day d: voltage 1 - b / 100, DLMP 10 t + b + 100 d."""
    grid = np.arange(n_bus, dtype=np.float32)[None, :] + 100 * np.arange(e)[:, None]
    fields = {
        "vm_pu": np.tile(1 - np.arange(n_bus, dtype=np.float32) / 100, (e, 1)),
        "dlmp_usd_per_mwh": (10 * t + grid).astype(np.float32),
        "ci_t_per_mwh": np.full((e, n_bus), 0.4, np.float32),
        "not_cleared": np.zeros(e, bool),
        **over,
    }
    msg = BusResults(run=RUN, episode=episode, attempt=attempt, t=t, **fields)
    return buses_key(RUN), encode(msg), msg


def test_every_bus_of_the_last_hour_and_only_of_this_network_and_attempt() -> None:
    s = ViewState(RUN, AGENTS, n_bus=4)
    s.apply(*_start(0, days=(4, 5)))
    assert s.snapshot().buses is None
    key, payload, msg = _buses(0, 1, e=2, not_cleared=np.array([False, True]))
    s.apply(key, payload)
    b = s.snapshot().buses
    assert b is not None and (b.episode, b.attempt, b.t) == (0, 0, 1)
    assert b.dlmp_usd_per_mwh == [10.0, 11.0, 12.0, 13.0]  # day 1 did not clear: day 0 only
    assert b.vm_pu[3] == float(np.float32(0.97)) and b.ci_t_per_mwh == [float(np.float32(0.4))] * 4
    assert position(msg) == (0, 0, 2, 0) == s.at  # it stands with Signal(2), which clears hour 1
    s.apply(*_buses(0, 2, n_bus=5, e=2)[:2])  # another network's width
    assert s.snapshot().rejected == 1 and s.snapshot().buses.t == 1
    s.apply(*_start(0, attempt=1))  # a new attempt starts without them
    assert s.snapshot().buses is None


def test_per_bus_results_of_groups_of_days_fill_their_own_days() -> None:
    s = ViewState(RUN, AGENTS, n_bus=4)
    start = EpisodeStart(run=RUN, episode=0, split="train", days=np.array([4, 5]), seed=1,
                         horizon=H, group_sizes=[1, 1])  # fmt: skip
    s.apply(episode_key(RUN), encode(start))
    key, _, msg = _buses(0, 0)
    s.apply(key, encode(msg.model_copy(update={"start": 1})))  # the second day's group first
    assert s.snapshot().buses.dlmp_usd_per_mwh == [0.0, 1.0, 2.0, 3.0]
    s.apply(*_buses(0, 0, dlmp_usd_per_mwh=np.full((1, 4), 10.0, np.float32))[:2])
    assert s.snapshot().buses.dlmp_usd_per_mwh == [5.0, 5.5, 6.0, 6.5]  # mean of both days
