"""One hour of market clearing for E parallel days, and the book of bids: pure, no bus.

The DSO process feeds bids in and publishes what comes out; ``lcdm verify`` re-runs the same
functions on a recording, so one code path serves live clearing and its audit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bus_schema import group_starts
from dso_service.carbon import nodal_intensity
from dso_service.grid import Grid
from dso_service.opf import OPFResult, OPFSolver
from dso_service.profiles import Profiles


@dataclass(frozen=True)
class HourInputs:
    """The DSO's private data for one hour of E days (background load, RES, prices)."""

    hour_of_day: int
    p_bg_mw: np.ndarray  # [E, n_bus] background load
    q_bg_mvar: np.ndarray  # [E, n_bus]
    res_avail_mw: np.ndarray  # [E, R] available renewable output (public forecast)
    price_usd_per_mwh: np.ndarray  # [E] wholesale price (public)
    grid_ci_t_per_mwh: np.ndarray  # [E] grid carbon intensity (public)


def hour_inputs(grid: Grid, profiles: Profiles, days: np.ndarray, hour: int) -> HourInputs:
    """Background load = nominal bus load x the day's load shape; RES = capacity x availability."""
    rows = np.asarray(days, dtype=np.int64) * 24 + hour
    shape = profiles.load_shape[rows][:, None]
    avail = np.stack([getattr(profiles, kind)[rows] for kind in grid.res_kind], axis=1)
    return HourInputs(
        hour_of_day=hour,
        p_bg_mw=shape * grid.p_load_mw[None, :],
        q_bg_mvar=shape * grid.q_load_mvar[None, :],
        res_avail_mw=avail * grid.res_capacity_mw[None, :],
        price_usd_per_mwh=profiles.price_usd_per_mwh[rows].astype(float),
        grid_ci_t_per_mwh=profiles.grid_ci_t_per_mwh[rows].astype(float),
    )


@dataclass(frozen=True)
class MarketClearing:
    """The DSO's own outcome of clearing one hour: what it publishes at the agent buses (as a
    ``bus_schema.SignalCleared``) and at every bus (``bus_schema.BusResults``), plus the raw
    OPF results it keeps. A day the OPF did not clear has 0 in every array."""

    dlmp_usd_per_mwh: np.ndarray  # [E, A]
    ci_t_per_mwh: np.ndarray  # [E, A]
    shed_mw: np.ndarray  # [E, A]
    v_pu_min: np.ndarray  # [E]
    v_pu_max: np.ndarray  # [E]
    bus_vm_pu: np.ndarray  # [E, n_bus]
    bus_dlmp_usd_per_mwh: np.ndarray  # [E, n_bus]
    bus_ci_t_per_mwh: np.ndarray  # [E, n_bus]
    results: list[OPFResult]

    @property
    def ok(self) -> bool:
        return all(r.status == "optimal" for r in self.results)

    @staticmethod
    def concat(parts: list[MarketClearing]) -> MarketClearing:
        """The clearings of consecutive groups of days as one clearing of all of them."""
        if len(parts) == 1:
            return parts[0]
        return MarketClearing(
            *(np.concatenate([getattr(p, f) for p in parts]) for f in _ARRAY_FIELDS),
            results=[r for p in parts for r in p.results],
        )


_ARRAY_FIELDS = (
    "dlmp_usd_per_mwh", "ci_t_per_mwh", "shed_mw", "v_pu_min", "v_pu_max",
    "bus_vm_pu", "bus_dlmp_usd_per_mwh", "bus_ci_t_per_mwh",
)  # fmt: skip


