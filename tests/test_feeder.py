"""A feeder brought by a scenario (dso_service.feeder, examples/cigre_mv): the scenario's
validation naming the field and the reason, and a short training on it over the bus.

The network's physics on this feeder (the OPF against pandapower's AC power flow, the DLMP
against finite differences) is checked with the built-in networks' in test_opf.py and
test_carbon.py, what the grid builder refuses in test_grid.py."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from deploy.scenario.model import load_scenario
from dso_service.config import DSOConfig
from dso_service.feeder import Feeder
from dso_service.grid import load_grid
from dso_service.results import read_results
from tests.grid_fixtures import CIGRE_MV, CIGRE_MV_SCENARIO
from tests.runs import fast_scenario, lcdm, metrics


def _variant(tmp_path: Path, old: str, new: str, file: str = "cigre-mv.toml") -> Path:
    """The example's folder copied to ``tmp_path`` with ``old`` replaced by ``new`` in ``file``."""
    folder = tmp_path / "cigre"
    shutil.copytree(CIGRE_MV_SCENARIO.parent, folder)
    text = (folder / file).read_text()
    assert old in text
    (folder / file).write_text(text.replace(old, new))
    return folder / "cigre-mv.toml"


def test_the_example_scenario_brings_a_feeder_not_in_the_repository() -> None:
    scn = load_scenario(CIGRE_MV_SCENARIO)
    assert isinstance(scn.network, Feeder) and scn.network == CIGRE_MV
    assert scn.network.function == "create_cigre_network_mv"
    assert scn.network.kwargs == {"with_der": False}
    assert scn.network.assets.network == "cigre-mv" and scn.network.assets.line_max_i_ka is None
    g = load_grid(scn.network)
    assert all(g.p_load_mw[g.bus_index(a)] > 0 for a in scn.agent_ids)  # at load buses


@pytest.mark.parametrize(
    ("old", "new", "file", "message"),
    [
        pytest.param(
            '"10"',
            '"99"',
            "cigre-mv.toml",
            r"agents: \['99'\] are not buses of network cigre-mv \(its buses: 0, 1, 2, ",
            id="agent-at-no-bus",
        ),
        pytest.param(
            "[network]\nsource",
            'network = "cigre"\n[nowhere]\nsource',
            "cigre-mv.toml",
            r"network\n.*'cigre' is not a built-in network \('ieee33', 'ieee123'\); bring a "
            r"feeder as a \[network\] table",
            id="not-built-in",
        ),
        pytest.param(
            'assets = "assets.toml"',
            'assets = "none.toml"',
            "cigre-mv.toml",
            r"network\.feeder\n.*assets: no asset file .*none\.toml",
            id="no-asset-file",
        ),
        pytest.param(
            'source = "pandapower.networks:create_cigre_network_mv"',
            'source = "cigre.json"',
            "cigre-mv.toml",
            r"source: no pandapower JSON file .*cigre\.json",
            id="no-network-file",
        ),
        pytest.param(
            'bus = "9"\nkind = "diesel"',
            'bus = "9"\nkind = "coal"',
            "assets.toml",
            r"gen\[0\] at bus '9': kind 'coal' has no cost; add \[gen_kind\.coal\] with a, b, c",
            id="unit-without-cost",
        ),
        pytest.param(
            "b = 205.0      # $/MWh\n",
            "",
            "assets.toml",
            r"network\.feeder\.assets\.gen_kind\.diesel\.b\n  Field required",
            id="cost-missing",
        ),
        pytest.param(
            'bus = "10"\nkind = "pv"\ncapacity_mw = 1.0',
            'bus = "10"\nkind = "pv"',
            "assets.toml",
            r"res\[1\] at bus '10': capacity_mw is missing",
            id="res-without-capacity",
        ),
    ],
)
def test_a_bad_feeder_scenario_is_refused_naming_the_field(
    tmp_path: Path, old: str, new: str, file: str, message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        load_scenario(_variant(tmp_path, old, new, file))


def test_an_asset_at_no_bus_is_refused_naming_the_unit(tmp_path: Path) -> None:
    path = _variant(tmp_path, 'bus = "13"', 'bus = "Bus 13"', "assets.toml")
    with pytest.raises(ValueError, match=r"assets gen\[2\]: bus 'Bus 13' is not a bus"):
        load_scenario(path)


@pytest.mark.integration
def test_agents_train_on_the_brought_feeder_over_the_bus(tmp_path: Path) -> None:
    """``lcdm up`` on the CIGRE MV scenario (FAST deadlines, E = 1, 2 episodes): the DSO
    reads the feeder from its private config (the function, its arguments and the assets
    inline, not the scenario), clears every hour on it, and each agent trains both episodes."""
    scenario = fast_scenario(tmp_path, template=CIGRE_MV_SCENARIO)
    run = tmp_path / "run"
    argv = ["up", "--scenario", str(scenario), "--episodes", "2", "--envs", "1"]
    done = lcdm(*argv, "--seed", "3", "--run-dir", str(run), "--no-eval", timeout=300)
    assert done.returncode == 0, done.stderr[-4000:]
    result = json.loads((run / "train_result.json").read_text())
    assert all(codes[-1] == 0 for codes in result["exit_codes"].values()), result
    dso = DSOConfig.model_validate_json((run / "private" / "dso.json").read_text())
    assert dso.network == CIGRE_MV and dso.agent_ids == ["4", "10", "14"]
    hours = read_results(run / "dso_results.jsonl")
    assert [(h.episode, h.t) for h in hours] == [(e, t) for e in (0, 1) for t in range(24)]
    assert all(h.status == ["optimal"] and h.gap < 1e-6 and not h.imputed for h in hours)
    g = load_grid(CIGRE_MV)
    assert all(g.v_min_pu - 1e-6 <= h.v_pu_min[0] <= h.v_pu_max[0] <= g.v_max_pu + 1e-6
               for h in hours)  # fmt: skip
    for agent in dso.agent_ids:
        rows = metrics(run, f"agent-{agent}")
        assert [int(r["episode"]) for r in rows] == [0, 1], agent
