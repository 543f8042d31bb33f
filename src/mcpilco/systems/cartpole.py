"""Cart-pole: a uniform rod on a cart with viscous friction, driven by a horizontal force.

=====  =========  ========================================  ======
index  name       meaning                                   unit
=====  =========  ========================================  ======
0      p          cart position                             m
1      theta      pole angle, 0 hanging down, pi upright    rad
2      dp         cart velocity                             m/s
3      dtheta     pole angular velocity                     rad/s
=====  =========  ========================================  ======

Input: ``u`` [1], the horizontal force on the cart in N, limited to ``[-u_max, u_max]``
(default 10 N) and held constant over each sample (default 0.05 s).

Parameters (:class:`CartPoleParams`): cart mass ``m_cart`` (M, 0.5 kg), pole mass ``m_pole``
(m, 0.5 kg), pole length ``length`` (l, 0.5 m; the pole is a uniform rod pivoting at one end),
viscous friction coefficient on the cart ``friction`` (b, 0.1 N s/m), gravity ``g`` (9.81 m/s^2).

Equations of motion (the standard PILCO cart-pole)::

    ddp     = (2 m l dtheta^2 sin th + 3 m g sin th cos th + 4 u - 4 b dp)
              / (4 (M + m) - 3 m cos^2 th)
    ddtheta = (-3 m l dtheta^2 sin th cos th - 6 (M + m) g sin th - 6 (u - b dp) cos th)
              / (4 l (M + m) - 3 m l cos^2 th)

They follow from the Lagrangian with total energy
``E = (M+m) dp^2 / 2 + m l dp dtheta cos th / 2 + m l^2 dtheta^2 / 6 - m g l cos th / 2``
(see :func:`cartpole_energy`), which is conserved when ``u = 0`` and ``b = 0``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mcpilco.spec import StateSpec
from mcpilco.systems.base import ODEPlant, PlantDefaults, final_window, sin_cos, stack_last

CARTPOLE_SPEC = StateSpec(
    names=("p", "theta", "dp", "dtheta"), angles=(1,), positions=(0, 1), velocities=(2, 3)
)


@dataclass(frozen=True)
class CartPoleParams:
    """Physical parameters of the cart-pole (SI units).

    Attributes:
        m_cart: Cart mass M (kg).
        m_pole: Pole mass m (kg).
        length: Pole length l (m), a uniform rod pivoting at one end.
        friction: Viscous friction b on the cart (N s/m).
        g: Gravity (m/s^2).
        total_mass: Derived, ``M + m``.
    """

    m_cart: float = 0.5
    m_pole: float = 0.5
    length: float = 0.5
    friction: float = 0.1
    g: float = 9.81
    total_mass: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("m_cart", "m_pole", "length"):
            if not getattr(self, name) > 0:
                raise ValueError(
                    f"CartPoleParams.{name} must be positive, got {getattr(self, name)}"
                )
        if self.friction < 0:
            raise ValueError(f"CartPoleParams.friction must be >= 0, got {self.friction}")
        object.__setattr__(self, "total_mass", self.m_cart + self.m_pole)


def cartpole_dynamics(x: np.ndarray, u: np.ndarray, params: CartPoleParams) -> np.ndarray:
    """Continuous-time cart-pole dynamics.

    Args:
        x: ``[..., 4]`` states ``[p, theta, dp, dtheta]`` (numpy, or torch for a
            differentiable batch).
        u: ``[..., 1]`` forces (N).
        params: Physical parameters.

    Returns:
        ``[..., 4]`` time derivatives ``[dp, dtheta, ddp, ddtheta]``.
    """
    m, l, b, g, mt = params.m_pole, params.length, params.friction, params.g, params.total_mass
    single = x.ndim == 1 and isinstance(x, np.ndarray)
    if single:  # scalar fast path (same formula): the simulator's hot loop
        th, dp, dth, f = float(x[1]), float(x[2]), float(x[3]), float(u[0])
        s, c = math.sin(th), math.cos(th)
    else:
        th, dp, dth, f = x[..., 1], x[..., 2], x[..., 3], u[..., 0]
        s, c = sin_cos(th)
    den = 4.0 * mt - 3.0 * m * c * c
    ddp = (2.0 * m * l * dth * dth * s + 3.0 * m * g * s * c + 4.0 * f - 4.0 * b * dp) / den
    ddth = (-3.0 * m * l * dth * dth * s * c - 6.0 * mt * g * s - 6.0 * (f - b * dp) * c) / (
        l * den
    )
    if single:
        return np.array([dp, dth, ddp, ddth])
    return stack_last((dp, dth, ddp, ddth))


def cartpole_energy(x: np.ndarray, params: CartPoleParams) -> np.ndarray:
    """Total mechanical energy ``[...]`` (J) of states ``[..., 4]``; zero potential at the pivot."""
    m, l, g, mt = params.m_pole, params.length, params.g, params.total_mass
    th, dp, dth = x[..., 1], x[..., 2], x[..., 3]
    kinetic = 0.5 * mt * dp**2 + 0.5 * m * l * dp * dth * np.cos(th) + m * l**2 * dth**2 / 6.0
    return kinetic - 0.5 * m * g * l * np.cos(th)


class CartPole(ODEPlant):
    """The reference cart-pole swing-up plant (see the module docstring for the equations).

    Args:
        params: Physical parameters.
        dt: Sampling time (s; default 0.05).
        u_max: Force bound (N; default 10).
        noise_std: Measurement noise std, scalar or ``[4]`` (default 0.01).
        x0_mean: Mean initial state, scalar or ``[4]`` (default: at rest, pole down).
        x0_std: Initial state std, scalar or ``[4]`` (default 0.01, i.e. variance 1e-4).
        substeps: RK4 steps per sample (default 30). 30 keeps the global integration error on a 3 s
            trajectory with random inputs in [-10, 10] N near 2e-7 (20 steps: up to about 1e-6);
            one 60-step episode takes about 20 ms on one core.
    """

    plant_spec = CARTPOLE_SPEC
    plant_dynamics = staticmethod(cartpole_dynamics)
    plant_params = CartPoleParams
    plant_defaults = PlantDefaults(dt=0.05, u_max=10.0, noise_std=0.01, substeps=30)


def angular_distance(theta: np.ndarray, target: float) -> np.ndarray:
    """Shortest distance on the circle between angles ``theta`` and ``target``, in ``[0, pi]``."""
    return np.abs(np.mod(np.asarray(theta, dtype=np.float64) - target + np.pi, 2 * np.pi) - np.pi)


def cartpole_success(
    true_states: np.ndarray,
    dt: float,
    last_seconds: float = 1.0,
    angle_tol: float = 0.1,
    pos_tol: float = 0.1,
) -> bool:
    """Whether a cart-pole trajectory ends swung up and centred.

    True when every sample in the last ``last_seconds`` (the ``round(last_seconds/dt) + 1``
    samples with time in ``[t_end - last_seconds, t_end]``) has angular distance to pi below
    ``angle_tol`` (any multiple of 2 pi counts as the same angle) and ``|p| < pos_tol``.

    Args:
        true_states: ``[T+1, 4]`` noiseless states.
        dt: Sampling time (s).
        last_seconds: Length of the final window (s).
        angle_tol: Angle tolerance (rad).
        pos_tol: Cart position tolerance (m).
    """
    tail = final_window(true_states, dt, last_seconds, 4, "cartpole_success")
    ok = (angular_distance(tail[:, 1], np.pi) < angle_tol) & (np.abs(tail[:, 0]) < pos_tol)
    return bool(np.all(ok))


def cartpole_tip_success(
    true_states: np.ndarray,
    dt: float,
    last_seconds: float = 1.0,
    tip_tol: float = 0.1,
    length: float = 0.5,
) -> bool:
    """Whether the pole tip ends held at its upright position above the origin, the target of
    the ``cartpole-tip`` cost (PILCO's and Black-DROPS's own cart-pole task).

    True when every sample in the last ``last_seconds`` has the tip within ``tip_tol`` of
    ``(0, l)``: ``(p + l sin theta)^2 + (l cos theta + l)^2 < tip_tol^2``. A tilted pole over a
    shifted cart can meet it (for example 0.15 rad off upright with the cart 0.07 m to the
    side), which :func:`cartpole_success` does not accept.

    Args:
        true_states: ``[T+1, 4]`` noiseless states.
        dt: Sampling time (s).
        last_seconds: Length of the final window (s).
        tip_tol: Tolerance of the tip's distance (m).
        length: Pole length ``l`` (m); bound to ``system.params.length``.
    """
    tail = final_window(true_states, dt, last_seconds, 4, "cartpole_tip_success")
    dx = tail[:, 0] + length * np.sin(tail[:, 1])
    dy = length * (np.cos(tail[:, 1]) + 1.0)
    return bool(np.all(dx * dx + dy * dy < tip_tol**2))
