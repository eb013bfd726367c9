"""Deterministic synthetic operating hours for the grid tests (independent of the profile data
set): a 0.5..1.1 daily load shape with seeded per-bus noise, renewable availability in
[0, 1] x capacity, wholesale prices in 20..200 $/MWh and grid intensities in 0.3..0.7 t/MWh;
and ``CIGRE_MV``, the feeder of examples/cigre_mv (not in the repository: pandapower builds
it), beside the built-in networks."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from dso_service.feeder import Feeder, Network
from dso_service.grid import Grid, load_grid
from dso_service.opf import OPF

CIGRE_MV_SCENARIO = Path(__file__).parents[1] / "examples" / "cigre_mv" / "cigre-mv.toml"
CIGRE_MV = Feeder.model_validate(
    tomllib.loads(CIGRE_MV_SCENARIO.read_text())["network"],
    context={"base_dir": str(CIGRE_MV_SCENARIO.parent)},
)
"""pandapower's CIGRE MV network with its switches open to the radial benchmark topology."""


@dataclass(frozen=True)
class Hours:
    """E operating hours: loads [E, n_bus], availability [E, n_res], price and intensity [E]."""

    p_load_mw: np.ndarray
    q_load_mvar: np.ndarray
    res_avail_mw: np.ndarray
    price_usd_per_mwh: np.ndarray
    grid_ci_t_per_mwh: np.ndarray

    def args(self) -> tuple[np.ndarray, ...]:
        return (
            self.p_load_mw,
            self.q_load_mvar,
            self.res_avail_mw,
            self.price_usd_per_mwh,
            self.grid_ci_t_per_mwh,
        )

    def hour(self, e: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
        return (
            self.p_load_mw[e],
            self.q_load_mvar[e],
            self.res_avail_mw[e],
            float(self.price_usd_per_mwh[e]),
            float(self.grid_ci_t_per_mwh[e]),
        )


def sample_day(grid: Grid, seed: int) -> Hours:
    """24 hours of one synthetic day."""
    rng = np.random.default_rng(seed)
    h = np.arange(24)
    shape = 0.5 + 0.6 * (0.5 - 0.5 * np.cos(2 * np.pi * (h - 4) / 24))  # 0.5 at 4h, 1.1 at 16h
    noise = np.clip(1 + 0.05 * rng.standard_normal((24, grid.n_bus)), 0.85, 1.15)
    scale = shape[:, None] * noise
    sun = np.clip(np.sin(np.pi * (h - 6) / 12), 0, None)
    avail = np.empty((24, grid.n_res))
    for k, kind in enumerate(grid.res_kind):
        level = rng.uniform(0, 1, 24) if kind == "wind" else sun * rng.uniform(0.5, 1.0, 24)
        avail[:, k] = np.clip(level, 0, 1) * grid.res_capacity_mw[k]
    price_usd_per_mwh = np.clip(20 + 180 * (shape - 0.5) / 0.6 + rng.normal(0, 15, 24), 20, 200)
    grid_ci_t_per_mwh = rng.uniform(0.3, 0.7, 24)
    return Hours(
        grid.p_load_mw * scale,
        grid.q_load_mvar * scale,
        avail,
        price_usd_per_mwh,
        grid_ci_t_per_mwh,
    )


def stack(hours: list[Hours]) -> Hours:
    """Concatenate hour sets along E."""
    return Hours(*(np.concatenate([getattr(x, f) for x in hours]) for f in Hours.__annotations__))


@cache
def opf_for(name: Network) -> OPF:
    """One OPF per network for the whole test session (its problems are cached per E)."""
    return OPF(load_grid(name))
