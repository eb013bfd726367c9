"""A batch of ``lcdm up`` runs: a run the batch is stopped in is marked interrupted, and the
batch that resumes it adds its time to the earlier part's."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from deploy.run.batch import Batch, Wall
from tests.runs import fast_scenario


@pytest.mark.integration
def test_a_run_stopped_with_its_batch_is_interrupted_and_its_resumption_adds_up(
    tmp_path: Path,
) -> None:
    run_dir = tmp_path / "run"
    scenario = str(fast_scenario(tmp_path))

    def args(episodes: int) -> list[str]:
        return ["--scenario", scenario, "--episodes", str(episodes), "--envs", "1", "--no-eval"]

    logged: list[str] = []
    batch = Batch(2, 200, logged.append)

    def run_one(item: str) -> None:
        if item == "long":
            batch.up(args(200), run_dir, "[long]", item)
            return
        deadline = time.monotonic() + 120
        while not any("episode 1/200" in m for m in logged):  # it has trained an episode
            assert time.monotonic() < deadline, logged
            time.sleep(0.1)
        raise RuntimeError("the other run failed")

    with pytest.raises(RuntimeError, match="the other run failed"):
        batch.run([("long",), ("stop",)], run_one)
    first = Wall.model_validate_json((run_dir / "wall.json").read_text())
    assert first.interrupted and first.parts == 1 and first.rc != 0

    again = Batch(1, 4, logged.append).up(args(4), run_dir, "[again]", "again")
    assert again.rc == 0 and not again.interrupted and again.parts == 2
    assert again.started_at == first.started_at
    assert again.wall_s > first.wall_s + 1.0  # the second part started a deployment too
    assert again == Wall.model_validate_json((run_dir / "wall.json").read_text())
