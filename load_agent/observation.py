"""Observations of a load agent: the public part (what the DSO publishes) and the private part.

Public part s_pub for E parallel days, fixed normalisation by ``ObsScales``
(docs/design.md#observation)::

    [sin(2 pi h/24), cos(2 pi h/24), h/24,
     price / price_scale, grid_ci / ci_scale, res_avail [R] / res_scale,
     last_dlmp [A] / price_scale, last_ci [A] / ci_scale, last_demand [A] / demand_scale]

Private part of one load (``PRIVATE_DIM`` features)::

    [P_uc now / p_uc_mw, running, done, hours done / Delta, hours left / 24,
     cumulative emission / allowance, remaining allowance / allowance]
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from load_agent.loads import LoadState

HOURS_PER_DAY = 24
PRIVATE_DIM = 7


class ObsScales(BaseModel):
    """Fixed scales of the public observation (the same for every agent)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    price_usd_per_mwh: float = Field(100.0, gt=0)
    ci_t_per_mwh: float = Field(1.0, gt=0)
    res_mw: float = Field(1.0, gt=0)
    demand_mw: float = Field(1.0, gt=0)


@dataclass(frozen=True)
class ObservedClearing:
    """The agent's view of one cleared hour at all A agent buses, [E, A] each: what it takes
    from a Signal's ``SignalCleared`` (or the in-process simulator's clearing)."""

    dlmp_usd_per_mwh: np.ndarray
    ci_t_per_mwh: np.ndarray
    demand_mw: np.ndarray


@dataclass(frozen=True)
class PublicInputs:
    """Public inputs of one hour for E days: the forecast of this hour and the last cleared hour.

    ``last_*`` are [E, A] (A = all agents of the Signal, zeros at t = 0)."""

    hour_of_day: int
    price_usd_per_mwh: np.ndarray
    grid_ci_t_per_mwh: np.ndarray
    res_avail_mw: np.ndarray
    last_dlmp_usd_per_mwh: np.ndarray
    last_ci_t_per_mwh: np.ndarray
    last_demand_mw: np.ndarray


def public_inputs(
    t: int,
    price_usd_per_mwh: np.ndarray,
    grid_ci_t_per_mwh: np.ndarray,
    res_avail_mw: np.ndarray,
    last: ObservedClearing | None,
    n_agents: int,
) -> PublicInputs:
    """The public inputs of hour t (of the episode, or of the day: only t % 24 is kept): this
    hour's forecast and the last cleared hour (zeros at the first hour). The one constructor of
    every caller: the agent process, the in-process simulator and the tests' synthetic market."""
    zeros = np.zeros((len(price_usd_per_mwh), n_agents))
    return PublicInputs(
        hour_of_day=t % 24,
        price_usd_per_mwh=price_usd_per_mwh,
        grid_ci_t_per_mwh=grid_ci_t_per_mwh,
        res_avail_mw=res_avail_mw,
        last_dlmp_usd_per_mwh=zeros if last is None else last.dlmp_usd_per_mwh,
        last_ci_t_per_mwh=zeros if last is None else last.ci_t_per_mwh,
        last_demand_mw=zeros if last is None else last.demand_mw,
    )


def public_dim(n_agents_public: int, n_res: int) -> int:
    """Length of the public observation for A agent buses and R renewable units."""
    return 3 + 2 + n_res + 3 * n_agents_public


def public_obs(inp: PublicInputs, scales: ObsScales) -> np.ndarray:
    """[E, d_pub] float32 public observation (layout in the module docstring)."""
    price = np.asarray(inp.price_usd_per_mwh, dtype=float)
    n_envs = price.shape[0]
    phase = 2.0 * np.pi * inp.hour_of_day / HOURS_PER_DAY
    clock = np.array([np.sin(phase), np.cos(phase), inp.hour_of_day / HOURS_PER_DAY])
    parts = [
        np.broadcast_to(clock, (n_envs, 3)),
        price[:, None] / scales.price_usd_per_mwh,
        np.asarray(inp.grid_ci_t_per_mwh, dtype=float)[:, None] / scales.ci_t_per_mwh,
        np.asarray(inp.res_avail_mw, dtype=float).reshape(n_envs, -1) / scales.res_mw,
        np.asarray(inp.last_dlmp_usd_per_mwh, dtype=float) / scales.price_usd_per_mwh,
        np.asarray(inp.last_ci_t_per_mwh, dtype=float) / scales.ci_t_per_mwh,
        np.asarray(inp.last_demand_mw, dtype=float) / scales.demand_mw,
    ]
    return np.concatenate(parts, axis=1).astype(np.float32)


