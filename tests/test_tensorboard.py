"""``--tensorboard DIR``: every process's per-episode values as TensorBoard event files, read
back with TensorBoard's own reader and compared with the metrics rows and the DSO's log."""

from __future__ import annotations

import csv
import importlib.util
import logging
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from bus_schema.jsonlog import read_log
from bus_schema.scalars import Scalars
from deploy.cli.main import main
from deploy.experiments.simulate import simulate
from deploy.run.layout import Phase
from deploy.run.private_files import write_private_files
from deploy.run.spec import RunSpec
from deploy.scenario.model import load_scenario
from dso_service.config import DSOConfig
from load_agent.config import AgentConfig
from load_agent.metrics_log import SCALAR_FIELDS

SCENARIO = load_scenario("ieee33")
DSO_TAGS = ("imputed_hours", "retries", "opf_s", "bids_s", "wall_s")


def read_scalars(log_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar tag under ``log_dir`` (all its event files): its (step, value) in order."""
    acc = EventAccumulator(str(log_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def as_written(value: float) -> float:
    """A value as an event file holds it (a 32-bit float)."""
    return float(np.float32(value))


def assert_rows_written(
    written: Mapping[str, list[tuple[int, float]]], rows: list[Mapping[str, Any]]
) -> None:
    """One value per metrics row and numeric field, at the row's episode, equal to the row's
    (``rows`` as ``metrics_rows`` returns them or as read back from the CSV file)."""
    expected: dict[str, list[tuple[int, float]]] = {}
    for row in rows:
        for field in SCALAR_FIELDS:
            value = math.nan if row[field] == "" else float(row[field])
            expected.setdefault(f"{field}/{row['agent']}", []).append((int(row["episode"]), value))
    assert set(written) == set(expected)
    for tag, points in expected.items():
        got = written[tag]
        assert [s for s, _ in got] == [s for s, _ in points], tag
        for (_, value), (_, want) in zip(got, points, strict=True):
            assert (math.isnan(value) and math.isnan(want)) or value == as_written(want), tag


def test_simulate_writes_each_processs_metrics_rows_and_the_opf_time(tmp_path: Path) -> None:
    out = simulate("ieee33", "cmacpo", 2, 1, 4, {}, tensorboard=tmp_path)
    history = out["history"]
    processes = {f"agent-{a}" for a in SCENARIO.agent_ids}
    assert {p.name for p in tmp_path.iterdir()} == {"dso", *processes}
    for process in processes:
        rows = [r for h in history for r in h["metrics"] if f"agent-{r['agent']}" == process]
        assert len(rows) == 2
        assert_rows_written(read_scalars(tmp_path / process), rows)
    dso = read_scalars(tmp_path / "dso")
    assert set(dso) == {"imputed_hours", "opf_s", "wall_s"}
    for tag, points in dso.items():
        assert points == [(k, as_written(h["dso"][tag])) for k, h in enumerate(history)], tag
    assert all(v > 0 for _, v in dso["opf_s"]) and all(v == 0 for _, v in dso["imputed_hours"])


def test_a_write_that_fails_is_a_warning_and_later_writes_go_on(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    def disk_full(*args: object, **kwargs: object) -> None:
        raise OSError("disk full")

    logger = logging.getLogger("test_tensorboard")
    with Scalars(tmp_path / "p", logger) as scalars:
        scalars.write(0, {"x": 1.0})
        assert scalars._writer is not None
        monkeypatch.setattr(scalars._writer, "add_scalar", disk_full)
        with caplog.at_level(logging.WARNING, logger="test_tensorboard"):
            scalars.write(1, {"x": 2.0})
        assert [r.getMessage() for r in caplog.records] == ["tensorboard write failed"]
        monkeypatch.undo()
        scalars.write(2, {"x": 3.0})
    assert read_scalars(tmp_path / "p") == {"x": [(0, 1.0), (2, 3.0)]}


def test_a_resumed_process_appends_to_the_same_run(tmp_path: Path) -> None:
    logger = logging.getLogger("test_tensorboard")
    for step in (0, 1):  # two process lives: two event files, one run
        with Scalars(tmp_path, logger) as scalars:
            scalars.write(step, {"x": float(step)})
    assert read_scalars(tmp_path) == {"x": [(0, 0.0), (1, 1.0)]}


def test_tensorboard_missing_is_an_error_naming_the_flag(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name == "tensorboard" else find_spec(name, *a),
    )
    for verb in ("simulate", "up"):
        argv = [verb, "--episodes", "1", "--tensorboard", str(tmp_path / "tb")]
        assert main([*argv, "--run-dir", str(tmp_path / "run")] if verb == "up" else argv) == 2
        assert "error: --tensorboard needs the tensorboard package" in capsys.readouterr().err
    assert not (tmp_path / "run").exists() and not (tmp_path / "tb").exists()


def test_each_process_gets_its_own_directory_in_its_private_file(tmp_path: Path) -> None:
    spec = RunSpec(scenario="ieee33", algo="cmacpo", episodes=1, n_envs=1, seed=0, run="r1")
    tb = tmp_path / "tb"
    files = write_private_files(
        spec, SCENARIO, Phase(tmp_path, "train"), 1, 1, "r1", tensorboard=tb
    )
    assert DSOConfig.model_validate_json(files["dso"].read_text()).tensorboard_dir == tb / "dso"
    for process in (f"agent-{a}" for a in SCENARIO.agent_ids):
        cfg = AgentConfig.model_validate_json(files[process].read_text())
        assert cfg.tensorboard_dir == tb / process


@pytest.mark.integration  # OS processes over a real router
def test_up_writes_every_agents_metrics_and_the_dsos_episode_numbers(baseline_run: Path) -> None:
    """The session's baseline run (conftest.py) was started with --tensorboard RUN/tb."""
    tb, run_dir = baseline_run / "tb", baseline_run
    processes = [f"agent-{a}" for a in SCENARIO.agent_ids]
    assert {p.name for p in tb.iterdir()} == {"dso", *processes}
    for process in processes:
        with (run_dir / "metrics" / f"{process}.csv").open(newline="") as f:
            rows = list(csv.DictReader(f))
        assert [int(r["episode"]) for r in rows] == [0, 1, 2]
        assert_rows_written(read_scalars(tb / process), rows)
    done = [e for e in read_log(run_dir / "logs" / "dso.jsonl") if e["event"] == "episode done"]
    assert [e["episode"] for e in done] == [0, 1, 2]
    dso = read_scalars(tb / "dso")
    assert set(dso) == set(DSO_TAGS)
    for tag in DSO_TAGS:
        assert dso[tag] == [(e["episode"], as_written(e[tag])) for e in done], tag
