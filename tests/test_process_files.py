"""The files the processes keep: the agent's checkpoint, metrics and eval book, the DSO's
results lines and state. Each round trip is checked against what was written."""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from dso_service.grid import load_grid
from dso_service.market import clear_hour, hour_inputs
from dso_service.opf import OPF
from dso_service.profiles import load_profiles
from dso_service.results import hour_result, read_results, write_result
from dso_service.state import DSOState, load_state, save_state
from load_agent.checkpoint import Checkpoint, load_checkpoint, save_checkpoint, state_digest
from load_agent.eval_log import append_eval, read_eval
from load_agent.learner_interface import AgentLearner
from load_agent.learner_kind import LearnerSpec, make_learner
from load_agent.loads import LoadParams
from load_agent.metrics_log import METRIC_FIELDS, append_metrics, metrics_rows

LOADS = [
    LoadParams(
        agent_id=a,
        p_uc_mw=0.2,
        p_a_max_mw=0.2,
        util_a=-250.0,
        util_b=200.0,
        p_tr_mw=0.1,
        delta_h=3,
        default_start_h=18,
        allowance_t=0.8,
    )
    for a in ("12", "17")
]


def test_a_checkpoint_loads_back_to_the_same_digest_and_episode(tmp_path: Path) -> None:
    learner = make_learner(LearnerSpec(algo="cpo", seed=1), LOADS, 2, 2)
    state = learner.state_dict()
    assert load_checkpoint(tmp_path) is None
    save_checkpoint(tmp_path, Checkpoint(state, 7))
    ckpt = load_checkpoint(tmp_path)
    assert ckpt is not None and ckpt.episodes_done == 7
    fresh = make_learner(LearnerSpec(algo="cpo", seed=2), LOADS, 2, 2)
    assert state_digest(fresh.state_dict()) != state_digest(state)
    fresh.load_state_dict(ckpt.learner)
    assert state_digest(fresh.state_dict()) == state_digest(state)


@pytest.mark.parametrize(
    "tamper, message",
    [
        (lambda d: d.pop("multiplier"), "multiplier: missing 'multiplier'"),
        (lambda d: d.update(algo="ppo-lag"), "algo: state of a ppo-lag learner, this one is cpo"),
        (lambda d: d["critics"].pop(), "critics: zip"),
        (lambda d: d.update(actor=_other_hidden().state_dict()["actor"]), "actor: .*size mismatch"),
    ],
    ids=["missing", "algo", "critics", "shape"],
)
def test_a_state_that_does_not_fit_the_learner_names_the_field(
    tamper: Callable[[dict], object], message: str
) -> None:
    learner = make_learner(LearnerSpec(algo="cpo"), LOADS, 2, 2)
    state = learner.state_dict()
    tamper(state)
    with pytest.raises(ValueError, match=message):
        make_learner(LearnerSpec(algo="cpo"), LOADS, 2, 2).load_state_dict(state)


def _other_hidden() -> AgentLearner:
    return make_learner(LearnerSpec(algo="cpo", settings={"hidden": [16]}), LOADS, 2, 2)


def test_state_digest_sees_every_element_and_key() -> None:
    base = {"a": torch.zeros(3), "b": [np.ones(2), 1.5]}
    assert state_digest(base) == state_digest({"b": [np.ones(2), 1.5], "a": torch.zeros(3)})
    assert state_digest(base) != state_digest({"a": torch.tensor([0.0, 0.0, 1e-9]), "b": base["b"]})
    assert state_digest(base) != state_digest({"c": base["a"], "b": base["b"]})


def test_metrics_rows_have_the_schema_and_one_row_per_load(tmp_path: Path) -> None:
    path = tmp_path / "m.csv"
    ret, cost = np.array([[10.0, 20.0], [30.0, 40.0]]), np.array([[0.5, 0.7], [0.9, 1.1]])
    for episode in (0, 1):
        rows = metrics_rows(episode, LOADS, ret, cost, {"kl": 0.01, "cpo_case": 3}, 0.2, 1, 4)
        append_metrics(path, rows)
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == METRIC_FIELDS and len(rows) == 4
    assert [(r["episode"], r["agent"]) for r in rows] == [
        ("0", "12"), ("0", "17"), ("1", "12"), ("1", "17")
    ]  # fmt: skip
    assert float(rows[1]["return"]) == 30.0 and float(rows[1]["cost"]) == 0.9
    # allowance 0.8 t: one of the two days over for each load, by 0.1 t and 0.3 t
    assert float(rows[0]["days_over"]) == 0.5 and float(rows[1]["days_over"]) == 0.5
    assert float(rows[0]["mean_daily_excess"]) == pytest.approx(0.1 / 0.8 / 2)
    assert float(rows[1]["mean_daily_excess"]) == pytest.approx(0.3 / 0.8 / 2)
    assert rows[0]["cpo_case"] == "3" and math.isnan(float(rows[0]["lam"]))


