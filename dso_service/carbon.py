"""Carbon emission flow (19)-(26): nodal carbon intensity from a cleared OPF hour.

Power is traced along the actual flow direction of each branch. The power that *arrives* over a
branch (its sending-end flow minus its loss r*I) enters (21)-(26) in both the numerator and the
denominator, and the branch loss is charged at the sending bus's intensity. Hence every tonne
emitted by the sources is accounted for exactly once:

    sum(source MW x factor) = sum(served load x psi) + sum(line loss emission)  (t/h).
"""

from __future__ import annotations

import numpy as np

from dso_service.grid import Grid
from dso_service.opf import OPFResult

# Below this throughput (MW) a bus carries no power and (21) is 0/0; it takes its upstream
# neighbour's intensity (the substation: the grid's), the intensity a small load there would see.
_IDLE_MW = 1e-9


def _end_withdrawals(result: OPFResult) -> tuple[np.ndarray, np.ndarray]:
    """Power each branch draws from its upstream (from) and downstream (to) bus, MW."""
    w_from = result.p_from_mw
    w_to = result.loss_mw - result.p_from_mw
    return w_from, w_to


def source_injections(grid: Grid, result: OPFResult) -> tuple[np.ndarray, np.ndarray]:
    """(19)-(20): gross source power P_in (MW) and its emission EM_in (t/h) per bus."""
    p_in = np.zeros(grid.n_bus)
    em_in = np.zeros(grid.n_bus)
    gen = np.clip(result.gen_p_mw, 0, None)
    res = np.clip(result.res_p_mw, 0, None)
    np.add.at(p_in, grid.gen_bus, gen)
    np.add.at(em_in, grid.gen_bus, gen * grid.gen_ef_t_per_mwh)
    np.add.at(p_in, grid.res_bus, res)
    np.add.at(em_in, grid.res_bus, res * grid.res_ef_t_per_mwh)
    p_grid = max(result.p_grid_mw, 0.0)
    p_in[0] += p_grid
    em_in[0] += p_grid * result.grid_ci_t_per_mwh
    return p_in, em_in


def nodal_intensity(grid: Grid, result: OPFResult) -> np.ndarray:
    """(26): psi = (P^N - (P^B)^T)^-1 P^G psi^G, t/MWh per bus.

    P^B[s, r] is the power arriving at r over the branch whose flow runs from s to r (either
    orientation); P^N the total power flowing into each bus (arrivals plus sources)."""
    n = grid.n_bus
    w_from, w_to = _end_withdrawals(result)
    forward = (w_from > 0) & (w_to < 0)
    backward = (w_to > 0) & (w_from < 0)
    send = np.where(forward, grid.from_bus, grid.to_bus)
    recv = np.where(forward, grid.to_bus, grid.from_bus)
    arrive = np.where(forward, -w_to, np.where(backward, -w_from, 0.0))
    p_in, em_in = source_injections(grid, result)
    inflow = p_in.copy()
    np.add.at(inflow, recv, arrive)
    A = np.diag(inflow)
    np.add.at(A, (recv, send), -arrive)
    rhs = em_in.copy()
    idle = np.flatnonzero(inflow < _IDLE_MW)
    parent = np.empty(n, dtype=int)
    parent[grid.to_bus] = grid.from_bus
    for k in idle:
        A[k] = 0.0
        A[k, k] = 1.0
        if k == 0:
            rhs[k] = result.grid_ci_t_per_mwh
        else:
            A[k, parent[k]] = -1.0
            rhs[k] = 0.0
    return np.linalg.solve(A, rhs)


def line_loss_emission(grid: Grid, result: OPFResult, psi: np.ndarray) -> np.ndarray:
    """Emission (t/h) of each branch's loss at its sending bus's intensity; a branch fed from
    both ends (a tiny flow whose losses exceed it) is charged at each end for what it draws."""
    w_from, w_to = _end_withdrawals(result)
    drawn = (
        np.clip(w_from, 0, None) * psi[grid.from_bus] + np.clip(w_to, 0, None) * (psi[grid.to_bus])
    )
    forward = (w_from > 0) & (w_to < 0)
    backward = (w_to > 0) & (w_from < 0)
    delivered = np.where(
        forward,
        -w_to * psi[grid.from_bus],
        np.where(backward, -w_from * psi[grid.to_bus], 0.0),
    )
    return drawn - delivered
