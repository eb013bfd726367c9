"""Networks and assets: what load_grid reads and derives (dso_service.grid)."""

from __future__ import annotations

import numpy as np
import pandapower as pp
import pandapower.networks as pn
import pytest

from dso_service.grid import load_grid

AGENTS = {
    "ieee33": ["12", "17", "19", "22", "25"],
    "ieee123": ["11", "24", "33", "39", "51", "66", "75", "83", "96", "113"],
}


@pytest.mark.parametrize("name", ["ieee33", "ieee123"])
def test_radial_and_oriented_away_from_the_substation(name: str) -> None:
    g = load_grid(name)
    assert g.n_line == g.n_bus - 1
    incoming = np.bincount(g.to_bus, minlength=g.n_bus)
    assert incoming[0] == 0 and (incoming[1:] == 1).all()
    depth = np.full(g.n_bus, -1)
    depth[0] = 0
    for _ in range(g.n_bus):  # every bus reachable from 0 by following from -> to
        for f, t in zip(g.from_bus, g.to_bus, strict=True):
            if depth[f] >= 0 and depth[t] < 0:
                depth[t] = depth[f] + 1
    assert (depth >= 0).all()
    assert g.bus_names[0] == ("0" if name == "ieee33" else "150")
    for b in AGENTS[name]:
        assert g.bus_names[g.bus_index(b)] == b


def test_ieee33_matches_case33bw() -> None:
    g = load_grid("ieee33")
    ref = pn.case33bw()
    assert g.n_bus == 33 and g.bus_names == [str(i) for i in range(33)]
    assert g.p_load_mw.sum() == pytest.approx(3.715) and g.q_load_mvar.sum() == pytest.approx(2.3)
    z_base = 12.66**2 / g.base_mva
    live = ref.line[ref.line.in_service]
    assert len(live) == 32
    for f, t, r_ohm, x_ohm in live[["from_bus", "to_bus", "r_ohm_per_km", "x_ohm_per_km"]].values:
        (k,) = np.flatnonzero((g.from_bus == f) & (g.to_bus == t))
        assert g.r_pu[k] == pytest.approx(r_ohm / z_base, rel=1e-9)
        assert g.x_pu[k] == pytest.approx(x_ohm / z_base, rel=1e-9)
    assert np.all(g.b_pu == 0) and np.all(g.tau_from == 1) and np.all(g.tau_to == 1)


def test_ieee33_assets_follow_section_iv_and_table_i() -> None:
    g = load_grid("ieee33")
    assert [g.bus_names[b] for b in g.gen_bus] == ["1", "2", "18", "28"]
    assert g.gen_kind == ["diesel", "diesel", "gas", "gas"]
    np.testing.assert_array_equal(g.gen_a, [25.5, 25.5, 10.5, 10.5])
    np.testing.assert_array_equal(g.gen_b, [205, 205, 90, 90])
    np.testing.assert_array_equal(g.gen_c, [50, 50, 12, 12])
    np.testing.assert_array_equal(g.gen_p_max_mw, [3, 3, 1.5, 1.5])
    np.testing.assert_array_equal(g.gen_ef, [0.9, 0.9, 0.5, 0.5])
    assert [g.bus_names[b] for b in g.res_bus] == ["3", "7"] and g.res_kind == ["wind", "pv"]
    np.testing.assert_array_equal(g.res_cost, [55, 55])
    np.testing.assert_array_equal(g.res_ef, [0.1, 0.1])
    assert (g.v_min_pu, g.v_max_pu, g.p_grid_max_mw) == (0.93, 1.05, 5.0)


def test_ieee123_assets_and_capacitors() -> None:
    g = load_grid("ieee123")
    assert g.n_bus == 119
    names = [g.bus_names[b] for b in g.gen_bus]
    assert names == ["2", "8", "18", "86", "13", "47", "101"]
    assert g.gen_kind == ["diesel"] * 4 + ["gas"] * 3
    assert [g.bus_names[b] for b in g.res_bus] == ["25", "57", "76", "89", "108"]
    assert g.res_kind == ["wind"] + ["pv"] * 4
    assert g.p_load_mw.sum() == pytest.approx(3.5115, abs=1e-4)
    caps = {g.bus_names[b]: q for b, q in enumerate(g.q_shunt_mvar) if q}
    assert caps == pytest.approx({"83": 0.6, "88": 0.05, "90": 0.05, "92": 0.05})


@pytest.mark.parametrize("name", ["ieee33", "ieee123"])
def test_to_pandapower_is_the_network_alone(name: str) -> None:
    g = load_grid(name)
    net = g.to_pandapower()
    assert list(net.bus.index) == list(range(g.n_bus))
    assert list(net.bus.name.astype(str)) == g.bus_names
    assert list(net.ext_grid.bus) == [0] and net.ext_grid.vm_pu.iloc[0] == g.v_sub_pu
    for table in ("load", "sgen", "gen", "shunt"):
        assert len(net[table]) == 0
    assert len(net.line) + len(net.trafo) == g.n_line
    assert g.to_pandapower() is not net  # a fresh copy each time
    pp.runpp(net, numba=False)
    np.testing.assert_allclose(net.res_bus.vm_pu, 1.0, atol=1e-9)  # unloaded, no charging
