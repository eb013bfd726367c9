"""The DSO's resumable state: episode counter, RNG state and bid book, one JSON file.

Written atomically at every attempt's start and after every counted episode, so a restarted
DSO continues with the same day draws and imputation history it would have had, and numbers
its next attempt above every one it announced before.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import BaseModel

from bus_schema.files import atomic_write_text

STATE_FILE = "dso_state.json"


class DSOState(BaseModel):
    """What the DSO needs to resume exactly: the episode counter, its RNG and the bid book
    (as at the episode's start), and how many attempts of the episode it has started."""

    episode: int = 0
    attempt: int = 0
    rng: dict
    bid_book: dict | None = None


def load_state(state_dir: Path, seed: int) -> DSOState:
    """The saved state in ``state_dir``, or episode 0 with an RNG seeded by ``seed``."""
    path = state_dir / STATE_FILE
    if path.exists():
        return DSOState.model_validate_json(path.read_text())
    return DSOState(rng=np.random.default_rng(seed).bit_generator.state)


def save_state(state_dir: Path, state: DSOState) -> None:
    atomic_write_text(state_dir / STATE_FILE, state.model_dump_json())
