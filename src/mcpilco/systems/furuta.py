"""Furuta pendulum (rotary inverted pendulum): a motor turns a horizontal arm about a vertical axis,
and a pendulum swings freely at the arm's tip in the plane perpendicular to the arm.

=====  =========  ==============================================  ======
index  name       meaning                                         unit
=====  =========  ==============================================  ======
0      theta      arm angle about the vertical axis               rad
1      alpha      pendulum angle, 0 hanging down, pi upright      rad
2      dtheta     arm angular velocity                            rad/s
3      dalpha     pendulum angular velocity                       rad/s
=====  =========  ==============================================  ======

Input: ``u`` [1], the DC motor voltage in V, limited to ``[-u_max, u_max]`` (default 5 V) and held
constant over each sample (default 0.025 s). The motor torque on the arm is
``tau = k_t (u - k_m dtheta) / R`` (armature inductance neglected; back-EMF included).

Parameters (:class:`FurutaParams`, SI units). The masses, lengths and motor constants are the
published data-sheet figures of a Quanser QUBE-Servo 2 rotary pendulum (rotary arm 0.095 kg,
0.085 m; pendulum link 0.024 kg, 0.129 m; terminal resistance 8.4 Ohm; torque and back-EMF
constants 0.042). The two viscous damping coefficients are small assumed values, not identified
figures. Both links are modelled as thin uniform rods, the arm pivoting at one end on the motor
axis, the pendulum pivoting at one end on the arm's tip:

================  ======  =============================================  ============
field             symbol  meaning                                        default
================  ======  =============================================  ============
``m_arm``         m_r     arm mass                                       0.095 kg
``l_arm``         L_r     arm length (motor axis to pendulum pivot)      0.085 m
``m_pend``        m_p     pendulum mass                                  0.024 kg
``l_pend``        L_p     pendulum length                                0.129 m
``b_arm``         b_r     viscous damping of the arm                     5e-4 N m s/rad
``b_pend``        b_p     viscous damping of the pendulum                3e-5 N m s/rad
``resistance``    R       motor terminal resistance                      8.4 Ohm
``k_t``           k_t     motor torque constant                          0.042 N m/A
``k_m``           k_m     motor back-EMF constant                        0.042 V s/rad
``g``             g       gravity                                        9.81 m/s^2
``arm_inertia``   J_r     arm inertia about the motor axis (optional)    m_r L_r^2 / 3
================  ======  =============================================  ============

Derived: ``J_r = m_r L_r^2 / 3`` (arm about the motor axis, unless ``arm_inertia`` is given),
``J_p = m_p L_p^2 / 3`` (pendulum about its pivot), ``l = L_p / 2`` (pendulum centre of mass).
With ``s = sin alpha``, ``c = cos alpha`` the equations of motion (Lagrange) are::

    (J_r + m_p L_r^2 + J_p s^2) ddtheta + m_p L_r l c ddalpha
        = tau - b_r dtheta - 2 J_p s c dtheta dalpha + m_p L_r l s dalpha^2
    m_p L_r l c ddtheta + J_p ddalpha
        = -b_p dalpha + J_p s c dtheta^2 - m_p g l s

from the kinetic energy
``T = (J_r + m_p L_r^2 + J_p s^2) dtheta^2 / 2 + m_p L_r l c dtheta dalpha + J_p dalpha^2 / 2``
and the potential ``V = -m_p g l c`` (see :func:`furuta_energy`; ``T + V`` is conserved when
``u = 0``, ``k_m = 0`` and both dampings are zero).

Task: swing the pendulum up from hanging at rest and balance it with the arm near ``theta = 0``.
At 5 V the stall torque (0.025 N m) accelerates the arm at about 60 rad/s^2, which drives the
pendulum about half as hard as gravity does (114 rad/s^2 at the horizontal): it is pumped up in
swings (a bang-bang rule, ``u = -5 sign((E_up - E) dalpha cos alpha)``, brings the total energy
from hanging at rest to the upright value in about 1 s, the arm turning more than a full circle).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mcpilco.spec import StateSpec
from mcpilco.systems.base import ODEPlant, PlantDefaults, final_window, sin_cos, stack_last
from mcpilco.systems.cartpole import angular_distance

FURUTA_SPEC = StateSpec(
    names=("theta", "alpha", "dtheta", "dalpha"),
    angles=(0, 1),
    positions=(0, 1),
    velocities=(2, 3),
)


@dataclass(frozen=True)
class FurutaParams:
    """Physical parameters of the Furuta pendulum (SI units; see the module docstring table).

    Attributes:
        m_arm: Arm mass m_r (kg).
        l_arm: Arm length L_r (m).
        m_pend: Pendulum mass m_p (kg).
        l_pend: Pendulum length L_p (m).
        b_arm: Viscous damping of the arm b_r (N m s/rad).
        b_pend: Viscous damping of the pendulum b_p (N m s/rad).
        resistance: Motor terminal resistance R (Ohm).
        k_t: Motor torque constant (N m/A).
        k_m: Motor back-EMF constant (V s/rad); 0 turns the input into a pure torque source
            scaled by ``k_t / R``.
        g: Gravity (m/s^2).
        arm_inertia: The arm's own moment of inertia about the motor axis (kg m^2); ``None``
            (default) takes the thin rod turning about one end, ``m_r L_r^2 / 3``. Quanser's
            QUBE-Servo 2 scripts use ``m_r L_r^2 / 12``.
        j_arm: Derived, ``arm_inertia`` or ``m_r L_r^2 / 3``.
        j_pend: Derived, ``m_p L_p^2 / 3``.
        l_com: Derived, ``L_p / 2``.
    """

    m_arm: float = 0.095
    l_arm: float = 0.085
    m_pend: float = 0.024
    l_pend: float = 0.129
    b_arm: float = 5e-4
    b_pend: float = 3e-5
    resistance: float = 8.4
    k_t: float = 0.042
    k_m: float = 0.042
    g: float = 9.81
    arm_inertia: float | None = None
    j_arm: float = field(init=False, repr=False)
    j_pend: float = field(init=False, repr=False)
    l_com: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("m_arm", "l_arm", "m_pend", "l_pend", "resistance", "k_t"):
            if not getattr(self, name) > 0:
                raise ValueError(f"FurutaParams.{name} must be positive, got {getattr(self, name)}")
        for name in ("b_arm", "b_pend", "k_m"):
            if getattr(self, name) < 0:
                raise ValueError(f"FurutaParams.{name} must be >= 0, got {getattr(self, name)}")
        if self.arm_inertia is not None and not self.arm_inertia > 0:
            raise ValueError(f"FurutaParams.arm_inertia must be positive, got {self.arm_inertia}")
        j_arm = self.m_arm * self.l_arm**2 / 3.0 if self.arm_inertia is None else self.arm_inertia
        object.__setattr__(self, "j_arm", float(j_arm))
        object.__setattr__(self, "j_pend", self.m_pend * self.l_pend**2 / 3.0)
        object.__setattr__(self, "l_com", self.l_pend / 2.0)


def furuta_dynamics(x: np.ndarray, u: np.ndarray, params: FurutaParams) -> np.ndarray:
    """Continuous-time Furuta pendulum dynamics.

    Args:
        x: ``[..., 4]`` states ``[theta, alpha, dtheta, dalpha]`` (numpy, or torch for a
            differentiable batch).
        u: ``[..., 1]`` motor voltages (V).
        params: Physical parameters.

    Returns:
        ``[..., 4]`` time derivatives ``[dtheta, dalpha, ddtheta, ddalpha]``.
    """
    p = params
    single = x.ndim == 1 and isinstance(x, np.ndarray)
    if single:  # scalar fast path (same formula): the simulator's hot loop
        al, dth, dal, v = float(x[1]), float(x[2]), float(x[3]), float(u[0])
        s, c = math.sin(al), math.cos(al)
    else:
        al, dth, dal, v = x[..., 1], x[..., 2], x[..., 3], u[..., 0]
        s, c = sin_cos(al)
    coupling = p.m_pend * p.l_arm * p.l_com
    m11 = p.j_arm + p.m_pend * p.l_arm**2 + p.j_pend * s * s
    m12 = coupling * c
    m22 = p.j_pend
    tau = p.k_t * (v - p.k_m * dth) / p.resistance
    r1 = tau - p.b_arm * dth - 2.0 * p.j_pend * s * c * dth * dal + coupling * s * dal * dal
    r2 = -p.b_pend * dal + p.j_pend * s * c * dth * dth - p.m_pend * p.g * p.l_com * s
    det = m11 * m22 - m12 * m12
    ddth = (m22 * r1 - m12 * r2) / det
    ddal = (m11 * r2 - m12 * r1) / det
    if single:
        return np.array([dth, dal, ddth, ddal])
    return stack_last((dth, dal, ddth, ddal))


def furuta_energy(x: np.ndarray, params: FurutaParams) -> np.ndarray:
    """Mechanical energy ``[...]`` (J) of states ``[..., 4]``; zero potential at pivot height."""
    p = params
    al, dth, dal = x[..., 1], x[..., 2], x[..., 3]
    s, c = np.sin(al), np.cos(al)
    m11 = p.j_arm + p.m_pend * p.l_arm**2 + p.j_pend * s * s
    kinetic = 0.5 * m11 * dth**2 + p.m_pend * p.l_arm * p.l_com * c * dth * dal
    kinetic = kinetic + 0.5 * p.j_pend * dal**2
    return kinetic - p.m_pend * p.g * p.l_com * c


class Furuta(ODEPlant):
    """Furuta pendulum swing-up plant (see the module docstring for equations and parameters).

    Args:
        params: Physical parameters.
        dt: Sampling time (s; default 0.025).
        u_max: Voltage bound (V; default 5).
        noise_std: Measurement noise std, scalar or ``[4]`` (default 0.005).
        x0_mean: Mean initial state, scalar or ``[4]`` (default: at rest, pendulum down).
        x0_std: Initial state std, scalar or ``[4]`` (default 0.01).
        substeps: RK4 steps per sample (default 20: the error of a 3 s trajectory with random
            inputs stays below 1e-7 against a tight-tolerance reference, checked in the tests).
    """

    plant_spec = FURUTA_SPEC
    plant_dynamics = staticmethod(furuta_dynamics)
    plant_params = FurutaParams
    plant_defaults = PlantDefaults(dt=0.025, u_max=5.0, noise_std=0.005, substeps=20)


def furuta_success(
    true_states: np.ndarray,
    dt: float,
    last_seconds: float = 1.0,
    angle_tol: float = 0.1,
    arm_tol: float = 1.0,
) -> bool:
    """Whether a Furuta trajectory ends with the pendulum balanced upright.

    True when every sample in the last ``last_seconds`` (the same window as
    :func:`mcpilco.systems.cartpole.cartpole_success`) has the pendulum angle within
    ``angle_tol`` of pi (any multiple of 2 pi counts as the same angle) and the raw arm angle
    within ``arm_tol`` of 0 (not wrapped: an arm that winds its cable round counts as a failure).

    Args:
        true_states: ``[T+1, 4]`` noiseless states.
        dt: Sampling time (s).
        last_seconds: Length of the final window (s).
        angle_tol: Pendulum angle tolerance (rad).
        arm_tol: Arm angle tolerance (rad).
    """
    tail = final_window(true_states, dt, last_seconds, 4, "furuta_success")
    ok = (angular_distance(tail[:, 1], np.pi) < angle_tol) & (np.abs(tail[:, 0]) < arm_tol)
    return bool(np.all(ok))
