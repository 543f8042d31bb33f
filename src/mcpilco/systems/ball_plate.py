"""Ball and plate: a ball rolls without slipping on a square plate that two servo motors tilt
about two perpendicular horizontal axes.

=====  =====  ===================================================  =======
index  name   meaning                                              unit
=====  =====  ===================================================  =======
0      x      ball position along the plate's first axis           m
1      y      ball position along the plate's second axis          m
2      a      plate tilt about the second axis (moves the ball in x)   rad
3      b      plate tilt about the first axis (moves the ball in y)    rad
4      dx     ball velocity along x                                m/s
5      dy     ball velocity along y                                m/s
6      da     tilt rate of ``a``                                   rad/s
7      db     tilt rate of ``b``                                   rad/s
=====  =====  ===================================================  =======

Input: ``u`` [2], the tilt rates ``(u_a, u_b)`` in rad/s commanded to the two servos, limited to
``[-u_max, u_max]`` (default 1.5 rad/s) and held constant over each sample (default 0.05 s). Each
servo's velocity loop is a first-order lag with time constant ``tau``.

Parameters (:class:`BallPlateParams`):

===================  ======  ================================================  ==========
field                symbol  meaning                                           default
===================  ======  ================================================  ==========
``inertia_ratio``    k       ball inertia ``J / (m r^2)`` (2/5: solid sphere)  0.4
``friction``         c       viscous rolling resistance per unit mass          0.05 1/s
``tau``              tau     servo velocity-loop time constant                 0.05 s
``half_width``       w       half side of the square plate                     0.15 m
``g``                g       gravity                                           9.81 m/s^2
===================  ======  ================================================  ==========

Equations of motion (the usual ball-and-plate model from the Lagrangian of a ball rolling on a
rotating plate, spin about the plate normal neglected; ball mass and radius cancel)::

    (1 + k) ddx = x da^2 + y da db - g sin a - (1 + k) c dx
    (1 + k) ddy = y db^2 + x da db - g sin b - (1 + k) c dy
    dda = (u_a - da) / tau
    ddb = (u_b - db) / tau

With the plate at rest (``da = db = 0``, ``u = 0``) and ``c = 0`` the energy per unit ball mass
``(1 + k) (dx^2 + dy^2) / 2 + g (x sin a + y sin b)`` is conserved (:func:`ball_plate_energy`).
The plate tilts are not listed as angles in the state spec: they stay small and never wrap, so
models and policies see them directly (a sin/cos pair would add a near-constant cosine).

Task: the ball starts at rest away from the centre on a level plate and has to be brought to the
centre and held there without leaving the plate (:func:`ball_plate_success`). The figures are of
a table-top rig (30 cm plate, a steel or glass ball of a few centimetres); they are not taken
from a particular product.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mcpilco.spec import StateSpec
from mcpilco.systems.base import ODEPlant, PlantDefaults, final_window

BALL_PLATE_SPEC = StateSpec(
    names=("x", "y", "a", "b", "dx", "dy", "da", "db"),
    positions=(0, 1, 2, 3),
    velocities=(4, 5, 6, 7),
)


@dataclass(frozen=True)
class BallPlateParams:
    """Physical parameters of the ball and plate (SI units; see the module docstring table).

    Attributes:
        inertia_ratio: Ball inertia over ``m r^2`` (0.4 for a solid sphere, 2/3 for a shell).
        friction: Viscous rolling resistance per unit mass c (1/s).
        tau: Servo velocity-loop time constant (s).
        half_width: Half side of the square plate (m); the success criterion's plate edge.
        g: Gravity (m/s^2).
    """

    inertia_ratio: float = 0.4
    friction: float = 0.05
    tau: float = 0.05
    half_width: float = 0.15
    g: float = 9.81

    def __post_init__(self) -> None:
        for name in ("tau", "half_width"):
            if not getattr(self, name) > 0:
                raise ValueError(
                    f"BallPlateParams.{name} must be positive, got {getattr(self, name)}"
                )
        for name in ("inertia_ratio", "friction"):
            if getattr(self, name) < 0:
                raise ValueError(f"BallPlateParams.{name} must be >= 0, got {getattr(self, name)}")


def ball_plate_dynamics(x: np.ndarray, u: np.ndarray, params: BallPlateParams) -> np.ndarray:
    """Continuous-time ball-and-plate dynamics.

    Args:
        x: ``[..., 8]`` states ``[x, y, a, b, dx, dy, da, db]``.
        u: ``[..., 2]`` commanded tilt rates (rad/s).
        params: Physical parameters.

    Returns:
        ``[..., 8]`` time derivatives ``[dx, dy, da, db, ddx, ddy, dda, ddb]``.
    """
    p = params
    inv_mass = 1.0 / (1.0 + p.inertia_ratio)
    if x.ndim == 1:  # scalar fast path (same formula)
        px, py, a, b, dx, dy, da, db = (float(v) for v in x)
        ua, ub = float(u[0]), float(u[1])
        sa, sb = math.sin(a), math.sin(b)
    else:
        px, py, a, b, dx, dy, da, db = (x[..., i] for i in range(8))
        ua, ub = u[..., 0], u[..., 1]
        sa, sb = np.sin(a), np.sin(b)
    ddx = inv_mass * (px * da * da + py * da * db - p.g * sa) - p.friction * dx
    ddy = inv_mass * (py * db * db + px * da * db - p.g * sb) - p.friction * dy
    dda = (ua - da) / p.tau
    ddb = (ub - db) / p.tau
    if x.ndim == 1:
        return np.array([dx, dy, da, db, ddx, ddy, dda, ddb])
    return np.stack(np.broadcast_arrays(dx, dy, da, db, ddx, ddy, dda, ddb), axis=-1)


def ball_plate_energy(x: np.ndarray, params: BallPlateParams) -> np.ndarray:
    """Ball energy per unit mass ``[...]`` (J/kg) of states ``[..., 8]`` on a plate at rest."""
    px, py, a, b, dx, dy = (x[..., i] for i in range(6))
    kinetic = 0.5 * (1.0 + params.inertia_ratio) * (dx**2 + dy**2)
    return kinetic + params.g * (px * np.sin(a) + py * np.sin(b))


class BallPlate(ODEPlant):
    """Ball-and-plate plant (see the module docstring for equations and parameters).

    Args:
        params: Physical parameters.
        dt: Sampling time (s; default 0.05).
        u_max: Bound of both commanded tilt rates (rad/s; default 1.5).
        noise_std: Measurement noise std, scalar or ``[8]`` (default 2 mm / 2 mrad on every
            component, a camera-and-encoder figure).
        x0_mean: Mean initial state, scalar or ``[8]`` (default: ball at rest at (0.1, 0.1) m on
            the level plate).
        x0_std: Initial state std, scalar or ``[8]`` (default 0.005).
        substeps: RK4 steps per sample (default 20: global error below 3e-7 on a 3 s trajectory of
            random inputs, checked in the tests).
    """

    plant_spec = BALL_PLATE_SPEC
    plant_dynamics = staticmethod(ball_plate_dynamics)
    plant_params = BallPlateParams
    plant_inputs = 2
    plant_defaults = PlantDefaults(
        dt=0.05,
        u_max=1.5,
        noise_std=0.002,
        substeps=20,
        x0_mean=(0.1, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        x0_std=0.005,
    )


def ball_plate_success(
    true_states: np.ndarray,
    dt: float,
    last_seconds: float = 1.0,
    pos_tol: float = 0.02,
    half_width: float = BallPlateParams.half_width,
) -> bool:
    """Whether the ball ends at the centre without ever leaving the plate.

    True when every sample in the last ``last_seconds`` (the same window as
    :func:`mcpilco.systems.cartpole.cartpole_success`) has the ball within ``pos_tol`` of the
    centre, and no sample of the whole trajectory has ``|x|`` or ``|y|`` beyond ``half_width``.

    Args:
        true_states: ``[T+1, 8]`` noiseless states.
        dt: Sampling time (s).
        last_seconds: Length of the final window (s).
        pos_tol: Distance to the centre allowed at the end (m).
        half_width: Half side of the plate (m); the default is that of :class:`BallPlateParams`.
            The trial loop passes the configured ``system.params.half_width`` (through
            :func:`mcpilco.systems.success_fn`).
    """
    x = np.asarray(true_states, dtype=np.float64)
    tail = final_window(true_states, dt, last_seconds, 8, "ball_plate_success")
    on_plate = np.all(np.abs(x[:, :2]) <= half_width)
    centred = np.all(np.hypot(tail[:, 0], tail[:, 1]) < pos_tol)
    return bool(on_plate and centred)
