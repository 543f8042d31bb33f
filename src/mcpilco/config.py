"""Typed experiment configuration, loaded from TOML presets and validated before work starts.

One dataclass per component, nested into :class:`ExperimentConfig`. Every field has a default, so
a preset only states what differs; ``extends = "NAME"`` at the top of a preset starts from another
preset. Unknown fields, wrong types and out-of-range values raise :class:`ConfigError` naming the
field (``model.kernel``) and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

PRESET_DIR = Path(__file__).resolve().parent / "configs"


class ConfigError(ValueError):
    """A configuration is invalid; the message names the field."""


@dataclass
class SystemConfig:
    """The plant. ``params`` overrides fields of the system's parameter dataclass."""

    name: str = "cartpole"
    dt: float = 0.05
    u_max: float = 10.0
    noise_std: float = 0.01
    params: dict[str, float] = field(default_factory=dict)


@dataclass
class InitialConfig:
    """Distribution of the initial state, for the real system and for the particles.

    ``kind``: ``gaussian`` (``mean``, ``std``), ``uniform`` (``low``, ``high``) or ``mixture``
    (a mixture of Gaussians: ``means``, ``stds`` and ``weights``, one entry per component).
    Empty lists mean zeros of the state width (``std`` empty means 0.01).
    """

    kind: str = "gaussian"
    mean: list[float] = field(default_factory=list)
    std: list[float] = field(default_factory=list)
    low: list[float] = field(default_factory=list)
    high: list[float] = field(default_factory=list)
    means: list[list[float]] = field(default_factory=list)
    stds: list[list[float]] = field(default_factory=list)
    weights: list[float] = field(default_factory=list)


@dataclass
class ModelConfig:
    """GP dynamics model.

    ``kind``: ``speed`` (speed integration: GPs predict velocity changes) or ``delta`` (GPs
    predict the change of every state component). ``kernel``: ``se``, ``se+poly`` or ``poly``.
    """

    kind: str = "speed"
    kernel: str = "se+poly"
    poly_degree: int = 2
    noise_std_init: float = 0.05
    noise_std_min: float = 1e-3
    fit_optimizer: str = "adam"
    fit_iterations: int = 1500
    fit_lr: float = 0.01
    sod: bool = True
    sod_threshold: float = 0.5
    sod_relative: bool = True


@dataclass
class PolicyConfig:
    """Squashed RBF network policy (``u_max`` comes from the system)."""

    num_basis: int = 200
    lengthscale_init: list[float] = field(default_factory=list)
    centre_range: list[float] = field(default_factory=list)


@dataclass
class CostConfig:
    """Cost by registry name with its keyword parameters."""

    name: str = "cartpole"
    params: dict[str, Any] = field(default_factory=dict)


@dataclass
class OptimConfig:
    """Policy optimisation: particles, Adam and the monitoring-signal schedule."""

    particles: int = 400
    lr: float = 0.01
    lr_min: float = 0.0025
    dropout: float = 0.25
    dropout_step: float = 0.125
    alpha_s: float = 0.99
    sigma_s: float = 0.08
    sigma_s_min: float = 0.01
    n_s: int = 200
    min_steps: int = 200
    max_steps_first: int = 2000
    max_steps: int = 4000
    nan_retries: int = 5
    particles_saved: int = 50


