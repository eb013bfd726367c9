"""CMACPO and its baselines behind one ``Learner`` (one code path, branching on ``AlgoSpec``).

A learner holds n loads (n = 1 for the networked algorithms, all loads for the centralised
ones) and runs the episode protocol (docs/design.md#episode-protocol) through
``begin_episode`` / ``act`` / ``settle`` / ``update``. What differs by algorithm is the table
``load_agent.algos.ALGOS``.

The reward critic V of a networked learner sees the public inputs and its own load's private
part (``critic_sees_own_state``; whether its run is still to pay) and is TD(lambda)-trained on
the learner's own reward (gamma = lambda = 1 by default: the day's remaining return, so a
one-shot start is credited with its whole run, docs/design.md#advantages); ``critic_vector``
is what consensus (53) averages, so every V_i tracks the value of the team-average reward
(Zhang et al. 2018). The actor's TD error uses
the own reward r_i (43): a reward head r_hat(s_pub+) on the post-decision public observation
(their Algorithm 2) misattributes the utility here, because the public cleared demand cannot
tell adjustable from transferable load (docs/experiments.md, "Learner design choices"; it was
removed after it did worse). The cost critic is local (public + private input). The constraint
value is c = J_C - (1 - cost_margin) x allowance, undiscounted over the day; cost advantages are
centred, not scaled.

``split_exogenous`` (default on) leaves the uncontrollable load's payment and emission out of
the advantages (they are not actions) and estimates their share of J_C over every past
training day: the single-customer meter data otherwise make an E-day mean of c scatter more
than the margin and than one trust-region step can change. The measurements behind both
choices are in docs/experiments.md ("Learner design choices").
"""

from __future__ import annotations

import copy
import math
import zlib
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from bus_schema import group_starts
from load_agent import cpo, ppo
from load_agent.adam import Adam
from load_agent.algos import ALGOS
from load_agent.batch import ActorBatch, surrogate, weighted_mean
from load_agent.critics import ValueNet, from_vector, to_vector
from load_agent.gae import gae
from load_agent.learner_config import LearnerConfig
from load_agent.learner_interface import LearnerSetup
from load_agent.loads import LoadState, load_mw, settle
from load_agent.observation import PRIVATE_DIM, PublicInputs, observe, public_dim
from load_agent.policy import HybridAction, HybridDist, HybridPolicy
from load_agent.start_credit import learned_starts, run_totals, start_advantages


@dataclass
class _Hour:
    """What one acted hour leaves in the episode buffer ([E, ...] arrays)."""

    inp: PublicInputs
    pub: np.ndarray
    obs: np.ndarray
    alpha: np.ndarray
    o: np.ndarray
    starts_left: np.ndarray
    p_a_mw: np.ndarray
    demand_mw: np.ndarray
    uc_mw: np.ndarray
    reward: np.ndarray | None = None
    cost: np.ndarray | None = None
    dlmp: np.ndarray | None = None
    ci: np.ndarray | None = None
    exo_reward: np.ndarray | None = None
    exo_cost: np.ndarray | None = None
    valid: np.ndarray | None = None


@dataclass
class _Group:
    """One group of an episode's days (rows ``start:start + n`` of E), acted and settled hour
    by hour on its own: the DSO clears groups apart (docs/design.md#overlapped-clearing)."""

    start: int
    state: LoadState
    uc: np.ndarray  # [n, T, n_loads] own meter data
    rng: np.random.Generator
    not_started: np.ndarray  # [n, n_loads] carried by the deterministic start rule
    hours: list[_Hour]


@contextmanager
def _field(name: str) -> Iterator[None]:
    """Re-raise what goes wrong loading state field ``name`` as ``ValueError("name: why")``."""
    try:
        yield
    except (KeyError, IndexError, TypeError, ValueError, RuntimeError) as err:
        why = (
            f"missing {err.args[0]!r}" if isinstance(err, KeyError) else " ".join(str(err).split())
        )
        raise ValueError(f"{name}: {why}") from None


def _flat(tensors: Sequence[Tensor]) -> Tensor:
    return torch.cat([t.reshape(-1) for t in tensors])


