"""Every ``lcdm`` verb once, as a user runs it: its help, and a real quick run where one is
cheap, each ending with an integer exit code (0 done, 1 failed run, 2 bad input)."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import deploy.faults
from bus_schema import children
from deploy.cli.main import main
from deploy.run.layout import Phase
from deploy.run.private_files import write_private_files
from deploy.run.spec import RunSpec
from deploy.scenario.model import load_scenario
from load_agent.checkpoint import Checkpoint, save_checkpoint
from load_agent.config import AgentConfig
from load_agent.learner_kind import make_learner
from load_agent.loads import LoadParams
from load_agent.metrics_log import append_metrics, metrics_rows

KNOWN_VERBS = {"up", "eval", "router", "report", "faults", "bench", "sites"}
PLAN = Path(deploy.faults.__file__).parent / "combined.toml"


def _lcdm(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return children.run(
        [sys.executable, "-m", "deploy.cli", *args], capture_output=True, text=True, timeout=timeout
    )


def _verbs(capsys: pytest.CaptureFixture[str]) -> set[str]:
    with pytest.raises(SystemExit) as exit_:
        main(["--help"])
    assert exit_.value.code == 0
    # argparse lists each sub-command with its help, indented under the positional arguments
    return set(re.findall(r"^    (\w+)\s{2,}\S", capsys.readouterr().out, flags=re.M))


def test_every_verb_has_help_that_exits_zero(capsys: pytest.CaptureFixture[str]) -> None:
    verbs = _verbs(capsys)
    assert verbs >= KNOWN_VERBS, verbs
    for verb in sorted(verbs):
        with pytest.raises(SystemExit) as exit_:
            main([verb, "--help"])
        assert exit_.value.code == 0, verb
        assert "usage: lcdm " + verb in capsys.readouterr().out
    for what in ("opf", "train", "scale"):
        with pytest.raises(SystemExit) as exit_:
            main(["bench", what, "--help"])
        assert exit_.value.code == 0 and f"usage: lcdm bench {what}" in capsys.readouterr().out


def test_help_imports_neither_torch_nor_pandapower() -> None:
    """``lcdm --help`` answers at once: building the parser loads no learner or grid stack."""
    probe = (
        "import sys; from deploy.cli.main import build_parser; build_parser(); "
        "print(sorted({'torch', 'pandapower', 'cvxpy', 'zenoh'} & set(sys.modules)))"
    )
    out = children.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_bad_input_exits_two_naming_the_problem(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["up", "--scenario", "no-such-scenario", "--run-dir", str(tmp_path / "r")]) == 2
    assert "no-such-scenario" in capsys.readouterr().err
    assert main(["eval", "--run-dir", str(tmp_path)]) == 2
    assert "no run.json" in capsys.readouterr().err
    assert main(["report", "--run-dir", str(tmp_path), "--no-figures"]) == 2
    assert "no training metrics" in capsys.readouterr().err


def _run_json(run_dir: Path, **change: object) -> Path:
    """A run directory whose run.json is a valid one with ``change`` (None: field removed)."""
    run_dir.mkdir(parents=True)
    spec = RunSpec(scenario="ieee33", algo="cmacpo", episodes=1, n_envs=1, seed=0, run="r0")
    fields = spec.model_dump() | change
    (run_dir / "run.json").write_text(
        json.dumps({k: v for k, v in fields.items() if v is not None})
    )
    return run_dir


def test_an_old_run_json_exits_two_naming_the_file_and_the_field(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    renamed = _run_json(tmp_path / "renamed", n_envs=None, envs=1)  # n_envs once was envs
    gone = _run_json(tmp_path / "gone", learner={"old_setting": 1})  # a setting since removed
    cases = [
        (renamed, "envs: not a run.json field; n_envs: Field required"),
        (gone, "learner: --set old_setting: not a LearnerConfig field"),
    ]
    for run_dir, why in cases:
        for verb in (["up", "--episodes", "1"], ["eval"]):
            assert main([*verb, "--run-dir", str(run_dir)]) == 2
            err = capsys.readouterr().err
            assert f"error: {run_dir / 'run.json'}: {why} (" in err and "new --run-dir" in err


def test_a_checkpoint_of_another_learner_exits_two_naming_the_file_and_the_field(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Before any process starts (each would crash on it and be restarted in vain)."""
    run_dir = _run_json(tmp_path / "run")
    spec = RunSpec.model_validate_json((run_dir / "run.json").read_text())
    phase = Phase(run_dir, "train")
    files = write_private_files(spec, load_scenario("ieee33"), phase, 1, 1, spec.run)
    cfg = AgentConfig.model_validate_json(files["agent-12"].read_text())
    other = cfg.learner.model_copy(update={"settings": {"hidden": [16]}})  # other layers
    learner = make_learner(other, cfg.loads, len(cfg.agent_ids), cfg.n_res)
    save_checkpoint(cfg.checkpoint_dir, Checkpoint(learner.state_dict(), 1))
    for verb in (["up", "--episodes", "2"], ["eval"]):
        assert main([*verb, "--run-dir", str(run_dir)]) == 2
        err = capsys.readouterr().err
        assert f"error: {cfg.checkpoint_dir / 'checkpoint.pt'}: learner.actor: " in err
        assert "size mismatch" in err and "new --run-dir" in err
    assert not (run_dir / "deployment.json").exists()  # nothing was started


