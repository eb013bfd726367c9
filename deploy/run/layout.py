"""Where one phase (training or evaluation) of a run keeps its files under the run directory."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal


@dataclass(frozen=True)
class Phase:
    """Directory layout of one phase under the run directory."""

    run_dir: Path
    split: Literal["train", "eval"]

    @property
    def dir(self) -> Path:
        return self.run_dir if self.split == "train" else self.run_dir / "eval"

    @property
    def private(self) -> Path:
        return self.dir / "private"

    @property
    def logs(self) -> Path:
        return self.dir / "logs"

    @property
    def metrics(self) -> Path:
        return self.run_dir / "metrics"

    def checkpoints(self, process: str) -> Path:
        return self.run_dir / "checkpoints" / process

    @property
    def dso_state(self) -> Path:
        """The DSO's resumable state: kept with the run's checkpoints when training, private to
        the phase when evaluating (an evaluation starts from episode 0 every time)."""
        return self.checkpoints("dso") if self.split == "train" else self.dir / "dso"

    @property
    def dso_results(self) -> Path:
        return self.dir / "dso_results.jsonl"

    @property
    def agent_eval(self) -> Path:
        """Where each agent writes its own per-day evaluation results."""
        return self.dir / "agent_eval"

    def eval_file(self, process: str) -> Path:
        return self.agent_eval / f"{process}.json"
