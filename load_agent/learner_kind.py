"""What ``--algo`` names, and the one way every learner is built.

``--algo`` is a built-in algorithm of ``load_agent.algos.ALGOS`` or a plug-in ``module:Class``
(the module importable by the launcher and the agent processes: installed, or on PYTHONPATH).
Either resolves to a ``LearnerKind``: its settings model (what ``--set`` is checked against),
whether it is centralised and shares a critic (what the launcher needs to split the scenario
into processes), its own metrics columns, and how to build it. A plug-in class is checked
against the learner interface (``load_agent.learner_interface``) when it is resolved, so a
missing method or a wrong signature is an error naming it before any process starts.

``make_learner`` is the one constructor of the agent process, the launcher's checkpoint check,
``lcdm simulate`` and the tests. Torch is imported only when a built-in learner is built.
"""

from __future__ import annotations

import functools
import importlib
import inspect
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from bus_schema.field_errors import field_errors
from load_agent.algos import ALGOS
from load_agent.learner_config import LearnerConfig
from load_agent.learner_interface import AgentLearner, LearnerSetup, SharingLearner
from load_agent.loads import LoadParams
from load_agent.metrics_log import METRIC_FIELDS

PLUGIN_FORM = "module.path:ClassName"
_PLUGIN = re.compile(r"(?P<module>[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*):(?P<attr>[A-Za-z_]\w*)")


class NoSettings(BaseModel):
    """The settings of a plug-in without a ``Settings`` model: none."""

    model_config = ConfigDict(extra="forbid", frozen=True)


@dataclass(frozen=True)
class LearnerKind:
    """One ``--algo``: what the launcher needs before any process starts, and the builder."""

    algo: str
    settings: type[BaseModel]
    centralised: bool
    shares_critic: bool
    metric_names: tuple[str, ...]
    build: Callable[[Any, LearnerSetup], AgentLearner]

    def settings_of(self, overrides: Mapping[str, Any]) -> BaseModel:
        """The settings model with ``overrides`` (``--set``); ValueError ``"<field>: <why>"``
        naming the first field that is unknown or does not validate."""
        name = self.settings.__name__
        if unknown := sorted(set(overrides) - set(self.settings.model_fields)):
            raise ValueError(f"{unknown[0]}: not a {name} field")
        try:
            return self.settings.model_validate(dict(overrides))
        except ValidationError as err:
            raise ValueError(field_errors(err, name)[0]) from None


def _builtin(settings: LearnerConfig, setup: LearnerSetup) -> AgentLearner:
    from load_agent.learners import Learner  # torch: only where a learner is built

    return Learner(settings, setup)


@functools.cache
def learner_kind(algo: str) -> LearnerKind:
    """The learner ``algo`` names; ValueError saying why when it names none (a malformed string,
    a module that does not import, a missing attribute, a class that is not a learner)."""
    if algo in ALGOS:
        spec = ALGOS[algo]  # type: ignore[index]
        return LearnerKind(algo, LearnerConfig, spec.centralised, spec.shares_critic, (), _builtin)
    match = _PLUGIN.fullmatch(algo)
    if match is None:
        raise ValueError(
            f"{algo!r} is neither a built-in learner ({', '.join(ALGOS)}) nor a plug-in "
            f"{PLUGIN_FORM}"
        )
    return _plugin_kind(algo, _import_class(algo, match["module"], match["attr"]))


def _import_class(algo: str, module: str, attr: str) -> type:
    try:
        imported = importlib.import_module(module)
    except Exception as err:  # whatever the plug-in's module raises while it is imported
        if isinstance(err, ModuleNotFoundError) and f"{module}.".startswith(f"{err.name}."):
            raise ValueError(
                f"{algo}: no module named {err.name!r} (install it, or put the directory that "
                "holds it on PYTHONPATH)"
            ) from None
        raise ValueError(
            f"{algo}: importing {module} failed: {type(err).__name__}: {err}"
        ) from None
    if not hasattr(imported, attr):
        raise ValueError(f"{algo}: module {module} has no attribute {attr!r}")
    cls = getattr(imported, attr)
    if not isinstance(cls, type):
        raise ValueError(f"{algo}: {attr} is a {type(cls).__name__}, not a class")
    return cls


