"""Learners on the synthetic harness: every algorithm runs, state round trips are exact, and
learning works (cmacpo improves within its allowance; without the constraint it is exceeded)."""

from __future__ import annotations

import time
from typing import get_args

import numpy as np
import pytest
import torch

from load_agent.algos import ALGOS, Algo
from load_agent.consensus import consensus_distance, mix, weights_row
from load_agent.learner_kind import LearnerSpec, make_learner
from load_agent.learners import Learner
from tests.harness import AGENT_IDS, N_RES, RING, EpisodeLog, SyntheticGrid, harness_loads, run

pytestmark = pytest.mark.usefixtures("one_thread")

N_DAYS = 12
ALLOWANCE = np.array([p.allowance_t for p in harness_loads()])


def _groups(algo: str, seed: int = 0, **kw: object) -> list[tuple[Learner, list[int]]]:
    loads = harness_loads()
    spec = LearnerSpec(algo=algo, seed=seed, settings=kw)

    def learner(held: list) -> Learner:
        built = make_learner(spec, held, len(loads), N_RES)
        assert isinstance(built, Learner)  # a built-in name: the package's learner
        return built

    if ALGOS[algo].centralised:
        return [(learner(loads), list(range(len(loads))))]
    return [(learner([p]), [k]) for k, p in enumerate(loads)]


def _team_return(logs: list[EpisodeLog]) -> float:
    return float(np.mean([log.team_return for log in logs]))


def _agent_cost(logs: list[EpisodeLog]) -> np.ndarray:
    return np.mean([log.agent_cost for log in logs], axis=0)


@pytest.mark.parametrize("algo", ["cmacpo", "macpo", "case2", "cpo", "ppo-penalty", "ppo-lag"])
def test_every_algorithm_trains_and_reports(algo: str) -> None:
    groups = _groups(algo)
    logs = run(groups, SyntheticGrid(harness_loads()), episodes=2, n_envs=4, seed=0)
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
    logs = run(groups, SyntheticGrid(harness_loads(), ci_scale=2.0), episodes=2, n_envs=4, seed=0)
    assert logs[0].diagnostics[0]["c"] > 0  # doubled intensity: over the allowance
    assert 0 < logs[0].diagnostics[0]["multiplier"] < logs[1].diagnostics[0]["multiplier"]


def test_case1_is_inflexible_and_does_not_train() -> None:
    groups = _groups("case1")
    before = [learner.state_dict() for learner, _ in groups]
    logs = run(groups, SyntheticGrid(harness_loads()), episodes=1, n_envs=2, seed=0)
    for (learner, _), sd in zip(groups, before, strict=True):
        after = learner.state_dict()["actor"]
        assert all(torch.equal(after[k], sd["actor"][k]) for k in after)
    assert np.isnan(logs[0].diagnostics[0]["loss_v"])


@pytest.mark.parametrize("algo", ["cmacpo", "ppo-lag"])
def test_state_dict_round_trip_resumes_bit_exactly(algo: str) -> None:
    grid = SyntheticGrid(harness_loads())
    trained = _groups(algo)
    run(trained, grid, episodes=2, n_envs=4, seed=0)
    saved = [learner.state_dict() for learner, _ in trained]
    fresh = _groups(algo, seed=99)  # a different initialisation, overwritten by the state
    for (learner, _), sd in zip(fresh, saved, strict=True):
        learner.load_state_dict(sd)
    a = run(trained, grid, episodes=1, n_envs=4, seed=7)[0]
    b = run(fresh, grid, episodes=1, n_envs=4, seed=7)[0]
    assert a.team_return == b.team_return
    assert np.array_equal(a.agent_cost, b.agent_cost)
    np.testing.assert_equal(a.diagnostics, b.diagnostics)  # NaN == NaN here, otherwise exact
    for (la, _), (lb, _) in zip(trained, fresh, strict=True):
        pa, pb = la.state_dict()["actor"], lb.state_dict()["actor"]
        assert all(torch.equal(pa[k], pb[k]) for k in pa)


@pytest.mark.integration
def test_cmacpo_learns_within_the_allowance_and_the_unconstrained_case_exceeds_it() -> None:
    """Learning works (fixed seeds, defaults of LearnerConfig): cmacpo raises the team return
    and ends with every agent's mean emission under its allowance; case2 (no allowance) ends
    above the total allowance, so the constraint really binds."""
    t0 = time.perf_counter()
    grid = SyntheticGrid(harness_loads())
    cm = run(_groups("cmacpo"), grid, episodes=40, n_envs=N_DAYS, seed=0)
    free = run(_groups("case2"), grid, episodes=40, n_envs=N_DAYS, seed=0)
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


