"""The built-in learners' hyper-parameters: their settings model, what ``lcdm up --set`` may
change for them (``load_agent.learner_kind``). Kept apart from ``learners`` so that reading or
writing a config (the launcher, ``lcdm up``'s checks) does not load torch."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from load_agent.observation import ObsScales

CG_ITERS = 10
"""Default conjugate-gradient iterations (the learner's ``cg_iters``)."""
MAX_BACKTRACKS = 10
"""Default backtracks of the line search after the full step."""
BACKTRACK_RATIO = 0.8
"""Default factor of each backtrack."""
CG_TOL = 1e-8
"""Default relative residual |g - Hx| / |g| at which conjugate gradient stops. With iterations
to spare (in floating point CG needs a few more than the dimension) the step then meets the
exact solution of (50)-(52) to 1e-6 relative (tests/test_cpo.py: worst 1.6e-8 over its
instances); a residual of 1e-5 left errors up to 3.4e-5, 1e-6 up to 2.2e-6."""


class LearnerConfig(BaseModel):
    """Hyper-parameters of the built-in learners (defaults from Table II where it gives them);
    the algorithm and the seed are the learner's ``LearnerSetup``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    gamma: float = Field(
        1.0,
        gt=0,
        le=1,
        description="reward discount (Table II: 0.95; 1: the day's profit, undiscounted, as "
        "it is evaluated: below 1 a run's payment deferred k hours weighs gamma^k less, so "
        "every run started at the last feasible hour)",
    )
    gae_lambda: float = Field(
        1.0,
        ge=0,
        le=1,
        description="GAE lambda (Table II: 0.95; 1: the return to the day's end minus V, so a "
        "start is credited with its whole run, whatever the critic has learnt)",
    )
    cost_gamma: float = Field(1.0, gt=0, le=1, description="cost discount (1: undiscounted c)")
    cost_gae_lambda: float = Field(
        1.0, ge=0, le=1, description="GAE lambda of the cost (1, as the reward's)"
    )
    hidden: tuple[int, ...] = Field((128, 32), description="actor and critic hidden layers")
    critic_lr: float = Field(5e-4, gt=0, description="Adam step of all critics (Table II)")
    critic_epochs: int = Field(10, ge=1, description="full-batch critic steps per update")
    huber_delta: float = Field(10.0, gt=0, description="Huber threshold on normalised targets")
    value_norm_beta: float = Field(0.99, gt=0, lt=1, description="EMA factor of ValueNorm")
    kl_delta: float = Field(0.02, gt=0, description="trust region (Table II says 0.2)")
    cg_iters: int = Field(
        CG_ITERS, ge=1, description="conjugate-gradient iterations of the CPO step"
    )
    cg_tol: float = Field(
        CG_TOL, gt=0, lt=1, description="CG stops at this relative residual |g - Hx| / |g|"
    )
    damping: float = Field(0.1, ge=0, description="added to the KL Hessian-vector product")
    max_backtracks: int = Field(MAX_BACKTRACKS, ge=0, description="line-search backtracks")
    backtrack_ratio: float = Field(
        BACKTRACK_RATIO, gt=0, lt=1, description="step factor of each backtrack"
    )
    ppo_clip: float = Field(0.2, gt=0)
    ppo_epochs: int = Field(10, ge=1, description="full-batch PPO steps per update")
    ppo_lr: float = Field(3e-4, gt=0)
    ppo_target_kl: float = Field(0.02, gt=0, description="PPO stops once KL > 1.5 x this")
    entropy_coef: float = Field(0.0, ge=0, description="PPO entropy bonus")
    penalty_coef: float = Field(200.0, ge=0, description="ppo-penalty: $ per t over allowance")
    lagrangian_lr: float = Field(0.05, gt=0, description="ppo-lag: multiplier step per t")
    lagrangian_init: float = Field(0.0, ge=0)
    cost_margin: float = Field(
        0.05, ge=0, lt=1, description="aim at (1 - margin) x allowance: room for cost noise"
    )
    start_prior: bool = Field(
        True,
        description="start-time hazard logit offset -log(k - 1), k start hours left: the "
        "initial policy starts uniformly over the feasible hours (load_agent/policy.py)",
    )
    start_credit: bool = Field(
        True,
        description="credit each free start decision o with its run's own payment and "
        "emission against the mean over the starts still open (load_agent/start_credit.py), "
        "not with the whole rest of the day's return",
    )
    critic_sees_own_state: bool = Field(
        True,
        description="a networked learner's reward critic sees its own load's private part "
        "too (whether its run is still to pay, hours left), not the public part alone",
    )
    split_exogenous: bool = Field(
        True,
        description="leave the uncontrollable load's payment and emission out of the "
        "advantages, and estimate its share of J_C over every past training day",
    )
    obs_scales: ObsScales = ObsScales()
