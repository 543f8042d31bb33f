"""The typed experiment settings, their parsing and the checks that need no component (the
bottom layer: it imports nothing of the package but :mod:`mcpilco.errors`).

One dataclass per component, nested into :class:`ExperimentConfig`. Every field has a default, so
a preset only states what differs; ``extends = "NAME"`` at the top of a preset starts from another
preset. Unknown fields, wrong types and out-of-range values raise :class:`ConfigError` naming the
field (``model.kernel``) and what is allowed. Load configs with :func:`mcpilco.config.load`,
which adds the checks against the registered systems, costs and algorithms; the modules of
those components import their settings from here.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcpilco.errors import ConfigError

PRESET_DIR = Path(__file__).resolve().parent / "configs"


@dataclass
class LayoutConfig:
    """Declared observation layout of a Gymnasium environment (``[system.layout]``, system
    ``gym`` only; see :mod:`mcpilco.systems.gym` and docs/gym_mujoco.md).

    ``observation``: one entry per observation component, in order: a name, or ``cos(NAME)`` /
    ``sin(NAME)`` (both present: the pair becomes one angle ``NAME``, unwrapped along an
    episode). The state is the names in order of first appearance; empty: no declared layout.
    ``angles``: names of observation components that are raw angles. ``velocities``: position
    name -> the name of its velocity. ``ignore``: names of observation components left out of
    the state (observed but not modelled; e.g. a distance the cost computes from the state's
    angles). ``set_state``: how a state is put into the environment:
    ``auto`` (a known environment's setter, or MuJoCo ``set_state`` when the state is
    ``[qpos, qvel]``), ``qpos_qvel``, ``attribute`` (``env.unwrapped.state = x``) or ``reset``
    (a state cannot be set: every episode starts from ``reset()``). ``reset_samples``: how many
    ``reset()`` samples estimate the start distribution when ``[initial]`` gives no ``mean``.
    """

    observation: list[str] = field(default_factory=list)
    angles: list[str] = field(default_factory=list)
    velocities: dict[str, str] = field(default_factory=dict)
    ignore: list[str] = field(default_factory=list)
    set_state: str = "auto"
    reset_samples: int = 100


@dataclass
class SystemConfig:
    """The plant. ``params`` overrides fields of the system's parameter dataclass; ``name``
    may also be ``"module:Class"``, a :class:`~mcpilco.systems.base.System` imported by path."""

    name: str = "cartpole"
    dt: float = 0.05
    u_max: float = 10.0
    noise_std: float = 0.01
    params: dict[str, float] = field(default_factory=dict)
    layout: LayoutConfig = field(default_factory=LayoutConfig)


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
    predict the change of every state component). ``kernel``: ``se``, ``se+poly``, ``poly`` or
    ``se+features`` (semi-parametric: SE plus a linear kernel on the physics-derived feature map
    named by ``features``, from :data:`mcpilco.gp.features.FEATURE_MAPS`; ``none`` otherwise).
    ``sod_fit`` (needs ``sod``): from the second fit on, fit the hyper-parameters on the points
    the subset of data keeps under the previous hyper-parameters (the union over the GPs)
    instead of on every transition, so the cost of a fit stops growing with the data; the
    subset for prediction is then selected again from all transitions.
    ``output_bound``: in particle rollouts, every sampled GP output (velocity change, or state
    change of the delta model) is clipped to the range of the training targets widened by this
    many times its width on each side (0: no bound). A model that extrapolates wildly off the
    data (the polynomial kernel's quadratic growth fed back through the integration) otherwise
    drives particles to infinity within a few steps and the cost to NaN; clipped outputs have
    zero gradient, and the saved particles' count is in the policy phase's metrics
    (``beyond_bound``). The default is far beyond what a healthy rollout reaches (at most 1.6
    widths over 612 trials of the benchmark runs, ``benchmarks/output_bound.py``).
    """

    kind: str = "speed"
    kernel: str = "se+poly"
    poly_degree: int = 2
    features: str = "none"
    noise_std_init: float = 0.05
    noise_std_min: float = 1e-3
    fit_optimizer: str = "adam"
    fit_iterations: int = 1500
    fit_lr: float = 0.01
    sod: bool = True
    sod_threshold: float = 0.5
    sod_relative: bool = True
    sod_fit: bool = False
    output_bound: float = 10.0