def test_faults_check_validates_the_packaged_plan(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["faults", "check", str(PLAN)]) == 0
    assert "valid for ieee33" in capsys.readouterr().out


def test_eval_has_no_split_flag() -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["eval", "--run-dir", ".", "--split", "test"])
    assert exit_.value.code == 2  # argparse: unrecognized argument


def test_report_prints_the_curve_and_the_eval_table(tmp_path: Path) -> None:
    loads = [
        LoadParams(
            agent_id=a, p_uc_mw=0.2, p_a_max_mw=0.2, util_a=-250.0, util_b=200.0,
            p_tr_mw=0.1, delta_h=3, default_start_h=18, allowance_t=0.8,
        )
        for a in ("12", "17")
    ]  # fmt: skip
    (tmp_path / "metrics").mkdir()
    for episode in range(3):
        ret, cost = np.full((2, 2), 10.0 + episode), np.full((2, 2), 0.7)
        rows = metrics_rows(episode, loads, ret, cost, {}, 0.0, 1, 0)
        append_metrics(tmp_path / "metrics" / "a.csv", rows)
    agent = {"profit_usd_per_day": 5.0, "emission_t_per_day": 0.7, "allowance_t": 0.8}
    rates = {"violation_rate": 0.0, "mean_daily_excess": 0.125, "days_over": 0.5}
    summary = {
        "days": [1, 2],
        "agents": {a: {**agent, **rates} for a in ("12", "17")},
        "total": {**agent, "allowance_t": 1.6, **rates},
        "network": {
            "v_pu_min": 0.95, "v_pu_max": 1.0, "shed_mwh": 0.011, "shed_mwh_by_hour": {"19": 0.011}
        },
    }  # fmt: skip
    (tmp_path / "eval.json").write_text(json.dumps(summary))
    out = _lcdm("report", "--run-dir", str(tmp_path), "--no-figures")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[1].split()[:2] == ["0", "20.00"] and lines[3].split()[:2] == ["2", "24.00"]
    assert "violation (paper)" in lines[0] and "mean daily excess" in out.stdout
    [total] = [line.split() for line in lines if line.split()[:1] == ["total"]]
    assert total[-3:] == ["0.0%", "12.5%", "50%"]
    assert "2 test days" in out.stdout and "shed 0.011 MWh (MWh by hour of day: 19 h 0.011)" in (
        out.stdout
    )
    del summary["total"]["mean_daily_excess"]  # an eval.json of before: not misread
    (tmp_path / "eval.json").write_text(json.dumps(summary))
    out = _lcdm("report", "--run-dir", str(tmp_path), "--no-figures")
    assert out.returncode != 0 and "lcdm eval --run-dir DIR" in out.stderr


