"""The DSO's clearing of a scenario as one in-process function: the market the in-process
simulator trains against and the oracle's references clear through (no bus, no processes)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from deploy.scenario.model import Scenario
from dso_service.days import EpisodeDraw
from dso_service.grid import load_grid
from dso_service.market import clear_hour, hour_inputs
from dso_service.opf_choice import make_opf
from dso_service.opf_paths import OPFPath
from dso_service.profiles import load_profiles
from load_agent.observation import ObservedClearing, PublicInputs, public_inputs


@dataclass(frozen=True)
class ProfileDays:
    """E days of the profile year: their indices, every agent's meter data [E, T, A] and the
    episode's sampling seed."""

    days: np.ndarray
    uc_mw: np.ndarray
    seed: int


class RealMarket:
    """The DSO's clearing of a scenario (a ``load_agent.episode_loop.Market``): OPF prices and
    intensities on the profile year, cleared on the OPF path ``opf``."""

    def __init__(self, scn: Scenario, opf: OPFPath = "fast") -> None:
        self.scn = scn
        self.agent_ids = scn.agent_ids
        self.horizon = scn.horizon
        self.grid = load_grid(scn.network)
        self.opf = make_opf(self.grid, opf)
        self.profiles = load_profiles()
        self.agent_bus = np.array([self.grid.bus_index(a) for a in self.agent_ids])
        self.n_res = len(self.grid.res_capacity_mw)
        self.uc_year = np.stack([a.meter_mw() for a in scn.agents], axis=-1)  # [365, 24, A]
        self.opf_s = 0.0  # seconds spent clearing so far (the DSO's OPF time)

    def days(self, draw: EpisodeDraw) -> ProfileDays:
        days = np.asarray(draw.days, dtype=np.int64)
        return ProfileDays(days, self.uc_year[days, : self.horizon], draw.seed)

    def inputs(self, days: ProfileDays, t: int, last: ObservedClearing | None) -> PublicInputs:
        hour = hour_inputs(self.grid, self.profiles, days.days, t)
        return public_inputs(
            t,
            hour.price_usd_per_mwh,
            hour.grid_ci_t_per_mwh,
            hour.res_avail_mw,
            last,
            len(self.agent_ids),
        )

    def clear(self, days: ProfileDays, t: int, demand_mw: np.ndarray) -> ObservedClearing:
        hour = hour_inputs(self.grid, self.profiles, days.days, t)
        tic = time.perf_counter()
        cleared = clear_hour(
            self.opf, self.grid, hour, self.agent_bus, demand_mw, self.scn.agent_power_factor
        )
        self.opf_s += time.perf_counter() - tic
        return ObservedClearing(cleared.dlmp_usd_per_mwh, cleared.ci_t_per_mwh, demand_mw.copy())
