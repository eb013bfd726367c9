"""What ``lcdm up`` was asked for (DIR/run.json), the learner settings it takes from
``--set``, and whether a run directory's checkpoints can be resumed by the processes about to
start on it."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator

from bus_schema.field_errors import field_errors
from deploy.run.layout import Phase
from dso_service.opf_paths import OPFPath
from dso_service.state import STATE_FILE, DSOState
from load_agent.config import AgentConfig
from load_agent.learner_kind import learner_kind


class RunSpec(BaseModel):
    """What ``lcdm up`` was asked for; saved as DIR/run.json so ``lcdm eval`` can follow."""

    model_config = ConfigDict(extra="forbid")

    scenario: str
    algo: str = Field(description="a built-in learner or a plug-in module:Class (--algo)")
    episodes: int = Field(ge=0)
    n_envs: int = Field(ge=1, le=365)
    seed: int = Field(ge=0)
    run: str
    learner: dict[str, Any] = Field(
        default_factory=dict, description="the learner's settings set with --set KEY=VALUE"
    )
    clear_groups: int = Field(
        1, ge=1, le=365, description="groups of days the DSO clears apart each hour (overlap)"
    )
    opf: OPFPath = Field("fast", description="the DSO's OPF path (DSOConfig.opf)")

    @field_validator("algo")
    @classmethod
    def _known_algo(cls, algo: str) -> str:
        learner_kind(algo)  # ValueError saying why it names no learner
        return algo

    @field_validator("learner")
    @classmethod
    def _learner_fields(cls, learner: dict[str, Any], info: ValidationInfo) -> dict[str, Any]:
        if "algo" in info.data:  # else the algo's own error is the one to show
            check_learner_overrides(info.data["algo"], learner)
        return learner


NEW_RUN_DIR = "written by another version of lcdm or with other settings: use a new --run-dir"


def load_run_spec(path: Path) -> RunSpec:
    """``DIR/run.json``; ValueError naming the file, the field and why it does not fit."""
    try:
        return RunSpec.model_validate_json(path.read_text())
    except ValidationError as err:
        why = "; ".join(field_errors(err, "run.json"))
        raise ValueError(f"{path}: {why} ({NEW_RUN_DIR})") from None


def check_resumable(phase: Phase, agent_configs: Sequence[Path]) -> None:
    """ValueError naming the file, the field and why, unless every agent checkpoint (and the
    DSO's state) in the run directory loads into the process about to be started on it: else
    each would crash at start and be restarted in vain."""
    try:
        for path in agent_configs:
            cfg = AgentConfig.model_validate_json(path.read_text())
            if cfg.checkpoint_dir.is_dir() and any(cfg.checkpoint_dir.iterdir()):
                from load_agent.checkpoint import check_checkpoint  # loads torch: resumes only

                check_checkpoint(cfg)
        dso_state = phase.dso_state / STATE_FILE
        if dso_state.exists():
            try:
                DSOState.model_validate_json(dso_state.read_text())
            except ValidationError as err:
                why = "; ".join(field_errors(err, "DSO state"))
                raise ValueError(f"{dso_state}: {why}") from None
    except ValueError as err:
        raise ValueError(f"{err} ({NEW_RUN_DIR})") from None


def parse_settings(items: Sequence[str]) -> dict[str, Any]:
    """``KEY=VALUE`` strings (``--set``) as a dict; VALUE is read as JSON when it parses
    (``0.05``, ``false``, ``[64, 64]``), else kept as a string (``cmacpo``)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


def check_learner_overrides(algo: str, overrides: Mapping[str, Any]) -> None:
    """Raise ValueError naming the field unless ``overrides`` validate against the settings
    model of ``algo``'s learner (``LearnerConfig`` for the built-in ones, a plug-in's own
    ``Settings``); ``algo`` and ``seed`` come from --algo and --seed, not --set."""
    if fixed := sorted({"algo", "seed"} & set(overrides)):
        raise ValueError(f"--set {fixed[0]}: set by --{fixed[0]}, not --set")
    try:
        learner_kind(algo).settings_of(overrides)
    except ValueError as err:
        raise ValueError(f"--set {err}") from None
