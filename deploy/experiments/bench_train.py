"""``lcdm bench train``: training over the bus against the same training in one process.

Each repeat trains cmacpo for ``episodes`` episodes at the same seed and E twice, back to back
so both see the same load: once in one process (``lcdm simulate``, which gives the bus's
results bit for bit) and once over the bus per ``--groups`` value (the DSO clearing the days in
that many groups, overlapping the agents' bids: docs/design.md#overlapped-clearing) and per
``--transports`` value (tcp, or mutual TLS on every link; each transport first in turn, the
order rotating by one each repeat, so a load that drifts within a repeat favours none). An
episode's time is the time from the end of the one before to its own end (over the bus: the DSO
log's ``episode done`` lines, so everything between two episodes counts: agents' update,
consensus, checkpoint, Ready, the next EpisodeStart); the first episode is left out (start-up,
warm caches). A training's figure is the median over its episodes; the bus/one-process ratio is
the median over repeats of each repeat's ratio of one process's time to the bus's (1.0: as
fast). Beside them: where the bus's episode goes (the DSO's OPF, its wait for bids, its wait
for Ready, the rest; the agents' update and consensus round) and the DSO's bare batched OPF
clearing the same hours at the same E with no bus (before and after each repeat's trainings,
their mean). With TLS and a tcp one, the cost of TLS is the median over repeats of the tcp
training's time over the TLS one's (neither uses Zenoh's shared memory:
``deploy.bus.router.SHARED_MEMORY_OFF``)."""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from bus_schema.jsonlog import read_log
from deploy.experiments.simulate import simulate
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


BenchTransport = Literal["tcp", "tls"]
"""tcp as ``lcdm up`` on one machine (shared memory on), tcp with shared memory off, TLS."""


def episode_times(ends: list[float]) -> list[float]:
    """Seconds of every episode after the first, from the times the episodes ended."""
    return [b - a for a, b in zip(ends[:-1], ends[1:], strict=True)]


def simulate_episode_s(scenario: str, n_envs: int, episodes: int, seed: int) -> float:
    """Median seconds per episode after the first of ``lcdm simulate`` (cmacpo, no eval)."""
    run = simulate(scenario, "cmacpo", episodes, n_envs, seed, {}, evaluate=False)
    return statistics.median(episode_times([row["seconds"] for row in run["history"]]))


@dataclass(frozen=True)
class BusTraining:
    """One training over the bus: median seconds per episode after the first, and where they
    went (the DSO's OPF, its waits for bids and for Ready; the agents' update and consensus
    round), medians over the same episodes."""

    episode_s: float
    opf_s: float
    bids_s: float
    ready_s: float
    update_s: float
    consensus_s: float
    result: PhaseResult


def bus_training(
    scenario: str, n_envs: int, episodes: int, n_groups: int, transport: BenchTransport, seed: int
) -> BusTraining:
    """One short cmacpo training over a real deployment, timed from its processes' logs."""
    with tempfile.TemporaryDirectory(prefix="lcdm-bench-") as tmp:
        run_dir = Path(tmp)
        spec = RunSpec(
            scenario=scenario, algo="cmacpo", episodes=episodes, n_envs=n_envs, seed=seed,
            run="bench", clear_groups=n_groups,
        )  # fmt: skip
        result = run_phase(
            spec, Phase(run_dir, "train"), episodes, n_envs,
            transport=transport,
        )  # fmt: skip
        if not result.ok:
            raise RuntimeError(f"bench: training failed: {result.exit_codes}")
        logs = run_dir / "logs"
        done = [e for e in read_log(logs / "dso.jsonl") if e["event"] == "episode done"]
        agents = [
            e for path in sorted(logs.glob("agent-*.jsonl")) for e in read_log(path)
            if e["event"] == "episode done" and e["episode"] > 0
        ]  # fmt: skip

    def median(entries: list[dict], key: str) -> float:
        return statistics.median(e[key] for e in entries)

    later = done[1:]
    return BusTraining(
        episode_s=statistics.median(episode_times([e["time"] for e in done])),
        opf_s=median(later, "opf_s"),
        bids_s=median(later, "bids_s"),
        ready_s=median(later, "ready_s"),
        update_s=median(agents, "update_s"),
        consensus_s=median(agents, "consensus_s"),
        result=result,
    )