@dataclass
class PolicyConfig:
    """Squashed RBF network policy (``u_max`` comes from the system).

    ``name``: ``"rbf"`` (the RBF network, set by ``num_basis``, ``lengthscale_init`` and
    ``centre_range``), or ``"module:attribute"``, a policy factory imported by path and called
    with ``params`` (see :func:`mcpilco.policies.make_policy`).
    """

    name: str = "rbf"
    num_basis: int = 200
    lengthscale_init: list[float] = field(default_factory=list)
    centre_range: list[float] = field(default_factory=list)
    params: dict[str, Any] = field(default_factory=dict)


@dataclass
class CostConfig:
    """Cost by registry name with its keyword parameters; ``name`` may also be
    ``"module:function"``, a cost ``f(x, **params)`` imported by path (see
    :func:`mcpilco.costs.make_cost`)."""

    name: str = "cartpole"
    params: dict[str, Any] = field(default_factory=dict)


@dataclass
class OptimConfig:
    """Policy optimisation: particles, Adam and the monitoring-signal schedule.

    ``grad_clip``: clip the policy gradient to this global norm (0: off); every clipped step
    is counted (``grad_clips`` in the policy phase's metrics line).
    ``floor_stop_tol``: at the learning-rate floor, stop when the cost fell by less than this
    fraction over ``n_s`` steps (0: off, the paper's schedule; see :mod:`mcpilco.optimize`).
    ``restore_best``: when the mean cost of the last ``n_s // 4`` steps exceeds that of the best
    such window by more than this fraction, the policy of the best window is returned instead
    of the last one (0: off, the paper's behaviour).
    ``save_trace``: also write the per-step trace (``trial_KKK/optim.jsonl``: step, cost,
    learning rate, dropout, monitoring signal); off by default, which keeps a finished run
    small (the policy phase's metrics line has its steps, last cost and stop reason).
    ``solved_stop``: stop once at least this fraction of ``particles_saved`` fixed model
    rollouts (no dropout) of the current policy meets the success criterion, checked on the
    starting policy (when it passes, the phase takes no step) and every ``n_s // 4`` steps
    from ``min_steps`` on (0: off, the paper's schedule; needs a ``success`` criterion; see
    :mod:`mcpilco.optimize`).
    ``kernel``: how the particle rollouts run: ``"auto"`` (default) as one compiled numba
    kernel where the model and policy qualify (:mod:`mcpilco.rollout_kernel`; same numbers as
    the torch path up to rounding; 1.3-1.55x faster per float64 step on the reference
    cart-pole, see docs/performance.md) and in torch elsewhere, ``"numba"``
    the same but refused when numba cannot be imported, ``"torch"`` always in torch.
    ``solved_confirm``: a check that passes ``solved_stop`` is repeated on a fresh set of
    ``particles_saved`` particles, and the optimisation stops only if that passes too (off by
    default; the fixed check particles make the first pass an optimistic one).
    ``keep_best_check``: with ``solved_stop``, an optimisation that ends without the solved
    stop returns the checked policy that the most particles were predicted to succeed with
    when that fraction exceeds the last policy's by at least this much (0: off, the last
    policy; see :mod:`mcpilco.optimize`).
    ``early_particles``: particles of the first ``early_trials`` learning trials, where the
    model has little data (0: ``particles`` in every trial; see docs/performance.md).
    ``unsolved_stages``: with ``solved_stop``, in the first ``early_trials`` learning trials, a
    policy optimisation in which no check so far has predicted a single particle to succeed
    stops at the end of this many stages of the schedule (learning-rate decays; stop reason
    "unsolved"): a trial the model gives no chance is worth the data it collects more than the
    last per cent of its cost (0: off, the full schedule; see :mod:`mcpilco.optimize`).
    ``optimism``: in the first ``early_trials`` learning trials, the fraction of the particles
    with the highest trajectory cost left out of each step's cost: the policy is optimised for
    the model's more favourable outcomes, which drives the early trials (and the data they
    collect) toward where the model is unsure the task can be done (0: off, every particle
    counts, the paper's Monte Carlo cost; see docs/algorithm.md).
    ``early_trials``: the learning trials ``early_particles``, ``unsolved_stages`` and
    ``optimism`` apply to.
    ``starts``: starting policies screened in each policy optimisation, the phase's own and
    ``starts - 1`` fresh draws, each optimised for ``start_steps`` steps; the one of lowest
    predicted cost goes on (1: off, the paper's single start; see :mod:`mcpilco.optimize`).
    """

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
    grad_clip: float = 0.0
    floor_stop_tol: float = 0.0
    restore_best: float = 0.1
    save_trace: bool = False
    solved_stop: float = 0.0
    kernel: str = "auto"
    solved_confirm: bool = False
    keep_best_check: float = 0.0
    early_particles: int = 0
    early_trials: int = 2
    unsolved_stages: int = 0
    optimism: float = 0.0
    starts: int = 1
    start_steps: int = 200