def _plugin_kind(algo: str, cls: type) -> LearnerKind:
    """The kind of a plug-in class, or ValueError listing everything it lacks."""
    problems = []
    flags: dict[str, bool] = {}
    for name in ("centralised", "shares_critic"):
        value = getattr(cls, name, None)
        if not isinstance(value, bool):
            got = "missing" if value is None else f"{value!r} is not a bool"
            problems.append(f"{name}: {got} (a bool class attribute)")
        flags[name] = value is True
    if flags["centralised"] and flags["shares_critic"]:
        problems.append("shares_critic: a centralised learner has no neighbours to share with")
    settings = getattr(cls, "Settings", NoSettings)
    if not (isinstance(settings, type) and issubclass(settings, BaseModel)):
        problems.append(f"Settings: {settings!r} is not a pydantic BaseModel subclass")
    metric_names = getattr(cls, "metric_names", ())
    problems += _metric_name_problems(metric_names)
    problems += interface_problems(cls, flags["shares_critic"])
    if problems:
        protocol = "SharingLearner" if flags["shares_critic"] else "AgentLearner"
        raise ValueError(
            f"{algo} is not a learner (load_agent.learner_interface.{protocol}): "
            + "; ".join(problems)
        )
    return LearnerKind(
        algo, settings, flags["centralised"], flags["shares_critic"], tuple(metric_names), cls
    )


def _metric_name_problems(names: object) -> list[str]:
    if not isinstance(names, (tuple, list)) or not all(isinstance(n, str) for n in names):
        return [f"metric_names: {names!r} is not a tuple of column names"]
    if common := sorted(set(names) & set(METRIC_FIELDS)):
        return [f"metric_names: {common[0]!r} is a common metrics column (metrics_log)"]
    if len(set(names)) < len(names):
        return ["metric_names: a name is given twice"]
    return []


def _methods(protocol: type) -> dict[str, inspect.Signature]:
    """The methods a protocol class declares itself, with their signatures."""
    return {
        name: inspect.signature(value)
        for name, value in vars(protocol).items()
        if inspect.isfunction(value) and not name.startswith("_")
    }


def interface_problems(cls: type, shares_critic: bool) -> list[str]:
    """What ``cls`` lacks of the learner interface's constructor and methods (of
    ``SharingLearner`` when it shares its critic): each missing one, and each whose parameters
    do not take the interface's call by position and by name."""
    methods = _methods(AgentLearner) | (_methods(SharingLearner) if shares_critic else {})
    problems = []
    if not _binds(inspect.signature(cls), ["settings", "setup"], []):
        problems.append(
            f"__init__({_names(inspect.signature(cls))}) does not take (settings, setup)"
        )
    for name, expected in methods.items():
        method = getattr(cls, name, None)
        if not callable(method):
            problems.append(f"{name}: missing")
            continue
        params = list(expected.parameters.values())[1:]  # after self
        required = [p.name for p in params if p.default is inspect.Parameter.empty]
        optional = [p.name for p in params if p.default is not inspect.Parameter.empty]
        actual = inspect.signature(method)
        if not _binds(actual, ["self", *required], optional):
            wanted = ", ".join([*required, *(f"{o}=..." for o in optional)])
            problems.append(f"{name}({_names(actual)}) does not take ({wanted})")
    return problems


def _names(sig: inspect.Signature) -> str:
    """A signature's parameters by name (``x=...`` with a default, ``*args``, ``**kw``)."""
    stars = {inspect.Parameter.VAR_POSITIONAL: "*", inspect.Parameter.VAR_KEYWORD: "**"}
    return ", ".join(
        stars.get(p.kind, "") + p.name + ("" if p.default is inspect.Parameter.empty else "=...")
        for p in sig.parameters.values()
    )


def _binds(sig: inspect.Signature, required: Sequence[str], optional: Sequence[str]) -> bool:
    """``sig`` takes ``required`` by position and by name, and ``optional`` by name."""
    keywords = dict.fromkeys(optional)
    try:
        sig.bind(*required, **keywords)
        sig.bind(required[0], **dict.fromkeys(required[1:]), **keywords)
    except TypeError:
        return False
    return True


class LearnerSpec(BaseModel):
    """One process's learner: ``--algo``, its seed and its ``--set`` settings, checked against
    the learner's own settings model when read (what its private config holds)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    algo: str = Field(description="a built-in name (load_agent.algos) or a plug-in module:Class")
    seed: int = Field(0, description="the learner's seed (run seed x 1000 + process index)")
    settings: dict[str, Any] = Field(
        default_factory=dict, description="the learner's settings given with --set KEY=VALUE"
    )

    @model_validator(mode="after")
    def _a_learner_with_these_settings(self) -> LearnerSpec:
        try:
            kind = learner_kind(self.algo)
        except ValueError as err:
            raise ValueError(f"algo: {err}") from None
        try:
            kind.settings_of(self.settings)
        except ValueError as err:
            raise ValueError(f"settings.{err}") from None
        return self


def make_learner(
    spec: LearnerSpec,
    loads: Sequence[LoadParams],
    n_agents: int,
    n_res: int,
    horizon: int = 24,
) -> AgentLearner:
    """The learner of ``spec`` over ``loads`` (``LearnerSetup``'s fields), built-in or plug-in."""
    kind = learner_kind(spec.algo)
    setup = LearnerSetup(spec.algo, spec.seed, tuple(loads), n_agents, n_res, horizon)
    return kind.build(kind.settings_of(spec.settings), setup)
