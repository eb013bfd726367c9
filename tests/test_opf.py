"""SOCP DistFlow OPF (8)-(18): relaxation exactness, AC physics, DLMP, batching, failures."""

from __future__ import annotations

import warnings
from collections.abc import Iterable

import numpy as np
import pandapower as pp
import pytest

from dso_service.feeder import Network
from dso_service.grid import Grid, load_grid
from dso_service.opf import OPFResult
from tests.grid_fixtures import CIGRE_MV, Hours, opf_for, sample_day, stack

# the ieee123 cases take most of this module's time: integration lane (pyproject markers);
# cigre-mv is a feeder brought by a scenario (examples/cigre_mv), not one in the repository
NETWORKS = [
    "ieee33",
    pytest.param("ieee123", marks=pytest.mark.integration),
    pytest.param(CIGRE_MV, id="cigre-mv"),
]
AGENTS = {
    "ieee33": ["12", "17", "19", "22", "25"],
    "ieee123": ["11", "24", "33", "39", "51", "66", "75", "83", "96", "113"],
    "cigre-mv": ["4", "10", "14"],
}
# Stress hours in which the voltage floor binds without shedding (found by scanning load scale).
# (load scale, price $/MWh, renewable availability as a share of capacity)
HEAVY = {"ieee33": (1.3, 60.0, 0.5), "ieee123": (3.9, 60.0, 0.0), "cigre-mv": (1.05, 60.0, 0.0)}


def uniform_hour(g: Grid, scale: float, price: float, res_level: float) -> Hours:
    return Hours(
        g.p_load_mw[None] * scale,
        g.q_load_mvar[None] * scale,
        g.res_capacity_mw[None] * res_level,
        np.array([price]),
        np.array([0.5]),
    )


@pytest.mark.parametrize("name", NETWORKS)
def test_relaxation_is_exact_on_20_days(name: Network) -> None:
    opf = opf_for(name)
    results = [r for d in range(20) for r in opf.solve_batch(*sample_day(opf.grid, d).args())]
    assert len(results) == 480
    assert all(r.status == "optimal" for r in results)
    assert max(r.gap_pu for r in results) <= 1e-6


@pytest.mark.parametrize("name", NETWORKS)
def test_ac_power_flow_reproduces_opf_voltages(name: Network) -> None:
    opf = opf_for(name)
    g = opf.grid
    for k in range(10):
        hour = sample_day(g, 100 + k)
        r = opf.solve(*hour.hour((5 + 7 * k) % 24))
        assert r.status == "optimal"
        net = _ac_power_flow(g.to_pandapower(), r, range(g.n_bus))
        # required 1e-3 pu; an exact relaxation of DistFlow is the AC solution (measured ~1e-9)
        np.testing.assert_allclose(net.res_bus.vm_pu.to_numpy(), r.v_pu, rtol=0, atol=1e-6)
        assert net.res_ext_grid.p_mw.iloc[0] == pytest.approx(r.p_grid_mw, abs=1e-5)
        assert net.res_ext_grid.q_mvar.iloc[0] == pytest.approx(r.q_grid_mvar, abs=1e-5)
        loss = net.res_line.pl_mw.sum() + net.res_trafo.pl_mw.sum()
        assert loss == pytest.approx(r.loss_mw.sum(), abs=1e-4)


def _ac_power_flow(net: pp.pandapowerNet, r: OPFResult, buses: Iterable[int]) -> pp.pandapowerNet:
    """pandapower's AC power flow of ``net`` with the OPF's net injections of the hour as
    sgens (grid bus k at ``net`` bus ``buses[k]``), solved to 1e-10 MVA."""
    for k, b in enumerate(buses):
        if r.p_inj_mw[k] or r.q_inj_mvar[k]:
            pp.create_sgen(net, b, p_mw=r.p_inj_mw[k], q_mvar=r.q_inj_mvar[k])
    pp.runpp(net, numba=False, tolerance_mva=1e-10)
    return net


