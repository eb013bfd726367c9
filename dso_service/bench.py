"""OPF benchmark: wall time per cleared hour beside Clarabel's own solve time, same run.

``lcdm bench opf [--repeats N] [--sizes 1 16] [--networks ieee33 ieee123]``

Each repeat clears E fresh hours (nominal loads scaled 0.5..1.1 per bus, renewable availability
0..1 of capacity, price 20..200 $/MWh; seeded) through ``OPF.solve_batch``. "whole" is the wall
time of that call (parameter update, Clarabel, unpacking the results) divided by E; "clarabel"
is the solver's own reported solve time for the same call divided by E. The first call per E
builds and canonicalises the problem and is reported separately as "build".
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from dso_service.grid import load_grid
from dso_service.network_names import NetworkName
from dso_service.opf import OPF


@dataclass(frozen=True)
class BenchRow:
    network: str
    n_envs: int
    build_s: float
    whole_ms: float
    clarabel_ms: float
    ratio: float  # median over repeats of whole / clarabel (paired, robust to load drift)
    n_optimal: int
    n_solved: int


def _hours(opf: OPF, n_envs: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    g = opf.grid
    scale = rng.uniform(0.5, 1.1, (n_envs, g.n_bus))
    avail = rng.uniform(0.0, 1.0, (n_envs, g.n_res)) * g.res_capacity_mw
    price = rng.uniform(20.0, 200.0, n_envs)
    ci = rng.uniform(0.3, 0.7, n_envs)
    return g.p_load_mw * scale, g.q_load_mvar * scale, avail, price, ci


def bench(network: NetworkName, n_envs: int, repeats: int, seed: int = 0) -> BenchRow:
    """Median whole and Clarabel milliseconds per instance over ``repeats`` batches of E."""
    rng = np.random.default_rng(seed)
    opf = OPF(load_grid(network))
    t0 = time.perf_counter()
    opf.solve_batch(*_hours(opf, n_envs, rng))
    build = time.perf_counter() - t0
    whole, own, n_opt = [], [], 0
    for _ in range(repeats):
        args = _hours(opf, n_envs, rng)
        t0 = time.perf_counter()
        res = opf.solve_batch(*args)
        whole.append((time.perf_counter() - t0) / n_envs)
        own.append(sum(r.solve_time_s for r in res) / n_envs)  # each holds its share of the call
        n_opt += sum(r.status == "optimal" for r in res)
    return BenchRow(
        network,
        n_envs,
        build,
        1e3 * float(np.median(whole)),
        1e3 * float(np.median(own)),
        float(np.median(np.array(whole) / np.array(own))),
        n_opt,
        repeats * n_envs,
    )


def bench_table(rows: list[BenchRow]) -> str:
    """The rows as the fixed-width table ``lcdm bench opf`` prints."""
    lines = [
        f"{'network':<8} {'E':>3} {'build s':>8} {'whole ms/inst':>14} "
        f"{'clarabel ms/inst':>17} {'ratio':>6} {'optimal':>9}"
    ]
    for r in rows:
        lines.append(
            f"{r.network:<8} {r.n_envs:>3} {r.build_s:>8.3f} {r.whole_ms:>14.3f} "
            f"{r.clarabel_ms:>17.3f} {r.ratio:>6.2f} {r.n_optimal:>4}/{r.n_solved:<4}"
        )
    return "\n".join(lines)