def test_eval_book_accumulates_days_with_the_papers_violation_rate(tmp_path: Path) -> None:
    path = tmp_path / "e.json"
    append_eval(path, LOADS, [3, 9], np.array([[1.0, 2.0], [3.0, 4.0]]), np.full((2, 2), 1.0))
    append_eval(path, LOADS, [11], np.array([[5.0, 6.0]]), np.array([[0.4, 0.8]]))
    book = read_eval(path)
    assert sorted(book) == ["12", "17"] and sorted(book["17"].days, key=int) == ["3", "9", "11"]
    assert book["17"].days["9"].profit_usd == 4.0
    assert book["12"].days["3"].violation == (1.0 - 0.8) / 0.8
    assert book["12"].days["11"].violation == 0.0
    assert book["12"].days["3"].p_a_mw is None  # no trace given


def test_eval_book_keeps_the_hourly_loads(tmp_path: Path) -> None:
    path = tmp_path / "e.json"
    p_a = np.arange(2 * 24 * 2, dtype=float).reshape(2, 24, 2)
    append_eval(path, LOADS, [3, 9], np.ones((2, 2)), np.ones((2, 2)), (p_a, 2 * p_a))
    book = read_eval(path)
    assert book["17"].days["9"].p_a_mw == p_a[1, :, 1].tolist()
    assert book["12"].days["3"].p_tr_mw == (2 * p_a[0, :, 0]).tolist()


def test_dso_state_starts_seeded_and_round_trips(tmp_path: Path) -> None:
    first = load_state(tmp_path, seed=4)
    assert first.episode == 0 and first == load_state(tmp_path / "other", seed=4)
    rng = np.random.default_rng()
    rng.bit_generator.state = first.rng
    draw = rng.integers(0, 100, 5)
    save_state(tmp_path, DSOState(episode=3, rng=first.rng, bid_book={"x": [1.0]}))
    again = load_state(tmp_path, seed=99)
    assert again.episode == 3 and again.bid_book == {"x": [1.0]}
    rng.bit_generator.state = again.rng
    assert (rng.integers(0, 100, 5) == draw).all()


def test_results_lines_read_back_as_written(tmp_path: Path) -> None:
    grid = load_grid("ieee33")
    agent_bus = np.array([grid.bus_index(a) for a in ("12", "17")])
    inputs = hour_inputs(grid, load_profiles(), np.array([10, 200]), 18)
    hour = clear_hour(OPF(grid), grid, inputs, agent_bus, np.full((2, 2), 0.3), 0.95)
    row = hour_result("eval", 2, 18, np.array([10, 200]), hour, ["17"])
    assert row.status == ["optimal"] and row.imputed == ["17"] and row.gap < 1e-6
    assert row.cost_usd == [r.cost_usd_per_h for r in hour.results]
    path = tmp_path / "results.jsonl"
    with path.open("w") as out:
        write_result(out, row)
        write_result(out, row.model_copy(update={"t": 19}))
    assert read_results(path) == [row, row.model_copy(update={"t": 19})]
    # an evaluation row keeps the hourly trace of the figures; a training row does not
    assert row.dlmp_usd_per_mwh == hour.dlmp_usd_per_mwh.tolist()
    assert row.v_pu == [r.v_pu.tolist() for r in hour.results]
    # every bus's results (what dso/buses publishes) hold the agents' and the extremes
    assert hour.bus_vm_pu.shape == hour.bus_dlmp_usd_per_mwh.shape == (2, grid.n_bus)
    assert (hour.bus_dlmp_usd_per_mwh[:, agent_bus] == hour.dlmp_usd_per_mwh).all()
    assert (hour.bus_ci_t_per_mwh[:, agent_bus] == hour.ci_t_per_mwh).all()
    assert (hour.bus_vm_pu.min(axis=1) == hour.v_pu_min).all()
    train = hour_result("train", 2, 18, np.array([10, 200]), hour, [])
    assert train.v_pu is None and train.dlmp_usd_per_mwh is None and train.ci_t_per_mwh is None