def test_cigre_mv_as_pandapower_builds_it_reproduces_opf_voltages() -> None:
    """The feeder brought by a scenario against pandapower's AC power flow of the network as
    pandapower.networks builds it (its own bus indices, open switches, 30 deg transformers),
    not the DSO's converted copy (which gives each line left energised from one end by an open
    switch a stub bus, and names buses by index)."""
    import pandapower.networks as pn

    opf = opf_for(CIGRE_MV)
    g = opf.grid
    for k in range(4):
        r = opf.solve(*sample_day(g, 200 + k).hour(6 + 4 * k))
        assert r.status == "optimal"
        net = pn.create_cigre_network_mv(with_der=False)
        net.load = net.load.iloc[0:0]
        ours = [k for k, b in enumerate(g.bus_names) if b.isdigit()]  # not the stubs
        assert len(ours) == len(net.bus) and g.n_bus == len(ours) + 3
        assert not r.p_inj_mw[g.n_bus - 3 :].any() and not r.q_inj_mvar[g.n_bus - 3 :].any()
        _ac_power_flow(net, r, [int(b) if b.isdigit() else 0 for b in g.bus_names])
        v = net.res_bus.vm_pu.loc[[int(g.bus_names[k]) for k in ours]].to_numpy()
        np.testing.assert_allclose(v, r.v_pu[ours], rtol=0, atol=1e-6)
        assert net.res_ext_grid.p_mw.iloc[0] == pytest.approx(r.p_grid_mw, abs=1e-5)
        assert net.res_ext_grid.q_mvar.iloc[0] == pytest.approx(r.q_grid_mvar, abs=1e-5)


def _finite_difference(name: Network, hour: Hours, base: OPFResult, dp: float = 1e-3) -> None:
    """Central difference of the optimal cost in each agent bus's load vs its DLMP."""
    opf = opf_for(name)
    g = opf.grid
    buses = [g.bus_index(b) for b in AGENTS[g.name]]
    p = np.repeat(hour.p_load_mw, 2 * len(buses), axis=0)
    for j, b in enumerate(buses):
        p[2 * j, b] += dp
        p[2 * j + 1, b] -= dp
    rep = lambda a: np.repeat(a, 2 * len(buses), axis=0)  # noqa: E731
    res = opf.solve_batch(
        p,
        rep(hour.q_load_mvar),
        rep(hour.res_avail_mw),
        rep(hour.price_usd_per_mwh),
        rep(hour.grid_ci_t_per_mwh),
    )
    assert all(r.status == "optimal" for r in res)
    for j, b in enumerate(buses):
        fd = (res[2 * j].cost_usd_per_h - res[2 * j + 1].cost_usd_per_h) / (2 * dp)
        assert fd == pytest.approx(base.dlmp_usd_per_mwh[b], rel=0.01, abs=0.05), (
            g.bus_names[b],
            fd,
        )


@pytest.mark.parametrize("name", NETWORKS)
def test_dlmp_is_the_marginal_cost_of_load(name: Network) -> None:
    opf = opf_for(name)
    g = opf.grid
    day = sample_day(g, 7)
    for e in (3, 11, 18):
        hour = Hours(*(a[e : e + 1] for a in day.args()))
        base = opf.solve_batch(*hour.args())[0]
        _finite_difference(name, hour, base)
    heavy = uniform_hour(g, *HEAVY[g.name])
    base = opf.solve_batch(*heavy.args())[0]
    assert base.v_pu.min() == pytest.approx(g.v_min_pu, abs=1e-6)  # the voltage floor binds
    assert base.shed_mw.sum() < 1e-6
    assert np.ptp(base.dlmp_usd_per_mwh) > 10.0  # and separates the prices
    _finite_difference(name, heavy, base)