@dataclass
class ExperimentConfig:
    """A whole MC-PILCO experiment."""

    name: str = "cartpole"
    algorithm: str = "mcpilco"
    seed: int = 0
    trials: int = 5
    exploration_trials: int = 1
    exploration: str = "random"
    episode_steps: int = 60
    device: str = "cpu"
    dtype: str = "float64"
    threads: int = 1
    success: str = "cartpole"
    system: SystemConfig = field(default_factory=SystemConfig)
    initial: InitialConfig = field(default_factory=InitialConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    cost: CostConfig = field(default_factory=CostConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


CHOICES: dict[str, tuple[str, ...]] = {
    "exploration": ("random", "sinusoids"),
    "device": ("cpu", "cuda", "cuda:0", "cuda:1", "mps"),
    "dtype": ("float32", "float64"),
    "initial.kind": ("gaussian", "uniform", "mixture"),
    "model.kind": ("speed", "delta"),
    "model.kernel": ("se", "se+poly", "poly"),
    "model.fit_optimizer": ("adam", "lbfgs"),
}


def registry_choices() -> dict[str, tuple[str, ...]]:
    """Choices read from the registries (systems, success criteria, costs, algorithms), so a
    newly registered component is accepted by configs without editing this module."""
    from mcpilco.algorithms import ALGORITHMS
    from mcpilco.costs import COSTS
    from mcpilco.systems import SUCCESS, SYSTEMS

    return {
        "algorithm": tuple(ALGORITHMS),
        "success": (*SUCCESS, "none"),
        "system.name": tuple(SYSTEMS),
        "cost.name": tuple(COSTS),
    }


# (lower, upper, lower inclusive) for numeric fields; None means unbounded.
RANGES: dict[str, tuple[float | None, float | None, bool]] = {
    "seed": (0, None, True),
    "trials": (0, 1000, True),
    "exploration_trials": (1, 100, True),
    "episode_steps": (1, 100000, True),
    "threads": (1, 1024, True),
    "system.dt": (0, 10, False),
    "system.u_max": (0, None, False),
    "system.noise_std": (0, None, True),
    "model.poly_degree": (1, 10, True),
    "model.noise_std_init": (0, None, False),
    "model.noise_std_min": (0, None, False),
    "model.fit_iterations": (0, 100000, True),
    "model.fit_lr": (0, 10, False),
    "model.sod_threshold": (0, None, False),
    "policy.num_basis": (1, 100000, True),
    "optim.particles": (1, 10**7, True),
    "optim.lr": (0, 10, False),
    "optim.lr_min": (0, 10, False),
    "optim.dropout": (0, 0.99, True),
    "optim.dropout_step": (0, 1, True),
    "optim.alpha_s": (0, 1, False),
    "optim.sigma_s": (0, None, False),
    "optim.sigma_s_min": (0, None, False),
    "optim.n_s": (1, 10**6, True),
    "optim.min_steps": (0, 10**7, True),
    "optim.max_steps_first": (0, 10**7, True),
    "optim.max_steps": (0, 10**7, True),
    "optim.nan_retries": (0, 1000, True),
    "optim.particles_saved": (0, 10**7, True),
}


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(path: str, value: Any, tp: Any) -> Any:
    """Check ``value`` against the annotation ``tp``; ints are accepted where floats are."""
    origin = typing.get_origin(tp)
    if origin is list:
        (item_tp,) = typing.get_args(tp)
        if not isinstance(value, list):
            raise ConfigError(f"{path}: expected a list, got {type(value).__name__} {value!r}")
        return [_coerce(f"{path}[{i}]", v, item_tp) for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a table, got {type(value).__name__} {value!r}")
        return dict(value)
    if isinstance(tp, types.UnionType):
        raise TypeError(f"unsupported annotation at {path}")
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {type(value).__name__} {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path}: expected a number, got {type(value).__name__} {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{path}: expected a finite number, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {type(value).__name__} {value!r}")
        return value
    raise TypeError(f"unsupported annotation {_type_name(tp)} at {path}")


def _build(cls: type, data: dict[str, Any], prefix: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = [k for k in data if k not in names]
    if unknown:
        where = f"[{prefix.rstrip('.')}]" if prefix else "the top level"
        raise ConfigError(
            f"{prefix}{unknown[0]}: unknown field in {where}; allowed: {', '.join(names)}"
        )
    kwargs = {}
    for name in names:
        if name not in data:
            continue
        tp = hints[name]
        path = prefix + name
        if dataclasses.is_dataclass(tp):
            if not isinstance(data[name], dict):
                raise ConfigError(f"{path}: expected a table [{path}], got {data[name]!r}")
            kwargs[name] = _build(tp, data[name], path + ".")
        else:
            kwargs[name] = _coerce(path, data[name], tp)
    return cls(**kwargs)


def _check_ranges(cfg: ExperimentConfig) -> None:
    flat = _flatten(cfg.to_dict())
    for path, allowed in {**CHOICES, **registry_choices()}.items():
        if flat[path] not in allowed:
            raise ConfigError(f"{path}: {flat[path]!r} is not allowed; choose one of {allowed}")
    for path, (lo, hi, lo_incl) in RANGES.items():
        v = flat[path]
        if lo is not None and (v < lo or (v == lo and not lo_incl)):
            op = ">=" if lo_incl else ">"
            raise ConfigError(f"{path}: {v!r} is out of range; must be {op} {lo}")
        if hi is not None and v > hi:
            raise ConfigError(f"{path}: {v!r} is out of range; must be <= {hi}")
    if cfg.optim.lr_min > cfg.optim.lr:
        raise ConfigError(
            f"optim.lr_min: {cfg.optim.lr_min} must not exceed optim.lr {cfg.optim.lr}"
        )
    if cfg.optim.sigma_s_min > cfg.optim.sigma_s:
        raise ConfigError("optim.sigma_s_min: must not exceed optim.sigma_s")


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict) and k not in ("params",):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict) and k != "params":
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def from_dict(data: dict[str, Any]) -> ExperimentConfig:
    """Build and validate a config from a (possibly partial) nested dictionary."""
    cfg = _build(ExperimentConfig, data)
    _check_ranges(cfg)
    return cfg


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.toml"))


def _read_toml(path: Path, seen: tuple[str, ...] = ()) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot be read: {e.strerror}") from None
    parent = data.pop("extends", None)
    if parent is None:
        return data
    if not isinstance(parent, str):
        raise ConfigError(f"{path}: extends: expected a preset name, got {parent!r}")
    if parent in seen:
        raise ConfigError(f"{path}: extends: preset {parent!r} extends itself")
    return _merge(_read_toml(_preset_path(parent), (*seen, parent)), data)


def _preset_path(name: str) -> Path:
    p = PRESET_DIR / f"{name}.toml"
    if not p.is_file():
        raise ConfigError(
            f"unknown preset {name!r}; available presets: {', '.join(preset_names())}"
        )
    return p


def load(name_or_path: str | Path, overrides: dict[str, Any] | None = None) -> ExperimentConfig:
    """Load a preset by name, or a TOML file by path, then apply nested ``overrides``."""
    p = Path(name_or_path)
    path = p if p.suffix == ".toml" or p.is_file() else _preset_path(str(name_or_path))
    data = _read_toml(path)
    if overrides:
        data = _merge(data, overrides)
    try:
        return from_dict(data)
    except ConfigError as e:
        raise ConfigError(f"{path.name}: {e}") from None


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def to_toml(cfg: ExperimentConfig) -> str:
    """The full resolved config, every default written out."""
    d = cfg.to_dict()
    lines = [f"{k} = {_toml_value(v)}" for k, v in d.items() if not isinstance(v, dict)]
    for k, v in d.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"]
            lines += [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"
