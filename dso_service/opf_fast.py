"""The fast OPF path: the reference's own one-hour conic program, cvxpy out of the loop.

``dso_service.opf.OPF`` (the reference) hands cvxpy a block problem of E hours and lets it
re-apply the parameters, call Clarabel and map the solution back on every call. Here the
one-hour problem ``_Block(grid, 1)`` is canonicalised by cvxpy once per grid
(``get_problem_data``), and what cvxpy would do per call is kept as plain arrays:

* the affine maps from the parameter vector (loads, shedding bounds, renewable availability,
  price) to Clarabel's data: the values of A on a fixed sparsity pattern, b and q (P is
  constant); checked against cvxpy's own data at construction; an update writes only the
  entries a parameter reaches (124 of A's 2793 values on ieee123);
* where each variable sits in Clarabel's x and the DLMP's constraint (12) in z, read off by
  letting cvxpy unpack a probe solution (x = 1..n, z = 1..m).

Each day's hour is then one small problem written into a persistent Clarabel solver with
``DefaultSolver.update`` (same settings as the reference, presolve off so that data updates
are allowed; our problem has no infinite bounds for presolve to remove), one solver per worker
thread, days spread over ``threads`` threads. Every solver is set up on the same nominal hour,
so its equilibration, and therefore every hour's result, does not depend on which thread or
after which hours it was solved. An hour that ends ``optimal_inaccurate`` (Clarabel met only
its reduced tolerances: about 1 in 200 random hours) is solved again by a solver set up on that
hour with shorter steps (``RETRY_SETTINGS``), as the reference re-solves such a block hour by
hour. The answer is the reference's to
the solver's tolerance (docs/experiments.md#fast-opf); statuses are the reference's strings.
Unlike the reference's block, an hour that cannot be cleared fails alone, not with the E - 1
others of its call.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from types import SimpleNamespace

import clarabel
import cvxpy as cp
import numpy as np
import scipy.sparse as sp
from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import (
    CLARABEL,
    dims_to_solver_cones,
)

from dso_service.grid import Grid
from dso_service.opf import OPFResult, OPFSolver, Solved, _Block, model_bounds

# cvxpy's text when Clarabel ends without a solution (it raises; the reference reports it)
SOLVER_FAILED = (
    "solver_error: SolverError: Solver 'CLARABEL' failed. Try another solver, or solve with "
    "verbose=True for more information."
)
NOMINAL_PRICE = 50.0
"""$/MWh of the nominal hour (nominal loads, half the renewable capacity) every solver is set
up on: its equilibration is the one all hours are solved with."""
FAST_SETTINGS: dict[str, bool] = {"iterative_refinement_enable": False}
"""On top of the reference's: no iterative refinement of the KKT solves. It takes 45% of the
solve time here and moves the answer by ~3e-9 relative, far below the solver's tolerance
(docs/experiments.md#fast-opf); an hour short of full accuracy is solved again with it."""
RETRY_SETTINGS: dict[str, float] = {"max_step_fraction": 0.95}
"""For an hour that ended ``optimal_inaccurate``: a solver set up on that hour, with iterative
refinement and steps of at most 95% of the way to the cone's boundary (Clarabel's default
99%). Every such hour measured then finished at full accuracy, 1-2 iterations more; the
reference's own hour-by-hour retry left 2 of the 3 in the ieee123 evaluation unfinished."""
_PARAMS = ("p_load", "q_load", "shed_max", "res_avail", "price")
_VARS = ("v", "P", "Q", "i_sq", "pg", "qg", "res_frac", "shed_frac", "p_grid", "q_grid")


class HourProgram:
    """The one-hour conic program of a grid as Clarabel data with affine parameter maps."""

    def __init__(self, grid: Grid, opts: dict[str, float | int]) -> None:
        self.opts = opts
        blk = _Block(grid, 1)
        nominal = model_bounds(
            grid, grid.p_load_mw[None], grid.q_load_mvar[None], 0.5 * grid.res_capacity_mw[None]
        )
        bounds = {**{k: a[0] for k, a in nominal.items()}, "price": np.array([NOMINAL_PRICE])}
        for name, value in bounds.items():
            getattr(blk, name).value = value
        data, chain, inverse = blk.problem.get_problem_data(cp.CLARABEL, solver_opts=dict(opts))
        prog = data[cp.settings.PARAM_PROB]
        m, n = data["A"].shape
        # the parameter vector: each parameter's block, and 1 in the constant's column
        self.n_theta = prog.total_param_size + 1
        self.cols = {
            name: prog.param_id_to_col[getattr(blk, name).id] + np.arange(getattr(blk, name).size)
            for name in _PARAMS
        }
        const = np.setdiff1d(np.arange(self.n_theta), np.concatenate(list(self.cols.values())))
        if len(const) != 1:
            raise RuntimeError(f"cvxpy's parameter vector: {len(const)} constant columns")
        self.const_col = int(const[0])
        # [A | b] = reduced_mat @ theta on a fixed pattern (keep_zeros: every entry any
        # parameter can reach stays in it); Clarabel's A is cvxpy's -A
        red = prog.reduced_A
        red.cache(keep_zeros=True)
        indices, indptr, shape = red.problem_data_index
        if tuple(shape) != (m, n + 1):
            raise RuntimeError(f"cvxpy's [A | b] tensor has shape {shape}, not {(m, n + 1)}")
        mat = sp.csr_array(red.reduced_mat)
        nnz_a = int(indptr[n])
        order = sp.csc_array(
            (np.arange(nnz_a, dtype=float), indices[:nnz_a], indptr[: n + 1]), shape=(m, n)
        )
        order.sort_indices()
        perm = order.data.astype(np.int64)
        self.a_indices, self.a_indptr = order.indices.copy(), order.indptr.copy()
        self.shape = (m, n)
        self._map_a = sp.csr_array(-mat[perm])
        b_rows = indices[nnz_a:]
        pick = sp.csr_array(
            (np.ones(len(b_rows)), (b_rows, np.arange(len(b_rows)))), shape=(m, len(b_rows))
        )
        self._map_b = sp.csr_array(pick @ mat[nnz_a:])
        self._map_q = sp.csr_array(prog.q)[:n]
        red_p = prog.reduced_P
        red_p.cache()
        if sp.csr_array(red_p.reduced_mat)[:, np.delete(np.arange(self.n_theta), const)].nnz:
            raise RuntimeError("the OPF's quadratic cost depends on a parameter")
        self.P = sp.triu(data["P"]).tocsc()
        self.cones = dims_to_solver_cones(data["dims"])
        theta = self.theta(bounds)
        a0 = self.matrix(self.a_values(theta))
        if (
            abs(a0 - data["A"]).max() != 0
            or not np.array_equal(self._map_b @ theta, data["b"])
            or not np.array_equal(self._map_q @ theta, data["c"])
        ):
            raise RuntimeError("the parameter maps do not give cvxpy's data at the nominal hour")
        self.theta0 = theta
        # the entries of q, A and b some parameter reaches: all a data update has to write
        params = np.delete(np.arange(self.n_theta), self.const_col)
        self._touched = {
            key: (rows, sp.csr_array(m[rows]))
            for key, m in (("q", self._map_q), ("A", self._map_a), ("b", self._map_b))
            for rows in [np.flatnonzero(np.diff(sp.csr_array(m[:, params]).indptr))]
        }
        # where cvxpy reads each variable and the dual of (12): unpack x = 1..n, z = 1..m
        probe = SimpleNamespace(
            x=np.arange(1.0, n + 1),
            z=np.arange(1.0, m + 1),
            s=np.zeros(m),
            status=CLARABEL.SOLVED,
            obj_val=0.0,
            solve_time=0.0,
            iterations=0,
        )
        blk.problem.unpack_results(probe, chain, inverse)
        self.x_index = {v: np.asarray(getattr(blk, v).value).reshape(-1) for v in _VARS}
        self.x_index = {k: np.rint(a).astype(np.int64) - 1 for k, a in self.x_index.items()}
        dual = np.asarray(blk.balance_p.dual_value).reshape(-1)
        self.dual_index = np.rint(np.abs(dual)).astype(np.int64) - 1
        self.dual_sign = np.sign(dual)

    def theta(self, params: dict[str, np.ndarray]) -> np.ndarray:
        """The parameter vector of one hour's per-unit parameter values."""
        theta = np.zeros(self.n_theta)
        theta[self.const_col] = 1.0
        for name, value in params.items():
            theta[self.cols[name]] = value
        return theta

    def a_values(self, theta: np.ndarray) -> np.ndarray:
        return self._map_a @ theta

    def b(self, theta: np.ndarray) -> np.ndarray:
        return self._map_b @ theta

    def q(self, theta: np.ndarray) -> np.ndarray:
        return self._map_q @ theta

    def updates(self, theta: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """``DefaultSolver.update`` arguments for the hour ``theta``: (indices, values) of the
        entries of q, A's values and b that depend on a parameter (the rest never change)."""
        return {key: (rows, m @ theta) for key, (rows, m) in self._touched.items()}

    def matrix(self, a_values: np.ndarray) -> sp.csc_array:
        return sp.csc_array((a_values, self.a_indices, self.a_indptr), shape=self.shape)

    def new_solver(self, theta: np.ndarray | None = None) -> clarabel.DefaultSolver:
        """A Clarabel solver open to data updates: set up on the nominal hour with
        ``FAST_SETTINGS``, or on the hour ``theta`` with ``RETRY_SETTINGS``."""
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        extra = FAST_SETTINGS if theta is None else RETRY_SETTINGS
        for key, value in {**self.opts, **extra}.items():
            setattr(settings, key, value)
        settings.presolve_enable = False
        settings.input_sparse_dropzeros = False
        t = self.theta0 if theta is None else theta
        return clarabel.DefaultSolver(
            self.P, self.q(t), self.matrix(self.a_values(t)), self.b(t), self.cones, settings
        )


def cvxpy_status(clarabel_status: str) -> str:
    """The status the reference reports for a Clarabel status (cvxpy's mapping)."""
    status = CLARABEL.STATUS_MAP.get(clarabel_status, cp.SOLVER_ERROR)
    if status == cp.SOLVER_ERROR:
        return SOLVER_FAILED
    if status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
        return str(status)
    return f"solver_error: {status}"


class FastOPF(OPFSolver):
    """The OPF through ``HourProgram``: one problem per day, persistent Clarabel solvers, days
    spread over ``threads`` threads (1: the calling thread)."""

    def __init__(
        self, grid: Grid, threads: int = 1, opts: dict[str, float | int] | None = None
    ) -> None:
        if threads < 1:
            raise ValueError(f"threads: {threads} is not >= 1")
        super().__init__(grid, opts)
        self.program = HourProgram(grid, self.opts)
        self.threads = threads
        self._local = threading.local()
        self._pool: ThreadPoolExecutor | None = None

    def _solver(self) -> clarabel.DefaultSolver:
        solver = getattr(self._local, "solver", None)
        if solver is None:
            solver = self._local.solver = self.program.new_solver()
        return solver

    def _one(self, theta: np.ndarray) -> tuple[str, np.ndarray, np.ndarray, float]:
        """Solve one hour in this thread's solver; an hour that ends just short of full
        accuracy is solved again by a solver set up (equilibrated) on that hour itself, with
        ``RETRY_SETTINGS``."""
        prog = self.program
        try:
            solver = self._solver()
            solver.update(**prog.updates(theta))
            sol = solver.solve()
            took = sol.solve_time
            if cvxpy_status(str(sol.status)) == cp.OPTIMAL_INACCURATE:
                sol = prog.new_solver(theta).solve()
                took += sol.solve_time
        except (ValueError, ArithmeticError) as exc:
            return f"solver_error: {type(exc).__name__}: {exc}", np.empty(0), np.empty(0), 0.0
        return cvxpy_status(str(sol.status)), np.asarray(sol.x), np.asarray(sol.z), took

    def _clear(
        self,
        p_load: np.ndarray,
        q_load: np.ndarray,
        avail: np.ndarray,
        price: np.ndarray,
        grid_ci: np.ndarray,
    ) -> list[OPFResult]:
        n_envs = len(price)
        bounds = model_bounds(self.grid, p_load, q_load, avail)
        thetas = [
            self.program.theta({**{k: a[e] for k, a in bounds.items()}, "price": price[e : e + 1]})
            for e in range(n_envs)
        ]
        if self.threads > 1 and n_envs > 1:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="opf")
            solved = list(self._pool.map(self._one, thetas))
        else:
            solved = [self._one(t) for t in thetas]
        ok = [e for e, s in enumerate(solved) if s[0] in ("optimal", "optimal_inaccurate")]
        out: list[OPFResult | None] = [None] * n_envs
        for e, (status, *_) in enumerate(solved):
            if e not in ok:
                out[e] = self.failed(status, p_load[e], q_load[e], price[e], grid_ci[e])
        if ok:
            x = np.stack([solved[e][1] for e in ok])
            z = np.stack([solved[e][2] for e in ok])
            idx = self.program.x_index
            at = {k: x[:, i] for k, i in idx.items()}
            res_avail, shed_max = bounds["res_avail"][ok], bounds["shed_max"][ok]
            sol = Solved(
                at["v"],
                at["P"],
                at["Q"],
                at["i_sq"],
                at["pg"],
                at["qg"],
                res_avail * at["res_frac"],
                shed_max * at["shed_frac"],
                p_grid=at["p_grid"][:, 0],
                q_grid=at["q_grid"][:, 0],
                dual_p=z[:, self.program.dual_index] * self.program.dual_sign,
            )
            times = np.array([solved[e][3] for e in ok])
            rows = self.results(
                [solved[e][0] for e in ok],
                sol,
                p_load[ok],
                q_load[ok],
                price[ok],
                grid_ci[ok],
                times,
            )
            for e, r in zip(ok, rows, strict=True):
                out[e] = r
        return [r for r in out if r is not None]
