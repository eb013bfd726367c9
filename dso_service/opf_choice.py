"""Which OPF path clears the market: the factory every caller builds its OPF with.

``fast`` (the default) is ``dso_service.opf_fast.FastOPF``: the reference's one-hour conic
program with cvxpy out of the loop, one problem per day, ``threads`` worker threads.
``reference`` is ``dso_service.opf.OPF``: the cvxpy problem of E hours in one block.
"""

from __future__ import annotations

from dso_service.grid import Grid
from dso_service.opf import OPF, OPFSolver
from dso_service.opf_fast import FastOPF
from dso_service.opf_paths import DEFAULT_THREADS, OPF_PATHS, OPFPath


def make_opf(grid: Grid, path: OPFPath = "fast", threads: int = DEFAULT_THREADS) -> OPFSolver:
    """The OPF of ``grid`` on ``path`` (``threads`` only matters on the fast path)."""
    if path == "fast":
        return FastOPF(grid, threads)
    if path == "reference":
        return OPF(grid)
    raise ValueError(f"opf: {path!r} is not one of {', '.join(OPF_PATHS)}")
