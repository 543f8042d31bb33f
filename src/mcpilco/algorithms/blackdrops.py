"""Black-DROPS (Chatzilygeroudis et al., 2017) in the MC-PILCO trial loop.

Only the policy phase differs from MC-PILCO (:class:`CMAESSearch`): the policy's parameters
(as one vector, :data:`POPULATION_METHODS`) are searched by CMA-ES (the ``cma`` package) on the
Monte Carlo estimate of the cumulative cost through the same GP model, without gradients. A
whole CMA-ES population is evaluated as one batched rollout (:func:`population_cost`: ``P``
candidates x ``M`` particles in one tensor), and every candidate of a generation sees the same
initial particles and model noise (common random numbers), so the ranking compares policies,
not noise draws.

Restarts follow IPOP-CMA-ES: start 0 begins at the current policy (the previous trial's), each
restart at a freshly drawn policy with twice the population. The best mean of every start is
re-evaluated on one fixed validation set of ``optim.particles`` particles, with the starting
policy, and the lowest cost wins. All randomness (CMA-ES samples through the ``randn`` option,
particles, model noise, re-initialisations) comes from the phase's seed, so a resumed run
repeats an uninterrupted one.
"""

from __future__ import annotations

import functools
import logging
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from mcpilco.algorithms.mcpilco import MCPILCO, PolicySearch, phase_seed
from mcpilco.costs import Cost, trajectory_costs
from mcpilco.errors import ConfigError
from mcpilco.models.dynamics import DynamicsModel

log = logging.getLogger(__name__)


@torch.no_grad()
def population_cost(
    model: DynamicsModel,
    policy: torch.nn.Module,
    theta: torch.Tensor,
    x0: torch.Tensor,
    eps: torch.Tensor,
    cost_fn: Cost,
) -> torch.Tensor:
    """Monte Carlo cumulative cost of every candidate, one batched rollout.

    Args:
        model: A fitted dynamics model.
        policy: Structure of the candidates.
        theta: ``[P, n]`` candidates.
        x0: ``[M, dx]`` initial particles (shared by all candidates).
        eps: ``[T, M, num_outputs]`` standard-normal model noise (shared).
        cost_fn: ``[T+1, P, M, dx] -> [T+1, P, M]`` (with the inputs ``[T, P, M, du]`` when it
            takes them, see :func:`mcpilco.costs.trajectory_costs`).

    Returns:
        ``[P]``: sum over time of the particle mean of the cost.
    """
    p, (m, dx) = theta.shape[0], x0.shape
    x = x0.expand(p, m, dx)
    xs, us = [x], []
    for t in range(eps.shape[0]):
        u = policy.batched(theta, x)
        e = eps[t].expand(p, -1, -1).reshape(p * m, -1)
        x = model.step(x.reshape(p * m, dx), u.reshape(p * m, -1), e).reshape(p, m, dx)
        xs.append(x)
        us.append(u)
    inputs = torch.stack(us) if us else None
    return trajectory_costs(cost_fn, torch.stack(xs), inputs).mean(-1).sum(0)


@dataclass
class CMAResult:
    """What :func:`cmaes` did: the final distribution mean of every start, the trace (one entry
    per generation: ``step, cost`` (best of the generation), ``mean_cost, lr`` (the step size
    sigma), ``evaluations, start``), evaluations, penalised (non-finite) values, stop reason."""

    means: list[np.ndarray] = field(default_factory=list)
    trace: list[dict[str, Any]] = field(default_factory=list)
    evaluations: int = 0
    penalised: int = 0
    stop_reason: str = ""


def _cma_options(
    rng: np.random.Generator, popsize: int, max_evals: int, tolfun: float
) -> dict[str, Any]:
    """The ``cma`` options of one start: every sample drawn from ``rng``, silent, no log."""
    return {
        "seed": np.nan,
        "randn": lambda *shape: rng.standard_normal(shape),
        "popsize": popsize,
        "maxfevals": max_evals,
        "tolfun": tolfun,
        "verbose": -9,
        "verb_log": 0,
        "verb_disp": 0,
        # cma resolves its (unused) log-file prefix against the working directory, which a
        # long sweep may have lost; an absolute prefix needs none (nothing is written)
        "verb_filenameprefix": os.path.join(tempfile.gettempdir(), "mcpilco-cma-"),
    }


def _cma_generation(
    es: Any,
    objective: Callable[[np.ndarray], np.ndarray],
    penalty: float,
    start: int,
    out: CMAResult,
) -> dict[str, Any]:
    """One generation of ``es`` (a ``cma.CMAEvolutionStrategy``): ask, evaluate the population
    (non-finite values replaced by ``penalty``), tell; counts and the new trace entry go to
    ``out``, and the entry is returned."""
    ys = es.ask()
    f = np.asarray(objective(np.asarray(ys)), dtype=float)
    bad = ~np.isfinite(f)
    out.penalised += int(bad.sum())
    f = np.where(bad, penalty, f)
    es.tell(ys, f.tolist())
    out.evaluations += len(ys)
    entry = {
        "step": len(out.trace),
        "cost": float(f.min()),
        "mean_cost": float(f.mean()),
        "lr": float(es.sigma),
        "dropout": 0.0,
        "evaluations": out.evaluations,
        "start": start,
    }
    out.trace.append(entry)
    return entry


