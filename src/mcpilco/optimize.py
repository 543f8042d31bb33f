"""Policy optimisation: Adam on the Monte Carlo cost with the monitoring-signal schedule.

The schedule follows the MC-PILCO journal paper. With ``d_j = J_j - J_{j-1}`` the difference of
consecutive cost estimates, two exponential filters (``alpha_s``) track its mean ``m`` and its
variance ``v``; the monitoring signal is ``m / sqrt(v)``. When ``|signal| < sigma_s`` for ``n_s``
consecutive steps, and at least ``min_steps`` steps have been taken, the learning rate is halved
(floor ``lr_min``), ``sigma_s`` halved (floor ``sigma_s_min``) and dropout lowered by
``dropout_step``; when the learning rate already sits at its floor, optimisation stops.

``floor_stop_tol > 0`` (off by default) adds a second stop at the floor: once the learning rate
has sat there for ``n_s`` steps, stop as soon as the mean cost of the last ``n_s // 4`` steps is
less than ``floor_stop_tol`` (relative) below the mean of the same number of steps ``n_s`` steps
earlier. On the reference cart-pole the last stage (floor learning rate, no dropout) took 61 % of
all optimisation steps for a median 0.9 % lower predicted cost, but in 4 of 50 optimisations
the cost kept falling late, and over 10 seeds the rule saved 20-62 % of the steps but solved 8
of them by trial 5 against 10 with the paper's schedule (see benchmarks/README.md).

``solved_stop > 0`` (off by default) stops as soon as the model already predicts success: before
the first step (on the starting policy, the previous trial's: when it passes, no step is taken)
and from ``min_steps`` on, every ``n_s // 4`` steps, ``particles_saved`` particles are rolled
out through the model with the current policy and no dropout, always from the same initial
states and the same sampling noise (a seed drawn once per optimisation from its generator, so
that the checks compare policies, not draws, and a resumed run checks the same particles), and
the system's success criterion is applied to each particle's trajectory. When at least that
fraction of them succeed, optimisation stops (``stop_reason`` "solved"); the policy checked is
the one returned (``restore_best`` does not replace it). Every check's predicted fraction is
recorded (``OptimResult.solved_checks``). On the reference cart-pole most steps of the paper's
schedule are spent after the policy already swings up in the model, and in 23 of the 32 trials
after a first success of a 20-seed sweep the starting policy passed the check already (see
docs/performance.md).

``keep_best_check = d > 0`` (off by default; needs ``solved_stop``): an optimisation that ends
without the ``solved`` stop returns, of the policies checked, the one the most fixed particles
were predicted to succeed with, when that fraction exceeds the last policy's (checked once more
at the end, on the same particles) by at least ``d`` (``OptimResult.kept_check``). The Monte
Carlo cost and the success criterion disagree where the cost is flat: on the reference
cart-pole, the third trials that missed the success window by a few centimetres ended the
schedule converged with 6-44 % of the particles predicted to succeed after checks at 50-72 %
earlier in the same phase (see docs/algorithm.md).

``unsolved_stages = K > 0`` (off by default; needs ``solved_stop``) stops an optimisation in
which no check so far has predicted a single particle to succeed at the end of the schedule's
``K``-th stage (its ``K``-th learning-rate decay; ``stop_reason`` "unsolved"). In the first
learning trials such a trial fails on the system in any case (on the cart-pole the model is not
ready yet, see docs/algorithm.md), so what it is worth is the data its policy collects, while
the later stages lower its cost by a few per cent in about half of its steps. Later, a model
that is ready can need the later stages to find a swing-up the early ones do not predict, so
the MC-PILCO loop applies the option in the first ``optim.early_trials`` learning trials only
(:func:`mcpilco.settings.trial_optim`).

``starts = K > 1`` (off by default) screens ``K`` starting policies before the phase goes on
with one of them: the phase's own starting policy (the previous trial's, or the first trial's
fresh one) and ``K - 1`` fresh draws (``policy.reinitialize``), each optimised for
``start_steps`` steps of the schedule from its own generator. The one with the lowest cost on a
common set of ``particles`` particles (a fixed seed, no dropout) goes on, with its Adam state,
schedule and generator, to the phase's step budget; the others are dropped. A candidate whose
screen ends in a stop of the schedule (or is predicted solved) keeps that stop; one the model
predicts to succeed (``solved_stop``) ends the screen at once, so that a starting policy that
already passes the check costs no screen. The screen costs ``(K - 1) * start_steps`` steps at
most; ``OptimResult.starts`` records each candidate's steps, screen cost and stop.

A non-finite cost (or gradient) is handled by drawing fresh particles (up to ``nan_retries``
times) and, when that does not help, by re-initialising the policy and Adam. Both are counted
in the result. With ``grad_clip > 0`` the gradient is clipped to that global norm before each
Adam step (exploding gradients); clipped steps are counted too.

A long optimisation can be checkpointed and continued: ``checkpoint(state)`` is called with the
whole state of the loop (policy, Adam, schedule, trace, counters, best window and the
generator's state) at most every ``checkpoint_every_s`` seconds, and ``optimize_policy(...,
resume=state)`` continues from it exactly where it was: the same random numbers, the same steps,
the same result as without the interruption.
"""

