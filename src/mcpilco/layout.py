"""Checks and resolution of the Gymnasium parts of a config, before any run directory exists.

:func:`check_declared` and :func:`check_config` run inside :func:`mcpilco.config.from_dict`
(no environment is built there). :func:`prepare` builds the system once, checks the declared
layout, cost and success criterion against it and returns the config of what the run will
actually use: the input bound the environment allows (``system.u_max``), and for an
environment without a declared start (``initial.mean`` empty) the Gaussian estimated from
``reset()`` samples. ``mcpilco run`` and ``mcpilco sweep`` write that config to
``config.toml``, so ``resume`` and ``eval`` rebuild the same run.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

import numpy as np

from mcpilco.errors import ConfigError
from mcpilco.settings import ExperimentConfig

log = logging.getLogger(__name__)

FIXED_LAYOUT = {
    "cartpole": "the cart-pole state [p, theta, dp, dtheta]",
    "pendulum": "the pendulum state [theta, dtheta]",
    "furuta": "the Furuta state [theta, alpha, dtheta, dalpha]",
    "ball-plate": "the ball-and-plate state",
}
"""Built-in costs and success criteria written for one plant's state."""


def check_declared(cfg: ExperimentConfig, data: dict[str, Any]) -> None:
    """A ``gym`` system must declare its cost and success criterion: the defaults are the
    cart-pole's and would be applied to whatever the observation is."""
    if cfg.system.name != "gym":
        return
    if "cost" not in data or "name" not in data.get("cost", {}):
        raise ConfigError(
            "cost.name: system 'gym' needs a declared cost (the default 'cartpole' cost assumes "
            "the cart-pole state); e.g. [cost] name = 'state' with params = { target = {...}, "
            "widths = {...} } (docs/gym_mujoco.md)"
        )
    if "success" not in data:
        raise ConfigError(
            "success: system 'gym' needs a declared success criterion: success = 'state' with "
            "[success_params] target, tolerances and window, or success = 'none'"
        )


def check_config(cfg: ExperimentConfig) -> None:
    """Structure of ``[system.layout]`` and ``[success_params]`` (no environment built)."""
    lay = cfg.system.layout
    declared = lay != type(lay)()
    if declared and cfg.system.name != "gym":
        raise ConfigError(
            f"system.layout: only system 'gym' takes an observation layout, not {cfg.system.name!r}"
        )
    for k, v in lay.velocities.items():
        if not isinstance(v, str):
            raise ConfigError(f"system.layout.velocities.{k}: expected a name, got {v!r}")
    if lay.observation:
        from mcpilco.systems.gym import ObservationLayout

        try:
            ObservationLayout.parse(lay.observation, lay.angles, lay.velocities, lay.ignore)
        except ValueError as e:
            raise ConfigError(f"system.layout.{e}") from None
    elif lay.angles or lay.velocities or lay.ignore:
        raise ConfigError("system.layout: angles, velocities and ignore need observation as well")
    if cfg.success_params and cfg.success in ("none",):
        raise ConfigError("success_params: success = 'none' takes no parameters")
    _check_success_keys(cfg.success, cfg.success_params)


def _check_success_keys(name: str, params: dict) -> None:
    """``[success_params]`` keys a built-in criterion takes (its keyword parameters after
    ``(true_states, dt)``); a ``module:function`` criterion is checked when it is bound."""
    from mcpilco.systems import SUCCESS, criterion_keywords

    if name not in SUCCESS:  # "none" (checked above) or module:function
        return
    takes = [k for k in criterion_keywords(SUCCESS[name]) if k != "spec"]
    for key in params:
        if key not in takes:
            raise ConfigError(
                f"success_params.{key}: success {name!r} takes no such parameter; "
                f"it takes: {', '.join(takes) or 'none'}"
            )


def prepare(cfg: ExperimentConfig) -> ExperimentConfig:
    """Check the config against its system and return what the run will actually use.

    Builds the system once (for ``gym``: makes the environment), checks the declared layout
    against the observation space, the state-setting mode against the environment, and the
    cost and success criterion against the state (names, widths, tolerances); then records
    the input bound actually applied in ``system.u_max`` and, for a ``gym`` system whose
    ``[initial]`` gives no ``mean`` (gaussian), the mean and std of
    ``system.layout.reset_samples`` seeded ``reset()`` states in ``initial``.

    Raises:
        ConfigError: naming the field, before anything is written.
    """
    from mcpilco.systems import system_from_config

    sc = cfg.system
    try:
        system = system_from_config(sc)
    except ImportError as e:
        raise ConfigError(f"system.name: {e}") from None
    except ValueError as e:
        msg = str(e)
        raise ConfigError(msg if msg.startswith("system.") else f"system: {msg}") from None
    try:
        _check_layout(cfg, system)
        _check_components(cfg, system)
        return _as_run_uses(cfg, system)
    finally:
        close = getattr(getattr(system, "env", None), "close", None)
        if close is not None:
            close()


