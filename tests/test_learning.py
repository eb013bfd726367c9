"""Learners on the synthetic harness: every algorithm runs, state round trips are exact, and
learning works (cmacpo improves within its allowance; without the constraint it is exceeded)."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest
import torch
from harness import N_RES, EpisodeLog, SyntheticGrid, harness_loads, run

from load_agent.learners import CENTRALISED, Learner, LearnerConfig, make_learner

N_DAYS = 16
ALLOWANCE = np.array([p.allowance_t for p in harness_loads()])


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    """The machine is shared: one intra-op thread is much faster than two contended ones."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _groups(algo: str, seed: int = 0, **kw: object) -> list[tuple[Learner, list[int]]]:
    loads = harness_loads()
    cfg = LearnerConfig(algo=algo, seed=seed, **kw)
    if algo in CENTRALISED:
        return [(make_learner(cfg, loads, len(loads), N_RES), list(range(len(loads))))]
    return [(make_learner(cfg, [p], len(loads), N_RES), [k]) for k, p in enumerate(loads)]


def _team_return(logs: list[EpisodeLog]) -> float:
    return float(np.mean([log.team_return for log in logs]))


def _agent_cost(logs: list[EpisodeLog]) -> np.ndarray:
    return np.mean([log.agent_cost for log in logs], axis=0)


@pytest.mark.parametrize("algo", ["cmacpo", "macpo", "case2", "cpo", "ppo-penalty", "ppo-lag"])
def test_every_algorithm_trains_and_reports(algo: str) -> None:
    groups = _groups(algo)
    logs = run(groups, SyntheticGrid(harness_loads()), episodes=2, n_days=4, seed=0)
    for diag in logs[-1].diagnostics:
        for key in ("episode_return", "episode_cost", "loss_v", "loss_c", "kl", "entropy", "c"):
            assert np.isfinite(diag[key]), key
        if algo in ("ppo-penalty", "ppo-lag"):
            assert np.isnan(diag["cpo_case"])
        else:
            assert diag["cpo_case"] in range(5)
            assert 0.0 <= diag["accepted_fraction"] <= 1.0
            assert diag["kl"] <= groups[0][0].cfg.kl_delta
        assert np.isfinite(diag["multiplier"]) == (algo == "ppo-lag")
    if groups[0][0].shares_critic:
        assert logs[-1].consensus_distance >= 0.0


def test_ppo_lag_multiplier_rises_on_violation() -> None:
    groups = _groups("ppo-lag", lagrangian_lr=1.0)
    logs = run(groups, SyntheticGrid(harness_loads(), ci_scale=2.0), episodes=2, n_days=4, seed=0)
    assert logs[0].diagnostics[0]["c"] > 0  # doubled intensity: over the allowance
    assert 0 < logs[0].diagnostics[0]["multiplier"] < logs[1].diagnostics[0]["multiplier"]


def test_case1_is_inflexible_and_does_not_train() -> None:
    groups = _groups("case1")
    before = [learner.state_dict() for learner, _ in groups]
    logs = run(groups, SyntheticGrid(harness_loads()), episodes=1, n_days=2, seed=0)
    for (learner, _), sd in zip(groups, before, strict=True):
        after = learner.state_dict()["actor"]
        assert all(torch.equal(after[k], sd["actor"][k]) for k in after)
    assert np.isnan(logs[0].diagnostics[0]["loss_v"])


@pytest.mark.parametrize("algo", ["cmacpo", "ppo-lag"])
def test_state_dict_round_trip_resumes_bit_exactly(algo: str) -> None:
    grid = SyntheticGrid(harness_loads())
    trained = _groups(algo)
    run(trained, grid, episodes=2, n_days=4, seed=0)
    saved = [learner.state_dict() for learner, _ in trained]
    fresh = _groups(algo, seed=99)  # a different initialisation, overwritten by the state
    for (learner, _), sd in zip(fresh, saved, strict=True):
        learner.load_state_dict(sd)
    a = run(trained, grid, episodes=1, n_days=4, seed=7)[0]
    b = run(fresh, grid, episodes=1, n_days=4, seed=7)[0]
    assert a.team_return == b.team_return
    assert np.array_equal(a.agent_cost, b.agent_cost)
    np.testing.assert_equal(a.diagnostics, b.diagnostics)  # NaN == NaN here, otherwise exact
    for (la, _), (lb, _) in zip(trained, fresh, strict=True):
        pa, pb = la.state_dict()["actor"], lb.state_dict()["actor"]
        assert all(torch.equal(pa[k], pb[k]) for k in pa)


def test_cmacpo_learns_within_the_allowance_and_the_unconstrained_case_exceeds_it() -> None:
    """Learning works (fixed seeds, defaults of LearnerConfig): cmacpo raises the team return
    and ends with every agent's mean emission under its allowance; case2 (no allowance) ends
    above the total allowance, so the constraint really binds."""
    t0 = time.perf_counter()
    grid = SyntheticGrid(harness_loads())
    cm = run(_groups("cmacpo"), grid, episodes=40, n_days=N_DAYS, seed=0)
    free = run(_groups("case2"), grid, episodes=25, n_days=N_DAYS, seed=0)
    elapsed = time.perf_counter() - t0

    start, end = _team_return(cm[:3]), _team_return(cm[-10:])
    cost_end = _agent_cost(cm[-10:])
    free_cost_end = _agent_cost(free[-10:])
    print(
        f"cmacpo return {start:.1f} -> {end:.1f}, emission/allowance {cost_end / ALLOWANCE}; "
        f"case2 return {_team_return(free[-10:]):.1f}, emission/allowance "
        f"{free_cost_end / ALLOWANCE}, total {free_cost_end.sum():.3f} t vs "
        f"{ALLOWANCE.sum():.2f} t; {elapsed:.1f} s"
    )
    assert end > start + 0.2 * abs(start)
    assert np.all(cost_end <= ALLOWANCE)
    assert free_cost_end.sum() > 1.05 * ALLOWANCE.sum()
    assert elapsed < 60.0