def _ac_opf(g: Grid, hour: Hours) -> pp.pandapowerNet:
    """pandapower's AC OPF (pypower interior point) of the same hour with the same costs and
    limits: units as controllable sgens (renewables at unity power factor), the substation
    voltage pinned by its bus limits, the grid import bounded and priced like (8), (11)."""
    p, q, avail, price, _ = hour.hour(0)
    net = g.to_pandapower()
    net.bus["min_vm_pu"] = g.v_min_pu
    net.bus["max_vm_pu"] = g.v_max_pu
    net.bus.loc[0, ["min_vm_pu", "max_vm_pu"]] = g.v_sub_pu
    for b in np.flatnonzero(p != 0):
        pp.create_load(net, b, p_mw=p[b], q_mvar=q[b])
    for k in range(g.n_gen):
        s = pp.create_sgen(
            net,
            g.gen_bus[k],
            p_mw=0.0,
            controllable=True,
            min_p_mw=g.gen_p_min_mw[k],
            max_p_mw=g.gen_p_max_mw[k],
            min_q_mvar=g.gen_q_min_mvar[k],
            max_q_mvar=g.gen_q_max_mvar[k],
        )
        pp.create_poly_cost(
            net,
            s,
            "sgen",
            cp0_eur=g.gen_c_usd_per_h[k],
            cp1_eur_per_mw=g.gen_b_usd_per_mwh[k],
            cp2_eur_per_mw2=g.gen_a_usd_per_mw2h[k],
        )
    for k in range(g.n_res):
        s = pp.create_sgen(
            net,
            g.res_bus[k],
            p_mw=0.0,
            controllable=True,
            min_p_mw=0.0,
            max_p_mw=avail[k],
            min_q_mvar=0.0,
            max_q_mvar=0.0,
        )
        pp.create_poly_cost(net, s, "sgen", cp1_eur_per_mw=g.res_cost_usd_per_mwh[k])
    net.ext_grid["min_p_mw"] = 0.0
    net.ext_grid["max_p_mw"] = g.p_grid_max_mw
    net.ext_grid["min_q_mvar"] = -50.0
    net.ext_grid["max_q_mvar"] = 50.0
    pp.create_poly_cost(net, 0, "ext_grid", cp1_eur_per_mw=price)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pp.runopp(net, numba=False)
    return net


@pytest.mark.parametrize(("scale", "binding"), [(1.0, False), (1.3, True)])
def test_dlmp_matches_pandapower_ac_opf(scale: float, binding: bool) -> None:
    """Same model on both sides (no limit on line currents binds; shedding stays zero, which
    pandapower's OPF does not have), so the exact SOCP must reproduce the AC OPF's prices."""
    g = load_grid("ieee33")
    hour = uniform_hour(g, scale, 60.0, 0.5)
    r = opf_for("ieee33").solve(*hour.hour(0))
    net = _ac_opf(g, hour)
    assert r.status == "optimal" and r.shed_mw.sum() < 1e-6
    assert bool(r.v_pu.min() - g.v_min_pu < 1e-6) == binding
    assert bool(net.res_bus.vm_pu.min() - g.v_min_pu < 1e-6) == binding
    lam = net.res_bus.lam_p.to_numpy()
    np.testing.assert_allclose(r.dlmp_usd_per_mwh, lam, rtol=5e-3)
    assert r.cost_usd_per_h == pytest.approx(net.res_cost, rel=1e-5)
    np.testing.assert_allclose(r.v_pu, net.res_bus.vm_pu, atol=1e-5)


@pytest.mark.parametrize("name", NETWORKS)
def test_batch_equals_single_solves(name: Network) -> None:
    """E = 16 hours in one block problem give the single-hour answers. Clarabel stops at a
    1e-7 duality gap, so primal values and duals agree to ~1e-5 (powers to ~1e-5 pu: 1e-4 MW
    on 10 MVA) and the cost to 1e-6."""
    opf = opf_for(name)
    mw = 1e-5 * opf.grid.base_mva
    hours = stack([sample_day(opf.grid, 40), sample_day(opf.grid, 41)])
    hours = Hours(*(a[4:20] for a in hours.args()))
    batch = opf.solve_batch(*hours.args())
    assert len(batch) == 16
    for e, rb in enumerate(batch):
        rs = opf.solve(*hours.hour(e))
        assert rb.status == rs.status == "optimal"
        assert rb.cost_usd_per_h == pytest.approx(rs.cost_usd_per_h, rel=1e-6)
        np.testing.assert_allclose(rb.v_pu, rs.v_pu, atol=5e-5)
        np.testing.assert_allclose(rb.dlmp_usd_per_mwh, rs.dlmp_usd_per_mwh, rtol=5e-5)
        np.testing.assert_allclose(rb.gen_p_mw, rs.gen_p_mw, atol=mw)
        np.testing.assert_allclose(rb.p_from_mw, rs.p_from_mw, atol=mw)


