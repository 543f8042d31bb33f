"""Experiment configs: loaded from TOML presets and files, and checked before work starts.

:func:`load` reads a preset or a file, and :func:`from_dict` a table, into the typed
:class:`ExperimentConfig` of :mod:`mcpilco.settings` (re-exported here), and checks it whole:
the checks of :mod:`mcpilco.settings` (types, closed choices, ranges, rules between fields) and
those against the components: the names of systems, success criteria, costs, algorithms and
feature maps in their registries (so a newly registered component is accepted without editing
this module) or importable as ``module:attribute``, a system's parameters, the measurement
model, the exploration, a Gymnasium layout and whether numba can be imported for
``optim.kernel = "numba"``. A wrong field raises :class:`ConfigError` naming it.

This module sits above the components it checks against; they import their settings from
:mod:`mcpilco.settings` and their errors from :mod:`mcpilco.errors`, never from here.
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path
from typing import Any

from mcpilco.algorithms import ALGORITHMS
from mcpilco.costs import COSTS
from mcpilco.errors import ConfigError
from mcpilco.gp.features import FEATURE_MAPS
from mcpilco.layout import check_config as check_layout
from mcpilco.layout import check_declared
from mcpilco.measurement import check_config as check_measurement
from mcpilco.policies.exploration import check_exploration_params
from mcpilco.references import resolve
from mcpilco.rollout_kernel import check_kernel
from mcpilco.settings import (
    CHOICES,
    PARALLEL_ALGORITHMS,
    PILCO_COSTS,
    POLICY_REFERENCE_ALGORITHMS,
    PRESET_DIR,
    RANGES,
    REFERENCE_FIELDS,
    BlackDropsConfig,
    CostConfig,
    ExperimentConfig,
    InitialConfig,
    LayoutConfig,
    MeasurementConfig,
    ModelConfig,
    OptimConfig,
    PILCOConfig,
    PolicyConfig,
    SystemConfig,
    _coerce,
    build,
    check,
    check_choices,
    flatten,
    merge,
    preset_names,
    preset_path,
    read,
    to_toml,
)
from mcpilco.systems import SUCCESS, SYSTEM_PARAMS, SYSTEMS

__all__ = [
    "CHOICES",
    "PARALLEL_ALGORITHMS",
    "PILCO_COSTS",
    "POLICY_REFERENCE_ALGORITHMS",
    "PRESET_DIR",
    "RANGES",
    "REFERENCE_FIELDS",
    "BlackDropsConfig",
    "ConfigError",
    "CostConfig",
    "ExperimentConfig",
    "InitialConfig",
    "LayoutConfig",
    "MeasurementConfig",
    "ModelConfig",
    "OptimConfig",
    "PILCOConfig",
    "PolicyConfig",
    "SystemConfig",
    "flatten",
    "from_dict",
    "load",
    "merge",
    "preset_names",
    "preset_path",
    "registry_choices",
    "to_toml",
]


def registry_choices() -> dict[str, tuple[str, ...]]:
    """Choices read from the registries (systems, success criteria, costs, algorithms, feature
    maps), as they are when the config is checked."""
    return {
        "model.features": ("none", *FEATURE_MAPS),
        "algorithm": tuple(ALGORITHMS),
        "success": (*SUCCESS, "none"),
        "system.name": tuple(SYSTEMS),
        "cost.name": tuple(COSTS),
    }


def _check_references(cfg: ExperimentConfig) -> None:
    """Fields of :data:`REFERENCE_FIELDS` holding ``module:attribute`` name importable code."""
    flat = flatten(cfg.to_dict())
    for path in REFERENCE_FIELDS:
        if ":" in str(flat[path]):
            resolve(path, flat[path])


def _check_system_params(cfg: ExperimentConfig) -> None:
    """``system.params``: names and types from the system's parameter dataclass."""
    cls = SYSTEM_PARAMS.get(cfg.system.name)
    if cls is None:
        if cfg.system.params and ":" not in cfg.system.name:  # a reference takes keywords
            raise ConfigError(f"system.params: system {cfg.system.name!r} takes no parameters")
        return
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    for k, v in cfg.system.params.items():
        if k not in names:
            raise ConfigError(
                f"system.params.{k}: unknown parameter of {cfg.system.name!r}; allowed: "
                f"{', '.join(names)}"
            )
        if hints.get(k) in (bool, int, float, str):
            cfg.system.params[k] = _coerce(f"system.params.{k}", v, hints[k])
    try:  # the dataclass's own checks, before any run directory exists
        cls(**cfg.system.params)
    except ValueError as e:
        msg = str(e) if str(e).startswith("system.params") else f"system.params: {e}"
        raise ConfigError(msg) from None


def from_dict(data: dict[str, Any]) -> ExperimentConfig:
    """Build and check a config from a (possibly partial) nested dictionary."""
    cfg = build(data)
    check_declared(cfg, data)
    check_choices(cfg, registry_choices())
    _check_references(cfg)
    check(cfg)
    _check_system_params(cfg)
    if cfg.optim.kernel == "numba":
        try:
            check_kernel(cfg.optim.kernel)
        except ValueError as e:
            raise ConfigError(str(e)) from None
    check_measurement(cfg)
    check_exploration_params(cfg.exploration, cfg.exploration_params)
    check_layout(cfg)
    return cfg


def load(name_or_path: str | Path, overrides: dict[str, Any] | None = None) -> ExperimentConfig:
    """Load a preset by name, or a TOML file by path, then apply nested ``overrides``.

    A :class:`~pathlib.Path`, or a string that ends in ``.toml`` or holds a path separator, is
    a path; any other string is a preset name: it never resolves to a file of that name in the
    working directory."""
    path, data = read(name_or_path, overrides)
    try:
        return from_dict(data)
    except ConfigError as e:
        raise ConfigError(f"{path.name}: {e}") from None