def _eval_starts(groups: list[tuple[Learner, list[int]]], grid: SyntheticGrid) -> np.ndarray:
    """[E, A] the deterministic start hours of the transferable loads on 8 fixed days."""
    (log,) = run(groups, grid, episodes=1, n_envs=8, seed=123, train=False, deterministic=True)
    return (log.p_tr_mw > 0).argmax(axis=1)


def test_transferable_starts_move_to_the_cheap_hours() -> None:
    """Prices of 25 $/MWh in hours 0-7 and 75 after: a short training (cpo, one learner for
    the five loads, defaults) moves the deterministic starts from mid-day (the fresh policy's
    uniform start) into the cheap hours. With the start decisions' own credit the mean start
    was 5.6 after 15 episodes and 2.2 after 30 (1.0 after 60 in a scratch run); with the
    whole rest of the day's return as their advantage (``start_credit=False``) 3.8 after 15,
    one agent's at 12. With Table II's gamma = lambda = 0.95 (a payment deferred k hours
    weighs 0.95^k less) the mean start went to 6.9 instead, one agent's to 18; without the
    start prior every start was at 0-1 h before any training."""
    grid = SyntheticGrid(harness_loads())
    grid.price_shape = np.where(np.arange(24) < 8, 25.0, 75.0)
    groups = _groups("cpo")
    before = _eval_starts(groups, grid)
    run(groups, grid, episodes=30, n_envs=8, seed=0)
    after = _eval_starts(groups, grid)
    print(f"mean start per agent {before.mean(0)} -> {after.mean(0)}")
    assert before.mean() > 8  # mid-day: the start prior, not the last hour (20-21)
    assert after.mean() < 5 and np.median(after) < 4


def _one_episode(learner: Learner, valid: bool) -> dict[str, float]:
    grid = SyntheticGrid(harness_loads())
    days = grid.sample_days(np.random.default_rng(0), 3)
    learner.begin_episode(days.uc_mw[:, :, :1], train=True)
    last = None
    for t in range(24):
        inp = grid.inputs(days, t, last)
        demand = np.zeros((3, 5))
        demand[:, :1] = learner.act(inp, deterministic=False)
        last = grid.clear(days, t, demand)
        learner.settle(
            last.dlmp_usd_per_mwh[:, :1], last.ci_t_per_mwh[:, :1], np.full((3, 1), valid)
        )
    return learner.update()


def test_imputed_hours_stay_out_of_learning() -> None:
    (learner, _), *_ = _groups("cmacpo")
    before = learner.state_dict()
    diag = _one_episode(learner, valid=False)
    assert diag["valid_fraction"] == 0.0 and np.isnan(diag["loss_v"])
    after = learner.state_dict()
    for name in ("actor",):
        assert all(torch.equal(after[name][k], before[name][k]) for k in after[name])
    assert np.isfinite(_one_episode(learner, valid=True)["loss_v"])


def test_critic_vector_round_trip_and_mixing_through_the_learner() -> None:
    groups = _groups("cmacpo")
    logs = run(groups, SyntheticGrid(harness_loads()), episodes=1, n_envs=4, seed=0)
    assert logs[0].consensus_distance > 0  # one round of (53) after local training
    learner = groups[0][0]
    v = learner.critic_vector()
    assert v.dtype == np.float32
    learner.load_critic_vector(v)
    assert np.array_equal(learner.critic_vector(), v)
    with pytest.raises(ValueError, match="shape"):
        learner.load_critic_vector(v[:-1])
    with pytest.raises(ValueError, match="finite"):
        learner.load_critic_vector(np.full_like(v, np.nan))
    with pytest.raises(RuntimeError, match="share"):
        _groups("macpo")[0][0].critic_vector()
    # repeated rounds of (53) through the learners' own vectors drive the spread to 0
    learners = {aid: lr for (lr, _), aid in zip(groups, AGENT_IDS, strict=True)}
    d0 = consensus_distance([lr.critic_vector() for lr in learners.values()])
    for _ in range(40):
        current = {aid: lr.critic_vector() for aid, lr in learners.items()}
        for aid, lr in learners.items():
            row = weights_row(aid, list(AGENT_IDS), RING)
            received = {j: current[j] for j in row if j != aid}
            lr.load_critic_vector(mix(aid, current[aid], received, row))
    assert consensus_distance([lr.critic_vector() for lr in learners.values()]) < 1e-3 * d0


def test_algos_table_lists_every_algorithm_once() -> None:
    assert tuple(ALGOS) == get_args(Algo)
    for name, spec in ALGOS.items():
        assert spec.learns == (name != "case1")
        assert (spec.step == "ppo") == (spec.constraint in ("penalty", "lagrange")), name