def _repeats(values: list[float]) -> str:
    return f"(repeats {' '.join(f'{x:.3f}' for x in values)})"


def bench_train(
    n_envs: int,
    episodes: int,
    scenario: str = "ieee33",
    groups: tuple[int, ...] = (1,),
    repeats: int = 1,
    transports: tuple[BenchTransport, ...] = ("tcp",),
    seed: int = 0,
) -> int:
    if episodes < 2:
        raise ValueError("--episodes: must be at least 2 (the first episode is not timed)")
    load = os.getloadavg()
    bus: dict[tuple[int, str], list[BusTraining]] = {(g, t): [] for g in groups for t in transports}
    one: list[float] = []
    bare: list[float] = []
    for r in range(repeats):
        before = bare_clearing_steps_per_s(scenario, n_envs)
        one.append(simulate_episode_s(scenario, n_envs, episodes, seed))
        print(f"repeat {r + 1}/{repeats}, one process: {one[-1]:.3f} s/episode", file=sys.stderr)
        for g in groups:
            for t in transports[r % len(transports) :] + transports[: r % len(transports)]:
                try:
                    training = bus_training(scenario, n_envs, episodes, g, t, seed)
                except RuntimeError as exc:
                    print(exc, file=sys.stderr)
                    return 1
                bus[g, t].append(training)
                print(
                    f"repeat {r + 1}/{repeats}, {g} group(s), {t}: "
                    f"{training.episode_s:.3f} s/episode",
                    file=sys.stderr,
                )
        bare.append((before + bare_clearing_steps_per_s(scenario, n_envs)) / 2)
    load_after = os.getloadavg()
    horizon = load_scenario(scenario).horizon
    steps = horizon * n_envs  # env-steps of one episode
    print(
        f"scenario {scenario}, cmacpo, E = {n_envs}, seed {seed}, {episodes} episodes "
        f"(the last {episodes - 1} timed), {repeats} repeat(s); medians"
    )
    print(
        f"one process (lcdm simulate): {statistics.median(one):.3f} s/episode, "
        f"{steps / statistics.median(one):.1f} env-steps/s {_repeats(one)}"
    )
    print(f"bare batched OPF (one batch of E): {statistics.median(bare):8.1f} env-steps/s")
    for g in groups:
        for t in transports:
            runs = bus[g, t]
            episode_s = statistics.median(b.episode_s for b in runs)
            vs_one = [o / b.episode_s for o, b in zip(one, runs, strict=True)]
            vs_bare = [steps / b.episode_s / a for b, a in zip(runs, bare, strict=True)]
            print(
                f"over the bus ({t}), {g} group(s): {episode_s:.3f} s/episode, "
                f"{steps / episode_s:.1f} env-steps/s; one process/bus "
                f"{statistics.median(vs_one):.3f} {_repeats(vs_one)}; bus/bare OPF "
                f"{statistics.median(vs_bare):.3f}"
            )

            def part(key: str, runs: list[BusTraining] = runs) -> float:
                return statistics.median(getattr(b, key) for b in runs)

            other = episode_s - part("opf_s") - part("bids_s") - part("ready_s")
            print(
                f"  an episode over the bus: DSO OPF {part('opf_s'):.3f} s, waiting for bids "
                f"{part('bids_s'):.3f} s ({part('bids_s') / horizon * 1e3:.1f} ms an hour)"
                f", waiting for Ready {part('ready_s'):.3f} s, the rest {other:.3f} s; "
                f"agents' update {part('update_s'):.3f} s, consensus {part('consensus_s'):.3f} s"
            )
        if "tcp" in transports and "tls" in transports:
            tls = [
                c.episode_s / s.episode_s for s, c in zip(bus[g, "tls"], bus[g, "tcp"], strict=True)
            ]
            print(f"TLS/tcp speed, {g} group(s): {statistics.median(tls):.3f} {_repeats(tls)}")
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
    print(memory_summary(bus[groups[0], transports[0]][-1].result))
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
