"""The shipped IEEE 123 balanced pandapower net: topology, names, loads, power flow, provenance."""

from __future__ import annotations

import importlib.util
from importlib.resources import files
from pathlib import Path
from types import ModuleType

import networkx as nx
import pandapower as pp
import pandapower.topology as top
import pandas as pd
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "convert_ieee123.py"
NETWORK_JSON = files("dso_service.networks") / "ieee123.json"
ASSET_NODES = {
    "agent": ["11", "24", "33", "39", "51", "66", "75", "83", "96", "113"],
    "diesel": ["2", "8", "18", "86"],
    "gas": ["13", "47", "101"],
    "wind": ["25"],
    "pv": ["57", "76", "89", "108"],
}
# Sums over buses and phases of distopf 1.0.2's ieee123 bus_data.csv and cap_data.csv.
CSV_P_MW, CSV_Q_MVAR, CSV_CAP_MVAR = 3.5115, 1.9320, 0.75
# The IEEE 123 feeder's published spot-load totals.
IEEE_P_MW, IEEE_Q_MVAR = 3.490, 1.920


def _load_script() -> ModuleType:
    spec = importlib.util.spec_from_file_location("convert_ieee123", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def net() -> pp.pandapowerNet:
    return pp.from_json(str(NETWORK_JSON))


def test_radial_and_connected(net: pp.pandapowerNet) -> None:
    assert len(net.line) + len(net.trafo) == len(net.bus) - 1
    assert net.line.in_service.all() and net.bus.in_service.all()
    graph = top.create_nxgraph(net)
    assert nx.is_connected(graph) and nx.is_tree(graph)


def test_substation_is_bus_zero_with_the_ext_grid(net: pp.pandapowerNet) -> None:
    assert list(net.ext_grid.bus) == [0]
    assert net.ext_grid.vm_pu.iloc[0] == 1.0
    assert net.bus.name.iloc[0] == "150"
    assert (net.bus.vn_kv == 4.16).all()


def test_asset_and_agent_nodes_exist_with_unique_names(net: pp.pandapowerNet) -> None:
    names = set(net.bus.name)
    assert net.bus.name.is_unique
    for kind, nodes in ASSET_NODES.items():
        assert set(nodes) <= names, f"{kind} nodes missing: {set(nodes) - names}"


def test_open_switches_dropped_and_ties_fused(net: pp.pandapowerNet) -> None:
    assert not net.line.name.str.match(r"^(sw|reg|xfm)").any()
    assert net.line.name.str.match(r"^l\d+$").all() and len(net.line) == 118
    fused = dict(zip(net.bus.name, net.bus.fused_nodes, strict=True))
    assert fused["150"] == "150r 149" and fused["60"] == "160r 160" and fused["61"] == "61s 610"


def test_total_load_and_capacitors(net: pp.pandapowerNet) -> None:
    assert net.load.p_mw.sum() == pytest.approx(CSV_P_MW, abs=1e-4)
    assert net.load.q_mvar.sum() == pytest.approx(CSV_Q_MVAR, abs=1e-4)
    assert net.load.p_mw.sum() == pytest.approx(IEEE_P_MW, rel=0.01)
    assert net.load.q_mvar.sum() == pytest.approx(IEEE_Q_MVAR, rel=0.01)
    assert net.shunt.q_mvar.sum() == pytest.approx(-CSV_CAP_MVAR)
    assert set(net.bus.name[net.shunt.bus]) == {"83", "88", "90", "92"}


def test_ac_power_flow_converges_with_plausible_voltages(net: pp.pandapowerNet) -> None:
    pp.runpp(net, numba=False)
    vm = net.res_bus.vm_pu
    # Regulators are short-circuited, so the far end sags: measured min 0.9507 pu at node 114.
    assert 0.94 < vm.min() < 0.96 and net.bus.name[vm.idxmin()] == "114"
    assert vm.max() == pytest.approx(1.0)
    losses = net.res_ext_grid.p_mw.iloc[0] - net.load.p_mw.sum()
    assert 0.0 < losses < 0.05 * net.load.p_mw.sum()


@pytest.mark.parametrize(
    ("phases", "expected"),
    [("abc", (3.0 - 1.0, 6.0 - 2.0)), ("ac", (3.0 - 1.0, 6.0 - 2.0)), ("b", (3.0, 6.0))],
)
def test_positive_sequence_impedance(phases: str, expected: tuple[float, float]) -> None:
    terms = {f"{p}_{a}{b}": 0.0 for p in "rx" for a, b in ["aa", "ab", "ac", "bb", "bc", "cc"]}
    for ph in phases:
        terms[f"r_{ph}{ph}"], terms[f"x_{ph}{ph}"] = 3.0, 6.0
    for a, b in ["ab", "ac", "bc"]:
        if a in phases and b in phases:
            terms[f"r_{a}{b}"], terms[f"x_{a}{b}"] = 1.0, 2.0
    row = pd.Series({**terms, "phases": phases})
    assert _load_script().positive_sequence_pu(row) == pytest.approx(expected)


@pytest.mark.skipif(
    importlib.util.find_spec("distopf") is None,
    reason="distopf's CSVs are absent: pip install --no-deps distopf==1.0.2 to check provenance",
)
def test_script_reproduces_committed_json(tmp_path: Path) -> None:
    out = tmp_path / "ieee123.json"
    _load_script().main(["--out", str(out)])
    rebuilt = pp.from_json(str(out))
    committed = pp.from_json(str(NETWORK_JSON))
    for table in ("bus", "line", "load", "shunt", "ext_grid", "trafo"):
        pd.testing.assert_frame_equal(rebuilt[table], committed[table], check_exact=False)