def observe(
    inp: PublicInputs, scales: ObsScales, state: LoadState, uc_now_mw: np.ndarray
) -> np.ndarray:
    """[E, d_pub + n_loads * PRIVATE_DIM] float32: what the actor of the loads of ``state``
    sees, s_pub followed by their private part (the agent process's and the env's one path)."""
    return np.concatenate([public_obs(inp, scales), private_obs(state, uc_now_mw)], axis=1)


def private_obs(state: LoadState, uc_now_mw: np.ndarray) -> np.ndarray:
    """[E, n_loads * PRIVATE_DIM] float32 private observation of the loads of ``state``."""
    p_uc = np.array([p.p_uc_mw for p in state.params])
    allowance = np.array([p.allowance_t for p in state.params])
    used = state.cum_emission_t / allowance
    running = state.running
    feats = np.stack(
        [
            np.asarray(uc_now_mw, dtype=float) / p_uc,
            running.astype(float),
            (state.started & ~running).astype(float),
            state.hours_done / state.delta,
            np.full(used.shape, state.hours_left / HOURS_PER_DAY),
            used,
            1.0 - used,
        ],
        axis=-1,
    )
    return feats.reshape(feats.shape[0], -1).astype(np.float32)


@dataclass(frozen=True)
class Feature:
    """One component of an observation vector: its name, what it is, its unit after the fixed
    scaling (e.g. "100 $/MWh": the value times 100 is in $/MWh) and its range."""

    name: str
    description: str
    unit: str
    low: float = -math.inf
    high: float = math.inf


def obs_features(agent_ids: list[str], n_res: int, scales: ObsScales) -> list[Feature]:
    """The components of ``observe``'s vector for one load, in order (the module docstring's
    layout): s_pub over the agent buses ``agent_ids`` and R renewables (sgen order), then the
    PRIVATE_DIM private features. ``last_*`` are 0 at the first hour."""
    price, ci = f"{scales.price_usd_per_mwh:g} $/MWh", f"{scales.ci_t_per_mwh:g} t/MWh"
    mw = f"{scales.demand_mw:g} MW"
    public = [
        Feature("hour_sin", "sin(2 pi h / 24) of the hour of day h", "1", -1.0, 1.0),
        Feature("hour_cos", "cos(2 pi h / 24) of the hour of day h", "1", -1.0, 1.0),
        Feature("hour_frac", "h / 24", "day", 0.0, 1.0),
        Feature("price", "wholesale (grid import) price forecast of this hour", price),
        Feature("grid_ci", "carbon intensity of grid imports this hour", ci, 0.0),
    ]
    res = f"{scales.res_mw:g} MW"
    public += [Feature(f"res_avail[{r}]", f"renewable {r}'s available output", res, 0.0)
               for r in range(n_res)]  # fmt: skip
    public += [Feature(f"last_dlmp[{a}]", f"last hour's DLMP at bus {a}", price)
               for a in agent_ids]  # fmt: skip
    public += [Feature(f"last_ci[{a}]", f"last hour's carbon intensity at bus {a}", ci, 0.0)
               for a in agent_ids]  # fmt: skip
    public += [Feature(f"last_demand[{a}]", f"last hour's cleared demand of agent {a}", mw, 0.0)
               for a in agent_ids]  # fmt: skip
    private = [
        Feature("uc_now", "own uncontrollable load P_uc this hour", "p_uc_mw", 0.0),
        Feature("running", "the transferable load is mid-run (1) or not (0)", "1", 0.0, 1.0),
        Feature("done", "the transferable run is over for the day", "1", 0.0, 1.0),
        Feature("hours_done", "hours of the run done / Delta", "Delta", 0.0, 1.0),
        Feature("hours_left", "hours left in the day, this one included, / 24", "day", 0.0, 1.0),
        Feature("emission_used", "own emission so far / daily allowance (7)", "allowance", 0.0),
        Feature("allowance_left", "1 - emission_used", "allowance", -math.inf, 1.0),
    ]
    assert len(private) == PRIVATE_DIM
    return public + private