@pytest.mark.integration
def test_bench_opf_prints_its_table_and_exits_zero() -> None:
    out = _lcdm("bench", "opf", "--networks", "ieee33", "--sizes", "1", "--repeats", "1")
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines()[1].split()[:2] == ["ieee33", "1"]
    assert "Traceback" not in out.stderr


@pytest.mark.integration
def test_bench_scale_writes_its_table_json_and_plot(tmp_path: Path) -> None:
    out = _lcdm(
        "bench", "scale", "--scenario", "ieee33", "--agents", "1,2", "--episodes", "1",
        "--envs", "1", "--out", str(tmp_path),
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    rows = json.loads((tmp_path / "scale.json").read_text())
    assert [r["agents"] for r in rows] == [1, 2] and all(r["episodes"] == 1 for r in rows)
    assert all(r["episode_s"] > 0 and r["agent_pss_mib"] > 10 for r in rows)
    assert (tmp_path / "scale.png").read_bytes()[:4] == b"\x89PNG"
    table = out.stdout.splitlines()
    assert [line.split()[0] for line in table[2:4]] == ["1", "2"]
    bad = _lcdm("bench", "scale", "--scenario", "ieee33", "--agents", "0,9", "--out", str(tmp_path))
    assert bad.returncode == 2 and "--agents" in bad.stderr


@pytest.mark.integration
def test_router_serves_until_sigterm_then_exits_zero(tmp_path: Path) -> None:
    proc = children.spawn(
        [sys.executable, "-m", "deploy.cli", "router", "--run-dir", str(tmp_path)],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        while not (tmp_path / "zenoh" / "dso.json5").exists() and time.monotonic() < deadline:
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            time.sleep(0.1)
        assert (tmp_path / "zenoh" / "dso.json5").exists()
        time.sleep(1.0)  # serving
        assert proc.poll() is None
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_the_papers_violation_rate_and_the_mean_daily_excess_differ_as_defined() -> None:
    """Emissions of 1.2 and 0.6 t against 1 t: under on average (the paper's rate 0), over by
    20% on one day of two (mean daily excess 10%)."""
    from deploy.run.metrics import _rates

    r = _rates([1.2, 0.6], 1.0)
    assert r["violation_rate"] == 0.0 and r["days_over"] == 0.5
    assert r["mean_daily_excess"] == pytest.approx(0.1)
    assert r["emission_t_per_day"] == pytest.approx(0.9)
    assert _rates([1.2, 1.0], 1.0)["violation_rate"] == pytest.approx(0.1)


def _simulate_out(path: Path, algo: str, seed: int, val_returns: list[float | None]) -> Path:
    """An ``lcdm simulate --out`` file whose history validated where a return is given."""
    history = [
        {
            "episode": k,
            "validation": None if v is None else {"return": v, "emission": 4.0 + v / 1e3},
        }
        for k, v in enumerate(val_returns)
    ]
    result = {"scenario": "ieee33", "algo": algo, "seed": seed}
    path.write_text(json.dumps({"result": result, "history": history}))
    return path


def test_curves_draws_the_validation_figures_and_rejects_runs_without_validation(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    files = [
        str(_simulate_out(tmp_path / f"c{s}.json", "cmacpo", s, [None, -300.0 - s, None, -290.0]))
        for s in range(3)
    ] + [str(_simulate_out(tmp_path / "m.json", "macpo", 0, [None, -310.0, None, -305.0]))]
    assert main(["curves", *files, "--out", str(tmp_path / "figs")]) == 0
    written = capsys.readouterr().out.split()
    assert [Path(p).name for p in written] == [
        "fig03_validation_reward.png",
        "fig04_validation_cost.png",
    ]
    assert all(Path(p).stat().st_size > 0 for p in written)
    bare = _simulate_out(tmp_path / "bare.json", "cmacpo", 0, [None, None])
    assert main(["curves", str(bare)]) == 2
    assert "no validation rows" in capsys.readouterr().err
