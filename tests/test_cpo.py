"""The CPO step (50)-(52) against an independent solve, in every case, and its line search.

The reference solves max g'x s.t. c + b'x <= 0, 1/2 x'Hx <= delta geometrically, without the
dual: with H = LL' and y = L'x the trust region is the ball |y| <= sqrt(2 delta) and the
constraint a half-space, so the optimum is the ball's top point if that is feasible, else the
top point of the disc where the hyperplane cuts the ball, else (nothing feasible) the recovery
step (52). Clarabel (through cvxpy) confirms the reference on a subset.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import cvxpy as cp
import numpy as np
import pytest
import torch

from load_agent.cpo import (
    CG_TOL,
    CPOCase,
    CPOInfo,
    conjugate_gradient,
    line_search,
    solve_cpo_step,
)

SEEDS_PER_CASE = 25


def random_spd(rng: np.random.Generator, n: int) -> np.ndarray:
    m = rng.normal(size=(n, n))
    return m @ m.T / n + rng.uniform(0.05, 1.0) * np.eye(n)


def reference_step(H: np.ndarray, g: np.ndarray, b: np.ndarray, c: float, delta: float):
    """Exact solution of (50) (or the recovery step (52) if (50) is infeasible), via the ball."""
    L = np.linalg.cholesky(H)
    g_hat, b_hat = np.linalg.solve(L, g), np.linalg.solve(L, b)
    radius = math.sqrt(2.0 * delta)
    y = radius * g_hat / np.linalg.norm(g_hat)
    norm_b = np.linalg.norm(b_hat)
    if norm_b > 0.0 and c + b_hat @ y > 0.0:
        n = b_hat / norm_b
        offset = -c / norm_b  # the hyperplane is n'y = offset
        if abs(offset) > radius:  # c > 0 here: the ball misses the feasible half-space
            y = -radius * n
        else:
            g_perp = g_hat - (g_hat @ n) * n
            y = offset * n + math.sqrt(radius**2 - offset**2) * g_perp / np.linalg.norm(g_perp)
    return np.linalg.solve(L.T, y)


def clarabel_step(H: np.ndarray, g: np.ndarray, b: np.ndarray, c: float, delta: float):
    L = np.linalg.cholesky(H)
    x = cp.Variable(len(g))
    problem = cp.Problem(
        cp.Maximize(g @ x), [c + b @ x <= 0, 0.5 * cp.sum_squares(L.T @ x) <= delta]
    )
    problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    return problem.status, x.value


def ours(
    H: np.ndarray, g: np.ndarray, b: np.ndarray, c: float, delta: float, cg_tol: float = 1e-24
):
    """Our step with CG iterations to spare (ten more than the dimension) and ``cg_tol``
    (default: to round-off, for the KKT checks; the contract's test passes the default)."""
    Ht = torch.from_numpy(H)
    step, info = solve_cpo_step(
        torch.from_numpy(g),
        torch.from_numpy(b),
        c,
        delta,
        lambda v: Ht @ v,
        cg_iters=len(g) + 10,
        cg_tol=cg_tol,
    )
    return step.numpy(), info


def make_instance(case: CPOCase, seed: int):
    """(H, g, b, c, delta) built to fall in ``case``."""
    rng = np.random.default_rng([int(case), seed])
    n = int(rng.integers(2, 51))
    H, g, b = random_spd(rng, n), rng.normal(size=n), rng.normal(size=n)
    delta = float(rng.uniform(0.005, 0.3))
    x_trpo = math.sqrt(2.0 * delta / (g @ np.linalg.solve(H, g))) * np.linalg.solve(H, g)
    trpo_recovers = case is CPOCase.INFEASIBLE_RECOVERABLE and seed % 3 == 2
    if (b @ x_trpo < 0.0) != trpo_recovers:
        b = -b  # the TRPO step raises the cost (so the constraint can bind), or lowers it
    cut = math.sqrt(2.0 * delta * (b @ np.linalg.solve(H, b)))  # |c| where the hyperplane touches
    u = float(rng.uniform(0.05, 0.95))
    if case is CPOCase.NO_COST_GRADIENT:
        b = 1e-6 * rng.normal(size=n) / math.sqrt(n) if seed % 2 else np.zeros(n)
        c = float(rng.normal())
    elif case is CPOCase.FEASIBLE_TRPO:
        c = -(1.0 + u) * cut if seed % 2 else -(b @ x_trpo) / u  # whole region / TRPO feasible
    elif case is CPOCase.FEASIBLE_BINDING:
        c = -u * (b @ x_trpo)
    elif case is CPOCase.INFEASIBLE_RECOVERABLE:
        c = -u * (b @ x_trpo) if trpo_recovers else u * cut  # c < cut by Cauchy-Schwarz
    else:
        c = (1.0 + u) * cut
    return H, g, b, float(c), delta


@pytest.mark.parametrize("case", list(CPOCase), ids=lambda k: k.name)
def test_step_matches_independent_solve_in_every_case(case: CPOCase) -> None:
    """The contract at the default CG tolerance: the exact solution to 1e-6 relative."""
    for seed in range(SEEDS_PER_CASE):
        H, g, b, c, delta = make_instance(case, seed)
        step, info = ours(H, g, b, c, delta, cg_tol=CG_TOL)
        if case is CPOCase.NO_COST_GRADIENT:
            b = np.zeros_like(b)  # a negligible cost gradient is treated as zero
        expected = reference_step(H, g, b, c, delta)
        assert info.case is case, (seed, info)
        err = np.linalg.norm(step - expected) / np.linalg.norm(expected)
        assert err <= 1e-6, (seed, err)
        assert info.optim_value == pytest.approx(g @ step, rel=1e-12)
        assert 0.5 * step @ H @ step == pytest.approx(delta, rel=1e-6)  # full trust region


@pytest.mark.parametrize(
    "case", [CPOCase.FEASIBLE_BINDING, CPOCase.INFEASIBLE_RECOVERABLE], ids=lambda k: k.name
)
def test_dual_solution_satisfies_kkt_and_strong_duality(case: CPOCase) -> None:
    binding = 0
    for seed in range(SEEDS_PER_CASE):
        H, g, b, c, delta = make_instance(case, seed)
        step, info = ours(H, g, b, c, delta)
        lam, nu = info.lam, info.nu
        assert lam > 0.0 and nu >= 0.0
        assert step == pytest.approx(np.linalg.solve(H, g - nu * b) / lam, rel=1e-9)  # (51)
        assert c + b @ step <= 1e-9 * abs(c)
        if nu > 0.0:  # complementary slackness
            binding += 1
            assert c + b @ step == pytest.approx(0.0, abs=1e-9 * abs(c))
        dual = (info.q - 2 * nu * info.r + nu**2 * info.s) / (2 * lam) + lam * delta - nu * c
        assert dual == pytest.approx(info.optim_value, rel=1e-9)
    # case 2 always binds; case 1 includes instances where the TRPO step itself recovers
    recovers = case is CPOCase.INFEASIBLE_RECOVERABLE
    assert binding == sum(not (recovers and seed % 3 == 2) for seed in range(SEEDS_PER_CASE))


def test_recovery_step_is_52_and_the_problem_is_really_infeasible() -> None:
    for seed in range(5):
        H, g, b, c, delta = make_instance(CPOCase.INFEASIBLE_RECOVERY, seed)
        step, info = ours(H, g, b, c, delta)
        h_inv_b = np.linalg.solve(H, b)
        recovery = -math.sqrt(2.0 * delta / (b @ h_inv_b)) * h_inv_b
        assert step == pytest.approx(recovery, rel=1e-9)
        assert info.nu == pytest.approx(math.sqrt(2.0 * delta / info.s))
        status, _ = clarabel_step(H, g, b, c, delta)
        assert status == cp.INFEASIBLE


@pytest.mark.parametrize(
    "case",
    [CPOCase.FEASIBLE_TRPO, CPOCase.FEASIBLE_BINDING, CPOCase.INFEASIBLE_RECOVERABLE],
    ids=lambda k: k.name,
)
def test_reference_and_step_agree_with_clarabel(case: CPOCase) -> None:
    for seed in range(4):
        H, g, b, c, delta = make_instance(case, seed)
        status, x = clarabel_step(H, g, b, c, delta)
        # At gap and feasibility 1e-10 Clarabel may not certify the last digits (on an AMD EPYC
        # one instance ends "optimal_inaccurate" 5e-11 from the reference): the distances decide.
        assert status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
        expected, (step, _) = reference_step(H, g, b, c, delta), ours(H, g, b, c, delta)
        # With only the ball active an interior-point solve pins the point to about sqrt(gap);
        # where the cost constraint binds too, Clarabel is far tighter.
        binds = abs(c + b @ expected) <= 1e-9 * abs(c)
        tol = 1e-6 if binds else 1e-5
        assert np.linalg.norm(x - expected) / np.linalg.norm(expected) <= tol
        assert np.linalg.norm(x - step) / np.linalg.norm(step) <= tol


def copied_formula_step(H: np.ndarray, g: np.ndarray, b: np.ndarray, c: float, delta: float):
    """The widely copied dual (nu = max(0, lam c - r)/s, f_a with -r c/s and the matching
    intervals), fed r = +g'H^-1 b from the ascent gradient g, as public code does."""
    x, p = np.linalg.solve(H, g), np.linalg.solve(H, b)
    q, r, s = g @ x, g @ p, b @ p
    A, B = q - r * r / s, 2 * delta - c * c / s

    def project(v: float, low: float, high: float) -> float:
        return max(min(v, high), low)

    lam_a, lam_b = math.sqrt(A / B), math.sqrt(q / (2 * delta))
    if c < 0:
        lam_a, lam_b = project(lam_a, 0.0, r / c), project(lam_b, r / c, math.inf)
    else:
        lam_a, lam_b = project(lam_a, r / c, math.inf), project(lam_b, 0.0, r / c)
    f_a = -0.5 * (A / (lam_a + 1e-8) + B * lam_a) - r * c / (s + 1e-8)
    f_b = -0.5 * (q / (lam_b + 1e-8) + 2 * delta * lam_b)
    lam = lam_a if f_a >= f_b else lam_b
    nu = max(0.0, lam * c - r) / (s + 1e-8)
    return (x - nu * p) / (lam + 1e-8)


@pytest.mark.parametrize(
    "case", [CPOCase.FEASIBLE_BINDING, CPOCase.INFEASIBLE_RECOVERABLE], ids=lambda k: k.name
)
def test_widely_copied_sign_of_r_gives_a_worse_step(case: CPOCase) -> None:
    """The sign pitfall (docs/design.md#cpo-step): the copied formulas with the ascent r."""
    for seed in range(10):
        H, g, b, c, delta = make_instance(case, seed)
        step, _ = ours(H, g, b, c, delta)
        wrong = copied_formula_step(H, g, b, c, delta)
        assert np.linalg.norm(wrong - step) / np.linalg.norm(step) > 1e-3
        violation = c + b @ wrong
        outside = 0.5 * wrong @ H @ wrong > delta * (1 + 1e-9)
        # x* is optimal over the feasible set, so a different point is infeasible or worse
        assert violation > 1e-6 * abs(c) or outside or g @ wrong < g @ step - 1e-9
    # On this instance the copied step breaks the very constraint our step meets exactly.
    H, g, b, c, delta = make_instance(case, 0)
    step, _ = ours(H, g, b, c, delta)
    assert c + b @ step == pytest.approx(0.0, abs=1e-12)
    assert c + b @ copied_formula_step(H, g, b, c, delta) > 0.3


def test_conjugate_gradient_solves_spd_system() -> None:
    rng = np.random.default_rng(7)
    for n in (1, 5, 30, 50):
        H = torch.from_numpy(random_spd(rng, n))
        g = torch.from_numpy(rng.normal(size=n))
        x = conjugate_gradient(lambda v, H=H: H @ v, g, iters=n + 10, tol=1e-24)
        assert torch.linalg.norm(H @ x - g) <= 1e-6 * torch.linalg.norm(g)
        assert torch.allclose(x, torch.linalg.solve(H, g), rtol=1e-6, atol=0)


def test_conjugate_gradient_stops_at_relative_tolerance() -> None:
    calls = []

    def identity(v: torch.Tensor) -> torch.Tensor:
        calls.append(v)
        return 3.0 * v

    g = torch.arange(1.0, 6.0, dtype=torch.float64) * 1e-4  # small gradient, relative tol
    x = conjugate_gradient(identity, g, iters=10)
    assert len(calls) == 1 and torch.allclose(x, g / 3.0)


def test_float32_step_is_finite_and_in_the_trust_region() -> None:
    H, g, b, c, delta = make_instance(CPOCase.FEASIBLE_BINDING, 0)
    Ht = torch.from_numpy(H).float()
    step, info = solve_cpo_step(
        torch.from_numpy(g).float(), torch.from_numpy(b).float(), c, delta, lambda v: Ht @ v, 60
    )
    assert step.dtype == torch.float32 and info.case is CPOCase.FEASIBLE_BINDING
    assert 0.5 * float(step @ Ht @ step) == pytest.approx(delta, rel=1e-3)
    assert isinstance(info, CPOInfo)


def test_zero_reward_gradient_moves_to_the_nearest_feasible_point() -> None:
    H, _, b, _, delta = make_instance(CPOCase.INFEASIBLE_RECOVERABLE, 3)
    c = 0.5 * math.sqrt(2.0 * delta * (b @ np.linalg.solve(H, b)))
    step, info = ours(H, np.zeros_like(b), b, c, delta)
    # with g = 0 every feasible x is optimal; the dual's limit is the H-nearest one, -c/s H^-1 b
    assert info.case is CPOCase.INFEASIBLE_RECOVERABLE
    assert step == pytest.approx(-c / info.s * np.linalg.solve(H, b), rel=1e-9)


def test_non_finite_gradient_or_indefinite_hvp_is_rejected() -> None:
    g, b = torch.ones(3, dtype=torch.float64), torch.ones(3, dtype=torch.float64)
    with pytest.raises(ValueError, match="q = g'H\\^-1 g = -3"):
        solve_cpo_step(g, b, 0.1, 0.01, lambda v: -v)
    with pytest.raises(ValueError, match="q = g'H\\^-1 g = nan"):
        solve_cpo_step(g * math.nan, b, 0.1, 0.01, lambda v: v)
    with pytest.raises(ValueError, match="finite b"):
        solve_cpo_step(g, b * math.inf, 0.1, 0.01, lambda v: v)


def quadratic_evaluate(
    kl_scale: float, improve_slope: float, cost_slope: float, curvature: float = 0.0
) -> tuple[Callable[[torch.Tensor], tuple[float, float, float]], list[float]]:
    """A 1-D surrogate world along a unit step: returns evaluate and the fractions it saw."""
    seen: list[float] = []

    def evaluate(candidate: torch.Tensor) -> tuple[float, float, float]:
        t = float(candidate[0])
        seen.append(t)
        return kl_scale * t * t, improve_slope * t - curvature * t * t, cost_slope * t

    return evaluate, seen


STEP = torch.tensor([1.0, 0.0])


def test_line_search_accepts_full_step() -> None:
    evaluate, seen = quadratic_evaluate(0.01, 1.0, -0.1)
    result = line_search(STEP, evaluate, 1.0, c=-0.5, delta=0.02, case=CPOCase.FEASIBLE_BINDING)
    assert (result.fraction, result.backtracks, seen) == (1.0, 0, [1.0])
    assert (result.kl, result.improve, result.cost_change) == (0.01, 1.0, -0.1)


def test_line_search_backtracks_until_kl_holds() -> None:
    evaluate, seen = quadratic_evaluate(0.04, 1.0, 0.0)  # kl = 0.04 t^2 <= 0.02 from t = 0.64
    result = line_search(STEP, evaluate, 1.0, c=-0.5, delta=0.02, case=CPOCase.FEASIBLE_TRPO)
    assert result.fraction == pytest.approx(0.64) and result.backtracks == 2
    assert seen == pytest.approx([1.0, 0.8, 0.64])
    assert result.kl == pytest.approx(0.04 * 0.64**2)


def test_line_search_enforces_the_cost_constraint_when_feasible() -> None:
    # c = -0.1: cost may rise by at most 0.1; cost_change = 0.2 t passes from t = 0.8^4 = 0.41
    evaluate, _ = quadratic_evaluate(0.0, 1.0, 0.2)
    result = line_search(STEP, evaluate, 1.0, c=-0.1, delta=0.02, case=CPOCase.FEASIBLE_BINDING)
    assert result.fraction == pytest.approx(0.8**4) and result.cost_change <= 0.1


def test_line_search_requires_reward_improvement_except_when_infeasible() -> None:
    evaluate, seen = quadratic_evaluate(0.0, -1.0, -0.3)  # reward falls, cost falls
    feasible = line_search(STEP, evaluate, 1.0, c=-0.1, delta=0.02, case=CPOCase.FEASIBLE_TRPO)
    assert (feasible.fraction, feasible.backtracks, len(seen)) == (0.0, 10, 11)
    assert (feasible.kl, feasible.improve, feasible.cost_change) == (0.0, 0.0, 0.0)
    for case in (CPOCase.INFEASIBLE_RECOVERY, CPOCase.INFEASIBLE_RECOVERABLE):
        result = line_search(STEP, evaluate, -1.0, c=0.5, delta=0.02, case=case)
        assert result.fraction == 1.0 and result.improve == -1.0


def test_line_search_recovery_needs_the_cost_to_fall() -> None:
    evaluate, _ = quadratic_evaluate(0.0, 1.0, 0.3)
    result = line_search(
        STEP, evaluate, 1.0, c=0.5, delta=0.02, case=CPOCase.INFEASIBLE_RECOVERY, max_backtracks=3
    )
    assert (result.fraction, result.backtracks) == (0.0, 3)


def test_line_search_min_improve_ratio_and_non_finite() -> None:
    # improve = t - t^2 against expected t: ratio 0.5 needs 1 - t > 0.5, so t = 0.8^4 = 0.41
    evaluate, _ = quadratic_evaluate(0.0, 1.0, 0.0, curvature=1.0)
    result = line_search(
        STEP, evaluate, 1.0, 0.0, 0.02, CPOCase.FEASIBLE_TRPO, min_improve_ratio=0.5
    )
    assert result.fraction == pytest.approx(0.8**4)

    def nan_then_fine(candidate: torch.Tensor) -> tuple[float, float, float]:
        return (math.nan, 1.0, 0.0) if float(candidate[0]) > 0.9 else (0.0, 1.0, 0.0)

    result = line_search(STEP, nan_then_fine, 1.0, -0.1, 0.02, CPOCase.FEASIBLE_TRPO)
    assert result.fraction == pytest.approx(0.8)
