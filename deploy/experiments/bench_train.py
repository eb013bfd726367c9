"""``lcdm bench train``: env-steps per second of training over the bus vs the bare OPF.

One env-step is one agent-hour of one of the E parallel days being bid, cleared and settled.
The bus figure of one training is the median over its episodes of E x T / wall time of an
episode (from the DSO's log: publish, bids, OPF, settle, update, consensus, Ready). The
baseline is the DSO's own clearing of the same hours at the same E with no bus, all E days in
one batch, measured right before and after each repeat's trainings (their mean, so a load
change during the repeat is split); the ratio (median over repeats of each
training's ratio to its own baseline) says what the distribution costs. Each repeat trains
once per ``--groups`` value (the DSO clearing the days in that many groups, overlapping the
agents' bids: docs/design.md#overlapped-clearing) and per ``--transports`` value (tcp; tcp with
Zenoh's shared memory off, as between machines; or mutual TLS on every link, which has it off
too), back to back, so they see the same load, each transport first in turn (the order rotates
by one each repeat, so a load that drifts within a repeat favours none); the cost of TLS is the
median over repeats of each TLS training's rate over its repeat's tcp one, and over its
tcp-noshm one (the cost of the encryption alone, shared memory being off in both).
"""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Literal

import numpy as np

from bus_schema.jsonlog import read_log
from deploy.run.layout import Phase
from deploy.run.phase import PhaseResult, run_phase
from deploy.run.spec import RunSpec
from deploy.scenario.model import load_scenario
from dso_service.days import episode_days
from dso_service.grid import load_grid
from dso_service.market import clear_hour, groups_of, hour_inputs, rows
from dso_service.opf_choice import make_opf
from dso_service.profiles import load_profiles


def bare_clearing_steps_per_s(
    scenario: str, n_envs: int, repeats: int = 3, n_groups: int = 1
) -> float:
    """Median env-steps/s of clearing whole days (T hours, E days each, in ``n_groups``
    batches per hour) with the OPF alone."""
    scn = load_scenario(scenario)
    grid = load_grid(scn.network)
    opf = make_opf(grid)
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
            for start, size in groups_of(n_envs, n_groups):
                part = rows(inputs, start, size)
                clear_hour(opf, grid, part, agent_bus, demand[:size], scn.agent_power_factor)
        rates.append(scn.horizon * n_envs / (time.perf_counter() - tic))
    return statistics.median(rates[1:])


BenchTransport = Literal["tcp", "tcp-noshm", "tls"]
"""tcp as ``lcdm up`` on one machine (shared memory on), tcp with shared memory off, TLS."""


def train_steps_per_s(
    scenario: str, n_envs: int, episodes: int, n_groups: int, transport: BenchTransport = "tcp"
) -> tuple[float, PhaseResult]:
    """Median env-steps/s over the episodes of one short cmacpo training over the bus."""
    with tempfile.TemporaryDirectory(prefix="lcdm-bench-") as tmp:
        run_dir = Path(tmp)
        spec = RunSpec(
            scenario=scenario, algo="cmacpo", episodes=episodes, n_envs=n_envs, seed=0,
            run="bench", clear_groups=n_groups,
        )  # fmt: skip
        result = run_phase(
            spec, Phase(run_dir, "train"), episodes, n_envs,
            transport="tls" if transport == "tls" else "tcp",
            shared_memory=False if transport == "tcp-noshm" else None,
        )  # fmt: skip
        if not result.ok:
            raise RuntimeError(f"bench: training failed: {result.exit_codes}")
        walls = [
            e["wall_s"] for e in read_log(run_dir / "logs" / "dso.jsonl")
            if e["event"] == "episode done"
        ]  # fmt: skip
    horizon = load_scenario(scenario).horizon
    return statistics.median(horizon * n_envs / w for w in walls), result


def bench_train(
    n_envs: int,
    episodes: int,
    scenario: str = "ieee33",
    groups: tuple[int, ...] = (1,),
    repeats: int = 1,
    transports: tuple[BenchTransport, ...] = ("tcp",),
) -> int:
    load = os.getloadavg()
    bus: dict[tuple[int, str], list[float]] = {(g, t): [] for g in groups for t in transports}
    bare: list[float] = []
    result: PhaseResult | None = None
    for r in range(repeats):
        before = bare_clearing_steps_per_s(scenario, n_envs)
        for g in groups:
            for t in transports[r % len(transports) :] + transports[: r % len(transports)]:
                try:
                    rate, result = train_steps_per_s(scenario, n_envs, episodes, g, t)
                except RuntimeError as exc:
                    print(exc, file=sys.stderr)
                    return 1
                bus[g, t].append(rate)
                print(
                    f"repeat {r + 1}/{repeats}, {g} group(s), {t}: {rate:.1f} env-steps/s",
                    file=sys.stderr,
                )
        bare.append((before + bare_clearing_steps_per_s(scenario, n_envs)) / 2)
    load_after = os.getloadavg()
    print(f"scenario {scenario}, cmacpo, E = {n_envs}, {episodes} episodes, {repeats} repeat(s)")
    print(f"bare batched OPF (one batch of E): {statistics.median(bare):8.1f} env-steps/s")
    for g in groups:
        for t in transports:
            ratios = [b / a for b, a in zip(bus[g, t], bare, strict=True)]
            print(
                f"over the bus ({t}), {g} group(s): {statistics.median(bus[g, t]):8.1f} "
                f"env-steps/s, ratio bus/bare {statistics.median(ratios):.3f} "
                f"(repeats {' '.join(f'{x:.3f}' for x in ratios)})"
            )
        for base in ("tcp", "tcp-noshm"):
            if base in transports and "tls" in transports:
                tls = [s / c for s, c in zip(bus[g, "tls"], bus[g, base], strict=True)]
                print(
                    f"TLS/{base}, {g} group(s): {statistics.median(tls):.3f} "
                    f"(repeats {' '.join(f'{x:.3f}' for x in tls)})"
                )
    for g in groups:
        if g > 1:
            grouped = bare_clearing_steps_per_s(scenario, n_envs, n_groups=g)
            print(f"bare OPF in {g} groups per hour: {grouped:8.1f} env-steps/s")
    print(
        "load average (1, 5, 15 min): before "
        + " ".join(f"{x:.1f}" for x in load)
        + ", after "
        + " ".join(f"{x:.1f}" for x in load_after)
    )
    assert result is not None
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