class Learner:
    """One built-in learner over ``setup.loads``; what ``setup.algo`` changes is its ``AlgoSpec``
    (``load_agent.algos.ALGOS``). It implements ``load_agent.learner_interface.SharingLearner``
    and is built, like a plug-in, by ``load_agent.learner_kind.make_learner``."""

    def __init__(self, cfg: LearnerConfig, setup: LearnerSetup) -> None:
        self.cfg = cfg
        self.algo = setup.algo
        self.loads = list(setup.loads)
        self.horizon = setup.horizon
        self.spec = ALGOS[setup.algo]  # type: ignore[index]
        self.centralised = self.spec.centralised
        if not self.centralised and len(self.loads) != 1:
            raise ValueError(f"{self.algo} is a networked algorithm: one load per learner")
        self.shares_critic = self.spec.shares_critic
        self.learns = self.spec.learns
        self.allowance_t = float(sum(p.allowance_t for p in self.loads))
        self.n_loads = len(self.loads)
        self.d_pub = public_dim(setup.n_agents, setup.n_res)
        d_obs = self.d_pub + self.n_loads * PRIVATE_DIM

        ids = ",".join(p.agent_id for p in self.loads)
        torch_seed, np_seed = np.random.SeedSequence(
            [setup.seed, zlib.crc32(ids.encode())]
        ).generate_state(2)
        gen = torch.Generator().manual_seed(int(torch_seed))
        self._sampling_seed = int(np_seed)
        self.rng = np.random.default_rng(self._sampling_seed)
        self.actor = HybridPolicy(d_obs, self.n_loads, cfg.hidden, gen, cfg.start_prior)
        self._critic_sees_state = self.centralised or cfg.critic_sees_own_state
        critic_in = d_obs if self._critic_sees_state else self.d_pub
        self.value = ValueNet(critic_in, cfg.hidden, cfg.value_norm_beta, gen)
        self.cost_value = ValueNet(d_obs, cfg.hidden, cfg.value_norm_beta, gen)
        critic_params = [p for m in self._critics() for p in m.parameters()]
        self.critic_opt = Adam(critic_params, lr=cfg.critic_lr)
        self.actor_opt = (
            Adam(self.actor.parameters(), lr=cfg.ppo_lr) if self.spec.step == "ppo" else None
        )
        self.multiplier = cfg.lagrangian_init
        self._exo_cost_sum = 0.0
        self._exo_days = 0
        self.episode = 0
        self._groups: list[_Group] = []
        self._rng_before = self.rng.bit_generator.state
        self._train = False

    # ----------------------------------------------------------------- episode protocol

    def begin_episode(
        self,
        uc_mw: np.ndarray,
        train: bool,
        seed: int | None = None,
        group_sizes: Sequence[int] | None = None,
    ) -> None:
        """Start an episode of E days with own meter data ``uc_mw`` [E, T, n_loads] (MW).

        ``seed`` (the episode's ``EpisodeStart.seed``) re-seeds the sampling from this
        learner's seed and it, so an episode run again after a fault draws what it drew the
        first time and changes nothing that follows; None continues the learner's generator.
        ``group_sizes`` (default one group of E) splits the days into consecutive groups that
        ``act``/``settle`` step apart; group 0 samples from the learner's generator, group
        g > 0 from its own generator seeded by (learner seed, ``seed``, g)."""
        self._rng_before = self.rng.bit_generator.state
        if seed is not None:
            self.rng = np.random.default_rng([self._sampling_seed, seed])
        uc = np.asarray(uc_mw, dtype=float)
        if uc.ndim != 3 or uc.shape[1:] != (self.horizon, self.n_loads):
            raise ValueError(f"uc_mw must be [E, {self.horizon}, {self.n_loads}], got {uc.shape}")
        sizes = [uc.shape[0]] if group_sizes is None else list(group_sizes)
        if sum(sizes) != uc.shape[0] or min(sizes) < 1:
            raise ValueError(f"group_sizes {sizes} must be positive and sum to E = {uc.shape[0]}")
        if len(sizes) > 1 and seed is None:
            raise ValueError("group_sizes: more than one group needs the episode seed")
        starts = group_starts(sizes)
        self._groups = [
            _Group(
                int(start),
                LoadState(self.loads, n, self.horizon),
                uc[start : start + n],
                self.rng if g == 0 else np.random.default_rng([self._sampling_seed, seed, g]),
                np.ones((n, self.n_loads)),
                [],
            )
            for g, (start, n) in enumerate(zip(starts, sizes, strict=True))
        ]
        self._train = train

    def discard_episode(self) -> None:
        """Forget the episode in progress as if it had not begun (a void or superseded attempt):
        nothing of it is learnt and the sampling generator is as it was before it."""
        self._group(0)
        self.rng = np.random.default_rng()
        self.rng.bit_generator.state = self._rng_before
        self._groups = []

    def act(self, inp: PublicInputs, deterministic: bool, group: int = 0) -> np.ndarray:
        """Demand (MW) of every load for the group's current hour, [n, n_loads] (n = the
        group's days, E with one group); the decision is stored."""
        grp = self._group(group)
        state, hours = grp.state, grp.hours
        if hours and hours[-1].reward is None:
            raise RuntimeError("act() called again before the last hour was settled")
        if state.t >= self.horizon:
            raise RuntimeError("the episode's horizon is over: call update()")
        obs = observe(inp, self.cfg.obs_scales, state, grp.uc[:, state.t])
        pub = obs[:, : self.d_pub]
        forced_on, _ = state.mask()
        starts_left = state.starts_left()
        if self.learns:
            with torch.no_grad():
                dist = self.actor(torch.from_numpy(obs), torch.from_numpy(starts_left))
            if deterministic:
                alpha, o, grp.not_started = dist.mode(forced_on, grp.not_started)
            else:
                alpha, o = dist.sample(grp.rng, forced_on)
        else:
            alpha, o = np.ones(starts_left.shape), state.default_schedule()
        uc_now = grp.uc[:, state.t]
        state.step(o)
        p_a, demand = load_mw(uc_now, alpha, o, self.loads)
        hours.append(_Hour(inp, pub, obs, alpha, o, starts_left, p_a, demand, uc_now))
        return demand

    def settle(
        self,
        dlmp_usd_per_mwh: np.ndarray,
        ci_t_per_mwh: np.ndarray,
        valid: np.ndarray,
        group: int = 0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Settle the group's hour last acted: (reward $, cost t), each [n, n_loads].

        ``dlmp``/``ci`` are at the own buses; ``valid`` is False where the DSO imputed the bid
        or did not clear the day (such samples stay out of the learning batch)."""
        grp = self._group(group)
        if not grp.hours or grp.hours[-1].reward is not None:
            raise RuntimeError("settle() without an unsettled act()")
        hour = grp.hours[-1]
        reward, cost = settle(
            hour.demand_mw, hour.p_a_mw, dlmp_usd_per_mwh, ci_t_per_mwh, self.loads
        )
        hour.reward, hour.cost = reward, cost
        hour.dlmp = np.broadcast_to(np.asarray(dlmp_usd_per_mwh, dtype=float), reward.shape).copy()
        hour.ci = np.broadcast_to(np.asarray(ci_t_per_mwh, dtype=float), reward.shape).copy()
        hour.exo_reward, hour.exo_cost = settle(
            hour.uc_mw, 0.0 * hour.p_a_mw, dlmp_usd_per_mwh, ci_t_per_mwh, self.loads
        )
        hour.valid = np.broadcast_to(np.asarray(valid, dtype=bool), reward.shape).copy()
        grp.state.add_emission(cost)
        return reward, cost

    def update(self) -> dict[str, float]:
        """End of episode: train the critics and the actor (training episodes only) and return
        diagnostics. NaN marks what this algorithm or episode does not compute."""
        self._group(0)
        if any(len(g.hours) != self.horizon or g.hours[-1].reward is None for g in self._groups):
            raise RuntimeError(f"update() before all {self.horizon} hours were acted and settled")
        stack = lambda name: self._stacked(name).sum(-1)  # noqa: E731  [E, T], over the loads
        reward, cost = stack("reward"), stack("cost")
        valid = self._stacked("valid").all(-1)  # [E, T]
        diag = {
            "episode_return": float(reward.sum(1).mean()),
            "episode_cost": float(cost.sum(1).mean()),
            "allowance": self.allowance_t,
            "valid_fraction": float(np.mean([valid[:, t].mean() for t in range(self.horizon)])),
        }
        for key in ("loss_v", "loss_c", "kl", "entropy", "cpo_case", "lam", "nu"):
            diag[key] = math.nan
        diag.update(accepted_fraction=math.nan, c=math.nan, multiplier=math.nan)
        self.episode += 1
        if self._train and self.learns and diag["valid_fraction"] > 0:
            diag.update(
                self._train_on_episode(reward, cost, stack("exo_reward"), stack("exo_cost"))
            )
        self._groups = []
        return diag

    # ----------------------------------------------------------------- consensus

    def episode_loads(self) -> tuple[np.ndarray, np.ndarray]:
        """The adjustable and transferable load (MW) of the hours acted so far in this episode,
        [E, t, n_loads] each (an evaluation episode keeps them until the next one begins)."""
        self._group(0)
        if any(not g.hours for g in self._groups):
            n_envs = sum(g.state.started.shape[0] for g in self._groups)
            empty = np.zeros((n_envs, 0, self.n_loads))
            return empty, empty
        p_tr = np.array([p.p_tr_mw for p in self.loads])
        return self._stacked("p_a_mw"), self._stacked("o") * p_tr

    def critic_vector(self) -> np.ndarray:
        """The shared critic: V and r_hat with their normalisers, flat float32 (53)."""
        return to_vector(self._shared())

    def load_critic_vector(self, v: np.ndarray) -> None:
        """Replace the shared critic by a (mixed) vector of ``critic_vector``'s layout."""
        from_vector(self._shared(), v)

    # ----------------------------------------------------------------- persistence

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume exactly at an episode boundary (all randomness is
        ``self.rng``; torch's global generator is never used after construction)."""
        state = {
            "algo": self.algo,
            "episode": self.episode,
            "multiplier": self.multiplier,
            "exo_cost": (self._exo_cost_sum, self._exo_days),
            "rng": self.rng.bit_generator.state,
            "actor": self.actor.state_dict(),
            "critics": [m.state_dict() for m in self._critics()],
            "critic_opt": self.critic_opt.state_dict(),
            "actor_opt": None if self.actor_opt is None else self.actor_opt.state_dict(),
        }
        return copy.deepcopy(state)

    def load_state_dict(self, d: dict[str, Any]) -> None:
        """Resume from ``state_dict()``'s output; ValueError ``"<field>: <why>"`` when it is not
        this learner's (another algorithm, network size or version of the code)."""
        if d.get("algo") != self.algo:
            raise ValueError(f"algo: state of a {d.get('algo')} learner, this one is {self.algo}")
        d = copy.deepcopy(d)
        with _field("episode"):
            self.episode = int(d["episode"])
        with _field("multiplier"):
            self.multiplier = float(d["multiplier"])
        with _field("exo_cost"):
            self._exo_cost_sum, self._exo_days = float(d["exo_cost"][0]), int(d["exo_cost"][1])
        with _field("rng"):
            self.rng.bit_generator.state = d["rng"]
        with _field("actor"):
            self.actor.load_state_dict(d["actor"])
        with _field("critics"):
            for module, sd in zip(self._critics(), d["critics"], strict=True):
                module.load_state_dict(sd)
        with _field("critic_opt"):
            self.critic_opt.load_state_dict(d["critic_opt"])
        if self.actor_opt is not None:
            with _field("actor_opt"):
                self.actor_opt.load_state_dict(d["actor_opt"])

    # ----------------------------------------------------------------- internals

    def _critics(self) -> list[nn.Module]:
        return [self.value, self.cost_value]

    def _shared(self) -> list[nn.Module]:
        if not self.shares_critic:
            raise RuntimeError(f"{self.algo} does not share its critic")
        return [self.value]

    def _group(self, group: int) -> _Group:
        if not self._groups:
            raise RuntimeError("no episode in progress: call begin_episode()")
        if not 0 <= group < len(self._groups):
            raise ValueError(f"group {group} not in 0..{len(self._groups) - 1}")
        return self._groups[group]

    def _stacked(self, name: str) -> np.ndarray:
        """[E, T, ...] of one _Hour field: each group's hours stacked, groups in day order."""
        parts = [np.stack([getattr(h, name) for h in g.hours], axis=1) for g in self._groups]
        return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=0)

    def _train_on_episode(
        self, reward: np.ndarray, cost: np.ndarray, exo_reward: np.ndarray, exo_cost: np.ndarray
    ) -> dict[str, float]:
        """Critics and actor from one episode's [E, T] team reward and cost and their
        exogenous parts (the uncontrollable load's payment and emission)."""
        cfg = self.cfg
        day_cost = torch.from_numpy(cost.sum(1)).float()
        j_c = self._cost_estimate(cost, exo_cost)
        if cfg.split_exogenous:
            reward, cost = reward - exo_reward, cost - exo_cost
        stack = lambda name: torch.from_numpy(self._stacked(name))  # noqa: E731
        obs, pub = stack("obs"), stack("pub")
        action = HybridAction(stack("alpha").float(), stack("o"))
        starts_left = stack("starts_left")
        w = stack("valid").all(-1).float()  # [E, T]
        n_envs = obs.shape[0]
        reward_t = torch.from_numpy(reward).float()
        cost_t = torch.from_numpy(cost).float()
        if self.spec.constraint == "penalty":
            reward_t[:, -1] -= cfg.penalty_coef * (day_cost - self.allowance_t).clamp(min=0.0)
        critic_in = obs if self._critic_sees_state else pub
        values, cost_values = self._estimates(critic_in, obs)
        adv, ret = gae(reward_t, values, cfg.gamma, cfg.gae_lambda)
        adv_c, ret_c = gae(cost_t, cost_values, cfg.cost_gamma, cfg.cost_gae_lambda)
        scale = weighted_mean((adv - weighted_mean(adv, w)) ** 2, w).sqrt().clamp(1e-8)
        adv = (adv - weighted_mean(adv, w)) / scale
        adv_c = adv_c - weighted_mean(adv_c, w)
        adv_o, adv_co = self._start_advantages(adv, adv_c, day_cost, scale, starts_left, w)
        c = j_c - (1.0 - cfg.cost_margin) * self.allowance_t

        with torch.no_grad():
            old = self.actor(obs, starts_left).detach()
            old_logp = old.log_prob(action)
        batch = ActorBatch(
            obs, starts_left, action, old, old_logp, adv, adv_o, adv_c, adv_co, w, n_envs
        )
        step = self._cpo_step if self.spec.trust_region else self._ppo_step
        diag = step(batch, c)
        diag["c"] = c
        targets = [(self.value, critic_in, ret), (self.cost_value, obs, ret_c)]
        diag.update(self._fit_critics(targets, w))
        return diag

    def _start_advantages(
        self,
        adv: Tensor,
        adv_c: Tensor,
        day_cost: Tensor,
        scale: Tensor,
        starts_left: Tensor,
        w: Tensor,
    ) -> tuple[Tensor, Tensor]:
        """[E, T, n] reward and cost advantages of each load's free o.

        With ``start_credit`` (load_agent.start_credit) they are the run's own payment and
        emission against the mean over the starts still open, at the day's own prices; the
        payment in units of the reward advantage (divided by its ``scale``), ppo-penalty's
        with the penalty's slope on days over the allowance. Only days with every hour
        cleared and bid (``w``) count; the others get 0. Without, every free o gets its hour's
        A and A_C, the joint action's."""
        free = (starts_left >= 2).float()
        if not self.cfg.start_credit:
            return adv[..., None] * free, adv_c[..., None] * free
        starts = learned_starts(self._stacked("o"))
        pay = start_advantages(run_totals(self._stacked("dlmp"), self.loads), starts, self.horizon)
        emit = -start_advantages(run_totals(self._stacked("ci"), self.loads), starts, self.horizon)
        adv_o, adv_co = torch.from_numpy(pay).float(), torch.from_numpy(emit).float()
        if self.spec.constraint == "penalty":
            over = (day_cost > self.allowance_t).float()[:, None, None]
            adv_o = adv_o - self.cfg.penalty_coef * over * adv_co
        whole_day = (w > 0).all(1).float()[:, None, None]
        return adv_o / scale * whole_day, adv_co * whole_day

    def _cost_estimate(self, cost: np.ndarray, exo_cost: np.ndarray) -> float:
        """J_C, the expected day emission of the policy, from this episode's [E, T] cost.

        Plainly the batch mean. With ``split_exogenous`` it is the batch mean of the emission
        the actions control plus the mean of the uncontrollable load's emission over every
        training day so far: that part does not depend on the policy (up to the agents'
        small effect on the nodal intensity), and its day-to-day spread (the meter data of a
        single customer) is most of the noise of an E-day mean."""
        if not self.cfg.split_exogenous:
            return float(cost.sum(1).mean())
        exo_day = exo_cost.sum(1)
        self._exo_cost_sum += float(exo_day.sum())
        self._exo_days += len(exo_day)
        return float((cost.sum(1) - exo_day).mean()) + self._exo_cost_sum / self._exo_days

    @torch.no_grad()
    def _estimates(self, critic_in: Tensor, obs: Tensor) -> tuple[Tensor, Tensor]:
        """[E, T+1] values and cost values (0 after the last hour)."""
        zeros = torch.zeros(obs.shape[0], 1)
        values = torch.cat([self.value(critic_in), zeros], dim=1)
        cost_values = torch.cat([self.cost_value(obs), zeros], dim=1)
        return values, cost_values

    def _fit_critics(
        self, targets: list[tuple[ValueNet, Tensor, Tensor]], w: Tensor
    ) -> dict[str, float]:
        """Normaliser updates, then full-batch Huber steps on every critic (one Adam)."""
        cfg = self.cfg
        for net, _, target in targets:
            net.norm.update(target[w > 0])
        for _ in range(cfg.critic_epochs):
            losses = [net.loss(x, y, w, cfg.huber_delta) for net, x, y in targets]
            self.critic_opt.zero_grad()
            sum(losses).backward()
            self.critic_opt.step()
        names = ["loss_v", "loss_c"]
        return {name: float(loss.detach()) for name, loss in zip(names, losses, strict=True)}

    def _cpo_step(self, batch: ActorBatch, c: float) -> dict[str, float]:
        """CPO (50)-(52) with the line search; step "trpo" is the zero-cost-surrogate special
        case."""
        cfg = self.cfg
        params = list(self.actor.parameters())
        constrained = self.spec.step == "cpo"
        cost_weight = 1.0 if constrained else 0.0
        c_step = c if constrained else 0.0

        def surrogates(dist: HybridDist) -> tuple[Tensor, Tensor, Tensor]:
            reward_sur = weighted_mean(surrogate(dist, batch, batch.adv, batch.adv_o), batch.w)
            cost = surrogate(dist, batch, batch.adv_c, batch.adv_co)
            cost_sur = (cost * batch.w).sum() / batch.n_envs * cost_weight
            return reward_sur, cost_sur, weighted_mean(batch.old.kl(dist), batch.w)

        dist = self.actor(batch.obs, batch.starts_left)
        reward0, cost0, kl0 = surrogates(dist)
        g = _flat(torch.autograd.grad(reward0, params, retain_graph=True))
        b = (
            _flat(torch.autograd.grad(cost0, params, retain_graph=True))
            if constrained
            else torch.zeros_like(g)
        )
        kl_grad = _flat(torch.autograd.grad(kl0, params, create_graph=True))

        def hvp(v: Tensor) -> Tensor:
            hv = torch.autograd.grad(kl_grad @ v, params, retain_graph=True)
            return _flat(hv).detach() + cfg.damping * v

        step, info = cpo.solve_cpo_step(
            g, b, c_step, cfg.kl_delta, hvp, cfg.cg_iters, cg_tol=cfg.cg_tol
        )
        theta0 = _flat([p.detach() for p in params]).clone()

        @torch.no_grad()
        def evaluate(candidate: Tensor) -> tuple[float, float, float]:
            nn.utils.vector_to_parameters(theta0 + candidate, params)
            r, cs, kl = surrogates(self.actor(batch.obs, batch.starts_left))
            return float(kl), float(r - reward0), float(cs - cost0)

        result = cpo.line_search(
            step,
            evaluate,
            info.optim_value,
            c_step,
            cfg.kl_delta,
            info.case,
            cfg.max_backtracks,
            cfg.backtrack_ratio,
        )
        with torch.no_grad():
            nn.utils.vector_to_parameters(theta0 + result.fraction * step, params)
            entropy = weighted_mean(self.actor(batch.obs, batch.starts_left).entropy(), batch.w)
        return {
            "kl": result.kl,
            "entropy": float(entropy),
            "cpo_case": float(int(info.case)),
            "lam": info.lam,
            "nu": info.nu,
            "accepted_fraction": result.fraction,
        }

    def _ppo_step(self, batch: ActorBatch, c: float) -> dict[str, float]:
        """PPO-clip (load_agent.ppo); with the lagrange constraint the multiplier steps first."""
        cfg = self.cfg
        adv = (batch.adv, batch.adv_o)
        lagrange = self.spec.constraint == "lagrange"
        if lagrange:
            self.multiplier = ppo.update_multiplier(self.multiplier, cfg.lagrangian_lr, c)
            adv = ppo.lagrangian_advantage(batch, self.multiplier)
        kl, entropy = ppo.ppo_update(
            self.actor,
            self.actor_opt,
            batch,
            adv,
            cfg.ppo_clip,
            cfg.ppo_epochs,
            cfg.ppo_target_kl,
            cfg.entropy_coef,
        )
        diag = {"kl": kl, "entropy": entropy}
        if lagrange:
            diag["multiplier"] = self.multiplier
        return diag
