"""MC-PILCO4PMS: MC-PILCO for partially measurable systems (positions measured, velocities
estimated).

Three differences from :class:`~mcpilco.algorithms.mcpilco.MCPILCO`, whose trial loop, run
directory and resume logic it keeps:

* **Execution.** The system runs behind the online estimator of ``[measurement]`` (as the base
  class does for any partially measured system): the policy acts on measured positions and
  filtered finite-difference velocities. ``data.npz`` stores that estimate as ``states``.
* **Model learning** uses :func:`mcpilco.measurement.offline_process` of each trial: zero-phase
  Butterworth filtering of the positions and central-difference velocities, first and last
  samples dropped.
* **Policy optimisation** propagates particles through :func:`pms_rollout`, which reproduces the
  online chain per particle: a noisy measurement of its positions, the finite difference, the
  low-pass filter state. The policy sees the estimate; the cost sees the particle state.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import torch

from mcpilco.algorithms.mcpilco import MCPILCO, Events
from mcpilco.config import ExperimentConfig
from mcpilco.measurement import MeasuredSystem, MeasurementModel, offline_process
from mcpilco.models.dynamics import DynamicsModel
from mcpilco.rollout import Noise, draw_noise, rollout
from mcpilco.runs import RunDir

log = logging.getLogger(__name__)


def pms_noise(
    model: DynamicsModel,
    policy: torch.nn.Module,
    measurement: MeasurementModel,
    particles: int,
    steps: int,
    generator: torch.Generator,
    dropout: float,
    sample: bool,
    like: torch.Tensor,
) -> tuple[torch.Tensor, Noise]:
    """Every random number of :func:`pms_rollout` in its order: the measurement noise
    ``[T+1, M, n_measured]`` (scaled; zeros without ``sample``), then those of
    :func:`mcpilco.rollout.draw_noise`."""
    opts = {"dtype": like.dtype, "device": like.device}
    nm = len(measurement.measured)
    noise = torch.randn((steps + 1, particles, nm), generator=generator, **opts)
    noise = noise * torch.as_tensor(measurement.noise_std, **opts)
    if not sample:
        noise = torch.zeros_like(noise)
    rest = draw_noise(model, policy, particles, steps, generator, dropout, sample, like)
    return noise, rest


def pms_rollout(
    model: DynamicsModel,
    policy: torch.nn.Module,
    x0: torch.Tensor,
    steps: int,
    generator: torch.Generator,
    measurement: MeasurementModel,
    dropout: float = 0.0,
    sample: bool = True,
    return_estimates: bool = False,
    fused: bool = True,
    noise: tuple[torch.Tensor, Noise] | None = None,
) -> tuple[torch.Tensor, ...]:
    """Propagate M particles with the online measurement chain in the loop.

    This is :func:`mcpilco.rollout.rollout` with the policy seeing the estimate (``observe``).
    Random numbers are drawn up front from ``generator``, in this order: the measurement noise
    ``[T+1, M, n_measured]`` (standard normal, scaled by ``measurement.noise_std``), the model
    noise ``[T, M, num_outputs]``, then the dropout masks. ``sample=False`` propagates
    the predictive mean and measures without noise.

    Args:
        model: A fitted dynamics model.
        policy: As for :func:`mcpilco.rollout.rollout`.
        x0: ``[M, dx]`` initial particles (true states).
        steps: Horizon T.
        generator: Source of every random number.
        measurement: Which components are measured, their noise, the online filter.
        dropout: Probability of dropping each basis activation.
        sample: ``False``: no model noise and no measurement noise.
        return_estimates: Also return the estimates the policy saw.
        fused: Take policy and model of each time step as one
            :class:`~mcpilco.rollout.FusedStep` node (policy on the estimate) where they
            qualify; same numbers as ``False``, which calls them separately.
        noise: The random numbers of :func:`pms_noise` for these particles (``generator``,
            ``dropout`` and ``sample`` are then not used; see :mod:`mcpilco.parallel`).

    Returns:
        ``states [T+1, M, dx]`` (true particle states, for the cost), ``inputs [T, M, du]``
        and, with ``return_estimates``, ``estimates [T+1, M, dx]``.
    """
    if noise is None:
        noise = pms_noise(
            model, policy, measurement, x0.shape[0], steps, generator, dropout, sample, x0
        )
    meas_noise, model_noise = noise
    meas = torch.tensor(measurement.measured, device=x0.device)
    est = measurement.estimator()
    xhs: list[torch.Tensor] = []

    def observe(t: int, x: torch.Tensor) -> torch.Tensor:
        z = x.index_select(-1, meas) + meas_noise[t]
        xhs.append(est.reset(z) if t == 0 else est.update(z))
        return xhs[-1]

    out = rollout(
        model,
        policy,
        x0,
        steps,
        generator,
        dropout,
        sample,
        fused=fused,
        observe=observe,
        noise=model_noise,
    )
    return (*out, torch.stack(xhs)) if return_estimates else out


class MCPILCO4PMS(MCPILCO):
    """MC-PILCO4PMS bound to a run directory (the interface of :class:`MCPILCO`).

    Raises:
        ValueError: when ``cfg.measurement`` leaves no velocity to estimate.
    """

    def __init__(self, cfg: ExperimentConfig, run: RunDir, events: Events | None = None) -> None:
        super().__init__(cfg, run, events)
        if not isinstance(self.system, MeasuredSystem) or not self.system.measurement.partial:
            raise ValueError(
                "measurement.measured: algorithm 'mcpilco4pms' needs unmeasured velocities"
            )
        self.measurement: MeasurementModel = self.system.measurement

    def trajectories(self, upto: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """Offline-processed (states, inputs) of trials ``0 .. upto-1``: filtered positions,
        central-difference velocities, first and last samples dropped."""
        out = []
        for k, (states, inputs) in enumerate(super().trajectories(upto)):
            try:
                out.append(offline_process(self.measurement, states, inputs))
            except ValueError as e:
                raise ValueError(f"trial {k}: {e}") from None
        return out

    def _pool_options(self) -> dict[str, Any] | None:
        return {"measurement": self.measurement}

    def particle_rollout(
        self,
        model: DynamicsModel,
        policy: torch.nn.Module,
        x0: torch.Tensor,
        steps: int,
        generator: torch.Generator,
        dropout: float = 0.0,
        sample: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:func:`pms_rollout` with this experiment's measurement model."""
        return pms_rollout(
            model, policy, x0, steps, generator, self.measurement, dropout=dropout, sample=sample
        )