from __future__ import annotations

import functools
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from mcpilco.costs import trajectory_costs
from mcpilco.distributions import InitialDistribution
from mcpilco.models.dynamics import DynamicsModel
from mcpilco.rollout import RolloutFn, rollout
from mcpilco.settings import OptimConfig

log = logging.getLogger(__name__)

CostFn = Callable[..., torch.Tensor]
SuccessFn = Callable[[np.ndarray], bool]
"""``success(states [T+1, dx]) -> bool`` for one particle's predicted trajectory."""


@dataclass
class OptimResult:
    """What one policy optimisation did.

    ``trace`` holds one dict per step: ``step, cost, lr, dropout, signal``.
    ``restored_best``: the step whose policy was returned because the run ended far worse than
    its best window (``OptimConfig.restore_best``), or None; ``restored_cost`` is then that
    window's mean cost estimate.
    ``solved_checks``: ``[step, fraction]`` per check of ``OptimConfig.solved_stop``: the
    number of steps taken and the fraction of the fixed particles predicted to succeed; with
    ``solved_confirm`` a passing check has a third entry, the fraction on fresh particles.
    ``kept_check``: with ``OptimConfig.keep_best_check``, the step of the checked policy
    returned in place of the last one (more particles predicted to succeed), or None.
    ``starts``: with ``OptimConfig.starts > 1``, one dict per screened starting policy
    (``steps``, ``screen_cost``: None for one predicted solved, ``stop_reason``); ``start``:
    the index of the one that went on (0: the phase's own starting policy).
    """

    trace: list[dict[str, float]] = field(default_factory=list)
    stop_reason: str = ""
    nan_resamples: int = 0
    reinitialisations: int = 0
    grad_clips: int = 0
    seconds: float = 0.0
    restored_best: int | None = None
    restored_cost: float | None = None
    solved_checks: list[list[float]] = field(default_factory=list)
    kept_check: int | None = None
    starts: list[dict[str, Any]] = field(default_factory=list)
    start: int | None = None

    @property
    def steps(self) -> int:
        return len(self.trace)


