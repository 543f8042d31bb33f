"""A success criterion declared in the config: ``success = "state"`` with ``[success_params]``.

Every sample of the final ``window`` seconds must lie within ``tolerances`` of ``target``, per
named state component; angle components (the state description's ``angles``) are compared on
the circle, so any whole number of turns counts as the same angle.

Example:
    >>> import numpy as np
    >>> from mcpilco.spec import StateSpec
    >>> spec = StateSpec(("theta", "dtheta"), angles=(0,), positions=(0,), velocities=(1,))
    >>> x = np.zeros((41, 2)); x[:, 0] = 2 * np.pi + 0.01
    >>> state_success(x, 0.05, target={"theta": 0.0}, tolerances={"theta": 0.1}, spec=spec)
    True
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mcpilco.systems.base import final_window


def _table(field: str, value: Any, names: tuple[str, ...]) -> dict[str, float]:
    if not isinstance(value, dict):
        raise ValueError(f"{field}: expected a table of state name = number, got {value!r}")
    for k, v in value.items():
        if k not in names:
            raise ValueError(f"{field}.{k}: not a state component; the state is {list(names)}")
        if isinstance(v, bool) or not isinstance(v, int | float) or math.isnan(v):
            raise ValueError(f"{field}.{k}: expected a number, got {v!r}")
    return {k: float(v) for k, v in value.items()}


def check_state_success(
    spec: Any,
    target: Any = None,
    tolerances: Any = None,
    window: Any = 1.0,
) -> None:
    """Refuse bad ``[success_params]`` of ``success = "state"`` with a message naming the
    field (``success_params.tolerances.theta``)."""
    if spec is None:
        raise ValueError("success_params: success 'state' needs the state description")
    _table("success_params.target", target or {}, spec.names)
    tol = _table("success_params.tolerances", tolerances, spec.names)
    if not tol:
        raise ValueError("success_params.tolerances: name at least one state component")
    bad = [k for k, v in tol.items() if not v > 0]
    if bad:
        raise ValueError(f"success_params.tolerances.{bad[0]}: must be > 0")
    _check_window(window)


def _check_window(window: Any) -> None:
    """``success_params.window``: finite seconds >= 0."""
    if (
        isinstance(window, bool)
        or not isinstance(window, int | float)
        or not 0 <= window < math.inf
    ):
        raise ValueError(f"success_params.window: expected seconds >= 0, got {window!r}")


def state_success(
    true_states: np.ndarray,
    dt: float,
    target: dict[str, float] | None = None,
    tolerances: dict[str, float] | None = None,
    window: float = 1.0,
    spec: Any = None,
) -> bool:
    """Whether every sample of the last ``window`` seconds (``round(window / dt) + 1``
    samples) is within ``tolerances`` of ``target`` (0 for components it does not name).

    Args:
        true_states: ``[T+1, dx]`` noiseless states.
        dt: Sampling time (s).
        target: State name -> target value.
        tolerances: State name -> tolerance (> 0); only these components are checked.
        window: Length of the final window (s).
        spec: The state description (names, angles).

    Raises:
        ValueError: when the trajectory is shorter than the window, or for bad parameters.
    """
    check_state_success(spec, target, tolerances, window)
    tail = final_window(true_states, dt, window, spec.dim, "state_success")
    target = target or {}
    for name, tol in (tolerances or {}).items():
        k = spec.names.index(name)
        d = tail[:, k] - float(target.get(name, 0.0))
        if k in spec.angles:
            d = np.mod(d + np.pi, 2 * np.pi) - np.pi
        if not np.all(np.abs(d) < tol):
            return False
    return True


def planar_tip_success(
    true_states: np.ndarray,
    dt: float,
    joints: Any = (),
    lengths: Any = (),
    target: Any = (0.0, 0.0),
    tolerance: float = 0.02,
    window: float = 1.0,
    spec: Any = None,
) -> bool:
    """Whether a planar arm's tip is within ``tolerance`` of the target at every sample of the
    last ``window`` seconds (``success = "planar-tip"``; ``joints``, ``lengths`` and ``target``
    as in :mod:`mcpilco.kinematics`).

    Raises:
        ValueError: when the trajectory is shorter than the window, or for bad parameters.
    """
    import torch

    arm = check_planar_tip_success(spec, joints, lengths, target, tolerance, window)
    tail = final_window(true_states, dt, window, spec.dim, "planar_tip_success")
    return bool(np.all(arm.distance(torch.from_numpy(tail)).numpy() < tolerance))


def check_planar_tip_success(
    spec: Any,
    joints: Any = (),
    lengths: Any = (),
    target: Any = (0.0, 0.0),
    tolerance: Any = 0.02,
    window: Any = 1.0,
) -> Any:
    """The :class:`~mcpilco.kinematics.PlanarArm` of ``success = "planar-tip"``; refuses bad
    ``[success_params]`` with a message naming the field."""
    from mcpilco.kinematics import PlanarArm

    arm = PlanarArm.parse(spec, joints, lengths, target, "success_params")
    if isinstance(tolerance, bool) or not isinstance(tolerance, int | float):
        raise ValueError(f"success_params.tolerance: expected a number > 0, got {tolerance!r}")
    if not 0 < tolerance < math.inf:
        raise ValueError(f"success_params.tolerance: must be > 0, got {tolerance!r}")
    _check_window(window)
    return arm
