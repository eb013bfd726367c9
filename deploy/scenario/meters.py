"""The agents' meter data: every agent's private uncontrollable-load series for the year.

They live in ``deploy/scenario/data/meters.npz`` (sources and processing in
``deploy/scenario/data/README.md``), apart from the DSO's profile file, because only the launcher
may hold them all: it slices each agent's own column into that agent's private file
(``AgentSpec.meter_mw``), and the in-process simulator plays every agent. No process package ships
or opens this file.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from importlib.resources import files

import numpy as np

from dso_service.profiles import DATASET_VERSION, HOURS_PER_DAY, N_DAYS, N_HOURS

N_AGENT_SERIES = 10
"""One private load series per agent: 10 agents on the 123-bus case, the first 5 on the 33-bus."""
METERS_FILE = "meters.npz"


@dataclass(frozen=True)
class Meters:
    """The agents' hourly series of one year; hour ``h`` of day ``d`` is row ``24 * d + h``."""

    version: str
    agent_load: np.ndarray
    """[8760, 10] private uncontrollable load per agent, p.u. of the agent's scale (peak 1.0)."""
    agent_profiles: tuple[str, ...]
    """The source profile name of each ``agent_load`` column (e.g. SimBench ``"H0-A"``)."""
    sources: tuple[str, ...]

    def days_mw(self, column: int, p_uc_mw: float) -> np.ndarray:
        """[365, 24] MW: column ``column`` scaled to an agent of peak ``p_uc_mw``."""
        if not 0 <= column < N_AGENT_SERIES:
            raise IndexError(f"meter column {column} outside 0..{N_AGENT_SERIES - 1}")
        return self.agent_load[:, column].reshape(N_DAYS, HOURS_PER_DAY) * p_uc_mw


def validated_meters(arrays: dict[str, np.ndarray]) -> Meters:
    """Check version, shape, finiteness and range of a loaded file; return read-only arrays."""
    version = str(arrays["version"])
    if version != DATASET_VERSION:
        raise ValueError(f"{METERS_FILE} has version {version}, expected {DATASET_VERSION}")
    load = np.asarray(arrays["agent_load"], dtype=np.float64)
    if load.shape != (N_HOURS, N_AGENT_SERIES):
        raise ValueError(f"agent_load has shape {load.shape}, expected {(N_HOURS, N_AGENT_SERIES)}")
    if not np.isfinite(load).all():
        raise ValueError("agent_load holds non-finite values")
    if load.min() < 0.0 or load.max() > 1.0:
        raise ValueError("agent_load leaves [0, 1]")
    load.setflags(write=False)
    names = tuple(str(s) for s in arrays["agent_profiles"])
    if len(names) != N_AGENT_SERIES:
        raise ValueError("agent_profiles must name one profile per agent_load column")
    return Meters(version, load, names, tuple(str(s) for s in arrays["sources"]))


@cache
def load_meters() -> Meters:
    """Read and validate the packaged ``deploy/scenario/data/meters.npz`` (cached)."""
    with (files("deploy.scenario.data") / METERS_FILE).open("rb") as fh, np.load(fh) as npz:
        return validated_meters({name: npz[name] for name in npz.files})