def cmaes(
    objective: Callable[[np.ndarray], np.ndarray],
    start: Callable[[int], np.ndarray],
    sigma0: float,
    rng: np.random.Generator,
    restarts: int = 0,
    population: int = 0,
    max_evals: int = 1000,
    tolfun: float = 1e-11,
    callback: Callable[[dict[str, Any]], None] | None = None,
    penalty: float = 1e30,
) -> CMAResult:
    """Minimise a batched objective by CMA-ES with IPOP restarts (population doubled each time).

    Args:
        objective: ``[P, n]`` candidates -> ``[P]`` values (the whole population at once).
        start: ``start(r)`` gives the initial mean ``[n]`` of start ``r``.
        sigma0: Initial step size.
        rng: Source of every CMA-ES sample (passed as the ``randn`` option; ``cma`` then never
            touches numpy's global generator).
        restarts: Starts after the first.
        population: Population of the first start; 0 means ``4 + int(3 ln n)``.
        max_evals: Objective evaluations per start.
        tolfun: ``cma`` option ``tolfun``.
        callback: Called with every trace entry.
        penalty: Value given to non-finite objective values.
    """
    import cma

    out = CMAResult()
    for r in range(restarts + 1):
        y0 = np.asarray(start(r), dtype=float)
        pop = population or 4 + int(3 * np.log(y0.size))
        opts = _cma_options(rng, pop * 2**r, max_evals, tolfun)
        es = cma.CMAEvolutionStrategy(y0, sigma0, opts)
        while not es.stop():
            entry = _cma_generation(es, objective, penalty, r, out)
            if callback is not None:
                callback(entry)
        out.stop_reason = ",".join(sorted(es.stop()))
        out.means.append(np.asarray(es.result.xfavorite, dtype=float))
    return out


POPULATION_METHODS = ("flatten", "load_vector", "batched", "search_scale")
"""What a policy needs for :class:`CMAESSearch` (:class:`~mcpilco.policies.rbf.RBFPolicy` and
:class:`~mcpilco.policies.mlp.MLPPolicy` have them): ``flatten() ->
[n]``, ``load_vector(theta [n])``, ``batched(theta [P, n], x [P, M, dx]) -> [P, M, du]`` and
``search_scale(centre_range) -> [n]`` (the scale of each search coordinate)."""


class CMAESSearch:
    """Black-DROPS's policy search (a :class:`~mcpilco.algorithms.mcpilco.PolicyOptimiser`):
    IPOP-CMA-ES (:func:`cmaes`) on the Monte Carlo cost of population rollouts
    (:func:`population_cost`), the best start chosen on one fixed validation set."""

    def __init__(self, loop: MCPILCO) -> None:
        self.loop = loop
        missing = [m for m in POPULATION_METHODS if not callable(getattr(loop.policy, m, None))]
        if missing:
            raise ConfigError(
                f"policy.name: algorithm 'blackdrops' searches the policy's parameters as one "
                f"vector; {type(loop.policy).__name__} lacks {', '.join(missing)} (see "
                "mcpilco.policies.mlp.MLPPolicy)"
            )

    def noise(self, m: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """``m`` initial particles ``[m, dx]`` and the model noise ``[T, m, outputs]`` of
        their rollouts, drawn from ``g``."""
        lp = self.loop
        x0 = lp.initial.sample(m, g, dtype=lp.dtype, device=lp.device)
        eps = torch.randn(
            (lp.cfg.episode_steps, m, lp.model.num_outputs),
            generator=g,
            dtype=lp.dtype,
            device=lp.device,
        )
        return x0, eps

    def search(self, trial: int, generator: torch.Generator) -> PolicySearch:
        lp, g = self.loop, generator
        policy = lp.policy
        rng = np.random.default_rng(phase_seed(lp.cfg.seed, trial, "policy"))
        bc = lp.cfg.blackdrops
        scale = policy.search_scale(lp.cfg.policy.centre_range)
        scale_t = scale.to(lp.dtype).to(lp.device)
        val_x0, val_eps = self.noise(lp.cfg.optim.particles, g)

        def evaluate(y: np.ndarray, x0: torch.Tensor, eps: torch.Tensor) -> np.ndarray:
            theta = torch.as_tensor(y, dtype=lp.dtype, device=lp.device) * scale_t
            return population_cost(lp.model, policy, theta, x0, eps, lp.cost_fn).cpu().numpy()

        def objective(ys: np.ndarray) -> np.ndarray:
            x0, eps = self.noise(bc.particles, g)
            return evaluate(ys, x0, eps)

        def restart_point(r: int) -> np.ndarray:
            if r > 0:
                policy.reinitialize(g)
            return (policy.flatten().cpu().to(torch.float64) / scale).numpy()

        start_y = restart_point(0)
        res = cmaes(
            objective,
            restart_point,
            bc.sigma0,
            rng,
            restarts=bc.restarts,
            population=bc.population,
            max_evals=bc.max_evals,
            tolfun=bc.tolfun,
            callback=lambda e: lp.events("optim_step", {"trial": trial, **e}),
            penalty=float(lp.cfg.episode_steps + 1),
        )
        candidates = [start_y, *res.means]
        vals = evaluate(np.stack(candidates), val_x0, val_eps)
        vals = np.where(np.isfinite(vals), vals, np.inf)
        best = int(np.argmin(vals))
        log.info("trial %d: CMA-ES candidates' validation costs %s", trial, vals.round(3))
        policy.load_vector(torch.as_tensor(candidates[best]) * scale)
        policy.eval()
        row = {
            "steps": len(res.trace),
            "cost": float(vals[best]),
            "stop_reason": res.stop_reason,
            "nan_resamples": res.penalised,
            "reinitialisations": bc.restarts,
            "evaluations": res.evaluations,
            "chosen_start": best - 1,
        }
        return PolicySearch(res.trace, row)


BlackDrops = functools.partial(MCPILCO, optimiser=CMAESSearch)
"""Black-DROPS bound to a run directory (the arguments of :class:`MCPILCO`): the trial loop
with :class:`CMAESSearch` as its policy search."""
