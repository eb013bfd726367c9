"""The fast OPF path against the cvxpy reference: the same published values to the solver's
tolerance over a few hundred hours (random, voltage floor binding, line limits binding,
degenerate, infeasible, not cleared), the same statuses, and answers that depend on neither
the worker threads nor the hours solved before."""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from deploy.scenario.model import load_scenario
from dso_service.carbon import nodal_intensity
from dso_service.feeder import Network
from dso_service.grid import Grid, load_grid
from dso_service.opf import OPF, OPFResult, OPFSolver, model_bounds
from dso_service.opf_choice import make_opf
from dso_service.opf_fast import FastOPF
from tests.grid_fixtures import CIGRE_MV, CIGRE_MV_SCENARIO

NETWORKS = [
    "ieee33",
    pytest.param("ieee123", marks=pytest.mark.integration),
    pytest.param(CIGRE_MV, id="cigre-mv"),  # a feeder brought by a scenario
]
SCENARIOS = {"ieee33": "ieee33", "ieee123": "ieee123", "cigre-mv": CIGRE_MV_SCENARIO}
# Largest relative difference (max |fast - ref| / max |ref| over the buses, as lcdm verify
# measures it) allowed per published field, about 5x the largest measured over these hours
# (ieee33 / ieee123: DLMP 1.8e-5 / 2.0e-5, V 3.8e-6 / 6.9e-6, dispatch 2.7e-5 / 3.0e-5, cost
# 2e-8 / 6e-8, CI 6.2e-5 / 7.9e-5). 1e-6 is out of reach at the reference's tolerances: its own
# block of 8 hours differs from its hour-by-hour answers as much (docs/experiments.md#fast-opf).
TOL = {"dlmp": 1e-4, "v": 5e-5, "dispatch": 2e-4, "cost": 1e-6, "ci": 5e-4}
# (load scale at which the voltage floor binds, load scale at which the hour is infeasible
# even with shedding, share of the random renewable availability kept in the floor's hours:
# on cigre-mv the wind at bus 7 lifts feeder 1 off the floor, so there are none)
STRESS = {"ieee33": (1.3, 6.0, 1.0), "ieee123": (3.9, 12.0, 1.0), "cigre-mv": (1.05, 4.0, 0.0)}


@dataclass(frozen=True)
class Case:
    kind: str
    grid: Grid
    args: tuple[np.ndarray, ...]  # solve_batch's arguments of E hours


def _hours(
    g: Grid,
    rng: np.random.Generator,
    n: int,
    scale: tuple[float, float] = (0.5, 1.1),
    price: tuple[float, float] = (20.0, 200.0),
) -> tuple[np.ndarray, ...]:
    s = rng.uniform(*scale, (n, g.n_bus))
    avail = rng.uniform(0.0, 1.0, (n, g.n_res)) * g.res_capacity_mw
    price_usd, ci = rng.uniform(*price, n), rng.uniform(0.3, 0.7, n)
    return g.p_load_mw * s, g.q_load_mvar * s, avail, price_usd, ci


