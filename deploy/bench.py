"""``lcdm bench train``: env-steps per second of training over the bus vs the bare OPF.

One env-step is one agent-hour of one of the E parallel days being bid, cleared and settled.
The bus figure is the median over the training episodes of E x T / wall time of an episode
(from the DSO's log: publish, bids, OPF, settle, update, consensus, Ready). The baseline is
the DSO's own batched clearing of the same hours at the same E with no bus, measured in the
same run; the ratio says what the distribution costs.
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bus_schema.jsonlog import read_log
from deploy.launcher import Phase, PhaseResult, RunSpec, run_phase
from deploy.scenario import load_scenario
from dso_service.days import episode_days
from dso_service.grid import load_grid
from dso_service.market import clear_hour, hour_inputs
from dso_service.opf import OPF
from dso_service.profiles import load_profiles


def bare_clearing_steps_per_s(scenario: str, n_envs: int, repeats: int = 3) -> float:
    """Median env-steps/s of clearing whole days (T hours, E days each) with the OPF alone."""
    scn = load_scenario(scenario)
    grid = load_grid(scn.network)
    opf = OPF(grid)
    profiles = load_profiles()
    agent_bus = np.array([grid.bus_index(a) for a in scn.agent_ids])
    rng = np.random.default_rng(0)
    rates = []
    for _ in range(repeats + 1):  # the first pass warms the cached problem up
        days = episode_days("train", n_envs, 0, rng)
        demand = np.full((n_envs, len(agent_bus)), 0.1)
        tic = time.perf_counter()
        for t in range(scn.horizon):
            inputs = hour_inputs(grid, profiles, days, t)
            clear_hour(opf, grid, inputs, agent_bus, demand, scn.agent_power_factor)
        rates.append(scn.horizon * n_envs / (time.perf_counter() - tic))
    return statistics.median(rates[1:])


def bench_train(n_envs: int, episodes: int, scenario: str = "ieee33") -> int:
    with tempfile.TemporaryDirectory(prefix="lcdm-bench-") as tmp:
        run_dir = Path(tmp)
        spec = RunSpec(
            scenario=scenario, algo="cmacpo", episodes=episodes, n_envs=n_envs, seed=0,
            run="bench",
        )  # fmt: skip
        result = run_phase(spec, Phase(run_dir, "train"), episodes, n_envs)
        if not result.ok:
            print(f"bench: training failed: {result.exit_codes}", file=sys.stderr)
            return 1
        walls = [
            e["wall_s"] for e in read_log(run_dir / "logs" / "dso.jsonl")
            if e["event"] == "episode done"
        ]  # fmt: skip
    horizon = load_scenario(scenario).horizon
    bus = statistics.median(horizon * n_envs / w for w in walls)
    bare = bare_clearing_steps_per_s(scenario, n_envs)
    print(f"scenario {scenario}, cmacpo, E = {n_envs}, {episodes} episodes")
    print(f"training over the bus: {bus:8.1f} env-steps/s (median of {len(walls)} episodes)")
    print(f"bare batched OPF:      {bare:8.1f} env-steps/s (median of 3 days)")
    print(f"ratio bus/bare:        {bus / bare:8.3f}")
    print(memory_summary(result))
    return 0


def memory_summary(result: PhaseResult) -> str:
    """Peak PSS by kind of process (agents: mean and max) and the router's CPU time."""
    mib = {n: (u.pss_peak_kib or 0) / 1024 for n, u in result.usage.items()}
    agents = [v for n, v in mib.items() if n.startswith("agent-")]
    total = sum(mib.values())
    lines = [
        f"peak PSS, MiB: {len(agents)} agent(s) mean {statistics.fmean(agents):.0f} "
        f"max {max(agents):.0f}; dso {mib.get('dso', 0):.0f}; router {mib.get('router', 0):.0f}; "
        f"sum {total:.0f}",
    ]
    if (router := result.usage.get("router")) and router.cpu_s is not None:
        lines.append(f"router CPU: {router.cpu_s:.1f} s")
    return "\n".join(lines)
