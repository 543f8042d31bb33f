"""Simulated plants and a small explicit registry of them.

Example:
    >>> import numpy as np
    >>> system = make_system("cartpole", dt=0.05)
    >>> traj = run_episode(system, lambda x, t: np.zeros(1), steps=60, rng=np.random.default_rng(0))
    >>> traj.states.shape
    (61, 4)
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
from typing import Any

from mcpilco.systems.ball_plate import (
    BALL_PLATE_SPEC,
    BallPlate,
    BallPlateParams,
    ball_plate_dynamics,
    ball_plate_energy,
    ball_plate_success,
)
from mcpilco.systems.base import (
    Controller,
    ODEPlant,
    ODESystem,
    PlantDefaults,
    System,
    Trajectory,
    run_episode,
)
from mcpilco.systems.cartpole import (
    CARTPOLE_SPEC,
    CartPole,
    CartPoleParams,
    angular_distance,
    cartpole_dynamics,
    cartpole_energy,
    cartpole_success,
    cartpole_tip_success,
)
from mcpilco.systems.criteria import (
    check_planar_tip_success,
    check_state_success,
    planar_tip_success,
    state_success,
)
from mcpilco.systems.furuta import (
    FURUTA_SPEC,
    Furuta,
    FurutaParams,
    furuta_dynamics,
    furuta_energy,
    furuta_success,
)
from mcpilco.systems.gym import GymEnvSystem, GymParams, GymSystem
from mcpilco.systems.mujoco_plants import (
    MujocoCartPole,
    MujocoCartPoleParams,
    MujocoSystem,
    UR5Arm,
    UR5Params,
)
from mcpilco.systems.pendulum import (
    PENDULUM_SPEC,
    Pendulum,
    PendulumParams,
    pendulum_dynamics,
    pendulum_energy,
    pendulum_success,
)

SYSTEMS: dict[str, type[System]] = {
    "cartpole": CartPole,
    "pendulum": Pendulum,
    "furuta": Furuta,
    "ball-plate": BallPlate,
}
"""Name -> system class, used by configs."""

SYSTEM_PARAMS: dict[str, type] = {
    "cartpole": CartPoleParams,
    "pendulum": PendulumParams,
    "furuta": FurutaParams,
    "ball-plate": BallPlateParams,
}
"""Name -> parameter dataclass of that system (fields settable from ``[system.params]``)."""

SUCCESS = {
    "cartpole": cartpole_success,
    "cartpole-tip": cartpole_tip_success,
    "pendulum": pendulum_success,
    "furuta": furuta_success,
    "ball-plate": ball_plate_success,
}
"""Name -> ``success(true_states [T+1, dx], dt, ...) -> bool``."""

# Simulator-backed plants: mujoco and gymnasium are optional and imported when one is built.
SYSTEMS.update({"mujoco_cartpole": MujocoCartPole, "ur5": UR5Arm, "gym": GymEnvSystem})
SYSTEM_PARAMS.update({"mujoco_cartpole": MujocoCartPoleParams, "ur5": UR5Params, "gym": GymParams})
SUCCESS["mujoco_cartpole"] = cartpole_success
# declared in the config by success_params (spec bound), their parameters checked when bound
SUCCESS["state"] = state_success
SUCCESS["planar-tip"] = planar_tip_success
_CHECKS = {state_success: check_state_success, planar_tip_success: check_planar_tip_success}


def make_system(name: str, **kwargs: Any) -> System:
    """Build a registered system by name; ``kwargs`` go to its constructor.

    Raises:
        ValueError: for an unknown name or keyword (the message lists the allowed ones).
    """
    try:
        cls = SYSTEMS[name]
    except KeyError:
        raise ValueError(
            f"unknown system {name!r}; known systems: {', '.join(sorted(SYSTEMS))}"
        ) from None
    allowed = [p for p in inspect.signature(cls).parameters if p != "self"]
    unknown = [k for k in kwargs if k not in allowed]
    if unknown:
        raise ValueError(
            f"system {name!r}: unknown parameter {unknown[0]!r}; allowed: {', '.join(allowed)}"
        )
    return cls(**kwargs)


def build_system(
    name: str,
    dt: float,
    u_max: float,
    noise_std: float,
    params: dict[str, Any] | None = None,
    layout: dict[str, Any] | None = None,
) -> System:
    """Build a system from config values; ``params`` overrides its parameter dataclass fields.

    ``name`` may be ``"module:Class"`` (:mod:`mcpilco.references`): the class is called with
    ``dt``, ``u_max``, ``noise_std`` and ``params`` as keyword arguments. ``layout`` (the
    ``[system.layout]`` table) goes to the ``gym`` system only.
    """
    params = dict(params or {})
    kwargs: dict[str, Any] = {"dt": dt, "u_max": u_max, "noise_std": noise_std}
    if ":" in name:
        from mcpilco.references import resolve

        system = resolve("system.name", name)(**kwargs, **params)
        if not isinstance(system, System):
            raise ValueError(f"system.name: {name!r} built a {type(system).__name__}, not a System")
        return system
    if layout and name == "gym":
        kwargs["layout"] = layout
    if name in SYSTEM_PARAMS:
        cls = SYSTEM_PARAMS[name]
        allowed = [f.name for f in dataclasses.fields(cls) if f.init]
        unknown = [k for k in params if k not in allowed]
        if unknown:
            raise ValueError(
                f"system.params.{unknown[0]}: unknown parameter of {name!r}; "
                f"allowed: {', '.join(allowed)}"
            )
        kwargs["params"] = cls(**params)
    elif params:
        raise ValueError(f"system.params: system {name!r} takes no parameters")
    return make_system(name, **kwargs)


def system_from_config(sc: Any) -> System:
    """The system of a :class:`~mcpilco.config.SystemConfig`."""
    layout = dataclasses.asdict(sc.layout) if dataclasses.is_dataclass(sc.layout) else sc.layout
    return build_system(sc.name, sc.dt, sc.u_max, sc.noise_std, sc.params, layout)


def criterion_keywords(fn: Any) -> list[str]:
    """The keyword parameters of a success criterion ``fn(true_states, dt, ...)``."""
    return list(inspect.signature(fn).parameters)[2:]


def success_fn(
    name: str,
    params: Any = None,
    success_params: dict[str, Any] | None = None,
    spec: Any = None,
):
    """``success(true_states, dt) -> bool`` by name; ``"none"`` gives ``None``.

    Args:
        name: A key of :data:`SUCCESS`, or ``"none"``.
        params: The system's parameter dataclass (e.g. ``system.params``), or None. Every
            keyword argument of the criterion named like one of its fields is bound to the
            field's value, so the criterion follows the configured plant (e.g. the ball-plate
            criterion's ``half_width`` follows ``system.params.half_width``).
        success_params: The config's ``[success_params]``, keyword arguments of the
            criterion (they win over ``params``); ``name`` may be ``"state"``
            (:func:`~mcpilco.systems.criteria.state_success`), ``"planar-tip"``
            (:func:`~mcpilco.systems.criteria.planar_tip_success`) or ``"module:function"``.
        spec: The state description, bound to a criterion with a ``spec`` parameter.
    """
    if name == "none":
        return None
    if SUCCESS.get(name) in _CHECKS or ":" in name or success_params:
        from mcpilco.references import resolve

        fn = SUCCESS.get(name)
        if fn is None and ":" in name:
            fn = resolve("success", name)
        if fn is None:
            raise ValueError(
                f"unknown success criterion {name!r}; known: none, state, "
                f"{', '.join(sorted(SUCCESS))}"
            )
        kw = dict(success_params or {})
        keywords = criterion_keywords(fn)
        if params is not None and dataclasses.is_dataclass(params):
            fields = {f.name for f in dataclasses.fields(params)}
            kw.update({k: getattr(params, k) for k in keywords if k in fields and k not in kw})
        if "spec" in keywords:
            kw["spec"] = spec
        try:
            inspect.signature(fn).bind(None, 0.0, **kw)
        except TypeError as e:
            raise ValueError(f"success_params: {e}") from None
        if fn in _CHECKS:
            _CHECKS[fn](spec, **{k: v for k, v in kw.items() if k != "spec"})
        return functools.partial(fn, **kw)
    try:
        fn = SUCCESS[name]
    except KeyError:
        raise ValueError(
            f"unknown success criterion {name!r}; known: none, {', '.join(sorted(SUCCESS))}"
        ) from None
    if params is None or not dataclasses.is_dataclass(params):
        return fn
    fields = {f.name for f in dataclasses.fields(params)}
    keywords = criterion_keywords(fn)
    bound = {k: getattr(params, k) for k in keywords if k in fields}
    return functools.partial(fn, **bound) if bound else fn


__all__ = [
    "BALL_PLATE_SPEC",
    "CARTPOLE_SPEC",
    "FURUTA_SPEC",
    "PENDULUM_SPEC",
    "SUCCESS",
    "SYSTEMS",
    "SYSTEM_PARAMS",
    "BallPlate",
    "BallPlateParams",
    "CartPole",
    "CartPoleParams",
    "Controller",
    "Furuta",
    "FurutaParams",
    "GymEnvSystem",
    "GymParams",
    "GymSystem",
    "MujocoCartPole",
    "MujocoCartPoleParams",
    "MujocoSystem",
    "ODEPlant",
    "ODESystem",
    "Pendulum",
    "PendulumParams",
    "PlantDefaults",
    "System",
    "Trajectory",
    "UR5Arm",
    "UR5Params",
    "angular_distance",
    "ball_plate_dynamics",
    "ball_plate_energy",
    "ball_plate_success",
    "build_system",
    "cartpole_dynamics",
    "cartpole_energy",
    "cartpole_success",
    "check_state_success",
    "furuta_dynamics",
    "furuta_energy",
    "furuta_success",
    "make_system",
    "pendulum_dynamics",
    "pendulum_energy",
    "pendulum_success",
    "run_episode",
    "state_success",
    "success_fn",
    "system_from_config",
]
