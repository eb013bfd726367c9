"""Learner plug-ins (``--algo module:Class``): resolved and checked against the learner
interface with errors naming what is wrong, their settings checked against their own model, the
built-in learners built through the same interface, and the example plug-in
(examples/random_learner.py) trained over the real bus exactly as ``lcdm simulate`` trains it.
A plug-in that opens its own session with its process's credentials hears no other agent's
keys (tests/snooping_learner.py)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from deploy.cli.main import main
from deploy.run.metrics import episode_totals
from deploy.run.spec import RunSpec, check_learner_overrides
from examples.random_learner import RandomLearner
from load_agent.algos import ALGOS
from load_agent.checkpoint import Checkpoint, check_checkpoint, load_checkpoint, save_checkpoint
from load_agent.config import AgentConfig
from load_agent.learner_config import LearnerConfig
from load_agent.learner_interface import AgentLearner, SharingLearner
from load_agent.learner_kind import LearnerSpec, interface_problems, learner_kind, make_learner
from load_agent.learners import Learner
from load_agent.metrics_log import METRIC_FIELDS
from load_agent.observation import PublicInputs
from tests.harness import N_RES, SyntheticGrid, harness_loads, run
from tests.runs import events, fast_scenario, metrics, up

EXAMPLE = "examples.random_learner:RandomLearner"
ROOT = Path(__file__).resolve().parent.parent
HERE = "tests.test_learner_plugins"


class LacksSettle(RandomLearner):
    settle = None  # type: ignore[assignment]


class ActsWithOtherParameters(RandomLearner):
    def act(self, obs, group=0):  # type: ignore[override]  # noqa: ANN001, ANN201
        return super().act(obs, False, group)


class SharesWithoutACritic(RandomLearner):
    shares_critic = True


class BidsTwice(RandomLearner):
    def act(self, inp: PublicInputs, deterministic: bool, group: int = 0) -> np.ndarray:
        demand = super().act(inp, deterministic, group)
        return np.concatenate([demand, demand], axis=1)


class BadClassAttributes(RandomLearner):
    centralised = "yes"  # type: ignore[assignment]
    Settings = dict  # type: ignore[assignment]
    metric_names = ("return",)


@pytest.mark.parametrize(
    ("algo", "message"),
    [
        ("cmacop", "'cmacop' is neither a built-in learner (cmacpo, macpo, "),
        ("examples.random_learner", "nor a plug-in module.path:ClassName"),
        ("examples.random_learner:Random-Learner", "nor a plug-in module.path:ClassName"),
        ("examples.no_such_module:X", "no module named 'examples.no_such_module' (install it,"),
        (f"{EXAMPLE}X", "module examples.random_learner has no attribute 'RandomLearnerX'"),
        ("examples.random_learner:np", "np is a module, not a class"),
        (
            "examples.random_learner:RandomSettings",
            "is not a learner (load_agent.learner_interface.AgentLearner): centralised: missing",
        ),
        (f"{HERE}:LacksSettle", "AgentLearner): settle: missing"),
        (
            f"{HERE}:ActsWithOtherParameters",
            "act(self, obs, group=...) does not take (inp, deterministic, group=...)",
        ),
        (
            f"{HERE}:SharesWithoutACritic",
            "SharingLearner): critic_vector: missing; load_critic_vector: missing",
        ),
        (f"{HERE}:BadClassAttributes", "centralised: 'yes' is not a bool"),
        (f"{HERE}:BadClassAttributes", "Settings: <class 'dict'> is not a pydantic BaseModel"),
        (f"{HERE}:BadClassAttributes", "metric_names: 'return' is a common metrics column"),
    ],
)
def test_a_bad_algo_is_refused_naming_what_is_wrong(
    algo: str, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(ValueError) as err:
        learner_kind(algo)
    assert message in str(err.value)
    with pytest.raises(SystemExit) as exit_:  # argparse: before anything is started
        main(["up", "--algo", algo, "--run-dir", "never-made"])
    assert exit_.value.code == 2
    assert f"argument --algo: {err.value}" in capsys.readouterr().err
    with pytest.raises(ValueError) as invalid:  # a run.json naming it
        RunSpec(scenario="ieee33", algo=algo, episodes=1, n_envs=1, seed=0, run="r")
    assert f"algo\n  Value error, {err.value}" in str(invalid.value)


def test_a_module_that_fails_to_import_is_named_with_its_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "broken_plugin.py").write_text("import no_such_dependency\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ValueError) as err:
        learner_kind("broken_plugin:Learner")
    assert str(err.value) == (
        "broken_plugin:Learner: importing broken_plugin failed: ModuleNotFoundError: "
        "No module named 'no_such_dependency'"
    )


def test_settings_are_checked_against_the_plugins_own_model() -> None:
    cases = [
        ({"p_start": 2}, "p_start: Input should be less than or equal to 1"),
        ({"kl_delta": 0.05}, "kl_delta: not a RandomSettings field"),
    ]
    for settings, message in cases:
        with pytest.raises(ValueError, match=f"^--set {message}"):
            check_learner_overrides(EXAMPLE, settings)
        with pytest.raises(ValueError, match=f"learner\n.*--set {message}"):
            RunSpec(
                scenario="ieee33", algo=EXAMPLE, episodes=1, n_envs=1, seed=0, run="r",
                learner=settings,
            )  # fmt: skip
        with pytest.raises(ValueError, match=f"settings.{message}"):
            LearnerSpec(algo=EXAMPLE, settings=settings)
    with pytest.raises(ValueError, match="--set seed: set by --seed, not --set"):
        check_learner_overrides(EXAMPLE, {"seed": 1})
    check_learner_overrides(EXAMPLE, {"p_start": 0.5, "alpha_low": 0.2})
    learner = make_learner(
        LearnerSpec(algo=EXAMPLE, settings={"p_start": 0.5}), harness_loads()[:1], 5, N_RES
    )
    assert isinstance(learner, RandomLearner) and learner.settings.p_start == 0.5


@pytest.mark.parametrize("algo", list(ALGOS))
def test_the_built_in_learners_go_through_the_same_interface(algo: str) -> None:
    kind = learner_kind(algo)
    spec = ALGOS[algo]
    assert kind.settings is LearnerConfig and kind.metric_names == ()
    assert (kind.centralised, kind.shares_critic) == (spec.centralised, spec.shares_critic)
    assert interface_problems(Learner, shares_critic=True) == []
    loads = harness_loads() if spec.centralised else harness_loads()[:1]
    learner = make_learner(LearnerSpec(algo=algo, settings={"hidden": [8]}), loads, 5, N_RES)
    assert isinstance(learner, Learner) and isinstance(learner, SharingLearner)
    assert (learner.centralised, learner.shares_critic) == (kind.centralised, kind.shares_critic)
    assert learner.cfg == LearnerConfig(hidden=(8,))


def test_the_example_resumes_bit_exactly_from_its_checkpoint(tmp_path: Path) -> None:
    """Through the harness's episode loop (the process's calls): two episodes, a checkpoint,
    then the next episode from the loaded state equals the next episode of the original."""
    loads, grid = harness_loads(), SyntheticGrid(harness_loads())

    def groups() -> list[tuple[AgentLearner, list[int]]]:
        spec = LearnerSpec(algo=EXAMPLE, seed=3, settings={"p_start": 0.3})
        return [(make_learner(spec, [p], len(loads), N_RES), [k]) for k, p in enumerate(loads)]

    trained = groups()
    first = run(trained, grid, episodes=2, n_envs=2, seed=0)
    assert [d["mean_alpha"] for d in first[0].diagnostics] != [
        d["mean_alpha"] for d in first[1].diagnostics
    ]
    for k, (learner, _) in enumerate(trained):
        save_checkpoint(tmp_path / str(k), Checkpoint(learner.state_dict(), 2))
    resumed = groups()
    for k, (learner, _) in enumerate(resumed):
        ckpt = load_checkpoint(tmp_path / str(k))
        assert ckpt is not None
        learner.load_state_dict(ckpt.learner)
    a, b = (run(g, grid, episodes=1, n_envs=2, seed=7)[0] for g in (trained, resumed))
    assert np.array_equal(a.returns, b.returns) and np.array_equal(a.costs, b.costs)
    assert a.diagnostics == b.diagnostics
    p_a, p_tr = trained[1][0].episode_loads()  # the evaluation's hourly traces
    assert p_a.shape == p_tr.shape == (2, 24, 1)
    assert np.all((p_tr > 0).sum(axis=1) == loads[1].delta_h)  # one run of Delta hours a day
    with pytest.raises(ValueError, match="episodes: missing"):
        resumed[0][0].load_state_dict({"actor": {}})


def test_a_bid_of_the_wrong_shape_is_an_error_naming_the_learner() -> None:
    spec = LearnerSpec(algo=f"{HERE}:BidsTwice")
    learner = make_learner(spec, harness_loads()[:1], 5, N_RES)
    with pytest.raises(
        ValueError, match=r"^BidsTwice: act\(\) returned shape \(2, 2\), not \(2, 1\)"
    ):
        run([(learner, [0])], SyntheticGrid(harness_loads()), episodes=1, n_envs=2, seed=0)


@pytest.fixture
def plugin_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """The repository root on PYTHONPATH of the processes a test starts (the launcher runs
    ``python -m deploy.cli`` from the working directory, which need not be the root)."""
    parts = [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(parts))


@pytest.mark.integration
@pytest.mark.usefixtures("plugin_path")
def test_the_example_plugin_trains_over_the_bus_as_lcdm_simulate_does(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``lcdm up --algo examples.random_learner:RandomLearner --set p_start=0.3`` (E = 1, two
    episodes): every process exits 0, every agent logs its metrics with the plug-in's own
    column and checkpoints a state that loads back into the plug-in; ``lcdm simulate`` with
    the same seed and settings gives the same returns, emissions and metrics."""
    settings = ["--algo", EXAMPLE, "--set", "p_start=0.3"]
    patient = {"bid_deadline_s": 30.0}  # no bid imputed on a loaded machine: bus == simulate
    run_dir = up(tmp_path, "run", 2, None, seed=5, timing=patient, extra=settings)
    out = tmp_path / "simulate.json"
    scenario = str(fast_scenario(tmp_path, patient))
    argv = ["simulate", "--scenario", scenario, "--episodes", "2", "--envs", "1", "--seed", "5"]
    assert main([*argv, *settings, "--no-eval", "--out", str(out)]) == 0
    assert json.loads(capsys.readouterr().out)["eval_return"] is None  # --no-eval
    history = json.loads(out.read_text())["history"]
    totals = episode_totals(run_dir / "metrics")
    same = pytest.approx  # the team sums add the agents' rows in another order
    assert [t["return"] for t in totals] == same([r["team_return"] for r in history], rel=1e-12)
    assert [t["emission_t"] for t in totals] == same(
        [r["team_emission"] for r in history], rel=1e-12
    )
    simulated = {(r["agent"], r["episode"]): r for h in history for r in h["metrics"]}
    for private in sorted((run_dir / "private").glob("agent-*.json")):
        cfg = AgentConfig.model_validate_json(private.read_text())
        rows = metrics(run_dir, cfg.process)
        assert list(rows[0]) == [*METRIC_FIELDS, "mean_alpha"] and len(rows) == 2
        for row in rows:
            assert row["imputed_hours"] == "0", row
            sim = simulated[(row["agent"], int(row["episode"]))]
            assert float(row["return"]) == pytest.approx(sim["return"], rel=1e-12)
            assert float(row["cost"]) == pytest.approx(sim["cost"], rel=1e-12)
            assert float(row["mean_alpha"]) == sim["mean_alpha"] and 0 < sim["mean_alpha"] < 1
            assert math.isnan(float(row["kl"])) and row["cpo_case"] == ""
        saved = events(run_dir, cfg.process, "checkpoint saved")
        assert [e["episodes_done"] for e in saved] == [1, 2]
        check_checkpoint(cfg)  # loads into the plug-in, as a restarted process would


@pytest.mark.integration
@pytest.mark.usefixtures("plugin_path")
def test_a_plugin_hears_no_other_agents_keys_with_its_processs_credentials(
    tmp_path: Path,
) -> None:
    """The access control comes from the scenario, not from the learner: a plug-in subscribing
    with its process's own session credentials to every other agent's bid, ready and critic
    keys (one by one, by wildcard, and ``**``) receives none of them over two episodes, while
    its subscriptions to what the process may hear (the DSO's messages, its neighbours'
    critics) do receive."""
    run_dir = up(
        tmp_path, "run", 2, None, seed=5, extra=["--algo", "tests.snooping_learner:SnoopingLearner"]
    )
    for agent in ("12", "17", "19", "22", "25"):
        last = metrics(run_dir, f"agent-{agent}")[-1]
        assert float(last["heard_dso"]) >= 2 * 24, last
        assert float(last["heard_neighbour_critics"]) >= 2, last  # each neighbour's, episode 0
        assert float(last["heard_forbidden"]) == 0, last
