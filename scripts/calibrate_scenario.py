"""Calibrate a scenario's utility coefficients and allowances on the TRAINING days only.

Rule (documented in deploy/scenario/builtin/*.toml): clear the inflexible Case I (alpha = 1, default
starts) through the real OPF on every ``--step``-th training day; then for each agent set the
marginal utility of its adjustable load, b + 2 a P (5), to the ``--hi`` percentile of the DLMP it
saw at P = 0 (b) and to the ``--lo`` percentile at P = P_a_max (a), so an agent trims at high
prices and runs at low ones; and split the scenario's total allowance in proportion to each
agent's Case I emission. Prints the chosen numbers and the Case I / perfect-foresight
(deploy.experiments.oracle, one clearing round) outcome on the same training days.

    python scripts/calibrate_scenario.py --scenario ieee33 --lo 15 --hi 90 --step 3
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

import numpy as np

from deploy.experiments import oracle
from deploy.scenario.model import Scenario, load_scenario


def calibrated(scn: Scenario, clearing: oracle.Clearing, days: np.ndarray, lo: float, hi: float):
    """The scenario with utilities and allowances set by the rule of the module docstring."""
    trace = oracle.case1(clearing, days).trace.dlmp_usd_per_mwh
    agents = []
    for i, a in enumerate(scn.agents):
        b = float(np.percentile(trace[:, :, i], hi))
        mu_full = float(np.percentile(trace[:, :, i], lo))
        agents.append(
            a.model_copy(
                update={"util_b": round(b, 1), "util_a": round((mu_full - b) / (2 * a.p_a_max_mw))}
            )
        )
    clearing.scn = scn.model_copy(update={"agents": agents})
    e1 = oracle.case1(clearing, days).emission_t.mean(0)
    share = np.round(scn.allowance_total_t * e1 / e1.sum(), 3)
    share[-1] = round(scn.allowance_total_t - share[:-1].sum(), 3)
    agents = [
        a.model_copy(update={"allowance_t": float(x)}) for a, x in zip(agents, share, strict=True)
    ]
    return scn.model_copy(update={"agents": agents}), e1


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="ieee33")
    ap.add_argument("--lo", type=float, default=15.0, help="DLMP percentile of MU at P_a_max")
    ap.add_argument("--hi", type=float, default=90.0, help="DLMP percentile of MU at P = 0")
    ap.add_argument("--step", type=int, default=3, help="use every step-th training day")
    args = ap.parse_args(argv)
    scn = load_scenario(args.scenario)
    clearing = oracle.Clearing(scn)
    days = clearing.profiles.train_days[:: args.step]
    scn, e1 = calibrated(scn, clearing, days, args.lo, args.hi)
    clearing.scn = scn
    total = scn.allowance_total_t
    for a, e in zip(scn.agents, e1, strict=True):
        print(
            f"agent {a.agent_id}: util_a = {a.util_a:.1f}, util_b = {a.util_b:.1f}, "
            f"Case I {e:.3f} t/day, allowance_t = {a.allowance_t}"
        )
    runs = [
        ("case1", oracle.case1(clearing, days)),
        ("oracle, no allowance", oracle.oracle(clearing, days, constrained=False, max_rounds=1)),
        ("oracle", oracle.oracle(clearing, days, max_rounds=1)),
    ]
    for name, out in runs:
        e, p = out.emission_t.sum(1).mean(), out.profit_usd.sum(1).mean()
        print(f"{name}: {p:.1f} $/day, {e:.3f} t/day ({e / total - 1:+.1%} vs allowance)")
    print(f"{len(days)} training days")


if __name__ == "__main__":
    main()
