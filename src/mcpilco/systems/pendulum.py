"""Torque-limited point-mass pendulum with viscous friction.

=====  =========  ========================================  ======
index  name       meaning                                   unit
=====  =========  ========================================  ======
0      theta      angle, 0 hanging down, pi upright         rad
1      dtheta     angular velocity                          rad/s
=====  =========  ========================================  ======

Input: ``u`` [1], the torque at the pivot in N m, limited to ``[-u_max, u_max]``. The default
bound (5 N m) is about half of ``m g l`` (9.81 N m): the pendulum cannot be lifted directly and
has to be swung up (energy pumping reaches the top in about 2.5 s).

Parameters (:class:`PendulumParams`): ``mass`` (m, 1 kg, concentrated at the tip), ``length``
(l, 1 m), viscous friction ``friction`` (b, 0.1 N m s/rad), gravity ``g`` (9.81 m/s^2).

Equation of motion::

    m l^2 ddtheta = u - b dtheta - m g l sin(theta)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mcpilco.spec import StateSpec
from mcpilco.systems.base import ODEPlant, PlantDefaults, final_window
from mcpilco.systems.cartpole import angular_distance

PENDULUM_SPEC = StateSpec(names=("theta", "dtheta"), angles=(0,), positions=(0,), velocities=(1,))


@dataclass(frozen=True)
class PendulumParams:
    """Physical parameters of the pendulum (SI units).

    Attributes:
        mass: Point mass m at the tip (kg).
        length: Rod length l (m), massless.
        friction: Viscous friction b at the pivot (N m s/rad).
        g: Gravity (m/s^2).
        inertia: Derived, ``m l^2``.
    """

    mass: float = 1.0
    length: float = 1.0
    friction: float = 0.1
    g: float = 9.81
    inertia: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("mass", "length"):
            if not getattr(self, name) > 0:
                raise ValueError(
                    f"PendulumParams.{name} must be positive, got {getattr(self, name)}"
                )
        if self.friction < 0:
            raise ValueError(f"PendulumParams.friction must be >= 0, got {self.friction}")
        object.__setattr__(self, "inertia", self.mass * self.length**2)


def pendulum_dynamics(x: np.ndarray, u: np.ndarray, params: PendulumParams) -> np.ndarray:
    """Continuous-time pendulum dynamics.

    Args:
        x: ``[..., 2]`` states ``[theta, dtheta]``.
        u: ``[..., 1]`` torques (N m).
        params: Physical parameters.

    Returns:
        ``[..., 2]`` time derivatives ``[dtheta, ddtheta]``.
    """
    mgl = params.mass * params.g * params.length
    if x.ndim == 1:  # scalar fast path (same formula)
        th, dth = float(x[0]), float(x[1])
        ddth = (float(u[0]) - params.friction * dth - mgl * math.sin(th)) / params.inertia
        return np.array([dth, ddth])
    th, dth = x[..., 0], x[..., 1]
    ddth = (u[..., 0] - params.friction * dth - mgl * np.sin(th)) / params.inertia
    return np.stack(np.broadcast_arrays(dth, ddth), axis=-1)


def pendulum_energy(x: np.ndarray, params: PendulumParams) -> np.ndarray:
    """Mechanical energy ``[...]`` (J) of states ``[..., 2]``; zero potential at the pivot."""
    th, dth = x[..., 0], x[..., 1]
    return 0.5 * params.inertia * dth**2 - params.mass * params.g * params.length * np.cos(th)


class Pendulum(ODEPlant):
    """Pendulum swing-up plant (see the module docstring).

    Args:
        params: Physical parameters.
        dt: Sampling time (s; default 0.05).
        u_max: Torque bound (N m; default 5).
        noise_std: Measurement noise std, scalar or ``[2]`` (default 0.01).
        x0_mean: Mean initial state, scalar or ``[2]`` (default: at rest, hanging down).
        x0_std: Initial state std, scalar or ``[2]`` (default 0.01).
        substeps: RK4 steps per sample (default 10).
    """

    plant_spec = PENDULUM_SPEC
    plant_dynamics = staticmethod(pendulum_dynamics)
    plant_params = PendulumParams
    plant_defaults = PlantDefaults(dt=0.05, u_max=5.0, noise_std=0.01, substeps=10)


def pendulum_success(
    true_states: np.ndarray, dt: float, last_seconds: float = 1.0, angle_tol: float = 0.1
) -> bool:
    """Whether every sample in the last ``last_seconds`` is within ``angle_tol`` of upright.

    Same window as :func:`mcpilco.systems.cartpole.cartpole_success`.

    Args:
        true_states: ``[T+1, 2]`` noiseless states.
        dt: Sampling time (s).
        last_seconds: Length of the final window (s).
        angle_tol: Angle tolerance (rad).
    """
    tail = final_window(true_states, dt, last_seconds, 2, "pendulum_success")
    return bool(np.all(angular_distance(tail[:, 0], np.pi) < angle_tol))