@dataclass
class MeasurementConfig:
    """What the rig measures and how missing velocities are estimated (see mcpilco.measurement).

    ``measured``: names of the measured state components; empty (the default) means every
    component, measured with ``system.noise_std`` as before. Otherwise measured positions get
    noise of std ``position_noise_std`` (other measured components ``system.noise_std``), and each
    unmeasured velocity is estimated online by finite differences of its position followed by a
    Butterworth low-pass filter (``velocity_filter_order``, ``velocity_cutoff_hz``); the policy
    acts on that estimate. Training data of ``mcpilco4pms`` are filtered offline with a
    zero-phase Butterworth filter (``offline_order``, ``offline_cutoff_hz``). ``noise_std``: the
    noise std of single measured components by name (``{ x = 1e-3 }``: a camera's beside an
    encoder's), in place of ``position_noise_std``. ``delay_steps``: samples by which measured
    components arrive late, by name (``{ x = 1 }``: a camera's latency); the policy acts on the
    late values, in the rig's loop and in every particle, and the training data are shifted
    back into line.
    """

    measured: list[str] = field(default_factory=list)
    position_noise_std: float = 0.003
    velocity_filter_order: int = 1
    velocity_cutoff_hz: float = 5.0
    offline_order: int = 2
    offline_cutoff_hz: float = 5.0
    noise_std: dict[str, float] = field(default_factory=dict)
    delay_steps: dict[str, int] = field(default_factory=dict)


@dataclass
class PILCOConfig:
    """PILCO baseline (``algorithm = "pilco"``): L-BFGS on the moment-matched expected cost.

    ``iterations``: L-BFGS iterations per start; ``restarts``: extra starts from a fresh random
    policy in every policy phase (the lowest expected cost wins); ``history``: L-BFGS memory.
    ``search``: the coordinates L-BFGS moves the RBF network's output layer in, ``"targets"``
    (PILCO's own: the network is the mean of a GP through pseudo-targets at the centres, the
    weights ``(K + target_noise^2 I)^-1 targets`` with ``K`` the SE kernel of the centres) or
    ``"weights"`` (the weights themselves). ``init``: the policy of the first learning trial and
    of every fresh start, ``"initial"`` (PILCO's own: centres at the features of states drawn
    from the initial-state distribution, lengthscales ``policy.lengthscale_init``, pseudo-targets
    normal with standard deviation ``target_std * u_max``) or ``"box"`` (the RBF network's own
    draw in its centre box, ``policy.centre_range``).
    """

    iterations: int = 150
    restarts: int = 0
    history: int = 50
    lr: float = 1.0
    search: str = "targets"
    init: str = "initial"
    target_noise: float = 0.01
    target_std: float = 0.01


