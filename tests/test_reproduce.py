"""lcdm reproduce's bookkeeping: table metrics by hand, tables from run directories on disk
(with the oracle reference cached), the resume rule, two real deployments side by side
(--jobs 2), and the CLI's argument checks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from deploy.cli.main import main
from deploy.experiments import reproduce


def test_metrics_by_hand() -> None:
    allowance = np.array([1.0, 2.0])
    emission = np.array([[1.2, 1.0], [0.9, 2.6]])  # team 2.2 and 3.5 t: mean 2.85 t
    profit = np.array([[10.0, -4.0], [2.0, 0.0]])
    m = reproduce.metrics(profit, emission, allowance)
    assert m["profit_usd_per_day"] == pytest.approx(4.0)
    assert m["emission_t_per_day"] == pytest.approx(2.85)
    assert m["violation_rate"] == pytest.approx(0.0)  # 2.85 t < 3 t: under on average
    assert m["agent_days_over"] == pytest.approx(0.5)  # 1.2 > 1 and 2.6 > 2
    assert m["mean_excess"] == pytest.approx((0.2 + 0.3) / 4)


def _fake_run(out: Path, algo: str, seed: int, profit: float, emission: float) -> None:
    d = reproduce.run_dir_of(out, algo, seed)
    (d / "eval" / "agent_eval").mkdir(parents=True)
    (d / "metrics").mkdir()
    (d / "run.json").write_text(json.dumps({"episodes": 30, "n_envs": 4}))
    book = {
        a: {
            "allowance_t": 0.85,
            "days": {
                str(day): {"profit_usd": profit / 5, "emission_t": emission / 5, "violation": 0.0}
                for day in (3, 9)
            },
        }
        for a in ("12", "17", "19", "22", "25")
    }
    (d / "eval" / "agent_eval" / "agents.json").write_text(json.dumps(book))
    (d / "eval.json").write_text("{}")


def test_tables_from_run_dirs(tmp_path: Path) -> None:
    _fake_run(tmp_path, "cmacpo", 0, -400.0, 4.0)
    _fake_run(tmp_path, "cmacpo", 1, -420.0, 4.2)
    _fake_run(tmp_path, "macpo", 0, -500.0, 4.0)
    _fake_run(tmp_path, "macpo", 1, -520.0, 4.0)
    _fake_run(tmp_path, "case1", 0, -600.0, 6.0)
    # two training episodes of cmacpo seed 0: agent 12 half its days over by 10%, then none
    (reproduce.run_dir_of(tmp_path, "cmacpo", 0) / "metrics" / "agent-12.csv").write_text(
        "episode,agent,return,cost,allowance,days_over,mean_daily_excess\n"
        "0,12,-80,0.9,0.85,0.5,0.1\n1,12,-70,0.8,0.85,0.0,0.0\n"
    )
    ref = {"profit_usd_per_day": -380.0, "emission_t_per_day": 4.1, "violation_rate": 0.0}
    ref |= {"agent_days_over": 0.0, "mean_excess": 0.0}
    cached = {
        "days": [3, 9],
        "oracle": ref,
        "case1 (in-process)": ref | {"profit_usd_per_day": -600.0},
        "oracle, no allowance": ref | {"profit_usd_per_day": -350.0, "emission_t_per_day": 4.6},
    }
    (tmp_path / "oracle.json").write_text(json.dumps(cached))
    md, table_csv, comparisons_csv = reproduce.tables(
        "ieee33", reproduce.seed_counts("ieee33", 2), tmp_path
    )
    row = next(line for line in md.splitlines() if line.startswith("| cmacpo | 2 |"))
    # two seeds: the resampled means are -400, -410 and -420
    assert "| -410.0 [-420.0, -400.0] | -410.0 [-420.0, -400.0] |" in row
    assert "4.100 [4.000, 4.200]" in row
    assert "0.0 [0.0, 0.0]%" in row  # 4.1 t < 4.25 t
    assert "| 86% |" in row  # (-410 + 600) / (-380 + 600)
    assert "| case1 | 1 | -600.0 | -600.0 | 41.2% |" in md  # one seed: 6.0 / 4.25 - 1, no interval
    assert "| ppo-penalty | 0 | not run |" in md
    assert md.count("| oracle, no allowance | 1 | -350.0") == 1  # Table IV only (has case2)
    # training safety of the one seed with per-day metrics: 25% of agent-days over, 5% excess
    assert "| cmacpo | 2 | 25.0% | 5.0% | 0.0% | 0.0 [0.0, 0.0]% |" in md
    assert "| macpo | 2 | - | - | - |" in md
    # cmacpo 100 $/day above macpo on both seeds and days; one case1 seed gives no interval
    assert "| macpo | 2, 2, 2 | 1.00 [1.00, 1.00] | 100.0 [100.0, 100.0] | better |" in md
    assert "| case1 | 2, 1, 1 | 1.00 | 200.0 | not resolved |" in md
    lines = table_csv.splitlines()
    assert lines[0].startswith("table,method,seeds,profit_usd_per_day_mean,profit_usd_per_day_low")
    assert not any(line.startswith("IV,case2") for line in lines)  # not run: no CSV row
    assert comparisons_csv.splitlines()[1] == "macpo,2,2,2,1,1,1,100,100,100,better"


def test_finished_runs_are_kept(tmp_path: Path) -> None:
    for algo in reproduce.methods("ieee123"):
        _fake_run(tmp_path, algo, 0, -1.0, 1.0)
    logged: list[str] = []
    reproduce.run_experiments(
        "ieee123", reproduce.seed_counts("ieee123", 1), 5, 2, tmp_path, log=logged.append
    )
    assert len(logged) == 4 and all("finished earlier, kept" in m for m in logged)


def test_plan_is_seed_major_with_fewer_seeds_for_the_others() -> None:
    counts = reproduce.seed_counts("ieee33", 3, 1)
    assert counts == {
        "cmacpo": 3, "macpo": 3, "cpo": 3, "ppo-penalty": 1, "ppo-lag": 1, "case1": 1, "case2": 3,
    }  # fmt: skip
    plan = reproduce.plan_of(counts)
    assert plan[:7] == [(a, 0) for a in counts]  # seed 0 of every method first
    assert plan[7:] == [(a, s) for s in (1, 2) for a in ("cmacpo", "macpo", "cpo", "case2")]
    assert reproduce.seed_counts("ieee123", 2) == dict.fromkeys(reproduce.methods("ieee123"), 2)


def test_days_to_95() -> None:
    totals = [{"return": float(min(e, 50))} for e in range(100)]
    # smoothed over 10 the rise is 4.5 -> 50; 95% of it (47.725) is first covered by the
    # window of episodes 44-53 (mean 47.9): 54 episodes of 8 days
    assert reproduce.days_to_95(totals, n_envs=8) == 8 * 54


def test_cli_rejects_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["reproduce", "--seeds", "0"]) == 2
    assert "--seeds" in capsys.readouterr().err
    assert main(["reproduce", "--seeds", "2", "--seeds-others", "0"]) == 2
    assert "--seeds-others" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["reproduce", "--scenario", "ieee34"])


def test_report_needs_a_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["report", str(tmp_path)]) == 2
    assert "no training metrics and no evaluation" in capsys.readouterr().err
    assert main(["report", str(tmp_path), "--run-dir", str(tmp_path)]) == 2


@pytest.mark.integration  # two real deployments (router, DSO, agents) at once
def test_two_jobs_run_experiments_side_by_side(tmp_path: Path) -> None:
    for algo in reproduce.methods("ieee33"):
        if algo not in ("cmacpo", "case1"):
            _fake_run(tmp_path, algo, 0, -1.0, 1.0)
    logged: list[str] = []
    counts = reproduce.seed_counts("ieee33", 1)
    reproduce.run_experiments("ieee33", counts, 1, 1, tmp_path, log=logged.append, jobs=2)
    walls = [
        json.loads((reproduce.run_dir_of(tmp_path, a, 0) / "wall.json").read_text())
        for a in ("cmacpo", "case1")
    ]
    assert all(w["rc"] == 0 for w in walls)
    assert all(
        (reproduce.run_dir_of(tmp_path, a, 0) / "eval.json").exists() for a in ("cmacpo", "case1")
    )
    first, second = sorted(walls, key=lambda w: w["started_at"])
    assert second["started_at"] < first["ended_at"]  # the two deployments overlapped
    assert (
        sum("finished earlier, kept" in m for m in logged) == len(reproduce.methods("ieee33")) - 2
    )
    assert any("estimate left" in m and "done in" in m for m in logged)