def groups_of(n_envs: int, n_groups: int) -> list[tuple[int, int]]:
    """(start, size) of ``n_groups`` consecutive groups of E days, sizes as equal as they can
    be (larger first); at most E groups."""
    k = max(1, min(n_groups, n_envs))
    sizes = [n_envs // k + (g < n_envs % k) for g in range(k)]
    return list(zip(group_starts(sizes), sizes, strict=True))


def rows(inputs: HourInputs, start: int, size: int) -> HourInputs:
    """The hour inputs of days ``start:start + size``."""
    sl = slice(start, start + size)
    return HourInputs(
        inputs.hour_of_day,
        inputs.p_bg_mw[sl],
        inputs.q_bg_mvar[sl],
        inputs.res_avail_mw[sl],
        inputs.price_usd_per_mwh[sl],
        inputs.grid_ci_t_per_mwh[sl],
    )


def clear_hour(
    opf: OPFSolver,
    grid: Grid,
    inputs: HourInputs,
    agent_bus: np.ndarray,
    demand_mw: np.ndarray,
    power_factor: float,
) -> MarketClearing:
    """Clear E copies of one hour: agents' demand [E, A] added at their buses, one batched OPF.

    Agent reactive demand is P tan(acos(pf)). DLMP is the OPF's dual of (12), carbon intensity
    the carbon emission flow (26) of the cleared dispatch.
    """
    tan_phi = np.tan(np.arccos(power_factor))
    p = inputs.p_bg_mw.copy()
    q = inputs.q_bg_mvar.copy()
    np.add.at(p, (slice(None), agent_bus), demand_mw)
    np.add.at(q, (slice(None), agent_bus), demand_mw * tan_phi)
    results = opf.solve_batch(
        p, q, inputs.res_avail_mw, inputs.price_usd_per_mwh, inputs.grid_ci_t_per_mwh
    )
    n_envs = demand_mw.shape[0]
    vm, dlmp, ci = (np.zeros((n_envs, grid.n_bus)) for _ in range(3))  # every bus
    shed = np.zeros((n_envs, len(agent_bus)))
    for e, res in enumerate(results):
        if res.status != "optimal":
            continue
        vm[e] = res.v_pu
        dlmp[e] = res.dlmp_usd_per_mwh
        ci[e] = nodal_intensity(grid, res)
        shed[e] = res.shed_mw[agent_bus]
    ok = np.array([r.status == "optimal" for r in results])
    v_min = np.where(ok, vm.min(axis=1), 0.0)
    v_max = np.where(ok, vm.max(axis=1), 0.0)
    return MarketClearing(
        dlmp[:, agent_bus], ci[:, agent_bus], shed, v_min, v_max, vm, dlmp, ci, results
    )


class BidBook:
    """Bids of the open hours, and each agent's last valid bid per hour of day for imputation.

    An open hour is a slot (t, start): hour t of the group of days that begins at ``start``
    (0 with one group of all E days). A missing or rejected bid is imputed, day by day, with
    that agent's last valid bid for the same hour of day, else its last valid bid of any hour,
    else zero demand.
    """

    def __init__(self, agent_ids: list[str], n_envs: int, horizon: int) -> None:
        self.agent_ids = list(agent_ids)
        self.n_envs = n_envs
        self.horizon = horizon
        self.last_by_hour = np.full((len(agent_ids), horizon, n_envs), np.nan)
        self.last_any = np.full((len(agent_ids), n_envs), np.nan)
        self._open: dict[tuple[int, int], tuple[int, dict[str, np.ndarray]]] = {}

    def open_hour(self, t: int, start: int = 0, size: int | None = None) -> None:
        """Open slot (t, start) of ``size`` days (default all E) for bids."""
        self._open[(t, start)] = (self.n_envs if size is None else size, {})

    def is_open(self, t: int, start: int = 0) -> bool:
        return (t, start) in self._open

    def offer(self, agent_id: str, demand_mw: np.ndarray, t: int, start: int = 0) -> bool:
        """Take a valid bid for an open slot; a second bid of the same agent is ignored."""
        bids = self._open[(t, start)][1]
        if agent_id not in self.agent_ids or agent_id in bids:
            return False
        bids[agent_id] = np.asarray(demand_mw, dtype=float)
        return True

    def has(self, agent_id: str, t: int, start: int = 0) -> bool:
        return agent_id in self._open[(t, start)][1]

    def close_hour(self, t: int, start: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Demand [n, A] of slot (t, start) and the imputed mask [n, A] (n = the slot's days);
        remembers the valid bids."""
        size, bids = self._open.pop((t, start))
        sl = slice(start, start + size)
        demand = np.zeros((size, len(self.agent_ids)))
        imputed = np.zeros_like(demand, dtype=bool)
        for a, agent_id in enumerate(self.agent_ids):
            bid = bids.get(agent_id)
            if bid is not None:
                demand[:, a] = bid
                self.last_by_hour[a, t, sl] = bid
                self.last_any[a, sl] = bid
                continue
            imputed[:, a] = True
            for fallback in (self.last_by_hour[a, t, sl], self.last_any[a, sl]):
                if not np.isnan(fallback).any():
                    demand[:, a] = fallback
                    break
        return demand, imputed

    def state(self) -> dict[str, list]:
        return {"last_by_hour": self.last_by_hour.tolist(), "last_any": self.last_any.tolist()}

    def load_state(self, state: dict[str, list]) -> None:
        last_by_hour = np.asarray(state["last_by_hour"], dtype=float)
        last_any = np.asarray(state["last_any"], dtype=float)
        if last_by_hour.shape != self.last_by_hour.shape or last_any.shape != self.last_any.shape:
            raise ValueError("bid book state: shapes do not match this deployment")
        self.last_by_hour, self.last_any = last_by_hour, last_any
