"""Networks and assets: what load_grid reads and derives (dso_service.grid)."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from collections.abc import Callable
from dataclasses import fields
from importlib.resources import files
from pathlib import Path

import numpy as np
import pandapower as pp
import pandapower.networks as pn
import pandas as pd
import pytest

from dso_service.assets import AssetFile
from dso_service.feeder import Feeder, Network, feeder_of
from dso_service.grid import Grid, build_grid, load_grid
from dso_service.opf import OPF
from tests.grid_fixtures import CIGRE_MV, CIGRE_MV_SCENARIO

AGENTS = {
    "ieee33": ["12", "17", "19", "22", "25"],
    "ieee123": ["11", "24", "33", "39", "51", "66", "75", "83", "96", "113"],
    "cigre-mv": ["4", "10", "14"],
}
NETWORKS = ["ieee33", "ieee123", pytest.param(CIGRE_MV, id="cigre-mv")]


@pytest.mark.parametrize("name", NETWORKS)
def test_radial_and_oriented_away_from_the_substation(name: Network) -> None:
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
    assert g.bus_names[0] == {"ieee33": "0", "ieee123": "150", "cigre-mv": "0"}[g.name]
    for b in AGENTS[g.name]:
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


@pytest.mark.parametrize("name", NETWORKS)
def test_the_cached_grid_is_the_one_pandapower_builds_and_loads_without_it(
    name: Network, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("LCDM_CACHE_DIR", str(tmp_path))
    load_grid.cache_clear()
    try:
        built = load_grid(name)  # a miss: built from pandapower, then written
        assert [p.name.rsplit("-", 1)[0] for p in tmp_path.iterdir()] == [built.name]
        load_grid.cache_clear()
        arg = (
            repr(name)
            if isinstance(name, str)
            else f"Feeder.model_validate_json({name.model_dump_json()!r})"
        )
        code = (
            "import sys; from dso_service.grid import load_grid; "
            "from dso_service.feeder import Feeder; "
            f"g = load_grid({arg}); print(g.n_bus, 'pandapower' in sys.modules)"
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


def test_the_digest_covers_every_input_of_a_feeder(tmp_path: Path) -> None:
    """An edited asset value, other function arguments, another switch state, another bus
    naming or an edited network file each miss the cache; the same inputs hit it."""
    import pandapower as pp

    from dso_service.grid import _inputs_digest

    base = _inputs_digest(feeder_of("ieee33"))
    assert _inputs_digest(feeder_of("ieee33")) == base
    ieee33 = feeder_of("ieee33")
    voll = ieee33.assets.model_copy(update={"voll_usd_per_mwh": 999.0})
    assert _inputs_digest(ieee33.model_copy(update={"assets": voll})) != base
    digests = {_inputs_digest(CIGRE_MV)}
    for update in (
        {"kwargs": {"with_der": False, "dummy": 1}},
        {"switches": {"S1": "open", "S2": "open"}},
        {"bus_names": "name"},
    ):
        digests.add(_inputs_digest(CIGRE_MV.model_copy(update=update)))
    assert len(digests) == 4
    net = pn.create_cigre_network_mv(with_der=False)
    path = tmp_path / "cigre.json"
    pp.to_json(net, str(path))
    from_file = CIGRE_MV.model_copy(update={"source": str(path), "kwargs": {}})
    before = _inputs_digest(from_file)
    net.line.loc[0, "length_km"] *= 1.01
    pp.to_json(net, str(path))
    assert _inputs_digest(from_file) != before


def test_a_feeder_from_a_json_file_is_the_one_from_its_function(tmp_path: Path) -> None:
    """A scenario naming the CIGRE MV network saved as pandapower JSON (beside it, by a relative
    path) builds the same grid as the one naming pandapower's function (JSON keeps floats to
    their last bit or so)."""
    pp.to_json(pn.create_cigre_network_mv(with_der=False), str(tmp_path / "cigre.json"))
    table = {**tomllib.loads(CIGRE_MV_SCENARIO.read_text())["network"], "source": "cigre.json"}
    table.pop("kwargs")
    table["assets"] = str(CIGRE_MV_SCENARIO.parent / "assets.toml")
    feeder = Feeder.model_validate(table, context={"base_dir": str(tmp_path)})
    assert feeder.source == str(tmp_path / "cigre.json") and feeder.function is None
    a, b = load_grid(feeder), load_grid(CIGRE_MV)
    for f in fields(Grid):
        if not f.name.startswith("_"):
            x, y = getattr(a, f.name), getattr(b, f.name)
            if isinstance(x, np.ndarray):
                np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-15, err_msg=f.name)
            else:
                assert x == y, f.name


def test_cigre_mv_keeps_its_transformers_ratings_and_energised_open_lines() -> None:
    g = load_grid(CIGRE_MV)
    assert g.name == "cigre-mv" and g.bus_names[0] == "0"
    # 15 buses and a stub at the open end of each of the three lines S1-S3 leave energised
    assert g.n_bus == 18 and g.bus_names[15:] == [f"open end of line {k}" for k in (12, 13, 14)]
    assert g.n_line == g.n_bus - 1
    trafos = np.flatnonzero(g.from_bus == 0)
    assert [g.bus_names[b] for b in g.to_bus[trafos]] == ["1", "12"]
    # 25 MVA on the 50 MVA base at 120 %; lines at their own 0.145 / 0.195 kA at 20 kV
    np.testing.assert_allclose(g.i_max_pu[trafos], 25 / 50 * 1.2)
    i_base = 50 / (np.sqrt(3) * 20.0)
    assert set(np.round(np.delete(g.i_max_pu, trafos) * i_base, 6)) == {0.145, 0.195}
    assert g.p_load_mw.sum() == pytest.approx(44.74215)


def _cigre(**update: object) -> Feeder:
    return CIGRE_MV.model_copy(update=update)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        pytest.param(
            lambda: _cigre(switches={"S1": "closed"}),
            r"not radial with its switches as given: trafo 'Trafo 0-12' \(index 1\), line "
            r"'Line 12-13' \(index 10\), line 'Line 13-14' \(index 11\), line 'Line 14-8' "
            r"\(index 14\), line 'Line 3-8' \(index 9\), line 'Line 2-3' \(index 1\), line "
            r"'Line 1-2' \(index 0\), trafo 'Trafo 0-1' \(index 0\) close a loop through buses "
            r"0, 12, 13, 14, 8, 3, 2, 1; open a switch on one of them \(the scenario's "
            r"network.switches\)",
            id="loop-through-both-transformers",
        ),
        pytest.param(
            lambda: _cigre(switches={"S9": "open"}),
            r"switches: 'S9' names 0 switches, not one \(named switches: \['S1', 'S2', 'S3'\]",
            id="unknown-switch",
        ),
        pytest.param(
            lambda: _cigre(kwargs={"with_der": "pv_wind"}),
            r"sgen 'PV 3' \(index 0\): the network's own units are not used: place them as "
            r"\[\[gen\]\] / \[\[res\]\] in the assets",
            id="own-units",
        ),
        pytest.param(
            lambda: _cigre(kwargs={"wrong": 1}),
            r"kwargs \{'wrong': 1\}: .*unexpected keyword",
            id="bad-kwargs",
        ),
        pytest.param(
            lambda: _cigre(source="pandapower.networks:nope"),
            r"pandapower.networks has no nope",
            id="no-function",
        ),
    ],
)
def test_a_feeder_the_opf_cannot_model_is_refused_naming_the_element(
    make: Callable[[], Feeder], message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        load_grid(make())


def _set(table: str, column: str, value: object) -> Callable[[pp.pandapowerNet], None]:
    def edit(net: pp.pandapowerNet) -> None:
        df = net[table]
        df[column] = value

    return edit


def _tap_controller(net: pp.pandapowerNet) -> None:
    from pandapower.control import ContinuousTapControl

    net.trafo[["tap_side", "tap_neutral", "tap_min", "tap_max", "tap_pos"]] = ["hv", 0, -9, 9, 0]
    net.trafo[["tap_step_percent", "tap_changer_type"]] = [1.5, "Ratio"]
    ContinuousTapControl(net, 0, vm_set_pu=1.0)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        pytest.param(
            _set("trafo", "pfe_kw", 10.0),
            r"trafo 'Trafo 0-1' \(index 0\): its iron losses \(pfe_kw\) are not modelled: set "
            r"pfe_kw = 0",
            id="iron-losses",
        ),
        pytest.param(
            _set("trafo", "oltc", True),
            r"trafo 'Trafo 0-1' \(index 0\): an on-load tap changer \(oltc\) is not modelled: "
            r"the OPF keeps the tap at tap_pos",
            id="oltc",
        ),
        pytest.param(
            _tap_controller,
            r"controller 0: controllers are not modelled: the OPF keeps every transformer at "
            r"its tap_pos",
            id="regulator",
        ),
        pytest.param(
            lambda n: pp.create_transformer3w(n, 0, 1, 12, "63/25/38 MVA 110/20/10 kV"),
            r"trafo3w 0: three-winding transformers are not modelled",
            id="three-winding",
        ),
        pytest.param(
            lambda n: n.switch.loc.__setitem__((1, "closed"), True),  # S2: line 6-7
            r"line 'Line 3-8' \(index 9\), line 'Line 7-8' \(index 5\), line 'Line 6-7' \(index "
            r"12\), line 'Line 5-6' \(index 4\), line 'Line 4-5' \(index 3\), line 'Line 3-4' "
            r"\(index 2\) close a loop through buses 3, 8, 7, 6, 5, 4;",
            id="loop-in-feeder-1",
        ),
        pytest.param(
            _set("switch", "closed", False),
            r"buses 1, .* are not connected to the external grid at bus 0",
            id="cut-off",
        ),
        pytest.param(
            _set("load", "const_z_p_percent", 50.0),
            r"load 'Load R1' \(index 0\): voltage-dependent load",
            id="zip-load",
        ),
    ],
)
def test_an_element_the_opf_does_not_model_is_refused_naming_it(
    edit: Callable[[pp.pandapowerNet], object], message: str
) -> None:
    net = pn.create_cigre_network_mv(with_der=False)
    edit(net)
    net.bus["name"] = [str(i) for i in net.bus.index]
    with pytest.raises(ValueError, match=message):
        build_grid("cigre-mv", net, CIGRE_MV.assets)
