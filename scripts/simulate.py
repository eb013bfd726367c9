"""Train and evaluate learners in-process on the real physics of a scenario, without the bus.

The DSO side is dso_service.market (hour_inputs + clear_hour: the SOCP OPF's DLMP and the
carbon-flow intensity) on the packaged profile year; the agents' side is the learners driven
by the episode loop of tests/driver.py, which calls them as load_agent/process.py does (one
learner per agent, or one for all with a centralised algo; consensus (53) over the scenario's
graph after every training episode). Days: E distinct training days per episode drawn like the
DSO does; evaluation on every held-out test day, deterministic actions, as ``lcdm up`` does.

Usage::

    python scripts/simulate.py --scenario ieee33 --algo cmacpo --episodes 200 --envs 8 --seed 0
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from driver import public_inputs, run_days  # noqa: E402

from deploy.launcher import speakers  # noqa: E402
from deploy.scenario import Scenario, load_scenario  # noqa: E402
from dso_service.grid import load_grid  # noqa: E402
from dso_service.market import clear_hour, hour_inputs  # noqa: E402
from dso_service.opf import OPF  # noqa: E402
from dso_service.profiles import load_profiles  # noqa: E402
from load_agent.learners import Learner, LearnerConfig  # noqa: E402
from load_agent.observation import ObservedClearing, PublicInputs  # noqa: E402


@dataclass(frozen=True)
class ProfileDays:
    """E days of the profile year: their indices and every agent's meter data [E, T, A]."""

    days: np.ndarray
    uc_mw: np.ndarray


class RealMarket:
    """The DSO's clearing of a scenario (a ``driver.Market``): OPF prices and intensities."""

    def __init__(self, scn: Scenario) -> None:
        self.scn = scn
        self.agent_ids = scn.agent_ids
        self.horizon = scn.horizon
        self.grid = load_grid(scn.network)
        self.opf = OPF(self.grid)
        self.profiles = load_profiles()
        self.agent_bus = np.array([self.grid.bus_index(a) for a in self.agent_ids])
        self.n_res = len(self.grid.res_capacity_mw)
        self.uc_year = np.stack(
            [
                self.profiles.agent_load[:, a.profile].reshape(-1, 24) * a.p_uc_mw
                for a in scn.agents
            ],
            axis=-1,
        )  # [365, 24, A], as deploy/launcher.py hands each agent its own column

    def days(self, days: np.ndarray) -> ProfileDays:
        days = np.asarray(days, dtype=np.int64)
        return ProfileDays(days, self.uc_year[days, : self.horizon])

    def sample_days(self, rng: np.random.Generator, n_envs: int) -> ProfileDays:
        """E distinct training days (as dso_service.process.episode_days draws them)."""
        return self.days(rng.choice(self.profiles.train_days, size=n_envs, replace=False))

    def test_episodes(self, n_envs: int | None = None) -> list[ProfileDays]:
        """Every held-out test day once, E per episode (default: all in one), in order (the
        last one wraps), as dso_service.process.episode_days does."""
        test = np.asarray(self.profiles.test_days, dtype=np.int64)
        n_envs = n_envs or len(test)
        n_episodes = -(-len(test) // n_envs)
        return [
            self.days(test[(k * n_envs + np.arange(n_envs)) % len(test)]) for k in range(n_episodes)
        ]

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
        cleared = clear_hour(
            self.opf, self.grid, hour, self.agent_bus, demand_mw, self.scn.agent_power_factor
        )
        return ObservedClearing(cleared.dlmp_usd_per_mwh, cleared.ci_t_per_mwh, demand_mw.copy())


def make_groups(
    scn: Scenario, n_res: int, algo: str, seed: int, **overrides: object
) -> list[tuple[Learner, list[int]]]:
    """The learners of ``algo`` with the agent columns they hold, seeded as the launcher does."""
    index = {a: k for k, a in enumerate(scn.agent_ids)}
    by_id = {a.agent_id: a for a in scn.agents}
    groups = []
    for k, ids in enumerate(speakers(scn, algo).values()):
        cfg = LearnerConfig(algo=algo, seed=seed * 1000 + k, **overrides)
        loads = [by_id[a] for a in ids]
        learner = Learner(cfg, loads, len(scn.agents), n_res, scn.horizon)
        groups.append((learner, [index[a] for a in ids]))
    return groups


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="ieee33")
    ap.add_argument("--algo", default="cmacpo")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--envs", dest="n_envs", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--eval-envs",
        dest="eval_n_envs",
        type=int,
        help="E of the evaluation (default: all test days)",
    )
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=JSON", help="LearnerConfig")
    ap.add_argument("--out", type=Path, help="write the per-episode log and eval as JSON")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    overrides = {k: json.loads(v) for k, v in (s.split("=", 1) for s in args.set)}

    scn = load_scenario(args.scenario)
    market = RealMarket(scn)
    groups = make_groups(scn, market.n_res, args.algo, args.seed, **overrides)
    allowance = scn.allowance_total_t
    rng = np.random.default_rng(args.seed)
    history = []
    tic = time.perf_counter()
    for episode in range(args.episodes):
        (log,) = run_days(groups, market, [market.sample_days(rng, args.n_envs)], scn.edges)
        cases = [d["cpo_case"] for d in log.diagnostics]
        row = {
            "episode": episode,
            "team_return": log.team_return,
            "team_emission": float(log.day_cost.mean()),
            "violation": float(np.clip(log.day_cost - allowance, 0, None).mean()),
            "cases": cases,
            "accepted": [d["accepted_fraction"] for d in log.diagnostics],
            "c": [d["c"] for d in log.diagnostics],
            "agent_emission": log.agent_cost.tolist(),
        }
        history.append(row)
        print(
            f"ep {episode:4d} return {row['team_return']:8.1f} emission "
            f"{row['team_emission']:.3f} t (allowance {allowance:.2f}) violation "
            f"{row['violation']:.3f} cases {cases} {time.perf_counter() - tic:.0f}s",
            flush=True,
        )
    tests = market.test_episodes(args.eval_n_envs)
    evals = run_days(groups, market, tests, scn.edges, train=False, deterministic=True)
    day_cost = np.concatenate([log.day_cost for log in evals])
    agent_cost = np.mean([log.agent_cost for log in evals], axis=0)
    last = history[-20:] if history else []
    result = {
        "algo": args.algo,
        "seed": args.seed,
        "n_envs": args.n_envs,
        "episodes": args.episodes,
        "overrides": overrides,
        "last20_return": float(np.mean([r["team_return"] for r in last])) if last else None,
        "last20_emission": float(np.mean([r["team_emission"] for r in last])) if last else None,
        "eval_return": float(np.mean([log.team_return for log in evals])),
        "eval_emission": float(day_cost.mean()),
        "eval_violation": float(np.clip(day_cost - allowance, 0, None).mean()),
        "eval_agent_emission": agent_cost.round(4).tolist(),
        "allowance": [a.allowance_t for a in scn.agents],
        "seconds": time.perf_counter() - tic,
    }
    print(json.dumps(result))
    if args.out:
        args.out.write_text(json.dumps({"result": result, "history": history}))


if __name__ == "__main__":
    main()
