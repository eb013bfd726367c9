"""Carbon emission flow (19)-(26) on cleared OPF hours (dso_service.carbon)."""

from __future__ import annotations

import numpy as np
import pytest

from dso_service.carbon import line_loss_emission, nodal_intensity, source_injections
from dso_service.feeder import Network
from dso_service.grid import Grid
from dso_service.opf import OPFResult
from tests.grid_fixtures import CIGRE_MV, opf_for, sample_day

# the ieee123 cases take most of this module's time: integration lane (pyproject markers)
NETWORKS = [
    "ieee33",
    pytest.param("ieee123", marks=pytest.mark.integration),
    pytest.param(CIGRE_MV, id="cigre-mv"),
]


def _loss_emission(g: Grid, r: OPFResult, psi: np.ndarray, k: int) -> float:
    """A branch's loss at its sending bus's intensity; a branch whose loss exceeds its flow
    (a tiny P with a large Q) is fed from both ends, each end paying for what it supplies."""
    f, t, p, loss = g.from_bus[k], g.to_bus[k], r.p_from_mw[k], r.loss_mw[k]
    if p - loss > 0:
        return loss * psi[f]
    if p < 0:
        return loss * psi[t]
    return p * psi[f] + (loss - p) * psi[t]


@pytest.mark.parametrize("name", NETWORKS)
def test_emission_is_conserved_and_intensities_are_bounded(name: Network) -> None:
    opf = opf_for(name)
    g = opf.grid
    reversed_lines = 0
    for d in (0, 5):
        for r in opf.solve_batch(*sample_day(g, 60 + d).args()):
            assert r.status == "optimal"
            psi = nodal_intensity(g, r)
            p_in, em_in = source_injections(g, r)
            # every source: generators, renewables and the grid import with its factor
            emitted = (
                (np.clip(r.gen_p_mw, 0, None) * g.gen_ef_t_per_mwh).sum()
                + (np.clip(r.res_p_mw, 0, None) * g.res_ef_t_per_mwh).sum()
                + max(r.p_grid_mw, 0.0) * r.grid_ci_t_per_mwh
            )
            assert em_in.sum() == pytest.approx(emitted, rel=1e-12)
            load_em = ((r.p_load_mw - r.shed_mw) * psi).sum()
            loss_em = np.array([_loss_emission(g, r, psi, k) for k in range(g.n_line)])
            assert load_em + loss_em.sum() == pytest.approx(emitted, rel=1e-6)
            np.testing.assert_allclose(line_loss_emission(g, r, psi), loss_em, atol=1e-12)
            factors = np.r_[g.gen_ef_t_per_mwh, g.res_ef_t_per_mwh, r.grid_ci_t_per_mwh]
            assert psi.min() >= factors.min() - 1e-12 and psi.max() <= factors.max() + 1e-12
            reversed_lines += int((r.p_from_mw < -1e-6).sum())
    assert reversed_lines > 0  # flows toward the substation were exercised


def test_nodal_balance_21_holds_bus_by_bus() -> None:
    """(21) re-derived per bus with explicit loops over the branches."""
    opf = opf_for("ieee33")
    g = opf.grid
    r = opf.solve(*sample_day(g, 9).hour(13))
    psi = nodal_intensity(g, r)
    p_in, em_in = source_injections(g, r)
    num, den = em_in.copy(), p_in.copy()
    for k in range(g.n_line):
        f, t, p, loss = g.from_bus[k], g.to_bus[k], r.p_from_mw[k], r.loss_mw[k]
        if p - loss > 0:  # flow from f arrives at t
            num[t] += (p - loss) * psi[f]
            den[t] += p - loss
        elif p < 0:  # flow from t arrives at f
            num[f] += -p * psi[t]
            den[f] += -p
    np.testing.assert_allclose(psi, num / den, rtol=1e-12)


def test_grid_only_supply_gives_the_grid_intensity_everywhere() -> None:
    opf = opf_for("ieee33")
    g = opf.grid
    r = opf.solve(g.p_load_mw * 0.6, g.q_load_mvar * 0.6, np.zeros(g.n_res), 20.0, 0.37)
    assert r.gen_p_mw.max() < 1e-6 and r.p_grid_mw > 0
    np.testing.assert_allclose(nodal_intensity(g, r), 0.37, rtol=1e-6)


def test_a_local_source_cleans_its_neighbourhood() -> None:
    """Wind at bus 3 (0.1 t/MWh) under a dirty grid (0.8): intensity drops at 3 and below it,
    not upstream (the flow into 3 still comes from the substation)."""
    opf = opf_for("ieee33")
    g = opf.grid
    avail = g.res_capacity_mw * np.array([1.0, 0.0])
    r = opf.solve(g.p_load_mw * 0.6, g.q_load_mvar * 0.6, avail, 60.0, 0.8)
    psi = nodal_intensity(g, r)
    assert r.res_p_mw[0] > 0.9 and r.gen_p_mw.max() < 1e-6
    assert r.p_from_mw[2] > 0  # line 2-3 still flows toward bus 3
    np.testing.assert_allclose(psi[:3], 0.8)
    assert psi[3] < 0.8 - 0.1
    assert psi[17] == pytest.approx(psi[3])  # radial downstream of 3, no other source