class MonitoringSchedule:
    """The monitoring-signal schedule on its own, so that it can be tested and reused."""

    def __init__(self, cfg: OptimConfig) -> None:
        self.cfg = cfg
        self.lr = cfg.lr
        self.sigma_s = cfg.sigma_s
        self.dropout = cfg.dropout
        self.mean = 0.0
        self.var = 0.0
        self.prev: float | None = None
        self.count = 0
        self.steps = 0
        self.signal = 0.0
        self.decays = 0  # learning-rate decays so far (the stages ended)
        self.stop_reason = ""
        self.window = max(1, cfg.n_s // 4)  # steps per window of the floor stop
        self._floor_costs: deque[float] = deque(maxlen=cfg.n_s + self.window)

    _STATE = ("lr", "sigma_s", "dropout", "mean", "var", "prev", "count", "steps", "signal")

    def state(self) -> dict[str, Any]:
        """Everything :meth:`update` has changed, for :meth:`load_state`."""
        return {
            **{k: getattr(self, k) for k in self._STATE},
            "decays": self.decays,
            "floor": list(self._floor_costs),
        }

    def load_state(self, state: dict[str, Any]) -> None:
        for k in self._STATE:
            setattr(self, k, state[k])
        self.decays = state.get("decays", 0)  # checkpoints written before it was counted
        self._floor_costs.clear()
        self._floor_costs.extend(state["floor"])

    def update(self, cost: float) -> bool:
        """Feed one cost estimate; returns True when optimisation should stop."""
        a = self.cfg.alpha_s
        self.steps += 1
        if self.prev is not None:
            d = cost - self.prev
            self.mean = a * self.mean + (1 - a) * d
            e = d - self.mean  # e * e, not e ** 2: a float power raises OverflowError
            self.var = a * self.var + (1 - a) * e * e
            self.signal = self.mean / math.sqrt(self.var) if self.var > 0 else 0.0
            self.count = self.count + 1 if abs(self.signal) < self.sigma_s else 0
        self.prev = cost
        if self.cfg.floor_stop_tol > 0 and self.lr <= self.cfg.lr_min:
            self._floor_costs.append(cost)
            if len(self._floor_costs) == self._floor_costs.maxlen:
                w, costs = self.window, list(self._floor_costs)
                old, new = sum(costs[:w]) / w, sum(costs[-w:]) / w
                if old - new < self.cfg.floor_stop_tol * abs(old):
                    self.stop_reason = "plateau"
                    return True
        if self.steps >= self.cfg.min_steps and self.count >= self.cfg.n_s:
            if self.lr <= self.cfg.lr_min:
                self.stop_reason = "converged"
                return True
            self.lr = max(self.lr / 2, self.cfg.lr_min)
            self.sigma_s = max(self.sigma_s / 2, self.cfg.sigma_s_min)
            self.dropout = max(self.dropout - self.cfg.dropout_step, 0.0)
            self.count = 0
            self.decays += 1
            log.debug(
                "schedule: lr %.4g, sigma_s %.4g, dropout %.3g", self.lr, self.sigma_s, self.dropout
            )
        return False


def clip_gradient(params: Iterable[torch.Tensor], max_norm: float) -> bool:
    """Scale finite gradients in place to global norm ``max_norm`` if it is exceeded.

    Unlike ``torch.nn.utils.clip_grad_norm_``, the norm is computed on gradients divided by
    their largest magnitude, so gradients whose squares overflow (above about 1e154 in float64)
    are clipped to the right direction instead of to zero. Returns whether it clipped.
    """
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return False
    big = max(float(g.detach().abs().max()) for g in grads)
    if big == 0.0:
        return False
    rel = math.sqrt(sum(float((g.detach() / big).square().sum()) for g in grads))  # norm / big
    if big * rel <= max_norm:
        return False
    for g in grads:
        g.div_(big).mul_(max_norm / rel)
    return True


def expected_cost(
    states: torch.Tensor,
    cost_fn: CostFn,
    inputs: torch.Tensor | None = None,
    optimism: float = 0.0,
) -> torch.Tensor:
    """J = sum over t of the particle mean of c(x_t) for ``states [T+1, M, dx]`` (and
    ``c(x_t, u_t)`` with ``inputs [T, M, du]`` for a cost that takes inputs, see
    :func:`mcpilco.costs.trajectory_costs`). With ``optimism`` > 0 the mean is over the
    ``ceil((1 - optimism) M)`` particles of lowest trajectory cost (``optim.optimism``)."""
    costs = trajectory_costs(cost_fn, states, inputs)
    if optimism <= 0:
        return costs.mean(dim=1).sum()
    per_particle = costs.sum(dim=0)
    keep = max(1, math.ceil((1.0 - optimism) * per_particle.shape[0]))
    return torch.topk(per_particle, keep, largest=False, sorted=False).values.mean()


def optimize_policy(
    model: DynamicsModel,
    policy: torch.nn.Module,
    initial: InitialDistribution,
    cost_fn: CostFn,
    horizon: int,
    cfg: OptimConfig,
    max_steps: int,
    generator: torch.Generator,
    callback: Callable[[dict[str, Any]], None] | None = None,
    rollout_fn: RolloutFn = rollout,
    checkpoint: Callable[[dict[str, Any]], None] | None = None,
    checkpoint_every_s: float = 60.0,
    resume: dict[str, Any] | None = None,
    particle_cost: Callable[[torch.Generator, float], torch.Tensor] | None = None,
    success: SuccessFn | None = None,
) -> OptimResult:
    """Optimise ``policy`` in place on the model's particle rollouts (see the module docstring
    for the schedule, the stops, the non-finite handling and the checkpoints).

    Args:
        model, policy, initial: A fitted dynamics model, a differentiable policy with
            ``reinitialize(generator)`` and p(x0) for the particles.
        cost_fn: ``[T+1, M, dx] -> [T+1, M]`` (called through
            :func:`mcpilco.costs.trajectory_costs`, with the inputs when it takes them).
        horizon, cfg, max_steps: Steps per rollout, settings, bound on the Adam steps.
        generator, callback: Randomness of particles, model samples and dropout masks; called
            after every step with that step's trace entry.
        rollout_fn: Called like :func:`mcpilco.rollout.rollout` (``model, policy, x0, horizon,
            generator, dropout=``), returning ``states [T+1, M, dx]`` and ``inputs [T, M, du]``
            (MC-PILCO4PMS passes one that simulates the measurement chain); the default runs
            with ``kernel=cfg.kernel``.
        checkpoint, checkpoint_every_s: Called with the loop's state at most every that many
            seconds (for ``torch.save``; its tensors are the loop's own: serialise at once).
        resume: A state given to ``checkpoint`` by an earlier call with the same arguments.
        particle_cost: Replaces each step's sampling and rollout: ``(generator, dropout) ->
            J`` drawing what they would draw (e.g. :meth:`mcpilco.parallel.ParticlePool.cost`);
            not with ``cfg.optimism`` (a ValueError), which ranks the particles this function
            rolls out itself.
        success: One predicted trajectory's success criterion (``cfg.solved_stop`` needs one).
    """
    t0 = time.perf_counter()
    if rollout_fn is rollout:
        rollout_fn = functools.partial(rollout, kernel=cfg.kernel)
    particle_cost = _step_cost(
        model, policy, initial, cost_fn, horizon, cfg, rollout_fn, particle_cost
    )
    watch = _success_check(model, policy, initial, horizon, cfg, rollout_fn, success)
    if resume is None and cfg.starts > 1:
        search = _screen_starts(
            policy, cfg, generator, particle_cost, watch, callback, max_steps,
            functools.partial(_screen_cost, model, policy, initial, cost_fn, horizon, rollout_fn),
        )  # fmt: skip
    else:
        search = _AdamSearch(policy, cfg, generator, watch)
        if resume is not None:
            t0 -= search.load(resume)
    res = search.run(particle_cost, max_steps, callback, checkpoint, checkpoint_every_s, t0)
    res.seconds = time.perf_counter() - t0
    return res


def _screen_starts(
    policy: torch.nn.Module,
    cfg: OptimConfig,
    generator: torch.Generator,
    particle_cost: Callable[[torch.Generator, float], torch.Tensor],
    watch: Callable[[int], float] | None,
    callback: Callable[[dict[str, Any]], None] | None,
    max_steps: int,
    score: Callable[[int, int], float],
) -> _AdamSearch:
    """The screen of ``optim.starts`` (module docstring): every candidate's search after
    ``start_steps`` steps (``max_steps`` at most), the best one's returned with ``policy`` set
    to its parameters and ``generator`` as its generator, to go on from where its screen
    ended."""
    seeds = torch.randint(0, 2**62, (cfg.starts + 1,), generator=generator).tolist()
    start_state = {k: v.detach().clone() for k, v in policy.state_dict().items()}
    found: list[tuple[float, _AdamSearch, dict[str, torch.Tensor]]] = []
    infos: list[dict[str, Any]] = []
    steps = min(cfg.start_steps, max_steps)
    for k in range(cfg.starts):
        g = torch.Generator(device=generator.device)
        g.manual_seed(seeds[k])
        policy.load_state_dict(start_state)
        if k:
            policy.reinitialize(g)
        search = _AdamSearch(policy, cfg, g, watch)
        step = None if callback is None else (lambda e, k=k: callback({**e, "start": k}))
        res = search.run(particle_cost, steps, step, None, math.inf, 0.0, final=False)
        cost = None if res.stop_reason == "solved" else score(cfg.particles, seeds[-1])
        infos.append({"steps": res.steps, "screen_cost": cost, "stop_reason": res.stop_reason})
        log.debug("start %d: %d steps, screen cost %s (%s)", k, res.steps, cost, res.stop_reason)
        state = {n: v.detach().clone() for n, v in policy.state_dict().items()}
        found.append((_screen_rank(cost, res.stop_reason), search, state))
        if res.stop_reason == "solved":
            break
    k = min(range(len(found)), key=lambda i: found[i][0])
    _, search, state = found[k]
    policy.load_state_dict(state)
    generator.set_state(search.generator.get_state())
    search.generator = generator
    res = search.res
    res.starts, res.start = infos, k
    if res.stop_reason == "max_steps":  # the screen's budget, not the phase's
        res.stop_reason = ""
    return search


def _screen_rank(cost: float | None, stop_reason: str) -> float:
    """What a screened start is ranked by: first a start predicted solved (``cost`` None),
    last one that gave up on non-finite costs or scored a non-finite cost."""
    if cost is None:
        return -math.inf
    if stop_reason.startswith("non-finite") or not math.isfinite(cost):
        return math.inf
    return cost


def _screen_cost(
    model: DynamicsModel,
    policy: torch.nn.Module,
    initial: InitialDistribution,
    cost_fn: CostFn,
    horizon: int,
    rollout_fn: RolloutFn,
    particles: int,
    seed: int,
) -> float:
    """The cost ``J`` of :func:`fixed_rollout`'s particles (the same ``seed`` for every
    candidate of a screen)."""
    states, inputs = fixed_rollout(model, policy, initial, horizon, particles, seed, rollout_fn)
    return float(expected_cost(states, cost_fn, inputs))


def _success_check(
    model: DynamicsModel,
    policy: torch.nn.Module,
    initial: InitialDistribution,
    horizon: int,
    cfg: OptimConfig,
    rollout_fn: RolloutFn,
    success: SuccessFn | None,
) -> Callable[[int], float] | None:
    """``seed -> fraction`` of :func:`predicted_success` for ``optim.solved_stop``, which
    needs a success criterion (a ValueError without one); None when the stop is off."""
    if cfg.solved_stop <= 0:
        return None
    if success is None:
        raise ValueError(
            "optim.solved_stop: stopping when the model predicts success needs a success "
            "criterion (the config's 'success' is 'none')"
        )
    return functools.partial(
        predicted_success, model, policy, initial, horizon, cfg.particles_saved,
        rollout_fn=rollout_fn, success=success,
    )  # fmt: skip


def _step_cost(
    model: DynamicsModel,
    policy: torch.nn.Module,
    initial: InitialDistribution,
    cost_fn: CostFn,
    horizon: int,
    cfg: OptimConfig,
    rollout_fn: RolloutFn,
    particle_cost: Callable[[torch.Generator, float], torch.Tensor] | None,
) -> Callable[[torch.Generator, float], torch.Tensor]:
    """A step's ``(generator, dropout) -> J``: the caller's ``particle_cost``, or
    :func:`_rollout_cost` on this model and policy; ``cfg.optimism`` ranks the particles of the
    latter and cannot apply to the former (a ValueError)."""
    if particle_cost is None:
        return functools.partial(
            _rollout_cost, model, policy, initial, cost_fn, horizon, cfg.particles, rollout_fn,
            cfg.optimism,
        )  # fmt: skip
    if cfg.optimism > 0:
        raise ValueError(
            f"optim.optimism: {cfg.optimism} ranks the particles of the rollout this function "
            "makes; a particle_cost of its own cannot apply it"
        )
    return particle_cost


def _rollout_cost(
    model: DynamicsModel,
    policy: torch.nn.Module,
    initial: InitialDistribution,
    cost_fn: CostFn,
    horizon: int,
    particles: int,
    rollout_fn: RolloutFn,
    optimism: float,
    generator: torch.Generator,
    dropout: float,
) -> torch.Tensor:
    """The Monte Carlo cost ``J`` of one step: fresh particles rolled out through the model
    (the best ``1 - optimism`` of them with ``optim.optimism``)."""
    p0 = next(policy.parameters())
    x0 = initial.sample(particles, generator, dtype=p0.dtype, device=p0.device)
    states, inputs = rollout_fn(model, policy, x0, horizon, generator, dropout=dropout)
    return expected_cost(states, cost_fn, inputs, optimism)


class _AdamSearch:
    """The state of one :func:`optimize_policy` call (what its checkpoints hold) and its
    steps: Adam on the policy, the monitoring schedule, the non-finite streak and the best
    window of ``optim.restore_best``."""

    def __init__(
        self,
        policy: torch.nn.Module,
        cfg: OptimConfig,
        generator: torch.Generator,
        watch: Callable[[int], float] | None = None,
    ) -> None:
        self.policy, self.cfg, self.generator = policy, cfg, generator
        self.sched = MonitoringSchedule(cfg)
        self.opt = torch.optim.Adam(policy.parameters(), lr=self.sched.lr)
        self.res = OptimResult()
        self.nan_streak = 0
        self.best = BestWindow(self.sched.window) if cfg.restore_best > 0 else None
        self.best_state: dict[str, torch.Tensor] | None = None  # the policy at its end
        self.solved_seed: int | None = None
        self.predicted: Callable[[int], float] | None = None  # the solved check's fraction
        self.best_check: tuple[float, int, dict[str, torch.Tensor]] | None = None
        if watch is not None:
            self.watch_success(watch)

    def run(
        self,
        particle_cost: Callable[[torch.Generator, float], torch.Tensor],
        max_steps: int,
        callback: Callable[[dict[str, Any]], None] | None,
        checkpoint: Callable[[dict[str, Any]], None] | None,
        checkpoint_every_s: float,
        t0: float,
        final: bool = True,
    ) -> OptimResult:
        """Adam steps on ``particle_cost`` until a stop or ``max_steps``; the best window's
        policy brought back where ``optim.restore_best`` asks (``t0``: the clock's start), not
        when the search is to go on (not ``final``: a screened start). A search that has
        stopped already (a screened start's stop) takes no step."""
        res = self.res
        saved = time.perf_counter()
        if not res.steps and not res.solved_checks and self.solved(start=True):
            self.policy.eval()  # the starting policy already solves the task on the model
            return res
        self.policy.train()
        while not res.stop_reason:
            if res.steps >= max_steps:
                res.stop_reason = "max_steps"
                break
            J = particle_cost(self.generator, self.sched.dropout)
            if not self.backward(J):
                if self.non_finite():
                    break
                continue
            if self.step(J, callback) or self.solved():
                break
            self.follow_schedule()
            if checkpoint is not None and time.perf_counter() - saved >= checkpoint_every_s:
                checkpoint(self.state(time.perf_counter() - t0))
                saved = time.perf_counter()
        if final:
            self.restore_best()
            self.keep_best_check()
        self.policy.eval()
        return res

    def watch_success(self, predicted: Callable[[int], float]) -> None:
        """Turn on the check of ``optim.solved_stop``: ``predicted(seed)`` is the fraction of
        the particles of ``seed`` the model predicts to succeed."""
        self.predicted = predicted
        # Drawn only when the check is on, so that the paper's schedule sees the same numbers.
        p0 = next(self.policy.parameters())
        self.solved_seed = int(
            torch.randint(0, 2**62, (1,), generator=self.generator, device=p0.device)
        )

    def solved(self, start: bool = False) -> bool:
        """The check of ``optim.solved_stop`` where one is due (on the starting policy with
        ``start``, then from ``min_steps`` on, every window): whether the model predicts
        success, confirmed on fresh particles with ``optim.solved_confirm`` (the same
        particles at every check make the first pass an optimistic one)."""
        cfg, res = self.cfg, self.res
        if self.solved_seed is None:
            return False
        if not start and (res.steps < cfg.min_steps or res.steps % self.sched.window):
            return False
        assert self.predicted is not None
        frac = self.predicted(self.solved_seed)
        res.solved_checks.append([res.steps, frac])
        log.debug("step %d: %.3f of the particles predicted to succeed", res.steps, frac)
        if cfg.keep_best_check > 0 and (self.best_check is None or frac > self.best_check[0]):
            state = {k: v.detach().clone() for k, v in self.policy.state_dict().items()}
            self.best_check = (frac, res.steps, state)
        if frac >= cfg.solved_stop and cfg.solved_confirm:
            fresh = self.predicted((self.solved_seed + len(res.solved_checks)) % 2**62)
            res.solved_checks[-1].append(fresh)
            frac = min(frac, fresh)
        if frac < cfg.solved_stop:
            return False
        res.stop_reason = "solved"
        return True

    def keep_best_check(self) -> None:
        """Return the checked policy predicted to succeed most often when the search ends
        without the ``solved`` stop and that policy's fraction exceeds the last one's (checked
        now, on the same particles) by at least ``optim.keep_best_check``."""
        res = self.res
        if self.best_check is None or res.stop_reason == "solved":
            return
        assert self.predicted is not None and self.solved_seed is not None
        final = self.predicted(self.solved_seed)
        res.solved_checks.append([res.steps, final])
        frac, step, state = self.best_check
        if frac - final < self.cfg.keep_best_check - 1e-9:  # fractions of a few particles
            return
        log.info(
            "policy optimisation ended with %.0f %% of the checked particles predicted to "
            "succeed against %.0f %% at step %d: returning that policy",
            100 * final, 100 * frac, step,
        )  # fmt: skip
        self.policy.load_state_dict(state)
        res.kept_check = step
        res.restored_best = res.restored_cost = None  # not the best window's policy

    def load(self, resume: dict[str, Any]) -> float:
        """Continue from a checkpoint's state; returns the seconds spent before it."""
        self.policy.load_state_dict(resume["policy"])
        self.opt.load_state_dict(resume["adam"])
        self.sched.load_state(resume["schedule"])
        res = self.res
        res.trace = list(resume["trace"])
        for k in ("nan_resamples", "reinitialisations", "grad_clips"):
            setattr(res, k, int(resume[k]))
        if self.best is not None and resume["best"] is not None:
            self.best.load_state(resume["best"])
            self.best_state = resume["best_policy"]
        self.generator.set_state(resume["generator"])
        res.solved_checks = [list(c) for c in resume.get("solved_checks", [])]
        self.solved_seed = resume.get("solved_seed", self.solved_seed)
        self.best_check = resume.get("best_check")
        res.starts, res.start = list(resume.get("starts", [])), resume.get("start")
        return float(resume["seconds"])

    def state(self, seconds: float) -> dict[str, Any]:
        """The checkpoint of the search after ``seconds`` of it (tensors are the search's own)."""
        res = self.res
        return {
            "policy": self.policy.state_dict(),
            "adam": self.opt.state_dict(),
            "schedule": self.sched.state(),
            "trace": list(res.trace),
            "nan_resamples": res.nan_resamples,
            "reinitialisations": res.reinitialisations,
            "grad_clips": res.grad_clips,
            "best": None if self.best is None else self.best.state(),
            "best_policy": self.best_state,
            "generator": self.generator.get_state(),
            "seconds": seconds,
            "solved_seed": self.solved_seed,
            "solved_checks": [list(c) for c in res.solved_checks],
            "best_check": self.best_check,
            "starts": list(res.starts),
            "start": res.start,
        }

    def backward(self, J: torch.Tensor) -> bool:
        """The gradient of the cost ``J``; whether the cost and the gradient are finite."""
        if not bool(torch.isfinite(J)):
            return False
        self.opt.zero_grad(set_to_none=True)
        J.backward()
        return all(
            p.grad is None or bool(torch.isfinite(p.grad).all()) for p in self.policy.parameters()
        )

    def non_finite(self) -> bool:
        """Count a non-finite cost or gradient (the step's particles are redrawn); after
        ``nan_retries`` in a row the policy is re-initialised. Returns whether to give up."""
        cfg, res = self.cfg, self.res
        self.nan_streak += 1
        res.nan_resamples += 1
        if self.nan_streak <= cfg.nan_retries:
            return False
        log.warning(
            "cost or gradient stayed non-finite %d times: re-initialising the policy",
            self.nan_streak,
        )
        self.policy.reinitialize(self.generator)
        self.opt = torch.optim.Adam(self.policy.parameters(), lr=self.sched.lr)
        res.reinitialisations += 1
        if self.best is not None:  # a policy that gave non-finite costs is not brought back
            self.best, self.best_state = BestWindow(self.best.window), None
        self.nan_streak = 0
        if res.reinitialisations > cfg.nan_retries:
            res.stop_reason = "non-finite cost after re-initialisation"
            return True
        return False

    def step(self, J: torch.Tensor, callback: Callable[[dict[str, Any]], None] | None) -> bool:
        """The Adam step of a finite cost ``J`` with its gradient, traced; returns whether the
        schedule stops the search."""
        res, sched = self.res, self.sched
        self.nan_streak = 0
        if self.cfg.grad_clip > 0 and clip_gradient(self.policy.parameters(), self.cfg.grad_clip):
            res.grad_clips += 1
        cost = float(J.detach())
        if self.best is not None and self.best.update(res.steps, cost):
            # the parameters this cost was estimated for
            self.best_state = {k: v.detach().clone() for k, v in self.policy.state_dict().items()}
        self.opt.step()
        entry = {
            "step": res.steps,
            "cost": cost,
            "lr": sched.lr,
            "dropout": sched.dropout,
            "signal": sched.signal,
        }
        res.trace.append(entry)
        if callback is not None:
            callback(entry)
        if sched.update(cost):
            res.stop_reason = sched.stop_reason
            return True
        if self.unsolved():  # first true at the decay that ends stage K, or never
            res.stop_reason = "unsolved"
            return True
        return False

    def unsolved(self) -> bool:
        """Whether ``optim.unsolved_stages`` stages have ended and no check of
        ``optim.solved_stop`` so far predicted a single particle to succeed."""
        k = self.cfg.unsolved_stages
        checks = self.res.solved_checks
        return bool(k and checks and self.sched.decays >= k and max(c[1] for c in checks) <= 0)

    def follow_schedule(self) -> None:
        """Give Adam the schedule's learning rate for the next step."""
        for g in self.opt.param_groups:
            g["lr"] = self.sched.lr

    def restore_best(self) -> None:
        """Bring back the policy of the best window when the search ended more than
        ``optim.restore_best`` above it (not after a ``solved`` stop: the policy checked is
        the one to return)."""
        best, res, cfg = self.best, self.res, self.cfg
        if (
            best is None
            or self.best_state is None
            or res.stop_reason == "solved"
            or not best.ended_above(cfg.restore_best)
        ):
            return
        log.warning(
            "policy optimisation ended at a mean cost of %.4g over its last %d steps, more "
            "than %.0f %% above its best window (%.4g, up to step %d): returning that policy",
            best.mean(),
            best.window,
            100 * cfg.restore_best,
            best.cost,
            best.step,
        )
        self.policy.load_state_dict(self.best_state)
        res.restored_best, res.restored_cost = best.step, best.cost


def predicted_success(
    model: DynamicsModel,
    policy: torch.nn.Module,
    initial: InitialDistribution,
    horizon: int,
    particles: int,
    seed: int,
    rollout_fn: RolloutFn,
    success: SuccessFn,
) -> float:
    """Fraction of :func:`fixed_rollout`'s particles that ``success`` accepts."""
    states, _ = fixed_rollout(model, policy, initial, horizon, particles, seed, rollout_fn)
    return success_fraction(states.detach().cpu().numpy(), success)


def fixed_rollout(
    model: DynamicsModel,
    policy: torch.nn.Module,
    initial: InitialDistribution,
    horizon: int,
    particles: int,
    seed: int,
    rollout_fn: RolloutFn,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``particles`` model rollouts of ``policy`` in eval mode, without dropout or gradients;
    initial states and sampling noise come from a generator seeded with ``seed``, so equal
    seeds roll out the same particles. Leaves the policy's mode as it found it."""
    p = next(policy.parameters())
    g = torch.Generator(device=p.device)
    g.manual_seed(seed)
    training = policy.training
    policy.eval()
    try:
        with torch.no_grad():
            x0 = initial.sample(particles, g, dtype=p.dtype, device=p.device)
            return rollout_fn(model, policy, x0, horizon, g, dropout=0.0)
    finally:
        policy.train(training)


def success_fraction(states: np.ndarray, success: SuccessFn) -> float:
    """Fraction of the particles of ``states [T+1, M, dx]`` whose trajectory ``success``
    accepts (0 for no particles)."""
    return sum(bool(success(states[:, i])) for i in range(states.shape[1])) / max(
        states.shape[1], 1
    )


class BestWindow:
    """The rule of ``OptimConfig.restore_best`` on a stream of cost estimates: the lowest mean
    over ``window`` consecutive steps (``cost``, ending at ``step``) against the last window's
    (``benchmarks/restore_best_replay.py`` replays it on recorded traces)."""

    def __init__(self, window: int) -> None:
        self.window = window
        self.costs: deque[float] = deque(maxlen=window)
        self.cost = math.inf
        self.step = -1

    def state(self) -> dict[str, Any]:
        return {"costs": list(self.costs), "cost": self.cost, "step": self.step}

    def load_state(self, state: dict[str, Any]) -> None:
        self.costs.clear()
        self.costs.extend(state["costs"])
        self.cost, self.step = state["cost"], state["step"]

    def mean(self) -> float:
        """Mean of the last ``window`` costs (fewer at the start)."""
        return sum(self.costs) / len(self.costs)

    def update(self, step: int, cost: float) -> bool:
        """Feed one cost; True when the window ending here is the best so far."""
        self.costs.append(cost)
        if len(self.costs) < self.window or not self.mean() < self.cost:
            return False
        self.cost, self.step = self.mean(), step
        return True

    def ended_above(self, margin: float) -> bool:
        """Whether the last window's mean is more than ``margin`` (a fraction) above the best."""
        return self.step >= 0 and self.mean() > (1.0 + margin) * self.cost
