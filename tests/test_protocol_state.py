"""The episode protocol's pure state: the DSO's attendance, stall-aware deadlines, the agent's
learner forgetting a void attempt, and the contract's rules for repeats and verdicts."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from bus_schema import Signal, SignalCleared, children
from bus_schema.timing import Deadline
from dso_service.attendance import Attendance, Status
from load_agent.checkpoint import state_digest
from load_agent.learner_interface import AgentLearner
from load_agent.learner_kind import LearnerSpec, make_learner
from load_agent.observation import public_inputs
from tests.harness import HORIZON, N_RES, harness_loads

AGENTS = ["12", "17", "19"]


def _attending() -> Attendance:
    att = Attendance(AGENTS)
    for a in AGENTS:
        att.token(a, alive=True)
    return att


def test_everyone_live_between_attempts_is_expected() -> None:
    att = _attending()
    assert att.expected() == set(AGENTS)
    att.begin_attempt()
    assert att.expected() == set(AGENTS)


def test_a_late_agent_is_not_waited_for_until_it_bids_in_time() -> None:
    att = _attending()
    att.begin_attempt()
    att.missed(["17"])
    assert att.status["17"] is Status.LATE and att.expected() == {"12", "19"}
    att.bid("17", in_time=False, t=0)  # its late bid for a closed hour does not make it expected
    assert att.status["17"] is Status.LATE
    att.bid("17", in_time=True, t=1)
    assert att.status["17"] is Status.IN
    att.missed(["17"])
    att.end_attempt()
    att.begin_attempt()  # not in a new attempt either: a stopped agent costs one deadline
    assert att.status["17"] is Status.LATE
    att.token("17", alive=False)
    att.token("17", alive=True)  # its token came back: waited for again
    att.end_attempt()
    att.begin_attempt()
    assert att.status["17"] is Status.IN


def test_a_late_agent_is_waited_for_when_nobody_else_is() -> None:
    att = _attending()
    att.begin_attempt()
    att.missed(AGENTS)
    att.end_attempt()
    att.begin_attempt()
    assert att.expected() == set(AGENTS)


def test_a_returning_agent_is_waited_for_once_it_has_bid_in_the_attempt() -> None:
    att = _attending()
    att.begin_attempt()
    att.token("19", alive=False)
    assert att.expected() == {"12", "17"}
    att.token("19", alive=True)  # back before it bid in this attempt: not waited for yet
    assert att.status["19"] is Status.RETURNED and "19" not in att.expected()
    att.bid("19", in_time=False, t=0)
    assert att.status["19"] is Status.IN


def test_an_agent_that_bid_and_flickered_is_still_in_the_attempt() -> None:
    att = _attending()
    att.begin_attempt()
    att.bid("12", in_time=True, t=0)
    for a in AGENTS:  # this process's own link went: every token goes and comes back
        att.token(a, alive=False)
    assert not att.live() and att.gone(att.took_part) == {"12"}
    for a in AGENTS:
        att.token(a, alive=True)
    assert att.status["12"] is Status.IN
    assert att.status["17"] is Status.RETURNED


def test_a_bid_from_an_agent_thought_gone_makes_it_expected() -> None:
    """Its token's return was lost (or came later than its bid): a bid for a later hour than
    the one open when its token went proves it is there; a bid for that hour or an earlier
    one was sent before it went (the token's end overtook it) and proves nothing."""
    att = _attending()
    att.begin_attempt()
    att.open_hour(11)
    att.token("17", alive=False)
    for t in (10, 11):
        att.bid("17", in_time=True, t=t)
        assert att.status["17"] is Status.GONE and "17" not in att.expected()
    att.open_hour(12)
    att.bid("17", in_time=True, t=12)
    assert att.status["17"] is Status.IN and "17" in att.expected()
    att.token("17", alive=False)
    att.end_attempt()
    att.begin_attempt()  # a new attempt: any bid in it was sent after the token went
    att.bid("17", in_time=True, t=0)
    assert att.status["17"] is Status.IN


def test_a_withdrawn_agent_is_not_waited_for_in_that_attempt_only() -> None:
    att = _attending()
    att.begin_attempt()
    att.withdrew("12")
    assert att.expected() == {"17", "19"}
    att.end_attempt()
    att.begin_attempt()
    assert att.status["12"] is Status.IN


def test_an_absent_agent_costs_one_rejoin_wait_per_absence() -> None:
    att = _attending()
    att.token("12", alive=False)
    assert att.to_rejoin() == {"12"}
    att.rejoin_waited({"12"})
    assert att.to_rejoin() == set()
    att.token("12", alive=True)
    att.token("12", alive=False)  # a new absence: worth a wait again
    assert att.to_rejoin() == {"12"}


def test_a_deadline_does_not_run_while_the_process_is_stopped() -> None:
    """A real SIGSTOP of a child process that holds a Deadline of 2 s: stopped for 3 s, it
    still has about 1.5 s left when continued; a wait it announced is no stall."""
    code = (
        "import sys, time\n"
        "from bus_schema.timing import Deadline\n"
        "d = Deadline(2.0, stall_s=1.0)\n"
        "time.sleep(d.waiting(0.4)); d.left()\n"
        "print('ready', flush=True)\n"
        "sys.stdin.readline()\n"  # stopped here
        "left = d.left()\n"
        "print(f'{left:.3f} {d.last_stall_s:.3f}', flush=True)\n"
    )
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    proc = children.spawn(
        [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        env=env,
    )  # fmt: skip
    assert proc.stdout is not None and proc.stdin is not None
    assert proc.stdout.readline().strip() == "ready"
    os.kill(proc.pid, signal.SIGSTOP)
    time.sleep(3.0)
    os.kill(proc.pid, signal.SIGCONT)
    proc.stdin.write("\n")
    proc.stdin.flush()
    left, stall = map(float, proc.stdout.readline().split())
    assert proc.wait(10) == 0
    assert stall > 2.5
    assert 0.5 < left < 1.7


def test_a_wait_announced_is_no_stall() -> None:
    d = Deadline(5.0, stall_s=0.2)
    time.sleep(d.waiting(0.5))
    assert d.left() == pytest.approx(4.5, abs=0.15)
    assert d.last_stall_s == 0.0


def _learner() -> AgentLearner:
    return make_learner(LearnerSpec(algo="cmacpo", seed=3), harness_loads()[:1], 5, N_RES)


def _play(learner: AgentLearner, hours: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    learner.begin_episode(rng.uniform(0.1, 0.3, (2, HORIZON, 1)), train=True, seed=seed)
    demands = []
    for t in range(hours):
        inp = public_inputs(
            t % 24, rng.uniform(20, 60, 2), rng.uniform(0.3, 0.6, 2), rng.uniform(0, 1, (2, N_RES)),
            None, 5,
        )  # fmt: skip
        demands.append(learner.act(inp, deterministic=False))
        learner.settle(rng.uniform(20, 60, (2, 1)), rng.uniform(0.3, 0.6, (2, 1)), np.ones((2, 1)))
    return np.array(demands)


def test_a_discarded_episode_leaves_the_learner_as_it_was() -> None:
    """Begin, act, settle 10 hours, discard: the state digest (actor, critics, optimiser,
    sampling generator) is the one before, and the next episode draws what it would have."""
    learner, fresh = _learner(), _learner()
    before = state_digest(learner.state_dict())
    _play(learner, 10, seed=11)
    learner.discard_episode()
    assert state_digest(learner.state_dict()) == before
    np.testing.assert_array_equal(_play(learner, 24, seed=12), _play(fresh, 24, seed=12))
    learner.update()
    fresh.update()
    assert state_digest(learner.state_dict()) == state_digest(fresh.state_dict())


def _signal(t: int, horizon: int = 2, **extra: object) -> Signal:
    cleared = SignalCleared(
        dlmp_usd_per_mwh=np.ones((1, 2)),
        ci_t_per_mwh=np.ones((1, 2)),
        demand_mw=np.zeros((1, 2)),
        imputed=np.zeros((1, 2), dtype=bool),
        not_cleared=np.zeros(1, dtype=bool),
        shed_mw=np.zeros((1, 2)),
        v_pu_min=np.ones(1),
    )
    return Signal(
        run="r1", episode=0, t=t, horizon=horizon, agent_ids=["12", "17"], cleared=cleared,
        forecast=None, **extra,
    )  # fmt: skip


def test_only_the_last_signal_can_void_and_repeats_name_known_agents() -> None:
    assert _signal(2, void=True, waiting_for=["17"]).void
    with pytest.raises(ValueError, match="waiting_for"):
        _signal(2, waiting_for=["99"])
    with pytest.raises(ValueError, match="void"):
        Signal.model_validate({**_signal(2).model_dump(by_alias=True), "t": 1, "void": True})