@dataclass
class BlackDropsConfig:
    """Black-DROPS baseline (``algorithm = "blackdrops"``): CMA-ES on the Monte Carlo cost.

    ``population``: CMA-ES population (0: the ``cma`` default ``4 + 3 ln n``), doubled at every
    restart; ``sigma0``: initial step size in parameter units scaled per group (for the RBF
    network the centre range, 1 for log-lengthscales, ``u_max`` for weights; another policy's
    ``search_scale``); ``max_evals``: policy evaluations per start;
    ``particles``: model rollouts per evaluation (shared by the whole population).
    """

    population: int = 0
    sigma0: float = 0.5
    restarts: int = 1
    max_evals: int = 3000
    particles: int = 20
    tolfun: float = 1e-3


@dataclass
class ExperimentConfig:
    """A whole MC-PILCO experiment."""

    name: str = "cartpole"
    algorithm: str = "mcpilco"
    seed: int = 0
    trials: int = 5
    exploration_trials: int = 1
    exploration: str = "random"
    exploration_params: dict[str, Any] = field(default_factory=dict)
    episode_steps: int = 60
    device: str = "cpu"
    dtype: str = "float64"
    threads: int = 1
    processes: int = 1
    success: str = "cartpole"
    success_params: dict[str, Any] = field(default_factory=dict)
    system: SystemConfig = field(default_factory=SystemConfig)
    initial: InitialConfig = field(default_factory=InitialConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    cost: CostConfig = field(default_factory=CostConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    pilco: PILCOConfig = field(default_factory=PILCOConfig)
    blackdrops: BlackDropsConfig = field(default_factory=BlackDropsConfig)
    measurement: MeasurementConfig = field(default_factory=MeasurementConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


FEATURE_KERNEL = "se+features"
"""The model kernel that needs, and alone uses, a feature map (``model.features``)."""

CHOICES: dict[str, tuple[str, ...]] = {
    "exploration": ("random", "sinusoids", "pd"),
    "device": ("cpu", "cuda", "cuda:0", "cuda:1", "mps"),
    "dtype": ("float32", "float64"),
    "initial.kind": ("gaussian", "uniform", "mixture"),
    "model.kind": ("speed", "delta"),
    "model.kernel": ("se", "se+poly", "poly", FEATURE_KERNEL),
    "model.fit_optimizer": ("adam", "lbfgs"),
    "optim.kernel": ("auto", "numba", "torch"),
    "system.layout.set_state": ("auto", "qpos_qvel", "attribute", "reset"),
    "policy.name": ("rbf",),
    "pilco.search": ("targets", "weights"),
    "pilco.init": ("initial", "box"),
}

POLICY_REFERENCE_ALGORITHMS = ("mcpilco", "mcpilco4pms", "blackdrops")
"""Algorithms that take a policy by reference (the others need the RBF network's structure)."""
NO_ADAM_ALGORITHMS = ("pilco", "blackdrops")
"""Algorithms that do not optimise particle rollouts with the Adam schedule of ``optim``."""

REFERENCE_FIELDS = ("system.name", "cost.name", "success", "policy.name")
"""Fields that also take user code by import path, ``"module:attribute"``."""


# (lower, upper, lower inclusive) for numeric fields; None means unbounded.
RANGES: dict[str, tuple[float | None, float | None, bool]] = {
    "seed": (0, None, True),
    "trials": (0, 1000, True),
    "exploration_trials": (1, 100, True),
    "episode_steps": (1, 100000, True),
    "threads": (1, 1024, True),
    "processes": (1, 1024, True),
    "system.dt": (0, 10, False),
    "system.u_max": (0, None, False),
    "system.noise_std": (0, None, True),
    "model.poly_degree": (1, 10, True),
    "model.noise_std_init": (0, None, False),
    "model.noise_std_min": (0, None, False),
    "model.fit_iterations": (0, 100000, True),
    "model.fit_lr": (0, 10, False),
    "model.sod_threshold": (0, None, False),
    "model.output_bound": (0, None, True),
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
    "optim.grad_clip": (0, None, True),
    "optim.floor_stop_tol": (0, 1, True),
    "optim.solved_stop": (0, 1, True),
    "optim.keep_best_check": (0, 1, True),
    "optim.early_particles": (0, 10**7, True),
    "optim.early_trials": (0, 1000, True),
    "optim.unsolved_stages": (0, 1000, True),
    "optim.optimism": (0, 0.99, True),
    "optim.starts": (1, 1000, True),
    "optim.start_steps": (1, 10**7, True),
    "pilco.iterations": (1, 10**6, True),
    "pilco.restarts": (0, 1000, True),
    "pilco.history": (1, 10**4, True),
    "pilco.lr": (0, 100, False),
    "pilco.target_noise": (0, 10, False),
    "pilco.target_std": (0, 10, True),
    "blackdrops.population": (0, 10**5, True),
    "blackdrops.sigma0": (0, 100, False),
    "blackdrops.restarts": (0, 100, True),
    "blackdrops.max_evals": (1, 10**8, True),
    "blackdrops.particles": (1, 10**6, True),
    "blackdrops.tolfun": (0, None, True),
    "measurement.position_noise_std": (0, None, True),
    "measurement.velocity_filter_order": (1, 8, True),
    "measurement.velocity_cutoff_hz": (0, None, False),
    "measurement.offline_order": (1, 8, True),
    "measurement.offline_cutoff_hz": (0, None, False),
    "system.layout.reset_samples": (2, 10**6, True),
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
        # Values are free-form here; system.params are typed by the system's parameter
        # dataclass in mcpilco.config._check_system_params.
        return _plain(path, value)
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
        _check_text(path, value)
        return value
    raise TypeError(f"unsupported annotation {_type_name(tp)} at {path}")


def _key_text(key: Any) -> str:
    """A field name as it appears in messages: plain when it is a word, else quoted."""
    return key if isinstance(key, str) and re.fullmatch(r"[A-Za-z0-9_+-]+", key) else repr(key)


def _check_text(path: str, text: str) -> None:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raise ConfigError(f"{path}: {text!r} is not valid Unicode text") from None


def _plain(path: str, value: Any) -> Any:
    """A free-form parameter (``cost.params``): numbers (not NaN), booleans, strings, lists and
    tables."""
    if isinstance(value, bool | int | str):
        return _coerce(path, value, str) if isinstance(value, str) else value
    if isinstance(value, float):
        if math.isnan(value):  # +-inf is meaningful here, e.g. a cost lengthscale that ignores x
            raise ConfigError(f"{path}: expected a number, got nan")
        return value
    if isinstance(value, list):
        return [_plain(f"{path}[{i}]", v) for i, v in enumerate(value)]
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise ConfigError(f"{path}: keys must be strings, got {k!r}")
            _check_text(path, k)
            out[k] = _plain(f"{path}.{k}", v)
        return out
    raise ConfigError(
        f"{path}: expected a number, string, boolean, list or table, got "
        f"{type(value).__name__} {value!r}"
    )


def _build(cls: type, data: dict[str, Any], prefix: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = [k for k in data if k not in names]
    if unknown:
        where = f"[{prefix.rstrip('.')}]" if prefix else "the top level"
        raise ConfigError(
            f"{prefix}{_key_text(unknown[0])}: unknown field in {where}; allowed: "
            f"{', '.join(names)}"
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


def check_choices(cfg: ExperimentConfig, choices: dict[str, tuple[str, ...]]) -> None:
    """Every field of ``choices`` holds one of its values (a field of
    :data:`REFERENCE_FIELDS` holding ``module:attribute`` is left to the caller)."""
    flat = flatten(cfg.to_dict())
    for path, allowed in choices.items():
        if path in REFERENCE_FIELDS and ":" in str(flat[path]):
            continue
        if flat[path] not in allowed:
            hint = (
                ", or 'module:attribute' to import your own (a name registered from Python is "
                "unknown to a later process: use the import path)"
                if path in REFERENCE_FIELDS
                else ""
            )
            raise ConfigError(
                f"{path}: {flat[path]!r} is not allowed; choose one of {allowed}{hint}"
            )


def check(cfg: ExperimentConfig) -> None:
    """The checks that need no component: closed choices, numeric ranges and the rules that
    tie fields together (ConfigError naming the field). :func:`mcpilco.config.from_dict` adds
    the checks against the registered systems, costs, algorithms and the rest."""
    check_choices(cfg, CHOICES)
    flat = flatten(cfg.to_dict())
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
    _check_solved_stop(cfg)
    _check_adam_particle_options(cfg)
    if cfg.exploration == "pd" and cfg.algorithm != "mcpilco-tracking":
        raise ConfigError(
            "exploration: 'pd' follows the system's reference trajectory and needs "
            f"algorithm = 'mcpilco-tracking', not {cfg.algorithm!r}"
        )
    if (cfg.model.kernel == FEATURE_KERNEL) != (cfg.model.features != "none"):
        raise ConfigError(
            f"model.features: {cfg.model.features!r} with model.kernel {cfg.model.kernel!r}; "
            f"a feature map is used by (and needed for) kernel {FEATURE_KERNEL!r} only"
        )
    if cfg.model.sod_fit and not cfg.model.sod:
        raise ConfigError("model.sod_fit: fitting on the subset of data needs model.sod = true")
    if cfg.algorithm == "pilco":
        _check_pilco(cfg)
    _check_policy(cfg)
    if cfg.processes > 1:
        _check_processes(cfg)


def _check_policy(cfg: ExperimentConfig) -> None:
    """``policy.params`` belong to a policy by reference, which the RBF-specific algorithms
    cannot optimise."""
    p = cfg.policy
    if p.name == "rbf":
        if p.params:
            raise ConfigError(
                f"policy.params: the built-in 'rbf' policy takes no params (got "
                f"{', '.join(p.params)}); its settings are policy.num_basis, "
                "policy.lengthscale_init and policy.centre_range"
            )
        return
    if cfg.algorithm not in POLICY_REFERENCE_ALGORITHMS:
        raise ConfigError(
            f"policy.name: a policy by reference ({p.name!r}) needs algorithm "
            f"{' or '.join(repr(a) for a in POLICY_REFERENCE_ALGORITHMS)}; "
            f"{cfg.algorithm!r} works on the RBF network's structure"
        )


def trial_optim(oc: OptimConfig, learning_trial: int) -> OptimConfig:
    """The optimisation settings of learning trial ``learning_trial`` (1 = the first after the
    exploration): ``early_particles`` particles in the first ``early_trials``, and
    ``unsolved_stages`` and ``optimism`` in those only (0 after them)."""
    early = learning_trial <= oc.early_trials
    changes: dict[str, Any] = {}
    if oc.early_particles > 0 and early:
        changes["particles"] = oc.early_particles
    if oc.unsolved_stages and not early:
        changes["unsolved_stages"] = 0
    if oc.optimism and not early:
        changes["optimism"] = 0.0
    return dataclasses.replace(oc, **changes) if changes else oc


def _check_adam_particle_options(cfg: ExperimentConfig) -> None:
    """``optim.early_particles``, ``optim.optimism`` and ``optim.starts`` change the Adam
    schedule's particles or starts only."""
    if cfg.algorithm not in NO_ADAM_ALGORITHMS:
        return
    for name, value in (("early_particles", 0), ("optimism", 0.0), ("starts", 1)):
        if getattr(cfg.optim, name) != value:
            raise ConfigError(
                f"optim.{name}: algorithm {cfg.algorithm!r} does not use the Adam "
                f"schedule; set optim.{name} = {value}"
            )


def _check_solved_stop(cfg: ExperimentConfig) -> None:
    """``optim.solved_stop`` needs a success criterion, particles to check and an algorithm
    that runs the Adam schedule."""
    if cfg.optim.solved_stop <= 0:
        if cfg.optim.solved_confirm:
            raise ConfigError(
                "optim.solved_confirm: confirms the stop of optim.solved_stop, which is 0 (off)"
            )
        if cfg.optim.unsolved_stages:
            raise ConfigError(
                "optim.unsolved_stages: stops where the checks of optim.solved_stop predicted "
                "no success, but optim.solved_stop is 0 (off)"
            )
        if cfg.optim.keep_best_check > 0:
            raise ConfigError(
                "optim.keep_best_check: keeps a policy checked by optim.solved_stop, which is "
                "0 (off)"
            )
        return
    if cfg.success == "none":
        raise ConfigError(
            f"optim.solved_stop: {cfg.optim.solved_stop} stops when the model predicts success, "
            f"but system {cfg.system.name!r} is configured without a success criterion "
            "(success = 'none'); set success or optim.solved_stop = 0"
        )
    if cfg.optim.particles_saved < 1:
        raise ConfigError(
            "optim.solved_stop: the check rolls out optim.particles_saved particles, which is 0"
        )
    if cfg.algorithm in NO_ADAM_ALGORITHMS:
        raise ConfigError(
            f"optim.solved_stop: algorithm {cfg.algorithm!r} does not use the Adam schedule "
            "that optim.solved_stop stops; set optim.solved_stop = 0"
        )


PILCO_COSTS = ("cartpole", "cartpole-tip", "pendulum", "saturating")
"""Costs PILCO can take the expectation of under a Gaussian state (see mcpilco.moments)."""


def _check_pilco(cfg: ExperimentConfig) -> None:
    """PILCO's moment matching needs SE-kernel GPs on the delta-state model."""
    bad = []
    if cfg.model.kernel != "se":
        bad.append(f"model.kernel = {cfg.model.kernel!r}")
    if cfg.model.kind != "delta":
        bad.append(f"model.kind = {cfg.model.kind!r}")
    if bad:
        raise ConfigError(
            f"algorithm = 'pilco' does not support {' and '.join(bad)}: PILCO's analytic moment "
            "matching supports only squared-exponential GPs (model.kernel = 'se') on the "
            "delta-state model (model.kind = 'delta'); use algorithm 'mcpilco' or 'blackdrops' "
            "for other kernels and the speed-integration model"
        )
    if cfg.cost.name not in PILCO_COSTS:
        raise ConfigError(
            f"cost.name: {cfg.cost.name!r} has no expected value under a Gaussian state; "
            f"algorithm = 'pilco' supports the costs {PILCO_COSTS}"
        )


PARALLEL_ALGORITHMS = ("mcpilco", "mcpilco-tracking", "mcpilco4pms")
"""Algorithms whose policy optimisation ``processes > 1`` splits (see mcpilco.parallel)."""


def _check_processes(cfg: ExperimentConfig) -> None:
    """``processes > 1`` splits the particles of the plain MC-PILCO rollout on the CPU."""
    if cfg.algorithm not in PARALLEL_ALGORITHMS:
        raise ConfigError(
            f"processes: {cfg.processes} processes need an algorithm that optimises particle "
            f"rollouts ({', '.join(PARALLEL_ALGORITHMS)}), not {cfg.algorithm!r}; set "
            "processes = 1"
        )
    if cfg.device != "cpu":
        raise ConfigError(
            f"processes: {cfg.processes} processes need device 'cpu', not {cfg.device!r}; "
            "set processes = 1"
        )
    if cfg.optim.optimism > 0:
        raise ConfigError(
            f"optim.optimism: {cfg.optim.optimism} ranks the particles of a step by their cost, "
            f"which {cfg.processes} processes each see a share of; set processes = 1 or "
            "optim.optimism = 0"
        )
    if cfg.optim.early_particles > 0 and cfg.processes > cfg.optim.early_particles:
        raise ConfigError(
            f"processes: {cfg.processes} processes for {cfg.optim.early_particles} particles "
            "(optim.early_particles); use at most one process per particle"
        )
    if cfg.processes > cfg.optim.particles:
        raise ConfigError(
            f"processes: {cfg.processes} processes for {cfg.optim.particles} particles "
            "(optim.particles); use at most one process per particle"
        )


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a.b": v}`` for ``{"a": {"b": v}}`` (``params`` tables stay whole)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict) and k not in ("params",):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``base`` with the fields of ``over`` set, table by table. A ``params`` table is merged
    key by key while its table keeps its ``name`` (``--set system.params.action_repeat=5``
    keeps the preset's ``env_id``) and replaced whole where ``over`` names another part (the
    parameters of one cost or system mean nothing to another)."""
    out = dict(base)
    renamed = "name" in over and over["name"] != base.get("name")
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict) and not (k == "params" and renamed):
            out[k] = merge(out[k], v)
        else:
            out[k] = v
    return out


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.toml"))


def _read_toml(path: Path, seen: tuple[str, ...] = ()) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: not UTF-8 text (byte {e.start})") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot be read: {e.strerror}") from None
    parent = data.pop("extends", None)
    if parent is None:
        return data
    if not isinstance(parent, str):
        raise ConfigError(f"{path}: extends: expected a preset name, got {parent!r}")
    if parent in seen:
        raise ConfigError(f"{path}: extends: preset {parent!r} extends itself")
    return merge(_read_toml(_preset_path(parent), (*seen, parent)), data)


def _preset_path(name: str) -> Path:
    p = PRESET_DIR / f"{name}.toml"
    if not p.is_file():
        raise ConfigError(
            f"unknown preset {name!r}; available presets: {', '.join(preset_names())}"
        )
    return p


def preset_path(name: str) -> Path:
    """The file of the preset ``name``; a ConfigError listing the presets when there is none."""
    return _preset_path(name)


def read(
    name_or_path: str | Path, overrides: dict[str, Any] | None = None
) -> tuple[Path, dict[str, Any]]:
    """The file of a preset name or a TOML path, and its table (``extends`` resolved,
    ``overrides`` merged in), not yet checked.

    A :class:`~pathlib.Path`, or a string that ends in ``.toml`` or holds a path separator, is
    a path; any other string is a preset name: it never resolves to a file of that name in the
    working directory."""
    if isinstance(name_or_path, Path):
        path = name_or_path
    else:
        text = str(name_or_path)
        is_path = text.endswith(".toml") or os.sep in text or (os.altsep or os.sep) in text
        path = Path(text) if is_path else _preset_path(text)
    data = _read_toml(path)
    if overrides:
        data = merge(data, overrides)
    return path, data


def build(data: dict[str, Any]) -> ExperimentConfig:
    """The typed config of a (possibly partial) nested table: unknown fields and wrong types
    refused, nothing else checked yet (see :func:`check`)."""
    if not isinstance(data, dict):
        raise ConfigError(f"the config must be a table of fields, got {type(data).__name__}")
    return _build(ExperimentConfig, data)


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else _toml_value(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        # JSON escapes are TOML basic-string escapes; TOML also wants DEL escaped.
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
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