def cases(name: Network, n_random: int = 200) -> list[Case]:
    """Blocks of 8 hours of each kind (the reference clears each block in one call)."""
    g = load_grid(name)
    heavy, infeasible, res = STRESS[g.name]
    rng = np.random.default_rng(18)
    out = [Case("random", g, _hours(g, rng, 8)) for _ in range(n_random // 8)]
    p, q, avail, price, ci = _hours(g, rng, 8, (heavy * 0.98, heavy * 1.02), (55, 65))
    out.append(Case("voltage floor", g, (p, q, avail * res, price, ci)))
    i_max = g.i_max_pu.copy()
    i_max[g.from_bus == 0] *= 0.2  # the substation's lines at a fifth, the import cheap
    lines = replace(g, i_max_pu=i_max)
    out.append(Case("line limits", lines, _hours(lines, rng, 8, (0.9, 1.1), (20, 40))))
    k_re = float(g.res_cost_usd_per_mwh[0])  # a price equal to the RES cost: ties the sources
    p, q, avail, price, ci = _hours(g, rng, 8, price=(k_re, k_re))
    avail[:4] = 0.0  # no renewable output at all
    p[4:, ::3] = q[4:, ::3] = 0.0  # every third bus without load
    out.append(Case("degenerate", g, (p, q, avail, price, ci)))
    out.append(Case("infeasible", g, _hours(g, rng, 2, (infeasible, infeasible))))
    p, q, avail, price, ci = _hours(g, rng, 2)
    price[1] = np.nan
    out.append(Case("not cleared", g, (p, q, avail, price, ci)))
    return out


@cache
def paths(g: Grid) -> tuple[OPF, FastOPF]:
    return OPF(g), FastOPF(g, threads=2)


def published(g: Grid, r: OPFResult, agent_bus: np.ndarray) -> dict[str, np.ndarray]:
    """What the DSO publishes or logs of an hour: the DLMP and voltage of every bus, the
    active dispatch (DG, RES, import, shedding) with its cost, and the carbon intensity at
    the agent buses. (Not at every bus: a bus whose throughput is within the solver's noise
    of the carbon flow's 1e-9 MW threshold, e.g. a substation importing nothing, takes one
    intensity or another by that noise, on either path and between the reference's own
    answers.)"""
    dispatch = np.concatenate([r.gen_p_mw, r.res_p_mw, [r.p_grid_mw], r.shed_mw])
    return {
        "dlmp": r.dlmp_usd_per_mwh,
        "v": r.v_pu,
        "dispatch": dispatch,
        "cost": np.array([r.cost_usd_per_h]),
        "ci": nodal_intensity(g, r)[agent_bus],
    }


def rel(got: np.ndarray, ref: np.ndarray) -> float:
    scale = float(np.max(np.abs(ref)))
    return float(np.max(np.abs(got - ref))) / scale


@pytest.mark.parametrize("name", NETWORKS)
def test_the_fast_path_publishes_the_references_values(name: Network) -> None:
    worst: dict[str, float] = {}
    g = load_grid(name)
    agent_bus = np.array([g.bus_index(a) for a in load_scenario(SCENARIOS[g.name]).agent_ids])
    statuses: dict[str, set[str]] = {}
    binding = {"voltage floor": 0, "line limits": 0}  # hours where that limit binds
    for case in cases(name):
        ref, fast = paths(case.grid)
        for a, b in zip(ref.solve_batch(*case.args), fast.solve_batch(*case.args), strict=True):
            assert b.status == a.status, case.kind
            statuses.setdefault(case.kind, set()).add(a.status)
            if a.status != "optimal":
                assert np.isnan(b.dlmp_usd_per_mwh).all() and np.isnan(b.v_pu).all()
                continue
            if case.kind == "voltage floor":
                binding["voltage floor"] += a.v_pu.min() < case.grid.v_min_pu + 1e-5
            if case.kind == "line limits":
                binding["line limits"] += np.max(a.i_sq_pu / case.grid.i_max_pu**2) > 1 - 1e-4
            pa, pb = published(case.grid, a, agent_bus), published(case.grid, b, agent_bus)
            for field, tol in TOL.items():
                d = rel(pb[field], pa[field])
                assert d <= tol, (case.kind, field, d)
                worst[field] = max(worst.get(field, 0.0), d)
    assert binding == {"voltage floor": 8, "line limits": 8}
    assert statuses["random"] == {"optimal"}
    assert statuses["infeasible"] == {"solver_error: infeasible"}
    assert statuses["not cleared"] == {"solver_error: non-finite input price"}
    print(g.name, {k: f"{v:.1e}" for k, v in worst.items()})


def test_a_solver_without_an_answer_reports_the_references_status() -> None:
    g = load_grid("ieee33")
    opts = {"max_iter": 3}
    args = _hours(g, np.random.default_rng(0), 2)
    for opf in (OPF(g, opts), FastOPF(g, opts=opts)):
        assert [r.status for r in opf.solve_batch(*args)] == ["solver_error: user_limit"] * 2


def test_an_infeasible_day_fails_alone_on_both_paths() -> None:
    """One infeasible day in a block: the reference re-clears the block day by day, so on
    both paths that day alone fails and the others clear, to the same prices."""
    g = load_grid("ieee33")
    rng = np.random.default_rng(1)
    good, bad = _hours(g, rng, 3), _hours(g, rng, 1, (6.0, 6.0))
    mixed = tuple(np.concatenate([a, b]) for a, b in zip(good, bad, strict=True))
    ref, fast = paths(g)
    by_ref, by_fast = ref.solve_batch(*mixed), fast.solve_batch(*mixed)
    for results in (by_ref, by_fast):
        assert [r.status for r in results] == ["optimal"] * 3 + ["solver_error: infeasible"]
    for r, f in zip(by_ref[:3], by_fast[:3], strict=True):
        scale = np.abs(r.dlmp_usd_per_mwh).max()
        assert np.abs(r.dlmp_usd_per_mwh - f.dlmp_usd_per_mwh).max() <= 1e-4 * scale


def _same(a: list[OPFResult], b: list[OPFResult]) -> None:
    for x, y in zip(a, b, strict=True):
        assert x.status == y.status
        for field in ("dlmp_usd_per_mwh", "v_pu", "gen_p_mw", "res_p_mw", "p_from_mw"):
            np.testing.assert_array_equal(getattr(x, field), getattr(y, field))


def test_answers_depend_on_neither_threads_nor_history() -> None:
    """Bit for bit: one thread or two, a fresh solver or one that cleared other hours first
    (the reference's cvxpy solver cache keeps the first hour's equilibration, so its last
    digits depend on what it solved first)."""
    g = load_grid("ieee33")
    rng = np.random.default_rng(2)
    first, args = _hours(g, rng, 5), _hours(g, rng, 6)
    alone = FastOPF(g, threads=1).solve_batch(*args)
    used = FastOPF(g, threads=2)
    used.solve_batch(*first)
    _same(used.solve_batch(*args), alone)
    _same([FastOPF(g).solve(*h) for h in zip(*args, strict=True)], alone)


def test_make_opf_builds_each_path_and_names_a_bad_one() -> None:
    g = load_grid("ieee33")
    assert isinstance(make_opf(g), FastOPF)
    assert isinstance(make_opf(g, "reference"), OPF)
    assert isinstance(make_opf(g, "fast", 1), OPFSolver)
    with pytest.raises(ValueError, match="opf: 'cvxpy' is not one of fast, reference"):
        make_opf(g, "cvxpy")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="threads: 0"):
        FastOPF(g, threads=0)


def test_hours_the_first_solve_leaves_inaccurate_are_cleared_by_the_retry() -> None:
    """Three hours of an ieee123 evaluation (an untrained team's bids on the test days) on
    which the persistent solver, and a fresh one with the reference's settings, stop at
    ``optimal_inaccurate`` (the reference leaves two of them not cleared): the retry with
    shorter steps (``RETRY_SETTINGS``) clears all three."""
    g = load_grid("ieee123")
    hard = np.load(Path(__file__).parent / "data" / "opf_hard_hours_ieee123.npz")
    args = tuple(hard[k] for k in ("p_load_mw", "q_load_mvar", "res_avail_mw"))
    args += (hard["price_usd_per_mwh"], hard["grid_ci_t_per_mwh"])
    fast = FastOPF(g)
    prog = fast.program
    for e in range(3):
        bounds = model_bounds(g, *(a[e : e + 1] for a in args[:3]))
        theta = prog.theta({**{k: a[0] for k, a in bounds.items()}, "price": args[3][e : e + 1]})
        first = prog.new_solver()
        first.update(q=prog.q(theta), A=prog.a_values(theta), b=prog.b(theta))
        assert str(first.solve().status) == "AlmostSolved"
    assert [r.status for r in fast.solve_batch(*args)] == ["optimal"] * 3
