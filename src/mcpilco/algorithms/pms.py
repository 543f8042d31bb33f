"""MC-PILCO4PMS: MC-PILCO for partially measurable systems (positions measured, velocities
estimated).

The trial loop of :class:`~mcpilco.algorithms.mcpilco.MCPILCO` with another measurement chain
(:class:`FilteredMeasurement`), which makes three differences:

* **Execution.** The system runs behind the online estimator of ``[measurement]`` (as the base
  class does for any partially measured system): the policy acts on measured positions and
  filtered finite-difference velocities. ``data.npz`` stores that estimate as ``states``.
* **Model learning** uses :func:`mcpilco.measurement.offline_process` of each trial: zero-phase
  Butterworth filtering of the positions and central-difference velocities, first and last
  samples dropped.
* **Policy optimisation** propagates particles through :func:`mcpilco.rollout.pms_rollout`,
  which reproduces the online chain per particle: a noisy measurement of its positions, the
  finite difference, the low-pass filter state. The policy sees the estimate; the cost sees
  the particle state.
"""

from __future__ import annotations

import functools
import logging
from typing import Any

import numpy as np

from mcpilco.algorithms.mcpilco import MCPILCO
from mcpilco.measurement import MeasuredSystem, MeasurementModel, offline_process
from mcpilco.rollout import pms_rollout

log = logging.getLogger(__name__)


class FilteredMeasurement:
    """MC-PILCO4PMS's measurement chain (a :class:`~mcpilco.algorithms.mcpilco.MeasurementChain`):
    the model learns from offline-processed trials, and every particle runs the online chain.

    Raises:
        ValueError: when ``cfg.measurement`` leaves no velocity to estimate.
    """

    def __init__(self, loop: MCPILCO) -> None:
        self.loop = loop
        if not isinstance(loop.system, MeasuredSystem) or not loop.system.measurement.partial:
            raise ValueError(
                "measurement.measured: algorithm 'mcpilco4pms' needs unmeasured velocities"
            )
        self.measurement: MeasurementModel = loop.system.measurement
        self.rollout = functools.partial(
            pms_rollout, measurement=self.measurement, kernel=loop.cfg.optim.kernel
        )

    def process(
        self, trial: int, states: np.ndarray, inputs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Filtered positions, central-difference velocities, first and last samples dropped
        (:func:`mcpilco.measurement.offline_process`)."""
        try:
            return offline_process(self.measurement, states, inputs)
        except ValueError as e:
            raise ValueError(f"trial {trial}: {e}") from None

    def pool_options(self) -> dict[str, Any] | None:
        return {"measurement": self.measurement}


MCPILCO4PMS = functools.partial(MCPILCO, chain=FilteredMeasurement)
"""MC-PILCO4PMS bound to a run directory (the arguments of :class:`MCPILCO`): the trial loop
with :class:`FilteredMeasurement` as its measurement chain."""
