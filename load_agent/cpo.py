"""The constrained policy optimisation step (50)-(52) and its backtracking line search.

Problem (50), in the reward-ascent convention used throughout this module::

    max_x  g'x   s.t.  c + b'x <= 0,   1/2 x'Hx <= delta

with g the gradient of the reward surrogate to *maximise* (48), b the gradient of the cost
surrogate (49), c = J_C - d (positive = violating) and H the Hessian of the mean KL.

Dual derivation (ascent convention; q = g'H^-1 g, r = g'H^-1 b, s = b'H^-1 b). The Lagrangian of
min -g'x is L = -g'x + nu (c + b'x) + lam (1/2 x'Hx - delta); stationarity gives (51)::

    x* = (1/lam) H^-1 (g - nu b)

and substituting back, the optimal value g'x* equals min over lam > 0, nu >= 0 of::

    F(lam, nu) = (q - 2 nu r + nu^2 s) / (2 lam) + lam delta - nu c.

For fixed lam, F is minimised by nu = max(0, (lam c + r) / s). Where that is positive
(Lambda_a = {lam: lam c + r > 0}) F reduces to F_a = A / (2 lam) + B lam / 2 - r c / s with
A = q - r^2/s, B = 2 delta - c^2/s; elsewhere (Lambda_b) nu = 0 and F_b = q / (2 lam) + lam delta.
F(lam) is convex, so its minimum is the smaller of the minima of F_a on Lambda_a and F_b on
Lambda_b, each attained at the unconstrained minimiser sqrt(A/B) resp. sqrt(q/(2 delta))
projected onto its interval.

Sign warning: the widely copied nu = max(0, lam c - r)/s and f_a = -(A/lam + B lam)/2 - r c/s
hold for r taken from the *loss* gradient (r_loss = -r here); with r = +g'H^-1 b they are wrong
whenever the constraint binds. tests/test_cpo.py shows the difference on an instance.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum

import torch
from torch import Tensor

from load_agent.learner_config import BACKTRACK_RATIO, CG_ITERS, CG_TOL, MAX_BACKTRACKS

COST_GRAD_EPS = 1e-8
"""b'b at or below this counts as a zero cost gradient (case 4)."""

_TINY = 1e-12


class CPOCase(IntEnum):
    """The five cases of the CPO step, numbered as in OmniSafe / safety-starter-agents.

    One refinement: OmniSafe labels every feasible instance whose constraint boundary crosses
    the trust region 2, even when the TRPO step satisfies the constraint (nu = 0); here those
    are 3, so 2 always means the constraint binds (nu > 0).
    """

    INFEASIBLE_RECOVERY = 0
    """c > 0 and no x in the trust region satisfies c + b'x <= 0: recovery step (52)."""
    INFEASIBLE_RECOVERABLE = 1
    """c > 0 but the trust region meets c + b'x <= 0: dual solution (51)."""
    FEASIBLE_BINDING = 2
    """c <= 0 and the TRPO step would violate the constraint: dual solution (51), nu > 0."""
    FEASIBLE_TRPO = 3
    """c <= 0 and the TRPO step already satisfies the constraint (this includes the whole trust
    region being feasible, c^2/s > 2 delta): plain TRPO step, nu = 0."""
    NO_COST_GRADIENT = 4
    """b'b <= COST_GRAD_EPS: the linearised constraint does not depend on x (always or never
    satisfied), so the step is plain TRPO; the line search still checks the cost."""


@dataclass(frozen=True)
class CPOInfo:
    """Diagnostics of one CPO step. For case 0, lam = 0 and nu is the recovery scale
    sqrt(2 delta / s) (step = -nu H^-1 b); for the TRPO cases nu = 0 and lam = sqrt(q/(2 delta));
    for case 4, r = s = 0 (H^-1 b is not computed)."""

    case: CPOCase
    lam: float
    nu: float
    q: float
    r: float
    s: float
    c: float
    optim_value: float
    """Predicted reward-surrogate improvement g'x of the full step."""


@dataclass(frozen=True)
class LineSearchResult:
    """Outcome of the line search: the accepted fraction of the step (0.0 if none passed) and
    what ``evaluate`` measured there (all zero for the zero step)."""

    fraction: float
    kl: float
    improve: float
    cost_change: float
    backtracks: int


def conjugate_gradient(
    hvp: Callable[[Tensor], Tensor], g: Tensor, iters: int = CG_ITERS, tol: float = CG_TOL
) -> Tensor:
    """Solve H x = g for symmetric positive definite H given only v -> Hv.

    Stops after ``iters`` iterations or once the residual |g - Hx| is at most ``tol * |g|``
    (relative, so the accuracy does not depend on the scale of g).
    Exact in at most dim(g) iterations in exact arithmetic.
    """
    x = torch.zeros_like(g)
    r = g.clone()
    p = g.clone()
    rr = torch.dot(r, r)
    stop = tol**2 * rr
    for _ in range(iters):
        if rr <= stop:
            break
        hp = hvp(p)
        alpha = rr / torch.dot(p, hp)
        x = x + alpha * p
        r = r - alpha * hp
        rr_new = torch.dot(r, r)
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


def _project(value: float, low: float, high: float) -> float:
    return min(max(value, low), high)


