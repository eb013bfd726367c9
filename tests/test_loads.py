"""Load models (1)-(7): settlement, the feasibility mask of (3)-(4), private observation."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from load_agent.learner_kind import LearnerSpec, make_learner
from load_agent.loads import LoadParams, LoadState, settle, utility
from load_agent.observation import ObsScales, PublicInputs, private_obs, public_dim, public_obs
from tests.harness import harness_loads

pytestmark = pytest.mark.usefixtures("one_thread")

T = 24


def _assert_one_contiguous_run(o: np.ndarray, delta: np.ndarray) -> None:
    """o [E, T, n]: every (day, load) is on exactly delta hours, in one contiguous block."""
    assert np.all(o.sum(axis=1) == delta)
    starts = np.diff(np.concatenate([np.zeros_like(o[:, :1]), o], axis=1), axis=1) == 1
    assert np.all(starts.sum(axis=1) == 1)


def test_random_rollouts_run_exactly_delta_contiguous_hours() -> None:
    loads = harness_loads()
    delta = np.array([p.delta_h for p in loads])
    rng = np.random.default_rng(0)
    n_envs = 1000
    state = LoadState(loads, n_envs, T)
    p_on = rng.uniform(0.0, 1.0, (n_envs, len(loads))) ** 3  # many days wait until forced
    history = []
    for _ in range(T):
        forced_on, free = state.mask()
        o = np.where(free, rng.random(free.shape) < p_on, forced_on).astype(int)
        state.step(o)
        history.append(o)
    o = np.stack(history, axis=1)
    _assert_one_contiguous_run(o, delta)
    late = o[:, T - delta[0] :, 0].all(axis=1)
    assert 0 < late.sum() < n_envs  # the forced last-chance start really happens, not always


def test_policy_rollouts_through_the_learner_respect_the_mask() -> None:
    loads = harness_loads()
    n_envs = 1000
    rng = np.random.default_rng(1)
    for k, params in enumerate(loads):
        learner = make_learner(LearnerSpec(algo="cmacpo", seed=k), [params], 5, 2)
        learner.begin_episode(rng.uniform(0.1, 0.3, (n_envs, T, 1)), train=False)
        for t in range(T):
            inp = PublicInputs(
                t,
                rng.uniform(30, 90, n_envs),
                rng.uniform(0.05, 0.2, n_envs),
                rng.uniform(0, 1, (n_envs, 2)),
                *(rng.uniform(0, 1, (n_envs, 5)) for _ in range(3)),
            )
            learner.act(inp, deterministic=False)
            learner.settle(np.full((n_envs, 1), 50.0), np.full((n_envs, 1), 0.1), np.ones(1, bool))
        _, p_tr_mw = learner.episode_loads()  # the decisions the learner stored, [E, T, 1]
        _assert_one_contiguous_run((p_tr_mw > 0).astype(int), np.array([params.delta_h]))


def _deterministic_start(o_bias: float) -> int:
    """The evaluation's start hour of a cmacpo learner (harness load 0, Delta = 4) whose
    Bernoulli logit is the constant ``o_bias`` plus the start prior."""
    import torch

    params = harness_loads()[0]
    learner = make_learner(LearnerSpec(algo="cmacpo", seed=0), [params], 5, 2)
    with torch.no_grad():
        last = learner.actor.net[-1]
        last.weight[2].zero_()
        last.bias[2] = o_bias
    rng = np.random.default_rng(0)
    learner.begin_episode(rng.uniform(0.1, 0.3, (1, T, 1)), train=False)
    for t in range(T):
        inp = PublicInputs(
            t, *(rng.uniform(0, 1, s) for s in (1, 1, (1, 2), (1, 5), (1, 5), (1, 5)))
        )
        learner.act(inp, deterministic=True)
        learner.settle(np.full((1, 1), 50.0), np.full((1, 1), 0.1), np.ones(1, bool))
    _, p_tr_mw = learner.episode_loads()
    return int(np.argmax(p_tr_mw[0, :, 0] > 0))


def test_the_evaluation_start_is_the_policys_median_start_not_a_default() -> None:
    """Deterministic actions start the run where the policy's start distribution has its
    median: at once for a high hazard, mid-day (hour 10 of the 21 feasible) for the uniform
    prior of a fresh policy, and at the forced last chance (20) only when the policy never
    wants to start."""
    assert _deterministic_start(30.0) == 0
    assert _deterministic_start(0.0) == 10
    assert _deterministic_start(-30.0) == T - harness_loads()[0].delta_h


def test_mask_rejects_an_infeasible_decision() -> None:
    params = harness_loads()[0]
    state = LoadState([params], 1, T)
    state.step(np.array([[1]]))
    with pytest.raises(ValueError, match="mask"):
        state.step(np.array([[0]]))  # a started run must continue
    state = LoadState([params], 1, T)
    for _ in range(T - params.delta_h):
        state.step(np.array([[0]]))
    assert state.mask()[0].all()  # hours left == Delta: forced on
    with pytest.raises(ValueError, match="mask"):
        state.step(np.array([[0]]))


def test_default_schedule_is_case_one_and_feasible() -> None:
    loads = harness_loads()
    state = LoadState(loads, 2, T)
    history = []
    for _ in range(T):
        o = state.default_schedule()
        state.step(o)
        history.append(o)
    o = np.stack(history, axis=1)
    for k, p in enumerate(loads):
        expected = np.zeros(T, int)
        expected[p.default_start_h : p.default_start_h + p.delta_h] = 1
        assert np.array_equal(o[0, :, k], expected)


def test_settlement_by_hand() -> None:
    p = LoadParams(
        agent_id="12",
        p_uc_mw=0.2,
        p_a_max_mw=0.25,
        util_a=-300.0,
        util_b=200.0,
        p_tr_mw=0.1,
        delta_h=4,
        default_start_h=18,
        allowance_t=0.8,
    )
    p_a = 0.5 * 0.25
    p_load = 0.2 + p_a + 0.1
    assert utility(np.array(p_a), p) == pytest.approx(-300 * p_a**2 + 200 * p_a)
    reward, cost = settle(np.array(p_load), np.array(p_a), np.array(60.0), np.array(0.12), p)
    assert reward == pytest.approx(-300 * 0.015625 + 25.0 - 60.0 * 0.425)
    assert cost == pytest.approx(0.12 * 0.425)


def test_params_are_validated() -> None:
    good = harness_loads()[0].model_dump()
    with pytest.raises(ValidationError):
        LoadParams(**{**good, "util_a": 10.0})  # utility must be concave
    with pytest.raises(ValidationError):
        LoadParams(**{**good, "unknown": 1})
    with pytest.raises(ValidationError):
        LoadParams(**{**good, "default_start_h": 22, "delta_h": 4})


def test_private_observation() -> None:
    p = harness_loads()[0]
    state = LoadState([p], 1, T)
    state.step(np.array([[1]]))
    state.add_emission(np.array([[0.25 * p.allowance_t]]))
    obs = private_obs(state, np.array([[2.0 * p.p_uc_mw]]))
    expected = [2.0, 1.0, 0.0, 1 / p.delta_h, (T - 1) / T, 0.25, 0.75]
    np.testing.assert_allclose(obs[0], expected, rtol=1e-6)


def test_public_observation_layout() -> None:
    n_envs, n_agents, n_res = 2, 5, 2
    inp = PublicInputs(
        hour_of_day=6,
        price_usd_per_mwh=np.array([50.0, 100.0]),
        grid_ci_t_per_mwh=np.array([0.5, 0.25]),
        res_avail_mw=np.ones((n_envs, n_res)),
        last_dlmp_usd_per_mwh=np.full((n_envs, n_agents), 200.0),
        last_ci_t_per_mwh=np.full((n_envs, n_agents), 0.1),
        last_demand_mw=np.full((n_envs, n_agents), 0.3),
    )
    obs = public_obs(inp, ObsScales())
    assert obs.shape == (n_envs, public_dim(n_agents, n_res)) and obs.dtype == np.float32
    np.testing.assert_allclose(obs[0, :3], [1.0, 0.0, 0.25], atol=1e-6)  # 06:00 on the clock
    np.testing.assert_allclose(obs[:, 3], [0.5, 1.0])
    np.testing.assert_allclose(obs[:, 4], [0.5, 0.25])
    np.testing.assert_allclose(obs[0, 7:], [2.0] * 5 + [0.1] * 5 + [0.3] * 5, rtol=1e-6)
