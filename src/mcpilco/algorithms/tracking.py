"""MC-PILCO for trajectory tracking (``algorithm = "mcpilco-tracking"``).

The system provides a reference: ``system.reference(times [T+1]) -> [T+1, dx]`` (e.g.
:class:`mcpilco.systems.UR5Arm`). Compared with :class:`~mcpilco.algorithms.MCPILCO`:

* the cost is ``trajectory`` (:func:`mcpilco.costs.trajectory_cost`, the saturating distance
  from the reference at every step); ``cost.params`` gives ``lengthscales`` (and ``angles``),
  the reference comes from the system;
* the policy is a :class:`mcpilco.policies.tracking.TrackingPolicy`, which sees the state and the
  tracking error ``r_t - x_t``;
* ``exploration = "pd"`` runs the system's PD controller (``system.pd_controller(steps)``) on
  the reference; the other explorations work as in MC-PILCO.
"""

from __future__ import annotations

import functools
import logging
from typing import Any

import numpy as np

from mcpilco.algorithms.mcpilco import MCPILCO, ConfiguredTask
from mcpilco.costs import Cost, cost_from_config
from mcpilco.errors import ConfigError
from mcpilco.policies.tracking import TrackingPolicy
from mcpilco.systems.base import Controller

log = logging.getLogger(__name__)


class ReferenceTracking(ConfiguredTask):
    """Tracking's task (a :class:`~mcpilco.algorithms.mcpilco.Task`): the ``trajectory`` cost
    bound to the system's reference, a :class:`~mcpilco.policies.tracking.TrackingPolicy` on
    it and the system's PD controller as ``exploration = "pd"`` (see the module docstring).

    Attributes:
        reference: ``[T+1, dx]`` reference states of one episode (``T = episode_steps``).

    Raises:
        ConfigError: for another cost, a ``cost.params.reference``, or a system without a
            reference trajectory.
    """

    def __init__(self, loop: MCPILCO) -> None:
        super().__init__(loop)
        cfg, system = loop.cfg, loop.system
        if cfg.cost.name != "trajectory":
            raise ConfigError(
                f"cost.name: algorithm 'mcpilco-tracking' uses cost 'trajectory', "
                f"not {cfg.cost.name!r}"
            )
        if "reference" in cfg.cost.params:
            raise ConfigError(
                "cost.params.reference: the reference comes from the system; remove it"
            )
        if not callable(getattr(system, "reference", None)):
            raise ConfigError(
                f"system.name: {cfg.system.name!r} has no reference trajectory "
                "(reference(times)); algorithm 'mcpilco-tracking' needs one"
            )
        times = system.dt * np.arange(cfg.episode_steps + 1)
        self.reference = np.asarray(system.reference(times), dtype=np.float64)

    def cost(self) -> Cost:
        params = {**self.loop.cfg.cost.params, "reference": self.reference.tolist()}
        return cost_from_config("trajectory", params, self.loop.spec)

    def policy(self, rbf: Any = TrackingPolicy, **extra: Any) -> Any:
        return super().policy(rbf, reference=self.reference, **extra)

    def exploration(self, trial: int) -> Controller:
        """``exploration = "pd"``: the system's PD controller on the reference; otherwise as
        in MC-PILCO."""
        lp = self.loop
        if lp.cfg.exploration != "pd":
            return super().exploration(trial)
        make_pd = getattr(lp.system, "pd_controller", None)
        if make_pd is None:
            raise ConfigError(
                f"exploration: system {lp.cfg.system.name!r} has no PD controller "
                "(pd_controller(steps)); choose another exploration"
            )
        return make_pd(lp.cfg.episode_steps)


TrackingMCPILCO = functools.partial(MCPILCO, task=ReferenceTracking)
"""MC-PILCO tracking the system's reference trajectory: the trial loop with the
:class:`ReferenceTracking` task."""