def solve_cpo_step(
    g: Tensor,
    b: Tensor,
    c: float,
    delta: float,
    hvp: Callable[[Tensor], Tensor],
    cg_iters: int = CG_ITERS,
    *,
    cg_tol: float = CG_TOL,
    cost_grad_eps: float = COST_GRAD_EPS,
) -> tuple[Tensor, CPOInfo]:
    """The full CPO step of (50)-(52), before the line search.

    ``g`` is the reward ascent gradient, ``b`` the cost-surrogate gradient, ``c = J_C - d``,
    ``delta`` the KL bound of the trust region 1/2 x'Hx <= delta and ``hvp`` v -> Hv used as
    given (damping is the caller's); ``cg_iters`` and ``cg_tol`` go to ``conjugate_gradient``.
    See the module docstring for the dual and the sign of r.
    """
    x_g = conjugate_gradient(hvp, g, cg_iters, cg_tol)
    q = float(torch.dot(x_g, hvp(x_g)))
    if not (math.isfinite(q) and q >= 0.0):
        raise ValueError(f"CPO needs a finite g and a positive definite H: q = g'H^-1 g = {q}")
    trpo_lam = math.sqrt(max(q, _TINY) / (2.0 * delta))
    trpo_step = x_g / trpo_lam

    def trpo(case: CPOCase, r: float, s: float) -> tuple[Tensor, CPOInfo]:
        value = float(torch.dot(g, trpo_step))
        return trpo_step, CPOInfo(case, trpo_lam, 0.0, q, r, s, c, value)

    if float(torch.dot(b, b)) <= cost_grad_eps:
        return trpo(CPOCase.NO_COST_GRADIENT, 0.0, 0.0)

    p = conjugate_gradient(hvp, b, cg_iters, cg_tol)
    r = float(torch.dot(g, p))
    s = float(torch.dot(b, p))
    if not (math.isfinite(r) and math.isfinite(s) and s > 0.0):
        raise ValueError(f"CPO needs a finite b and a positive definite H: r = {r}, s = {s}")
    B = 2.0 * delta - c * c / s

    if c > 0.0 and B < 0.0:
        nu = math.sqrt(2.0 * delta / s)
        step = -nu * p
        return step, CPOInfo(
            CPOCase.INFEASIBLE_RECOVERY, 0.0, nu, q, r, s, c, float(torch.dot(g, step))
        )
    if c <= 0.0 and c + float(torch.dot(b, trpo_step)) <= 0.0:
        return trpo(CPOCase.FEASIBLE_TRPO, r, s)

    A = max(q - r * r / s, 0.0)
    B = max(B, _TINY)
    inf = math.inf
    if c > 0.0:
        interval_a, interval_b = (max(0.0, -r / c), inf), (0.0, -r / c)
    elif c < 0.0:
        interval_a, interval_b = (0.0, -r / c), (max(0.0, -r / c), inf)
    else:
        interval_a, interval_b = ((0.0, inf), (0.0, 0.0)) if r > 0.0 else ((0.0, 0.0), (0.0, inf))

    candidates: list[tuple[float, float]] = []  # (F(lam), lam)
    if interval_a[1] > interval_a[0]:
        lam_a = max(_project(math.sqrt(A / B), *interval_a), _TINY)
        candidates.append((A / (2.0 * lam_a) + B * lam_a / 2.0 - r * c / s, lam_a))
    if interval_b[1] > interval_b[0]:
        lam_b = max(_project(math.sqrt(q / (2.0 * delta)), *interval_b), _TINY)
        candidates.append((q / (2.0 * lam_b) + lam_b * delta, lam_b))
    _, lam = min(candidates)
    nu = max(0.0, (lam * c + r) / s)
    step = (x_g - nu * p) / lam
    case = CPOCase.INFEASIBLE_RECOVERABLE if c > 0.0 else CPOCase.FEASIBLE_BINDING
    return step, CPOInfo(case, lam, nu, q, r, s, c, float(torch.dot(g, step)))


def line_search(
    step: Tensor,
    evaluate: Callable[[Tensor], tuple[float, float, float]],
    expected_improve: float,
    c: float,
    delta: float,
    case: CPOCase,
    max_backtracks: int = MAX_BACKTRACKS,
    ratio: float = BACKTRACK_RATIO,
    *,
    min_improve_ratio: float = 0.0,
) -> LineSearchResult:
    """Backtrack over fractions 1, ratio, ratio^2, ..., ratio^max_backtracks of ``step``.

    ``evaluate(candidate)`` returns (kl, reward-surrogate improvement, cost-surrogate change)
    at theta0 + candidate. A fraction is accepted when all three are finite, kl <= delta, and
    - cases 0, 1 (infeasible): the cost surrogate decreases (cost_change < 0);
    - cases 2, 3, 4: cost_change <= max(-c, 0) (the constraint holds, or at least the cost does
      not rise when c > 0) and the reward improvement exceeds
      min_improve_ratio * fraction * expected_improve (default: it is positive).
    Returns the first accepted fraction, or fraction 0.0 (the caller keeps theta0) if none passes.
    """
    fraction = 1.0
    for backtracks in range(max_backtracks + 1):
        kl, improve, cost_change = evaluate(fraction * step)
        finite = all(math.isfinite(v) for v in (kl, improve, cost_change))
        if case in (CPOCase.INFEASIBLE_RECOVERY, CPOCase.INFEASIBLE_RECOVERABLE):
            ok = cost_change < 0.0
        else:
            threshold = min_improve_ratio * fraction * max(expected_improve, 0.0)
            ok = cost_change <= max(-c, 0.0) and improve > threshold
        if finite and ok and kl <= delta:
            return LineSearchResult(fraction, kl, improve, cost_change, backtracks)
        fraction *= ratio
    return LineSearchResult(0.0, 0.0, 0.0, 0.0, max_backtracks)
