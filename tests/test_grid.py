"""Networks and assets: what load_grid reads and derives (dso_service.grid)."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from dataclasses import fields
from importlib.resources import files
from pathlib import Path

import numpy as np
import pandapower as pp
import pandapower.networks as pn
import pandas as pd
import pytest

from dso_service.assets import AssetFile
from dso_service.grid import Grid, build_grid, load_grid
from dso_service.opf import OPF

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
    np.testing.assert_array_equal(g.gen_a_usd_per_mw2h, [25.5, 25.5, 10.5, 10.5])
    np.testing.assert_array_equal(g.gen_b_usd_per_mwh, [205, 205, 90, 90])
    np.testing.assert_array_equal(g.gen_c_usd_per_h, [50, 50, 12, 12])
    np.testing.assert_array_equal(g.gen_p_max_mw, [3, 3, 1.5, 1.5])
    np.testing.assert_array_equal(g.gen_ef_t_per_mwh, [0.9, 0.9, 0.5, 0.5])
    assert [g.bus_names[b] for b in g.res_bus] == ["3", "7"] and g.res_kind == ["wind", "pv"]
    np.testing.assert_array_equal(g.res_cost_usd_per_mwh, [55, 55])
    np.testing.assert_array_equal(g.res_ef_t_per_mwh, [0.1, 0.1])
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


def _tapped_feeder() -> pp.pandapowerNet:
    """20 kV substation, a 20/10 kV transformer at tap +2 (2.5 % steps, hv side), a 10 kV
    feeder of three lines with loads and a capacitor."""
    net = pp.create_empty_network(sn_mva=10.0)
    buses = [pp.create_bus(net, vn_kv=20.0, name="sub")]
    buses += [pp.create_bus(net, vn_kv=10.0, name=f"n{k}") for k in range(1, 5)]
    pp.create_ext_grid(net, buses[0], vm_pu=1.0)
    pp.create_transformer_from_parameters(
        net, buses[0], buses[1], sn_mva=10.0, vn_hv_kv=20.0, vn_lv_kv=10.0, vkr_percent=0.5,
        vk_percent=6.0, pfe_kw=0.0, i0_percent=0.0, tap_side="hv", tap_neutral=0, tap_min=-5,
        tap_max=5, tap_step_percent=2.5, tap_pos=2, tap_changer_type="Ratio",
    )  # fmt: skip
    for a, b in zip(buses[1:-1], buses[2:], strict=True):
        pp.create_line_from_parameters(
            net, a, b, length_km=2.0, r_ohm_per_km=0.3, x_ohm_per_km=0.35, c_nf_per_km=0.0,
            max_i_ka=0.4,
        )  # fmt: skip
    for b, p in zip(buses[2:], [1.0, 0.8, 1.2], strict=True):
        pp.create_load(net, b, p_mw=p, q_mvar=0.4 * p)
    pp.create_shunt(net, buses[3], q_mvar=-0.3)
    return net


def test_fixed_tap_transformer_matches_ac_power_flow() -> None:
    """A tapped transformer enters the OPF as a series branch with the squared voltage of its
    tapped side scaled by 1/tap^2; the OPF's voltages then match runpp's."""
    assets = AssetFile.model_validate(
        {
            **tomllib.loads((files("dso_service") / "assets" / "ieee33.toml").read_text()),
            "network": "tapped",
            "gen": [{"bus": "n4", "kind": "gas"}],
            "res": [],
        }
    )
    g = build_grid("tapped", _tapped_feeder(), assets)
    (k,) = np.flatnonzero(g.from_bus == 0)  # the transformer (branches: lines, then trafos)
    assert g.n_line == 4 and k == 3 and g.tau_from[k] == pytest.approx(1 / 1.05**2)
    assert np.all(g.tau_to == 1) and np.all(g.tau_from[:3] == 1)
    assert g.q_shunt_mvar[3] == pytest.approx(0.3)
    r = OPF(g).solve(g.p_load_mw, g.q_load_mvar, np.zeros(0), 150.0, 0.5)
    assert r.status == "optimal" and r.gap_pu < 1e-6 and r.gen_p_mw[0] > 0.1
    net = g.to_pandapower()
    assert len(net.trafo) == 1 and net.trafo.tap_pos.iloc[0] == 2
    for b in range(g.n_bus):
        pp.create_sgen(net, b, p_mw=r.p_inj_mw[b], q_mvar=r.q_inj_mvar[b])
    pp.runpp(net, numba=False, tolerance_mva=1e-10)
    np.testing.assert_allclose(net.res_bus.vm_pu.to_numpy(), r.v_pu, atol=1e-5)
    assert net.res_ext_grid.p_mw.iloc[0] == pytest.approx(r.p_grid_mw, abs=1e-5)


@pytest.mark.parametrize("name", ["ieee33", "ieee123"])
def test_the_cached_grid_is_the_one_pandapower_builds_and_loads_without_it(
    name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("LCDM_CACHE_DIR", str(tmp_path))
    load_grid.cache_clear()
    try:
        built = load_grid(name)  # a miss: built from pandapower, then written
        assert [p.name.split("-")[0] for p in tmp_path.iterdir()] == [name]
        load_grid.cache_clear()
        code = (
            "import sys; from dso_service.grid import load_grid; "
            f"g = load_grid({name!r}); print(g.n_bus, 'pandapower' in sys.modules)"
        )
        env = {**os.environ, "LCDM_CACHE_DIR": str(tmp_path)}
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
        ).stdout.split()
        assert out == [str(built.n_bus), "False"]  # a DSO start reads the cache, not pandapower
        cached = load_grid(name)
        for f in fields(Grid):
            if f.name.startswith("_"):
                continue
            a, b = getattr(cached, f.name), getattr(built, f.name)
            assert type(a) is type(b), f.name
            if isinstance(a, np.ndarray):
                assert a.dtype == b.dtype and np.array_equal(a, b) and not a.flags.writeable
            else:
                assert a == b, f.name
        assert cached.bus_index(built.bus_names[-1]) == built.n_bus - 1
        pd.testing.assert_frame_equal(cached.to_pandapower().line, built.to_pandapower().line)
    finally:
        load_grid.cache_clear()


def test_an_edited_asset_file_misses_the_cache(tmp_path: Path) -> None:
    from dso_service.grid import _inputs_digest

    before = _inputs_digest("ieee33")
    asset = files("dso_service") / "assets" / "ieee33.toml"
    text = asset.read_text()
    Path(str(asset)).write_text(text + "\n# edited\n")
    try:
        assert _inputs_digest("ieee33") != before
    finally:
        Path(str(asset)).write_text(text)
    assert _inputs_digest("ieee33") == before
