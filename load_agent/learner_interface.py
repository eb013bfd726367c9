"""The learner interface: what an agent process (and ``lcdm simulate``'s loop) calls on a learner.

Every learner, the built-in ones (``load_agent.learners.Learner`` for each name of
``load_agent.algos.ALGOS``) and a plug-in named ``--algo module:Class``, is built as
``Class(settings, setup)`` and driven through these methods only; ``load_agent.learner_kind``
checks that a plug-in class has them before any process starts (docs/design.md#learner-plug-ins).

Per episode (docs/design.md#episode-protocol): ``begin_episode``, then for every hour of each
group of days ``act`` (the demand it bids) and, once the DSO has cleared the hour, ``settle``;
after the last hour of a training episode ``update`` (``lcdm simulate`` calls it after an
evaluation episode too, begun with ``train=False``: nothing is to be learnt from it), after an
evaluation episode ``episode_loads``; a void or superseded attempt is ``discard_episode``
instead. After a training episode's update
a learner with ``shares_critic`` gives ``critic_vector`` to its graph neighbours and gets the
mixed vector (53) back with ``load_critic_vector``; then ``state_dict`` is checkpointed.
A restarted process calls ``load_state_dict`` with the last checkpoint.

A learner sees only what its process holds: its own loads, meter data and settlement, and the
public inputs of every hour. It gets no bus session and cannot subscribe to anything: what its
process hears is fixed by the router's access control, generated from the scenario.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from load_agent.loads import LoadParams
from load_agent.observation import PublicInputs


@dataclass(frozen=True)
class LearnerSetup:
    """What the process gives every learner besides its settings."""

    algo: str
    """``--algo`` as given: a built-in name or ``module:Class``."""
    seed: int
    """This learner's seed (run seed x 1000 + the process's index): all its randomness."""
    loads: tuple[LoadParams, ...]
    """The loads it holds (one, or every load for a centralised learner), in bid order."""
    n_agents: int
    """Agents of the public Signal: the width A of ``PublicInputs.last_*``."""
    n_res: int
    """Renewable units of the public forecast (``PublicInputs.res_avail_mw`` [E, R])."""
    horizon: int = 24
    """Hours T of an episode."""


@runtime_checkable
class AgentLearner(Protocol):
    """One learner over ``setup.loads``. Arrays are [n, n_loads] for the n days of a group (E
    with one group), loads in ``setup.loads`` order; MW, $/MWh, t/MWh, $ and t."""

    centralised: bool
    """True: one process holds every load (and is the only agent process)."""
    shares_critic: bool
    """True: ``critic_vector``/``load_critic_vector`` take part in consensus (53)."""

    def begin_episode(
        self,
        uc_mw: np.ndarray,
        train: bool,
        seed: int | None = None,
        group_sizes: Sequence[int] | None = None,
    ) -> None:
        """Start E days with own meter data ``uc_mw`` [E, T, n_loads]; ``seed`` is the
        episode's (the same when the episode is run again after a fault); the days are acted
        and settled in consecutive groups of ``group_sizes`` (default one group of E)."""
        ...

    def discard_episode(self) -> None:
        """Forget the episode in progress (void or superseded): learn nothing of it."""
        ...

    def act(self, inp: PublicInputs, deterministic: bool, group: int = 0) -> np.ndarray:
        """The group's demand for its current hour (6), [n, n_loads] MW; it must respect the
        feasibility mask (3)-(4) (``loads.LoadState``). ``deterministic`` in evaluation."""
        ...

    def settle(
        self,
        dlmp_usd_per_mwh: np.ndarray,
        ci_t_per_mwh: np.ndarray,
        valid: np.ndarray,
        group: int = 0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The group's hour last acted, cleared at the own buses: (reward $, emission t)
        ``loads.settle`` gives for what it bid, [n, n_loads] each; what the metrics and the
        evaluation report. ``valid`` is False where the DSO imputed its bid."""
        ...

    def update(self) -> Mapping[str, float]:
        """End of the episode: learn (training episodes) and return its diagnostics: values of
        the common metrics columns (``metrics_log.DIAGNOSTICS``) and of the class's
        ``metric_names``; one missing is NaN, any other key is not logged."""
        ...

    def episode_loads(self) -> tuple[np.ndarray, np.ndarray]:
        """The adjustable and transferable load (MW) of every hour acted in this episode,
        [E, t, n_loads] each: the evaluation's hourly traces (eval.json, the figures)."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume exactly at an episode boundary (``torch.save``-able)."""
        ...

    def load_state_dict(self, d: dict[str, Any]) -> None:
        """Resume from ``state_dict()``'s output; ValueError ``"<field>: <why>"`` if not its."""
        ...


@runtime_checkable
class SharingLearner(AgentLearner, Protocol):
    """A learner with ``shares_critic``: what consensus (53) averages over the graph."""

    def critic_vector(self) -> np.ndarray:
        """The shared parameters, flat float32, the same length at every agent."""
        ...

    def load_critic_vector(self, v: np.ndarray) -> None:
        """Take the mixed vector (``critic_vector``'s layout) in place of its own."""
        ...


def checked_demand(algo: str, demand: object, n_envs: int, n_loads: int) -> np.ndarray:
    """``act``'s result as a float array [n_envs, n_loads]; ValueError naming the learner and
    what is wrong otherwise (before a bid of the wrong shape or a NaN leaves the process)."""
    out = np.asarray(demand, dtype=float)
    if out.shape != (n_envs, n_loads):
        raise ValueError(f"{algo}: act() returned shape {out.shape}, not ({n_envs}, {n_loads})")
    if not np.isfinite(out).all():
        raise ValueError(f"{algo}: act() returned a demand that is not finite")
    return out
