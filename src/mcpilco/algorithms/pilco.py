"""PILCO (Deisenroth & Rasmussen, 2011): the MC-PILCO trial loop with another policy search.

Only the policy phase differs (:class:`MomentLBFGS`): the state distribution is propagated as
one Gaussian by analytic moment matching (:func:`mcpilco.moments.rollout_moments`) through
SE-kernel GPs of the delta-state model, and the expected saturating cost
(:func:`mcpilco.moments.gaussian_cost`, the configured cost with angle distances as chords)
summed over the horizon is minimised by L-BFGS with gradients by autograd, by default in PILCO's
own coordinates of the RBF network (:class:`PseudoTargets`) from PILCO's own initial policy
(``pilco.search``, ``pilco.init``). Exploration, model
learning and execution, the run directory files and the metrics rows are those of MC-PILCO;
``particles.npz`` holds particles sampled through the model with the final policy (as MC-PILCO
writes) plus the moment-matched ``mean`` ``[T+1, dx]`` and ``cov`` ``[T+1, dx, dx]``.
"""

from __future__ import annotations

import copy
import functools
import logging
import math
from collections.abc import Callable

import torch
from torch.nn.utils import parameters_to_vector, vector_to_parameters

from mcpilco.algorithms.mcpilco import MCPILCO, PolicySearch
from mcpilco.errors import OptimisationError
from mcpilco.moments import gaussian_cost, initial_moments, rollout_moments

log = logging.getLogger(__name__)

MAX_FAILURES = 5
"""Failed evaluations (see :meth:`MomentLBFGS._lbfgs`) after which one L-BFGS start ends."""

MAX_STALLS = 3
"""Stalled starts (see :meth:`MomentLBFGS.search`) replaced by a fresh policy in one phase."""

DEAD_INPUT = 0.01
"""A policy whose every input stays below this fraction of ``u_max`` along the predicted mean
trajectory is dead (:meth:`MomentLBFGS.dead_policy`)."""


LINE_SEARCH_EVALUATIONS = 25
"""Evaluations per L-BFGS iteration a start may use (torch's strong-Wolfe line search takes at
most 25), so that ``pilco.iterations`` bounds the iterations, as PILCO's own budget of line
searches does; torch's default of 1.25 evaluations per iteration can end a start first (trial 1
of PILCO's own cart-pole, seed 0: 187 evaluations)."""


class PseudoTargets(torch.nn.Module):
    """PILCO's coordinates of an RBF network: the network as the mean of a GP.

    The output layer is given by pseudo-targets ``y [nb, du]`` at the centres instead of the
    weights: ``W = (K + noise^2 I)^-1 y`` with ``K_ij = exp(-0.5 ||(c_i - c_j) / lambda||^2)``,
    the network's own basis functions at its centres, so the network passes (nearly) through
    ``y`` at the centres whatever its lengthscales. The function class is the network's; only
    the search moves differently: in the weights, L-BFGS on the cart-pole follows a valley in
    which lengthscales and weights grow together without end (the network tends to a
    polynomial of a few features, its other inputs ignored), which PILCO's coordinates do not
    have. The view reads the network's centres and lengthscales and has the attributes the
    moment matching reads (``centres``, ``lengthscales``, ``weights``, ``u_max``,
    ``input_dim``); :meth:`write_back` copies its weights into the network.
    """

    def __init__(self, policy: torch.nn.Module, noise: float) -> None:
        super().__init__()
        self.__dict__["net"] = policy  # not a submodule: the parameters stay the network's
        self.noise = float(noise)
        with torch.no_grad():
            y = self.gram() @ policy.weights
        self.targets = torch.nn.Parameter(y.clone())

    def gram(self) -> torch.Tensor:
        """``K + noise^2 I`` ``[nb, nb]`` of the network's centres."""
        z = self.net.centres / self.net.lengthscales
        sq = (z * z).sum(-1)
        d2 = (sq[:, None] + sq[None, :] - 2.0 * z @ z.T).clamp_min(0.0)
        eye = torch.eye(z.shape[0], dtype=z.dtype, device=z.device)
        return torch.exp(-0.5 * d2) + self.noise**2 * eye

    @property
    def weights(self) -> torch.Tensor:
        return torch.linalg.solve(self.gram(), self.targets)

    def __getattr__(self, name: str):
        if name in ("centres", "lengthscales", "u_max", "input_dim"):
            return getattr(self.__dict__["net"], name)
        return super().__getattr__(name)

    def parameters_to_search(self) -> list[torch.nn.Parameter]:
        return [self.net.centres, self.net.log_lengthscales, self.targets]

    @torch.no_grad()
    def write_back(self) -> None:
        self.net.weights.copy_(self.weights)


