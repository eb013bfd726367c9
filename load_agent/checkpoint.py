"""The agent's checkpoint: one torch file holding the learner's state and the episode count.

Written atomically after every training episode, loaded at start, so a restarted process
resumes exactly; :func:`state_digest` is logged at save and after load to show it does.
"""

from __future__ import annotations

import hashlib
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bus_schema.files import atomic_write_bytes
from load_agent.config import AgentConfig
from load_agent.learner_kind import make_learner

CHECKPOINT_FILE = "checkpoint.pt"


@dataclass(frozen=True)
class Checkpoint:
    """What a resumed agent needs: its learner's ``state_dict`` and the episodes done."""

    learner: dict[str, Any]
    episodes_done: int


def state_digest(obj: object) -> str:
    """SHA-256 over every tensor, array and scalar of a (nested) state dict, in key order."""
    h = hashlib.sha256()

    def walk(x: object) -> None:
        if isinstance(x, dict):
            for k in sorted(x, key=str):
                h.update(str(k).encode())
                walk(x[k])
        elif isinstance(x, (list, tuple)):
            for v in x:
                walk(v)
        elif isinstance(x, torch.Tensor):
            h.update(x.detach().cpu().contiguous().numpy().tobytes())
        elif isinstance(x, np.ndarray):
            h.update(np.ascontiguousarray(x).tobytes())
        else:
            h.update(repr(x).encode())

    walk(obj)
    return h.hexdigest()


def save_checkpoint(checkpoint_dir: Path, ckpt: Checkpoint) -> None:
    """Atomically write ``checkpoint_dir/CHECKPOINT_FILE`` (temp file + rename)."""
    buf = io.BytesIO()
    torch.save({"learner": ckpt.learner, "episodes_done": ckpt.episodes_done}, buf)
    atomic_write_bytes(checkpoint_dir / CHECKPOINT_FILE, buf.getvalue())


def load_checkpoint(checkpoint_dir: Path) -> Checkpoint | None:
    """The checkpoint in ``checkpoint_dir``, or None when there is none yet; ValueError naming
    the file and the field when one is missing."""
    path = checkpoint_dir / CHECKPOINT_FILE
    if not path.exists():
        return None
    raw = torch.load(path, map_location="cpu", weights_only=False)
    if missing := sorted({"learner", "episodes_done"} - set(raw)):
        raise ValueError(f"{path}: {missing[0]}: missing")
    return Checkpoint(learner=raw["learner"], episodes_done=int(raw["episodes_done"]))


def check_checkpoint(cfg: AgentConfig) -> None:
    """ValueError ``"<file>: learner.<field>: <why>"`` unless the checkpoint of ``cfg``'s process
    (if it has one) loads into the learner ``cfg`` describes, as the process would load it: what
    the launcher checks before it starts the process on an existing run directory."""
    if (ckpt := load_checkpoint(cfg.checkpoint_dir)) is None:
        return
    try:
        learner = make_learner(cfg.learner, cfg.loads, len(cfg.agent_ids), cfg.n_res)
        learner.load_state_dict(ckpt.learner)
    except ValueError as err:
        raise ValueError(f"{cfg.checkpoint_dir / CHECKPOINT_FILE}: learner.{err}") from None
