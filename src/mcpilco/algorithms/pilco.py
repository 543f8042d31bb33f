"""PILCO (Deisenroth & Rasmussen, 2011) in the MC-PILCO trial loop.

Only the policy phase differs from :class:`~mcpilco.algorithms.mcpilco.MCPILCO`: the state
distribution is propagated as one Gaussian by analytic moment matching
(:func:`mcpilco.moments.rollout_moments`) through SE-kernel GPs of the delta-state model, and
the expected saturating cost (:func:`mcpilco.moments.gaussian_cost`, the configured cost with
angle distances as chords) summed over the horizon is minimised by L-BFGS with gradients by
autograd. Exploration, model learning and execution, the run directory files and the metrics
rows are those of MC-PILCO; ``particles.npz`` holds particles sampled through the model with the
final policy (as MC-PILCO writes) plus the moment-matched ``mean`` ``[T+1, dx]`` and ``cov``
``[T+1, dx, dx]``.
"""

from __future__ import annotations

import copy
import logging
import math
import time

import torch

from mcpilco.algorithms.mcpilco import MCPILCO, phase_seed, torch_generator
from mcpilco.moments import gaussian_cost, initial_moments, rollout_moments
from mcpilco.recovery import OptimisationError

log = logging.getLogger(__name__)


class PILCO(MCPILCO):
    """PILCO bound to a run directory; same arguments as :class:`MCPILCO`.

    The config must use ``model.kind = "delta"`` and ``model.kernel = "se"`` (checked when the
    config is loaded) and a cost with a Gaussian expectation (``cartpole``, ``pendulum``,
    ``saturating``).
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.gcost = gaussian_cost(self.spec, self.cfg.cost.name, self.cfg.cost.params)

    def expected_cost(self) -> torch.Tensor:
        """Sum over ``t = 0..T`` of the expected cost of the moment-matched state (differentiable
        with respect to the policy parameters)."""
        m0, s0 = initial_moments(self.initial, self.dtype, str(self.device))
        ms, ss = rollout_moments(self.model, self.policy, m0, s0, self.cfg.episode_steps)
        return sum(self.gcost.expected_state(ms[t], ss[t]) for t in range(ms.shape[0]))

    def _lbfgs(self, trial: int, start: int, trace: list[dict]) -> float:
        pc = self.cfg.pilco
        opt = torch.optim.LBFGS(
            self.policy.parameters(),
            lr=pc.lr,
            max_iter=pc.iterations,
            history_size=pc.history,
            line_search_fn="strong_wolfe",
        )

        def closure() -> torch.Tensor:
            opt.zero_grad(set_to_none=True)
            j = self.expected_cost()
            if not torch.isfinite(j):
                return j.detach()
            j.backward()
            entry = {
                "step": len(trace),
                "cost": float(j.detach()),
                "lr": pc.lr,
                "dropout": 0.0,
                "start": start,
            }
            trace.append(entry)
            self.events("optim_step", {"trial": trial, **entry})
            return j

        opt.step(closure)
        with torch.no_grad():
            return float(self.expected_cost())

    def _optimise(self, trial: int) -> None:
        t0 = self._start(trial, "policy")
        first = trial == self.cfg.exploration_trials
        if not first:
            self._load_policy(trial - 1)
        g = torch_generator(phase_seed(self.cfg.seed, trial, "policy"), self.device)
        trace: list[dict] = []
        best_cost, best_state, reinit, nonfinite = math.inf, None, 0, 0
        self.policy.train()
        for start in range(self.cfg.pilco.restarts + 1):
            if start > 0:
                self.policy.reinitialize(g)
                reinit += 1
            cost = self._lbfgs(trial, start, trace)
            if not math.isfinite(cost):
                nonfinite += 1
                log.warning("trial %d: PILCO start %d ended with a non-finite cost", trial, start)
            elif cost < best_cost:
                best_cost, best_state = cost, copy.deepcopy(self.policy.state_dict())
        if best_state is None:
            raise OptimisationError(
                f"trial {trial}: PILCO policy optimisation: the expected cost stayed non-finite "
                f"in all {self.cfg.pilco.restarts + 1} starts; nothing of this phase was written"
            )
        self.policy.load_state_dict(best_state)
        self.policy.eval()
        td = f"trial_{trial:03d}"
        oc = self.cfg.optim
        with torch.no_grad():
            m0, s0 = initial_moments(self.initial, self.dtype, str(self.device))
            ms, ss = rollout_moments(self.model, self.policy, m0, s0, self.cfg.episode_steps)
            x0 = self.initial.sample(oc.particles_saved, g, dtype=self.dtype, device=self.device)
            states, inputs = self.particle_rollout(
                self.model, self.policy, x0, self.cfg.episode_steps, g
            )
        self.run_dir.write_npz(
            f"{td}/particles.npz",
            states=states.cpu().numpy(),
            inputs=inputs.cpu().numpy(),
            mean=ms.cpu().numpy(),
            cov=ss.cpu().numpy(),
        )
        self.run_dir.write_jsonl(f"{td}/optim.jsonl", trace)
        self.run_dir.write_torch(f"{td}/policy.pt", self.policy.state_dict())
        self._finish(
            {
                "trial": trial,
                "phase": "policy",
                "seconds": time.perf_counter() - t0,
                "steps": len(trace),
                "cost": best_cost,
                "stop_reason": "lbfgs",
                "nan_resamples": nonfinite,
                "reinitialisations": reinit,
            }
        )