def test_shedding_keeps_an_overloaded_hour_feasible_at_voll() -> None:
    """KKT of the shedding slack 0 <= shed <= load: a partly shed bus prices at VOLL, a wholly
    shed one at VOLL or above (its balance dual; an extra MW there would be shed too)."""
    g = load_grid("ieee33")
    load = g.p_load_mw * 1.6
    r = opf_for("ieee33").solve(*uniform_hour(g, 1.6, 60.0, 0.0).hour(0))
    assert r.status == "optimal"
    assert r.v_pu.min() == pytest.approx(g.v_min_pu, abs=1e-6)
    assert (r.shed_mw >= -1e-9).all() and (r.shed_mw <= load + 1e-9).all()
    partly = (r.shed_mw > 1e-4) & (r.shed_mw < load - 1e-4)
    wholly = (r.shed_mw >= load - 1e-4) & (load > 0)
    assert partly.any() and wholly.any()
    np.testing.assert_allclose(r.dlmp_usd_per_mwh[partly], g.voll_usd_per_mwh, rtol=1e-4)
    assert (r.dlmp_usd_per_mwh[wholly] >= g.voll_usd_per_mwh * (1 - 1e-4)).all()
    assert (r.dlmp_usd_per_mwh[r.shed_mw < 1e-6] <= g.voll_usd_per_mwh * (1 + 1e-4)).all()


def test_injections_balance_supply_and_losses() -> None:
    g = load_grid("ieee33")
    r = opf_for("ieee33").solve(*sample_day(g, 3).hour(12))
    assert r.p_grid_mw + r.p_inj_mw.sum() == pytest.approx(r.loss_mw.sum(), abs=1e-6)
    served = r.p_load_mw - r.shed_mw
    supply = r.gen_p_mw.sum() + r.res_p_mw.sum()
    assert r.p_inj_mw.sum() == pytest.approx(supply - served.sum(), abs=1e-9)
    pg = r.gen_p_mw
    expected = (g.gen_a_usd_per_mw2h * pg**2 + g.gen_b_usd_per_mwh * pg + g.gen_c_usd_per_h).sum()
    expected += (
        (g.res_cost_usd_per_mwh * r.res_p_mw).sum()
        + r.price_usd_per_mwh * r.p_grid_mw
        + g.voll_usd_per_mwh * r.shed_mw.sum()
    )
    assert r.cost_usd_per_h == pytest.approx(expected, rel=1e-12)


def test_failure_is_a_status_not_an_exception() -> None:
    g = load_grid("ieee33")
    p = g.p_load_mw.copy()
    p[5] = np.nan
    r = opf_for("ieee33").solve(p, g.q_load_mvar, g.res_capacity_mw, 50.0, 0.4)
    assert r.status.startswith("solver_error") and "p_load_mw" in r.status
    assert np.isnan(r.dlmp_usd_per_mwh).all() and np.isnan(r.cost_usd_per_h)
    ok = opf_for("ieee33").solve(g.p_load_mw, g.q_load_mvar, g.res_capacity_mw, 50.0, 0.4)
    assert ok.status == "optimal"  # the OPF is still usable afterwards
    with pytest.raises(ValueError, match="shapes"):
        opf_for("ieee33").solve(g.p_load_mw[:-1], g.q_load_mvar, g.res_capacity_mw, 50.0, 0.4)


def test_gap_exposes_an_inexact_relaxation_at_a_free_grid() -> None:
    """At a wholesale price of 0 losses cost nothing, the relaxation may dissipate power in
    fictitious losses, and the reported gap shows it (the exactness above is not vacuous)."""
    g = load_grid("ieee33")
    r = opf_for("ieee33").solve(*uniform_hour(g, 0.5, 0.0, 0.0).hour(0))
    assert r.status == "optimal" and r.gap_pu > 1e-3