def _check_layout(cfg: ExperimentConfig, system: Any) -> None:
    """The state-setting mode, the speed model's positions and velocities and the fixed-layout
    costs and criteria against the system's state."""
    sc, spec = cfg.system, system.spec
    if sc.name == "gym" and system.set_state is None and not system.reset_only:
        raise ConfigError(
            f"system.layout.set_state: environment {system.env_name} cannot be put into a given "
            "state (its observation is not [qpos, qvel] and it is not a known environment); "
            "declare set_state = 'reset' (every episode starts from reset(), the start "
            "distribution estimated from reset() samples), 'attribute' or 'qpos_qvel'"
        )
    if cfg.model.kind == "speed" and not spec.is_mechanical:
        other = [
            n for i, n in enumerate(spec.names) if i not in (*spec.positions, *spec.velocities)
        ]
        raise ConfigError(
            f"model.kind: 'speed' integrates velocities into positions and needs every state "
            f"component to be one; {other or list(spec.names)} of the state {list(spec.names)} "
            "are neither (declare system.layout.velocities) - or use model.kind = 'delta'"
        )
    if sc.name == "gym":
        for field, name in (("cost.name", cfg.cost.name), ("success", cfg.success)):
            if name in FIXED_LAYOUT and spec.dim != _fixed_dim(name):
                raise ConfigError(
                    f"{field}: {name!r} is written for {FIXED_LAYOUT[name]}, not the state "
                    f"{list(spec.names)} of {sc.params.get('env_id')}; use 'state' "
                    "(docs/gym_mujoco.md)"
                )


def _check_components(cfg: ExperimentConfig, system: Any) -> None:
    """Build the cost, a policy by reference and the success criterion once on the system's
    state, so that their parameters are refused now."""
    import torch

    from mcpilco.costs import cost_from_config, takes_inputs, trajectory_costs
    from mcpilco.systems import success_fn

    spec = system.spec
    try:
        if cfg.algorithm != "mcpilco-tracking":  # its cost gets the system's reference later
            cost = cost_from_config(cfg.cost.name, cfg.cost.params, spec)
            # a built-in cost's input term: its widths against the system's inputs
            if takes_inputs(cost) and ":" not in cfg.cost.name:
                x = torch.zeros((2, 1, spec.dim), dtype=torch.float64)
                trajectory_costs(cost, x, torch.zeros((1, 1, system.input_dim), dtype=x.dtype))
    except ValueError as e:
        msg = str(e)
        raise ConfigError(msg if msg.startswith("cost.") else f"cost.params: {msg}") from None
    if cfg.policy.name != "rbf":  # a policy by reference: its parameters and interface
        from mcpilco.policies import make_policy

        make_policy(cfg.policy, spec, system.input_dim, system.u_max, torch.Generator())
    try:
        success_fn(cfg.success, getattr(system, "params", None), cfg.success_params, spec)
    except ValueError as e:
        msg = str(e)
        raise ConfigError(msg if msg.startswith("success") else f"success: {msg}") from None


def _as_run_uses(cfg: ExperimentConfig, system: Any) -> ExperimentConfig:
    """The config with the input bound the system applies and, where the start is estimated
    from ``reset()`` samples, that Gaussian in ``initial``."""
    sc, ic = cfg.system, cfg.initial
    out = dataclasses.replace(cfg)
    bound = float(np.max(system.u_max))
    if bound < sc.u_max:
        out.system = dataclasses.replace(sc, u_max=bound)
        log.info("system.u_max: %s recorded as %s, the bound applied", sc.u_max, bound)
    estimate = getattr(system, "estimate_initial", None)
    if estimate is not None and ic.kind == "gaussian" and not ic.mean:
        # seeded 0, not by the run's seed: the start distribution is the environment's, and
        # seed k of a sweep (estimated once for all seeds) and `run --set seed=k` must agree
        mean, std = estimate(sc.layout.reset_samples, 0)
        given = np.asarray(ic.std, dtype=float) if ic.std else None
        if given is not None and given.shape != std.shape:
            raise ConfigError(f"initial.std: has {given.size} entries, the state has {std.size}")
        out.initial = dataclasses.replace(
            ic,
            mean=[float(v) for v in mean],
            std=[float(v) for v in (given if given is not None else std)],
        )
        log.info(
            "initial: estimated from %d reset() samples: mean %s std %s",
            sc.layout.reset_samples,
            np.round(mean, 4).tolist(),
            np.round(std, 4).tolist(),
        )
    if getattr(system, "reset_only", False) and ic.kind != "gaussian":
        raise ConfigError(
            f"initial.kind: {ic.kind!r} with system.layout.set_state = 'reset'; a reset-only "
            "environment starts where reset() puts it, described by a Gaussian"
        )
    return out


def _fixed_dim(name: str) -> int:
    from mcpilco import systems

    return {
        "cartpole": systems.CARTPOLE_SPEC,
        "pendulum": systems.PENDULUM_SPEC,
        "furuta": systems.FURUTA_SPEC,
        "ball-plate": systems.BALL_PLATE_SPEC,
    }[name].dim
