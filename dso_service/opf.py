"""The DSO's market clearing: SOCP-relaxed DistFlow OPF (8)-(18) with the DLMP as the dual of
the nodal balance (12).

One parametric cvxpy problem (DPP) per batch size E, built once and cached: loads, renewable
availability and wholesale price are cvxpy Parameters, so each solve only re-applies parameter
values to the canonicalised problem and calls Clarabel. E hours form one block problem of E
independent copies, cleared in one solver call.

Model per hour, in per unit on ``grid.base_mva`` (branch l from the upstream bus s to r, flow
P, Q entering its series impedance at s, squared current I, squared voltages v):

* (12)-(14) balance at bus n: arrivals sum_{l->n}(P_l - r_l I_l) + local supply - load + shed
  = sum_{n->l} P_l (likewise Q with x, generator/grid reactive power, capacitors as constant
  Mvar and line charging b/2 * v at both ends).
* (15) tau_to v_r = tau_from v_s - 2 (r P + x Q) + (r^2 + x^2) I.
* (16) ||(2P, 2Q, I - tau_from v_s)|| <= I + tau_from v_s, i.e. I tau_from v_s >= P^2 + Q^2.
* (17) v_min^2 <= v <= v_max^2 (v_0 = v_sub^2), (18) I <= I_max^2, (9)-(11) unit limits.
* (8) cost: sum a P_DG^2 + b P_DG + c + k_re P_re + price P_grid, plus VOLL * shed.

The relaxation is exact when cost strictly increases with losses, which holds here since every
source has a positive marginal cost (so the wholesale price must be > 0: at a price <= 0 the
relaxation may burn power in fictitious losses); ``OPFResult.gap_pu`` reports
max |I tau v - P^2 - Q^2| so that any inexact hour is visible.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, replace

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from dso_service.grid import Grid

# The objective is the cost in units of COST_SCALE $, which keeps Clarabel's data near unit size.
COST_SCALE = 100.0
CLARABEL_OPTS: dict[str, float | int] = {
    "tol_gap_abs": 1e-7,
    "tol_gap_rel": 1e-7,
    "tol_feas": 1e-8,
    "max_iter": 200,
}


@dataclass(frozen=True)
class OPFResult:
    """One cleared hour. Powers in MW / Mvar, prices in $/MWh, ``gap_pu`` and ``i_sq_pu`` in the
    model's per unit, ``solve_time_s`` Clarabel's own time for the call divided by the hours
    it cleared. ``status`` is ``"optimal"``, ``"optimal_inaccurate"`` (Clarabel met only its
    reduced tolerances; values are filled) or ``"solver_error: <why>"`` (values are NaN)."""

    status: str
    cost_usd_per_h: float
    dlmp_usd_per_mwh: np.ndarray
    v_pu: np.ndarray
    p_from_mw: np.ndarray
    q_from_mvar: np.ndarray
    i_sq_pu: np.ndarray
    loss_mw: np.ndarray
    gen_p_mw: np.ndarray
    gen_q_mvar: np.ndarray
    res_p_mw: np.ndarray
    p_grid_mw: float
    q_grid_mvar: float
    shed_mw: np.ndarray
    p_inj_mw: np.ndarray
    q_inj_mvar: np.ndarray
    p_load_mw: np.ndarray
    q_load_mvar: np.ndarray
    price_usd_per_mwh: float
    grid_ci_t_per_mwh: float
    gap_pu: float
    solve_time_s: float


class _Block:
    """The cvxpy problem for E independent hours (variables hour-major: index e * k + j)."""

    def __init__(self, grid: Grid, n_envs: int) -> None:
        g = grid
        n, L, G, R = g.n_bus, g.n_line, g.n_gen, g.n_res
        base = g.base_mva
        eye = sp.identity(n_envs, format="csr")

        def block(m: sp.spmatrix) -> sp.csr_matrix:
            return sp.kron(eye, m, format="csr")

        def incidence(rows: np.ndarray, n_cols: int) -> sp.csr_matrix:
            k = len(rows)
            return sp.csr_matrix((np.ones(k), (rows, np.arange(k))), shape=(n, n_cols))

        Cf, Ct = incidence(g.from_bus, L), incidence(g.to_bus, L)
        Cg, Cr = incidence(g.gen_bus, G), incidence(g.res_bus, R)
        e0 = incidence(np.zeros(1, dtype=int), 1)
        r, x, z2 = g.r_pu, g.x_pu, g.r_pu**2 + g.x_pu**2
        b_half = Cf @ (g.b_pu / 2) + Ct @ (g.b_pu / 2)

        self.p_load = cp.Parameter(n_envs * n, name="p_load")
        self.q_load = cp.Parameter(n_envs * n, name="q_load")
        self.shed_max = cp.Parameter(n_envs * n, nonneg=True, name="shed_max")
        self.res_avail = cp.Parameter(n_envs * R, nonneg=True, name="res_avail")
        self.price = cp.Parameter(n_envs, name="price")

        self.v = cp.Variable(n_envs * n, name="v")
        self.P = cp.Variable(n_envs * L, name="P")
        self.Q = cp.Variable(n_envs * L, name="Q")
        self.i_sq = cp.Variable(n_envs * L, name="i_sq")
        self.pg = cp.Variable(n_envs * G, name="pg")
        self.qg = cp.Variable(n_envs * G, name="qg")
        # renewable output and shedding as fractions of their parametric bounds, so a zero
        # availability or load never makes a box degenerate (0 <= x <= 0), where an IPM loses
        # accuracy (docs/experiments.md#opf-conditioning)
        self.res_frac = cp.Variable(n_envs * R, name="res_frac")
        self.pre = cp.multiply(self.res_avail, self.res_frac)
        self.p_grid = cp.Variable(n_envs, name="p_grid")
        self.q_grid = cp.Variable(n_envs, name="q_grid")
        self.shed_frac = cp.Variable(n_envs * n, name="shed_frac")
        self.shed = cp.multiply(self.shed_max, self.shed_frac)

        P, Q, i_sq, v = self.P, self.Q, self.i_sq, self.v
        supply_p = block(Cg) @ self.pg + block(Cr) @ self.pre + block(e0) @ self.p_grid
        supply_q = block(Cg) @ self.qg + block(e0) @ self.q_grid
        arrive_p = block(Ct) @ P - block(Ct @ sp.diags(r)) @ i_sq - block(Cf) @ P
        arrive_q = block(Ct) @ Q - block(Ct @ sp.diags(x)) @ i_sq - block(Cf) @ Q
        q_fixed = np.tile(g.q_shunt_mvar / base, n_envs)
        # (12): written as (load - supply) == 0 so that its dual is d(cost)/d(load) directly
        self.balance_p = self.p_load - self.shed - supply_p - arrive_p == 0
        balance_q = self.q_load - q_fixed - supply_q - arrive_q - block(sp.diags(b_half)) @ v == 0
        u_from = block(sp.diags(g.tau_from) @ Cf.T) @ v
        u_to = block(sp.diags(g.tau_to) @ Ct.T) @ v
        drop = u_to == u_from - 2 * block(sp.diags(r)) @ P - 2 * block(sp.diags(x)) @ Q + (
            block(sp.diags(z2)) @ i_sq
        )
        # (16) is imposed on (b P, b Q, b^2 i_sq, tau v) with b = base_mva, i.e. with powers in
        # MW/Mvar instead of per unit: the same set. In per unit i_sq ~ 1e-2 v leaves the cone's
        # points by its boundary ray and stalls Clarabel's last iterations
        # (docs/experiments.md#opf-conditioning).
        soc = cp.SOC(
            base**2 * i_sq + u_from,
            cp.vstack([2 * base * P, 2 * base * Q, base**2 * i_sq - u_from]),
            axis=0,
        )
        not_sub = np.tile(np.arange(n) != 0, n_envs)
        sub = ~not_sub
        tile = lambda a: np.tile(a, n_envs)  # noqa: E731
        cons = [
            self.balance_p,
            balance_q,
            drop,
            soc,
            v[sub] == g.v_sub_pu**2,
            v[not_sub] >= g.v_min_pu**2,
            v[not_sub] <= g.v_max_pu**2,
            i_sq <= tile(g.i_max_pu**2),
            self.pg >= tile(g.gen_p_min_mw / base),
            self.pg <= tile(g.gen_p_max_mw / base),
            self.qg >= tile(g.gen_q_min_mvar / base),
            self.qg <= tile(g.gen_q_max_mvar / base),
            self.res_frac >= 0,
            self.res_frac <= 1,
            self.p_grid >= 0,
            self.p_grid <= g.p_grid_max_mw / base,
            self.shed_frac >= 0,
            self.shed_frac <= 1,
        ]
        s = base / COST_SCALE
        cost = (
            cp.sum_squares(cp.multiply(tile(np.sqrt(g.gen_a_usd_per_mw2h * base * s)), self.pg))
            + tile(g.gen_b_usd_per_mwh * s) @ self.pg
            + tile(g.res_cost_usd_per_mwh * s) @ self.pre
            + s * (self.price @ self.p_grid)
            + g.voll_usd_per_mwh * s * cp.sum(self.shed)
        )
        self.problem = cp.Problem(cp.Minimize(cost), cons)
        assert self.problem.is_dcp(dpp=True)
        self.grid, self.n_envs = grid, n_envs


def model_bounds(
    grid: Grid, p_load: np.ndarray, q_load: np.ndarray, avail: np.ndarray
) -> dict[str, np.ndarray]:
    """The parameters of ``_Block`` for hours in MW (loads, the shedding bound, available
    renewable output, all [n, k]) in per unit: what both paths write into the problem."""
    base = grid.base_mva
    return {
        "p_load": p_load / base,
        "q_load": q_load / base,
        "shed_max": np.maximum(p_load, 0) / base,
        "res_avail": np.clip(avail, 0, None) / base,
    }


@dataclass(frozen=True)
class Solved:
    """The optimal points of n hours in the model's per unit, hour-major ([n, k], [n] for the
    grid's import); ``dual_p`` is the dual of (12) in the objective's units (COST_SCALE $ per
    p.u.), which ``OPFSolver.results`` turns into the DLMP."""

    v: np.ndarray
    P: np.ndarray
    Q: np.ndarray
    i_sq: np.ndarray
    pg: np.ndarray
    qg: np.ndarray
    pre: np.ndarray
    shed: np.ndarray
    p_grid: np.ndarray
    q_grid: np.ndarray
    dual_p: np.ndarray


class OPFSolver(ABC):
    """SOCP DistFlow OPF of one grid; ``solve`` clears one hour, ``solve_batch`` E at once.

    This base checks the inputs, fails non-finite ones and turns optimal points into
    ``OPFResult``; a subclass clears: ``OPF`` (the cvxpy reference) or
    ``dso_service.opf_fast.FastOPF`` (the same conic program, cvxpy out of the loop)."""

    def __init__(self, grid: Grid, opts: dict[str, float | int] | None = None) -> None:
        self.grid = grid
        self.opts = dict(CLARABEL_OPTS if opts is None else opts)  # Clarabel's settings

    def solve(
        self,
        p_load_mw: np.ndarray,
        q_load_mvar: np.ndarray,
        res_avail_mw: np.ndarray,
        price_usd_per_mwh: float,
        grid_ci_t_per_mwh: float,
    ) -> OPFResult:
        """Clear one hour: loads per bus, available renewable output per unit, wholesale price
        ($/MWh) and grid carbon intensity (t/MWh, carried through for the carbon flow)."""
        return self.solve_batch(
            np.asarray(p_load_mw, dtype=float)[None],
            np.asarray(q_load_mvar, dtype=float)[None],
            np.asarray(res_avail_mw, dtype=float)[None],
            np.array([price_usd_per_mwh], dtype=float),
            np.array([grid_ci_t_per_mwh], dtype=float),
        )[0]

    def solve_batch(
        self,
        p_load_mw: np.ndarray,
        q_load_mvar: np.ndarray,
        res_avail_mw: np.ndarray,
        price_usd_per_mwh: np.ndarray,
        grid_ci_t_per_mwh: np.ndarray,
    ) -> list[OPFResult]:
        """Clear E independent hours; arrays are [E, n_bus], [E, n_res] and [E]. Never raises
        on a solver failure: the results carry the status."""
        g = self.grid
        p_load = np.asarray(p_load_mw, dtype=float)
        q_load = np.asarray(q_load_mvar, dtype=float)
        avail = np.asarray(res_avail_mw, dtype=float)
        price = np.asarray(price_usd_per_mwh, dtype=float).reshape(-1)
        grid_ci = np.asarray(grid_ci_t_per_mwh, dtype=float).reshape(-1)
        n_envs = len(price)
        if (
            p_load.shape != (n_envs, g.n_bus)
            or q_load.shape != (n_envs, g.n_bus)
            or avail.shape != (n_envs, g.n_res)
            or grid_ci.shape != (n_envs,)
        ):
            raise ValueError(
                f"shapes p{p_load.shape} q{q_load.shape} res{avail.shape} price{price.shape} "
                f"ci{grid_ci.shape} do not fit n_envs={n_envs}, n_bus={g.n_bus}, n_res={g.n_res}"
            )
        inputs = {"p_load_mw": p_load, "q_load_mvar": q_load, "res_avail_mw": avail}
        bad = [k for k, a in {**inputs, "price": price}.items() if not np.isfinite(a).all()]
        if bad:
            status = f"solver_error: non-finite input {', '.join(bad)}"
            return [
                self.failed(status, p_load[e], q_load[e], price[e], grid_ci[e])
                for e in range(n_envs)
            ]
        return self._clear(p_load, q_load, avail, price, grid_ci)

    @abstractmethod
    def _clear(
        self,
        p_load: np.ndarray,
        q_load: np.ndarray,
        avail: np.ndarray,
        price: np.ndarray,
        grid_ci: np.ndarray,
    ) -> list[OPFResult]:
        """Clear checked, finite inputs (MW, Mvar, $/MWh, t/MWh)."""

    def results(
        self,
        status: list[str],
        sol: Solved,
        p_load: np.ndarray,
        q_load: np.ndarray,
        price: np.ndarray,
        grid_ci: np.ndarray,
        solve_time: np.ndarray,
    ) -> list[OPFResult]:
        """The ``OPFResult`` of each of n solved hours (status and solve time per hour)."""
        g, base = self.grid, self.grid.base_mva
        n_envs = len(status)
        v, P, Q, i_sq = sol.v, sol.P, sol.Q, sol.i_sq
        pg, qg, pre, shed = sol.pg, sol.qg, sol.pre, sol.shed
        p_grid, q_grid = sol.p_grid, sol.q_grid
        dlmp = sol.dual_p * COST_SCALE / base
        u_from = v[:, g.from_bus] * g.tau_from
        gap = np.abs(i_sq * u_from - P**2 - Q**2).max(axis=1)
        q_from = Q - v[:, g.from_bus] * g.b_pu / 2
        p_inj = np.zeros((n_envs, g.n_bus))
        q_inj = np.tile(g.q_shunt_mvar, (n_envs, 1)) - q_load
        p_inj -= p_load - shed * base
        np.add.at(p_inj, (slice(None), g.gen_bus), pg * base)
        np.add.at(p_inj, (slice(None), g.res_bus), pre * base)
        np.add.at(q_inj, (slice(None), g.gen_bus), qg * base)
        pg_mw = pg * base
        cost = (
            (g.gen_a_usd_per_mw2h * pg_mw**2 + g.gen_b_usd_per_mwh * pg_mw + g.gen_c_usd_per_h).sum(
                axis=1
            )
            + (g.res_cost_usd_per_mwh * pre * base).sum(axis=1)
            + price * p_grid * base
            + g.voll_usd_per_mwh * shed.sum(axis=1) * base
        )
        return [
            OPFResult(
                status=status[e],
                cost_usd_per_h=float(cost[e]),
                dlmp_usd_per_mwh=dlmp[e],
                v_pu=np.sqrt(np.clip(v[e], 0, None)),
                p_from_mw=P[e] * base,
                q_from_mvar=q_from[e] * base,
                i_sq_pu=i_sq[e],
                loss_mw=g.r_pu * i_sq[e] * base,
                gen_p_mw=pg_mw[e],
                gen_q_mvar=qg[e] * base,
                res_p_mw=pre[e] * base,
                p_grid_mw=float(p_grid[e] * base),
                q_grid_mvar=float(q_grid[e] * base),
                shed_mw=shed[e] * base,
                p_inj_mw=p_inj[e],
                q_inj_mvar=q_inj[e],
                p_load_mw=p_load[e].copy(),
                q_load_mvar=q_load[e].copy(),
                price_usd_per_mwh=float(price[e]),
                grid_ci_t_per_mwh=float(grid_ci[e]),
                gap_pu=float(gap[e]),
                solve_time_s=float(solve_time[e]),
            )
            for e in range(n_envs)
        ]

    def failed(
        self, status: str, p_load: np.ndarray, q_load: np.ndarray, price: float, grid_ci: float
    ) -> OPFResult:
        """An hour not cleared: NaN values, the inputs and ``status`` kept."""
        g = self.grid

        def nan(k: int) -> np.ndarray:
            return np.full(k, np.nan)

        return OPFResult(
            status=status,
            cost_usd_per_h=float("nan"),
            dlmp_usd_per_mwh=nan(g.n_bus),
            v_pu=nan(g.n_bus),
            p_from_mw=nan(g.n_line),
            q_from_mvar=nan(g.n_line),
            i_sq_pu=nan(g.n_line),
            loss_mw=nan(g.n_line),
            gen_p_mw=nan(g.n_gen),
            gen_q_mvar=nan(g.n_gen),
            res_p_mw=nan(g.n_res),
            p_grid_mw=float("nan"),
            q_grid_mvar=float("nan"),
            shed_mw=nan(g.n_bus),
            p_inj_mw=nan(g.n_bus),
            q_inj_mvar=nan(g.n_bus),
            p_load_mw=p_load.copy(),
            q_load_mvar=q_load.copy(),
            price_usd_per_mwh=float(price),
            grid_ci_t_per_mwh=float(grid_ci),
            gap_pu=float("nan"),
            solve_time_s=float("nan"),
        )


class OPF(OPFSolver):
    """The reference: the parametric cvxpy problem per batch size E, solved by Clarabel through
    cvxpy; E hours form one block problem, cleared in one solver call."""

    def __init__(self, grid: Grid, opts: dict[str, float | int] | None = None) -> None:
        super().__init__(grid, opts)
        self._blocks: dict[int, _Block] = {}

    def _block(self, n_envs: int) -> _Block:
        if n_envs not in self._blocks:
            self._blocks[n_envs] = _Block(self.grid, n_envs)
        return self._blocks[n_envs]

    def _clear(
        self,
        p_load: np.ndarray,
        q_load: np.ndarray,
        avail: np.ndarray,
        price: np.ndarray,
        grid_ci: np.ndarray,
    ) -> list[OPFResult]:
        n_envs = len(price)
        blk = self._block(n_envs)
        for name, value in model_bounds(self.grid, p_load, q_load, avail).items():
            getattr(blk, name).value = value.reshape(-1)
        blk.price.value = price
        try:
            blk.problem.solve(solver=cp.CLARABEL, **self.opts)
            status = str(blk.problem.status)
            solve_time = float(blk.problem.solver_stats.solve_time or 0.0) / n_envs
        except (cp.SolverError, ValueError, ArithmeticError) as exc:
            status, solve_time = f"solver_error: {type(exc).__name__}: {exc}", 0.0
        if status != "optimal" and n_envs > 1:
            # One infeasible hour fails the whole block, and one near-degenerate hour (e.g. a
            # price equal to k_re) can stall it just short of full accuracy: re-clear hour by
            # hour, so each hour gets its own status, charging the block's time too.
            singles = [
                self.solve(p_load[e], q_load[e], avail[e], price[e], grid_ci[e])
                for e in range(n_envs)
            ]
            return [replace(r, solve_time_s=r.solve_time_s + solve_time) for r in singles]
        if status not in ("optimal", "optimal_inaccurate"):
            if not status.startswith("solver_error"):
                status = f"solver_error: {status}"
            return [
                self.failed(status, p_load[e], q_load[e], price[e], grid_ci[e])
                for e in range(n_envs)
            ]

        def val(var: cp.Expression) -> np.ndarray:
            return np.asarray(var.value).reshape(n_envs, -1)

        sol = Solved(
            *(val(x) for x in (blk.v, blk.P, blk.Q, blk.i_sq, blk.pg, blk.qg, blk.pre, blk.shed)),
            p_grid=val(blk.p_grid)[:, 0],
            q_grid=val(blk.q_grid)[:, 0],
            dual_p=np.asarray(blk.balance_p.dual_value).reshape(n_envs, -1),
        )
        times = np.full(n_envs, solve_time)
        return self.results([status] * n_envs, sol, p_load, q_load, price, grid_ci, times)
