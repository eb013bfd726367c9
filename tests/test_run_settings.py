"""``--set KEY=VALUE``: learner settings parsed, validated by LearnerConfig with errors naming
the field, stored in run.json, and applied by the one seed rule the launcher and the in-process
simulator share; ``lcdm simulate`` runs end to end."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from deploy.cli.main import main
from deploy.run.spec import RunSpec, check_learner_overrides, parse_settings
from deploy.scenario.processes import learner_spec
from load_agent.learner_config import LearnerConfig
from load_agent.learner_kind import LearnerSpec


def test_values_parse_as_json_or_stay_strings() -> None:
    settings = parse_settings(["kl_delta=0.05", "hidden=[64, 16]", "hidden_name=wide"])
    assert settings == {"kl_delta": 0.05, "hidden": [64, 16], "hidden_name": "wide"}
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_settings(["kl_delta"])


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"kl_delta": -1}, "--set kl_delta: Input should be greater than 0"),
        ({"kl_deltaa": 0.1}, "--set kl_deltaa: not a LearnerConfig field"),
        ({"seed": 3}, "--set seed: set by --seed"),
        ({"hidden": "wide"}, "--set hidden: Input should be a valid tuple"),
    ],
)
def test_bad_settings_are_refused_naming_the_field(settings: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        check_learner_overrides("cmacpo", settings)
    with pytest.raises(ValueError, match=message):
        RunSpec(scenario="ieee33", algo="cmacpo", episodes=1, n_envs=1, seed=0, run="r", **{
            "learner": settings
        })  # fmt: skip


def test_settings_round_trip_through_run_json_into_every_learner() -> None:
    spec = RunSpec(
        scenario="ieee33", algo="cmacpo", episodes=1, n_envs=1, seed=4, run="r",
        learner={"kl_delta": 0.05},
    )  # fmt: skip
    again = RunSpec.model_validate_json(spec.model_dump_json())
    spec = learner_spec(again.algo, again.seed, 2, again.learner)
    assert spec == LearnerSpec(algo="cmacpo", seed=4002, settings={"kl_delta": 0.05})
    assert LearnerConfig().kl_delta == LearnerConfig.model_fields["kl_delta"].default


@pytest.mark.integration  # a training episode and an evaluation on the real OPF
def test_simulate_verb_trains_evaluates_and_writes_json(tmp_path: Path, capsys) -> None:
    out = tmp_path / "sim.json"
    argv = ["simulate", "--episodes", "1", "--envs", "2", "--eval-envs", "26", "--out", str(out)]
    assert main([*argv, "--set", "critic_epochs=2"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["overrides"] == {"critic_epochs": 2} and result["episodes"] == 1
    assert result == json.loads(out.read_text())["result"]
    assert main(["simulate", "--set", "critic_epochs=0"]) == 2
    assert "--set critic_epochs" in capsys.readouterr().err
