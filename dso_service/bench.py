"""OPF benchmark: both OPF paths side by side on the same hours, in the same run.

``lcdm bench opf [--repeats N] [--sizes 1 8] [--networks ieee33 ieee123] [--paths ...]
[--threads 1 2]``

Each repeat draws E fresh hours (nominal loads scaled 0.5..1.1 per bus, renewable availability
0..1 of capacity, price 20..200 $/MWh; seeded) and clears them on every path in turn: the
reference (``OPF``: the cvxpy block of E hours) and the fast path (``FastOPF``: one problem per
day) with each of ``threads`` worker threads. "whole" is the wall time of ``solve_batch``
(parameters, Clarabel, results) divided by E; "cpu" the process's CPU time for the call (all
threads; on a loaded machine it shows the work where wall time shows the wait) divided by E;
"clarabel" is the solver's own reported time
for the same call divided by E; "speed-up" is the median over repeats of the reference's whole
time over this path's on the same hours (paired, robust to load drift). The first call per
path builds its problem and is reported as "build". "max rel" is the largest difference of
any hour's DLMP from the reference's, relative to that hour's largest DLMP.
"""

from __future__ import annotations

import resource
import time
from dataclasses import dataclass

import numpy as np

from dso_service.grid import Grid, load_grid
from dso_service.network_names import NetworkName
from dso_service.opf import OPF, OPFResult, OPFSolver
from dso_service.opf_fast import FastOPF
from dso_service.opf_paths import OPFPath


@dataclass(frozen=True)
class BenchRow:
    network: str
    n_envs: int
    path: str  # "reference" or "fast xT" (T worker threads)
    build_s: float
    whole_ms: float
    cpu_ms: float  # CPU time of the process (all threads) per instance, median over repeats
    clarabel_ms: float
    speedup: float  # median over repeats of reference whole / this path's whole (NaN alone)
    max_rel: float  # largest DLMP difference from the reference, relative (NaN without it)
    n_optimal: int
    n_solved: int


def _hours(g: Grid, n_envs: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    scale = rng.uniform(0.5, 1.1, (n_envs, g.n_bus))
    avail = rng.uniform(0.0, 1.0, (n_envs, g.n_res)) * g.res_capacity_mw
    price = rng.uniform(20.0, 200.0, n_envs)
    ci = rng.uniform(0.3, 0.7, n_envs)
    return g.p_load_mw * scale, g.q_load_mvar * scale, avail, price, ci


def _dlmp_rel(got: list[OPFResult], ref: list[OPFResult]) -> float:
    worst = 0.0
    for a, b in zip(got, ref, strict=True):
        if a.status == b.status == "optimal":
            d = np.abs(a.dlmp_usd_per_mwh - b.dlmp_usd_per_mwh).max()
            worst = max(worst, float(d / np.abs(b.dlmp_usd_per_mwh).max()))
    return worst


def bench(
    network: NetworkName,
    n_envs: int,
    repeats: int,
    seed: int = 0,
    paths: tuple[OPFPath, ...] = ("reference", "fast"),
    threads: tuple[int, ...] = (1, 2),
) -> list[BenchRow]:
    """One row per path (the fast path once per thread count): medians over ``repeats``
    batches of E hours, every path clearing the same hours."""
    rng = np.random.default_rng(seed)
    grid = load_grid(network)
    solvers: dict[str, OPFSolver] = {}
    build: dict[str, float] = {}
    first = _hours(grid, n_envs, rng)
    for path in sorted(set(paths), key=("reference", "fast").index):  # the reference first
        for t in threads if path == "fast" else (1,):
            name = f"fast x{t}" if path == "fast" else "reference"
            t0 = time.perf_counter()
            solvers[name] = FastOPF(grid, t) if path == "fast" else OPF(grid)
            solvers[name].solve_batch(*first)
            build[name] = time.perf_counter() - t0
    whole: dict[str, list[float]] = {k: [] for k in solvers}
    own: dict[str, list[float]] = {k: [] for k in solvers}
    cpu: dict[str, list[float]] = {k: [] for k in solvers}
    rel: dict[str, float] = dict.fromkeys(solvers, 0.0)
    n_opt = dict.fromkeys(solvers, 0)
    for _ in range(repeats):
        args = _hours(grid, n_envs, rng)
        out = {}
        for name, opf in solvers.items():
            t0, c0 = time.perf_counter(), time.process_time()
            out[name] = opf.solve_batch(*args)
            whole[name].append((time.perf_counter() - t0) / n_envs)
            cpu[name].append((time.process_time() - c0) / n_envs)
            # each result holds its share of the call's Clarabel time
            own[name].append(sum(r.solve_time_s for r in out[name]) / n_envs)
            n_opt[name] += sum(r.status == "optimal" for r in out[name])
        if "reference" in out:
            for name in solvers:
                rel[name] = max(rel[name], _dlmp_rel(out[name], out["reference"]))
    rows = []
    for name in solvers:
        ref = whole.get("reference")
        speedup = np.median(np.array(ref) / np.array(whole[name])) if ref else np.nan
        rows.append(
            BenchRow(
                network,
                n_envs,
                name,
                build[name],
                1e3 * float(np.median(whole[name])),
                1e3 * float(np.median(cpu[name])),
                1e3 * float(np.median(own[name])),
                float(speedup),
                rel[name] if ref else float("nan"),
                n_opt[name],
                repeats * n_envs,
            )
        )
    return rows


def peak_rss_mib() -> float:
    """This process's peak resident set so far (Linux ``ru_maxrss``, KiB), MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def bench_table(rows: list[BenchRow]) -> str:
    """The rows as the fixed-width table ``lcdm bench opf`` prints."""
    lines = [
        f"{'network':<8} {'E':>3} {'path':<10} {'build s':>8} {'whole ms/inst':>14} "
        f"{'cpu ms/inst':>12} {'clarabel ms/inst':>17} {'speed-up':>9} {'max rel':>8} "
        f"{'optimal':>9}"
    ]
    for r in rows:
        lines.append(
            f"{r.network:<8} {r.n_envs:>3} {r.path:<10} {r.build_s:>8.3f} {r.whole_ms:>14.3f} "
            f"{r.cpu_ms:>12.3f} {r.clarabel_ms:>17.3f} {r.speedup:>9.2f} {r.max_rel:>8.1e} "
            f"{r.n_optimal:>4}/{r.n_solved:<4}"
        )
    return "\n".join(lines)