class _FailedEvaluation(Exception):
    """An expected-cost evaluation that L-BFGS must not see (raised inside its closure)."""


class MomentLBFGS:
    """PILCO's policy search (a :class:`~mcpilco.algorithms.mcpilco.PolicyOptimiser`): L-BFGS
    on the expected cost of the moment-matched state distribution, with restarts from fresh
    policies.

    The config must use ``model.kind = "delta"`` and ``model.kernel = "se"`` (checked when the
    config is loaded) and a cost with a Gaussian expectation (``cartpole``, ``pendulum``,
    ``saturating``).
    """

    def __init__(self, loop: MCPILCO) -> None:
        self.loop = loop
        self.gcost = gaussian_cost(loop.spec, loop.cfg.cost.name, loop.cfg.cost.params)

    @property
    def policy(self) -> torch.nn.Module:
        return self.loop.policy

    def _moments(self, policy: torch.nn.Module | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        lp = self.loop
        m0, s0 = initial_moments(lp.initial, lp.dtype, str(lp.device))
        return rollout_moments(lp.model, policy or lp.policy, m0, s0, lp.cfg.episode_steps)

    def expected_cost(self, policy: torch.nn.Module | None = None) -> torch.Tensor:
        """Sum over ``t = 0..T`` of the expected cost of the moment-matched state (differentiable
        with respect to the policy parameters); ``policy``: the network or a view of it
        (:class:`PseudoTargets`), default the loop's policy."""
        ms, ss = self._moments(policy)
        return sum(self.gcost.expected_state(ms[t], ss[t]) for t in range(ms.shape[0]))

    def dead_policy(self) -> bool:
        """Whether the policy does (almost) nothing along its predicted trajectory: every input
        at the moment-matched mean states stays below ``DEAD_INPUT * u_max``. Its basis
        functions then miss the states the system visits (for instance lengthscales shrunk far
        below the spread of the data), the gradient that could revive it is tiny, and
        warm-starting from it hands it on from trial to trial."""
        with torch.no_grad():
            try:
                ms, _ = self._moments()
            except torch.linalg.LinAlgError:
                return False
            u = self.policy(ms[:-1]).abs().amax(0)
        return bool((u < DEAD_INPUT * self.policy.u_max).all())

    def _lbfgs(self, trial: int, start: int, trace: list[dict]) -> tuple[float, int]:
        """One L-BFGS start; returns the final expected cost and the failed evaluations.

        An evaluation fails when the moment matching does (a propagated state covariance so
        far from positive definite that a Cholesky factorisation or solve breaks, which the
        strong-Wolfe line search can meet at a long trial step) or when the cost or its
        gradient is not finite. Torch's L-BFGS cannot back off from such a point (a NaN cost
        with a zero gradient even passes its curvature test), so the start then goes on from
        the best point evaluated so far with a fresh L-BFGS history and half the step size,
        within the same iteration budget; after ``MAX_FAILURES`` failures the start ends at
        that best point.
        """
        pc = self.loop.cfg.pilco
        view = PseudoTargets(self.policy, pc.target_noise) if pc.search == "targets" else None
        try:
            return self._lbfgs_in(view or self.policy, trial, start, trace)
        finally:
            if view is not None:
                view.write_back()

    def _lbfgs_in(
        self, target: torch.nn.Module, trial: int, start: int, trace: list[dict]
    ) -> tuple[float, int]:
        """:meth:`_lbfgs` in the coordinates of ``target`` (the network or its view)."""
        pc = self.loop.cfg.pilco
        search = getattr(target, "parameters_to_search", target.parameters)
        params = [p for p in search() if p.requires_grad]
        best: dict = {"cost": math.inf, "x": None}
        lr, used, failures = pc.lr, 0, 0
        while used < pc.iterations:
            opt = torch.optim.LBFGS(
                params,
                lr=lr,
                max_iter=pc.iterations - used,
                max_eval=LINE_SEARCH_EVALUATIONS * (pc.iterations - used),
                history_size=pc.history,
                line_search_fn="strong_wolfe",
            )
            closure = self._lbfgs_closure(opt, lr, params, best, (target, trial, start), trace)
            try:
                opt.step(closure)
                break
            except _FailedEvaluation as e:
                failures += 1
                used += max(1, opt.state[params[0]].get("n_iter", 0))
                if best["x"] is None:
                    log.warning(
                        "trial %d: PILCO start %d: first evaluation failed (%s)", trial, start, e
                    )
                    return math.inf, failures
                vector_to_parameters(best["x"], params)
                log.warning(
                    "trial %d: PILCO start %d: %s after %d iterations; back to the best point "
                    "(expected cost %.4g), failure %d of at most %d",
                    trial,
                    start,
                    e,
                    used,
                    best["cost"],
                    failures,
                    MAX_FAILURES,
                )
                if failures >= MAX_FAILURES:
                    break
                lr /= 2
        return self._final_cost(failures, target)

    def _lbfgs_closure(
        self,
        opt: torch.optim.LBFGS,
        lr: float,
        params: list[torch.nn.Parameter],
        best: dict,
        where: tuple[torch.nn.Module, int, int],
        trace: list[dict],
    ) -> Callable[[], torch.Tensor]:
        """The closure ``opt`` evaluates: the expected cost of ``where = (policy or view,
        trial, start)`` and its gradient at the current parameters. A failed evaluation (see
        :meth:`_lbfgs`) raises :class:`_FailedEvaluation`; a good one updates ``best`` (``cost``
        and parameter vector ``x``) when it improves on it, and is appended to ``trace`` and
        sent as an ``optim_step`` event."""
        target, trial, start = where

        def closure() -> torch.Tensor:
            opt.zero_grad(set_to_none=True)
            try:
                j = self.expected_cost(target)
            except torch.linalg.LinAlgError as e:
                raise _FailedEvaluation(f"moment matching failed: {e}") from e
            if not torch.isfinite(j):
                raise _FailedEvaluation(f"expected cost {float(j.detach())}")
            j.backward()
            if not all(bool(torch.isfinite(p.grad).all()) for p in params if p.grad is not None):
                raise _FailedEvaluation("non-finite gradient")
            cost = float(j.detach())
            if cost < best["cost"]:
                best["cost"], best["x"] = cost, parameters_to_vector(params).detach().clone()
            entry = {"step": len(trace), "cost": cost, "lr": lr, "dropout": 0.0, "start": start}
            trace.append(entry)
            self.loop.events("optim_step", {"trial": trial, **entry})
            return j

        return closure

    def _final_cost(self, failures: int, target: torch.nn.Module) -> tuple[float, int]:
        """The expected cost where a start ended and its failed evaluations (one more, and an
        infinite cost, when the moment matching fails there)."""
        with torch.no_grad():
            try:
                return float(self.expected_cost(target)), failures
            except torch.linalg.LinAlgError:
                return math.inf, failures + 1

    @torch.no_grad()
    def fresh_policy(self, generator: torch.Generator) -> None:
        """Fresh parameters, drawn as ``pilco.init`` says: ``"box"`` the network's own
        ``reinitialize``; ``"initial"`` PILCO's (centres at the features of ``num_basis``
        states drawn from the initial-state distribution, the lengthscales reset, pseudo-targets
        normal with standard deviation ``target_std * u_max``, the weights from them)."""
        pc, pol, lp = self.loop.cfg.pilco, self.policy, self.loop
        if pc.init == "box":
            pol.reinitialize(generator)
            return
        dtype, device = pol.centres.dtype, pol.centres.device
        x = lp.initial.sample(pol.num_basis, generator, dtype=dtype, device=device)
        pol.centres.copy_(pol.spec.features(x))
        pol.reset_lengthscales()
        shape = (pol.num_basis, pol.input_dim)
        y = torch.randn(shape, generator=generator, dtype=dtype, device=device)
        view = PseudoTargets(pol, pc.target_noise)
        view.targets.copy_(y * pc.target_std * pol.u_max)
        view.write_back()

    def _stalled(self, cost: float, failed: int, evaluations: int) -> str:
        """Why a start stalled, or "": L-BFGS stopped at its first point (the gradient is below
        its tolerance: a policy saturated or dead along the whole predicted trajectory) or the
        start ended with a dead policy (also after a failed evaluation it recovered from);
        warm-starting from it can hand it on forever."""
        if evaluations == 1 and not failed:
            return "stalled at its first point (gradient below the L-BFGS tolerance)"
        if math.isfinite(cost) and self.dead_policy():
            return f"ended with a dead policy (inputs below {DEAD_INPUT:g} u_max)"
        return ""

    def search(self, trial: int, generator: torch.Generator) -> PolicySearch:
        g = generator
        trace: list[dict] = []
        best_cost, best_state, reinit, nonfinite, stalls = math.inf, None, 0, 0, 0
        self.policy.train()
        starts, start = self.loop.cfg.pilco.restarts + 1, 0
        # the first learning trial starts from PILCO's own initial policy (pilco.init)
        first = trial == self.loop.cfg.exploration_trials and self.loop.cfg.pilco.init != "box"
        while start < starts:
            if start > 0 or first:
                self.fresh_policy(g)
                reinit += int(start > 0)
            evaluated = len(trace)
            cost, failed = self._lbfgs(trial, start, trace)
            nonfinite += failed
            if not math.isfinite(cost):
                log.warning("trial %d: PILCO start %d ended with a non-finite cost", trial, start)
            elif cost < best_cost:
                best_cost, best_state = cost, copy.deepcopy(self.policy.state_dict())
            why = self._stalled(cost, failed, len(trace) - evaluated) if stalls < MAX_STALLS else ""
            if why:
                stalls += 1
                starts += 1
                log.warning(
                    "trial %d: PILCO start %d %s, expected cost %.4g; one more start from a "
                    "fresh policy",
                    trial,
                    start,
                    why,
                    cost,
                )
            start += 1
        if best_state is None:
            raise OptimisationError(
                f"trial {trial}: PILCO policy optimisation: the expected cost stayed non-finite "
                f"in all {self.loop.cfg.pilco.restarts + 1} starts; nothing of this phase was "
                "written"
            )
        self.policy.load_state_dict(best_state)
        self.policy.eval()
        with torch.no_grad():
            ms, ss = self._moments()
        row = {
            "steps": len(trace),
            "cost": best_cost,
            "stop_reason": "lbfgs",
            "nan_resamples": nonfinite,
            "reinitialisations": reinit,
            "stalled_starts": stalls,
        }
        return PolicySearch(trace, row, arrays={"mean": ms, "cov": ss})


PILCO = functools.partial(MCPILCO, optimiser=MomentLBFGS)
"""PILCO bound to a run directory (the arguments of :class:`MCPILCO`): the trial loop with
:class:`MomentLBFGS` as its policy search."""
