"""Partial measurements: which state components a rig measures, and how velocities are estimated.

Real rigs measure positions (encoders, cameras); velocities come from numerical differentiation
and filters. This module holds the three parts of that chain used by MC-PILCO4PMS:

* :class:`MeasurementModel`: which components are measured, their noise, and the coefficients of
  the online velocity estimator (finite differences followed by a discrete low-pass Butterworth
  filter of configurable order and cut-off).
* :class:`OnlineEstimator`: that estimator as a stateful filter. The same object works on numpy
  arrays (the loop next to the rig, one state ``[n_measured]``) and on torch tensors (one filter
  state per particle, ``[M, n_measured]``, differentiable), so both chains compute the same
  numbers. :class:`MeasuredSystem` wraps a simulated plant so that ``reset``/``step`` return
  the estimate the policy sees, while ``state`` stays the noiseless state.
* :func:`offline_process`: training data from a measured trial: zero-phase Butterworth filtering
  of the positions (``scipy.signal.filtfilt``) and central differences for the velocities; the
  first and last samples, which have no central difference, are dropped.

The estimate has the width of the state: measured components are their measurement, each
unmeasured velocity is the filtered finite difference of its measured position. At the first
sample of an episode the finite difference is taken as zero (the previous measurement is taken
equal to the first one) and the filter starts at rest. A measured component may arrive
``delay`` samples late (a camera's latency): its measurement at step ``t`` is the component at
step ``t - delay`` (the initial state while ``t < delay``), so the policy acts on old positions;
:func:`offline_process` shifts it back into line before the model learns from it.

The numpy part imports neither torch nor the rest of mcpilco at import time, so a rig computer can
use :class:`OnlineEstimator` next to :mod:`mcpilco.deploy`.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from mcpilco.spec import StateSpec

log = logging.getLogger(__name__)


def butterworth(order: int, cutoff_hz: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Discrete low-pass Butterworth coefficients ``(b, a)`` (``a[0] == 1``), bilinear transform.

    Raises:
        ValueError: when the cut-off is not strictly between 0 and the Nyquist frequency.
    """
    from scipy.signal import butter

    nyquist = 0.5 / dt
    if not 0 < cutoff_hz < nyquist:
        raise ValueError(
            f"cut-off {cutoff_hz} Hz must lie strictly between 0 and the Nyquist frequency "
            f"{nyquist:g} Hz of dt = {dt:g} s"
        )
    if order < 1:
        raise ValueError(f"filter order must be at least 1, got {order}")
    b, a = butter(int(order), cutoff_hz, btype="low", fs=1.0 / dt)
    return np.asarray(b, dtype=np.float64), np.asarray(a, dtype=np.float64)


@dataclass(frozen=True)
class MeasurementModel:
    """What a rig measures and how the missing velocities are estimated online.

    Attributes:
        spec: The state description.
        dt: Sampling time (s).
        measured: Indices of the measured state components, in state order.
        noise_std: ``[n_measured]`` std of the additive Gaussian noise on each measurement.
        estimated: Indices of the velocities that are estimated (not measured).
        sources: ``sources[k]`` is the index of the measured position whose finite difference
            estimates ``estimated[k]``.
        b: Numerator coefficients of the online low-pass filter.
        a: Denominator coefficients (``a[0] == 1``).
        offline_b: Numerator of the offline (zero-phase) filter.
        offline_a: Denominator of the offline filter.
        delay: ``[n_measured]`` samples by which each measurement lags its component (empty:
            none lags).
    """

    spec: StateSpec
    dt: float
    measured: tuple[int, ...]
    noise_std: np.ndarray
    estimated: tuple[int, ...]
    sources: tuple[int, ...]
    b: np.ndarray
    a: np.ndarray
    offline_b: np.ndarray
    offline_a: np.ndarray
    delay: tuple[int, ...] = ()

    @classmethod
    def build(
        cls,
        spec: StateSpec,
        dt: float,
        measured: Sequence[str] = (),
        position_noise_std: float = 0.0,
        other_noise_std: float | np.ndarray = 0.0,
        velocity_filter_order: int = 1,
        velocity_cutoff_hz: float = 5.0,
        offline_order: int = 2,
        offline_cutoff_hz: float = 5.0,
        field: str = "measurement",
        noise_std: dict[str, float] | None = None,
        delay_steps: dict[str, int] | None = None,
    ) -> MeasurementModel:
        """A measurement model from component names.

        Args:
            spec: State description.
            dt: Sampling time (s).
            measured: Names of the measured components; empty means every component.
            position_noise_std: Noise std on measured positions.
            other_noise_std: Noise std on other measured components (scalar or ``[dx]``).
            velocity_filter_order: Order of the online low-pass filter.
            velocity_cutoff_hz: Its cut-off frequency (Hz), below the Nyquist frequency.
            offline_order: Order of the zero-phase offline Butterworth filter.
            offline_cutoff_hz: Its cut-off frequency (Hz).
            field: Name used in error messages (the config section).
            noise_std: Noise std of single measured components by name (a camera's and an
                encoder's differ), in place of the two defaults above.
            delay_steps: Samples by which measured components arrive late, by name.

        Raises:
            ValueError: naming the field, for an unknown or repeated component name, an
                unmeasured component that is not a velocity of a measured position, a
                cut-off outside ``(0, Nyquist)``, a negative noise std or a delay that is not
                a non-negative integer of a measured component.
        """
        idx = _measured_indices(spec, measured, field)
        estimated, sources = _estimated_velocities(spec, idx, field)
        other = np.broadcast_to(np.asarray(other_noise_std, dtype=np.float64), (spec.dim,))
        named = _by_measured_name(spec, idx, noise_std or {}, f"{field}.noise_std", float)
        std = np.array(
            [named.get(j, position_noise_std if j in spec.positions else other[j]) for j in idx],
            np.float64,
        )
        if (std < 0).any():
            raise ValueError(f"{field}: noise std must be non-negative, got {std}")
        lags = _by_measured_name(spec, idx, delay_steps or {}, f"{field}.delay_steps", int)
        delay = tuple(lags.get(j, 0) for j in idx) if any(lags.values()) else ()
        try:
            b, a = butterworth(velocity_filter_order, velocity_cutoff_hz, dt)
        except ValueError as e:
            raise ValueError(f"{field}.velocity_cutoff_hz: {e}") from None
        try:
            ob, oa = butterworth(offline_order, offline_cutoff_hz, dt)
        except ValueError as e:
            raise ValueError(f"{field}.offline_cutoff_hz: {e}") from None
        return cls(spec, float(dt), idx, std, tuple(estimated), tuple(sources), b, a, ob, oa, delay)

    @classmethod
    def from_config(cls, cfg: Any, spec: StateSpec, dt: float, system_noise_std: Any = 0.0):
        """From a :class:`~mcpilco.config.MeasurementConfig`; ``system_noise_std`` is the noise
        of measured components that are not positions."""
        return cls.build(
            spec,
            dt,
            cfg.measured,
            cfg.position_noise_std,
            system_noise_std,
            cfg.velocity_filter_order,
            cfg.velocity_cutoff_hz,
            cfg.offline_order,
            cfg.offline_cutoff_hz,
            noise_std=cfg.noise_std,
            delay_steps=cfg.delay_steps,
        )

    @property
    def partial(self) -> bool:
        """True when some component is estimated rather than measured."""
        return bool(self.estimated)

    @property
    def measured_names(self) -> list[str]:
        return [self.spec.names[j] for j in self.measured]

    @property
    def max_delay(self) -> int:
        """The largest delay of a measured component (samples; 0 when none lags)."""
        return max(self.delay, default=0)

    def lagged(self, history: Sequence[Any]) -> Any:
        """The state ``[..., dx]`` as the sensors report it now, from the states so far
        (``history``, oldest first, the current one last; numpy arrays or torch tensors): each
        measured component from ``delay`` steps back (the oldest state where the history is
        shorter), every other component current."""
        if not self.delay:
            return history[-1]
        n, lag = len(history), dict(zip(self.measured, self.delay))
        cols = [history[max(n - 1 - lag.get(j, 0), 0)][..., j] for j in range(self.spec.dim)]
        if _is_torch(history[-1]):
            import torch

            return torch.stack(cols, dim=-1)
        return np.stack(cols, axis=-1)

    def measure(self, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Noisy measurement ``[..., n_measured]`` of noiseless states ``x [..., dx]`` (numpy;
        with delays, ``x`` is :meth:`lagged`)."""
        x = np.asarray(x, dtype=np.float64)
        y = x[..., list(self.measured)]
        return y + self.noise_std * rng.standard_normal(y.shape)

    def estimator(self) -> OnlineEstimator:
        """A fresh online estimator (call its ``reset`` first)."""
        return OnlineEstimator(self)

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible description, enough for a rig to rebuild the online estimator."""
        return {
            "dt": self.dt,
            "state_names": list(self.spec.names),
            "measured": self.measured_names,
            "noise_std": self.noise_std.tolist(),
            "estimated": [self.spec.names[j] for j in self.estimated],
            "sources": [self.spec.names[j] for j in self.sources],
            "filter_b": self.b.tolist(),
            "filter_a": self.a.tolist(),
            "delay_steps": list(self.delay) or [0] * len(self.measured),
        }


def measurement_from_dict(d: dict[str, Any], spec: StateSpec) -> MeasurementModel:
    """Rebuild the online part of a model from :meth:`MeasurementModel.to_dict` (e.g. on the
    rig computer, from a serve request); ``spec`` is the state description (its names must
    match ``d["state_names"]``). The offline filter is not part of the dict and is left empty."""
    if list(spec.names) != list(d["state_names"]):
        raise ValueError(f"state names {d['state_names']} do not match the spec {spec.names}")
    names = list(spec.names)
    return MeasurementModel(
        spec,
        float(d["dt"]),
        tuple(names.index(n) for n in d["measured"]),
        np.asarray(d["noise_std"], dtype=np.float64),
        tuple(names.index(n) for n in d["estimated"]),
        tuple(names.index(n) for n in d["sources"]),
        np.asarray(d["filter_b"], dtype=np.float64),
        np.asarray(d["filter_a"], dtype=np.float64),
        np.zeros(0),
        np.zeros(0),
        tuple(int(v) for v in d.get("delay_steps", ())) if any(d.get("delay_steps", ())) else (),
    )


def _is_torch(x: Any) -> bool:
    return type(x).__module__.startswith("torch")


class OnlineEstimator:
    """Finite differences plus a low-pass IIR filter, one filter state per batch element.

    Works on numpy arrays and on torch tensors (out-of-place operations only, so gradients flow
    from the estimate back to the measurements). The filter is applied in transposed direct form
    II, which gives exactly ``scipy.signal.lfilter(b, a, v)`` started from rest.

    Args:
        model: The measurement model (which components, filter coefficients, ``dt``).

    Example:
        >>> est = model.estimator()                       # doctest: +SKIP
        >>> x_hat = est.reset(y0)   # y0 [n_measured] -> x_hat [dx]; velocities 0
        >>> x_hat = est.update(y1)  # filtered (y1 - y0) / dt in the velocity slots
    """

    def __init__(self, model: MeasurementModel) -> None:
        self.model = model
        self._b = [float(v) for v in model.b]
        self._a = [float(v) for v in model.a]
        meas, est = list(model.measured), list(model.estimated)
        self._src = [meas.index(q) for q in model.sources]
        # state column j of the estimate is column order[j] of [measurements, velocities]
        self._order = [
            meas.index(j) if j in meas else len(meas) + est.index(j) for j in range(model.spec.dim)
        ]
        self._index: dict[Any, tuple[Any, Any]] = {}  # torch device -> (sources, order)
        self._prev: Any = None
        self._z: list[Any] = []

    def _torch_index(self, device: Any) -> tuple[Any, Any]:
        """Index tensors of the sources (None when they are the measurements, in order) and of
        the order, made once per device (``index_select`` with a tensor is the cheapest
        gather; the rollout calls this at every time step)."""
        if device not in self._index:
            import torch

            same = self._src == list(range(len(self.model.measured)))
            src = None if same else torch.tensor(self._src, device=device)
            self._index[device] = (src, torch.tensor(self._order, device=device))
        return self._index[device]

    def _source(self, y: Any) -> Any:
        if not self._src:
            return y[..., :0]
        if _is_torch(y):
            src = self._torch_index(y.device)[0]
            return y if src is None else y.index_select(-1, src)
        return np.asarray(y)[..., self._src]

    def _assemble(self, y: Any, v: Any) -> Any:
        if _is_torch(y):
            import torch

            return torch.cat([y, v], dim=-1).index_select(-1, self._torch_index(y.device)[1])
        return np.concatenate([y, v], axis=-1)[..., self._order]

    def reset(self, y0: Any) -> Any:
        """Start from the first measurement ``y0 [..., n_measured]``; returns the estimate
        ``[..., dx]`` (velocities zero)."""
        if not _is_torch(y0):
            y0 = np.asarray(y0, dtype=np.float64)
        self._check(y0)
        s = self._source(y0)
        self._prev = s
        self._z = [s * 0.0 for _ in range(len(self._a) - 1)]
        return self._assemble(y0, s * 0.0)

    def update(self, y: Any) -> Any:
        """Feed the next measurement ``y [..., n_measured]``; returns the estimate ``[..., dx]``."""
        if self._prev is None:
            raise RuntimeError("OnlineEstimator.update: call reset() first")
        if not _is_torch(y):
            y = np.asarray(y, dtype=np.float64)
        self._check(y)
        s = self._source(y)
        v = (s - self._prev) / self.model.dt
        self._prev = s
        b, a, z = self._b, self._a, self._z
        out = b[0] * v + z[0] if z else b[0] * v
        n = len(z)
        self._z = [b[i + 1] * v - a[i + 1] * out for i in range(n)]
        for i in range(n - 1):
            self._z[i] = self._z[i] + z[i + 1]
        return self._assemble(y, out)

    def _check(self, y: Any) -> None:
        n = len(self.model.measured)
        if y.shape[-1] != n:
            raise ValueError(
                f"measurement has width {y.shape[-1]}, expected {n} "
                f"({', '.join(self.model.measured_names)})"
            )

    def run(self, y: np.ndarray) -> np.ndarray:
        """Estimates ``[T+1, dx]`` of a whole measured episode ``y [T+1, n_measured]`` (numpy)."""
        y = np.asarray(y, dtype=np.float64)
        out = [self.reset(y[0])]
        out += [self.update(y[t]) for t in range(1, y.shape[0])]
        return np.stack(out)


def offline_process(
    model: MeasurementModel, states: np.ndarray, inputs: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Training data of one measured trial.

    Measured positions that feed an estimated velocity are filtered forward and backward with the
    offline Butterworth filter (zero phase); each estimated velocity is the central difference
    ``(q[t+1] - q[t-1]) / (2 dt)`` of its filtered position. The first and last samples are
    dropped, and with them the inputs applied at the first and at the last sample. Delayed
    components are first shifted back by their delay (the sample of step ``t + delay`` is the
    component at step ``t``), which leaves ``max_delay`` fewer samples.

    Args:
        model: The measurement model.
        states: ``[T+1, dx]`` estimates as recorded (measured components in their columns;
            the estimated columns are ignored).
        inputs: ``[T, du]`` applied inputs.

    Returns:
        ``states [T-1-D, dx]`` and ``inputs [T-2-D, du]``, ``D`` the largest delay.

    Raises:
        ValueError: when the trial is too short for the offline filter.
    """
    from scipy.signal import filtfilt

    states = np.asarray(states, dtype=np.float64)
    inputs = np.asarray(inputs, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != model.spec.dim:
        raise ValueError(f"states: shape {states.shape}, expected (T+1, {model.spec.dim})")
    if inputs.ndim != 2 or inputs.shape[0] != states.shape[0] - 1:
        raise ValueError(f"inputs: shape {inputs.shape}, expected ({states.shape[0] - 1}, du)")
    states, inputs = _realign(model, states, inputs)
    out = states.copy()
    if model.partial:
        padlen = 3 * max(len(model.offline_a), len(model.offline_b))
        if states.shape[0] <= padlen:
            raise ValueError(
                f"trial of {states.shape[0]} samples is too short for the offline filter of "
                f"order {len(model.offline_a) - 1}: it needs more than {padlen}"
            )
        src = sorted(set(model.sources))
        out[:, src] = filtfilt(model.offline_b, model.offline_a, states[:, src], axis=0)
        for j, q in zip(model.estimated, model.sources):
            out[1:-1, j] = (out[2:, q] - out[:-2, q]) / (2.0 * model.dt)
    return out[1:-1], inputs[1:-1]


def _realign(
    model: MeasurementModel, states: np.ndarray, inputs: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``states`` with every delayed component shifted back into line with the others (the
    last ``max_delay`` samples, which hold no complete state, dropped) and the inputs with them."""
    lag = model.max_delay
    if not lag:
        return states, inputs
    n = states.shape[0] - lag
    if n < 2:
        raise ValueError(f"trial of {states.shape[0]} samples is too short for a delay of {lag}")
    out = states[:n].copy()
    for j, d in zip(model.measured, model.delay):
        out[:, j] = states[d : d + n, j]
    return out, inputs[: n - 1]


class MeasuredSystem:
    """A simulated plant seen through a measurement model and the online estimator.

    ``reset`` and ``step`` return the estimate ``[dx]`` the policy acts on (see the module
    docstring); :attr:`state` is the noiseless state, :attr:`last_measurement` the raw
    measurement ``[n_measured]`` and :attr:`noise_std` the noise of the measurement model.
    Every other attribute (``spec``, ``dt``, ``u_max``, ``input_dim``, ``transition``, ...) is
    the wrapped system's.

    Args:
        system: A :class:`~mcpilco.systems.base.System`.
        model: The measurement model.
    """

    def __init__(self, system: Any, model: MeasurementModel) -> None:
        self.system = system
        self.measurement = model
        self._est: OnlineEstimator | None = None
        self._state: np.ndarray | None = None
        self._history: list[np.ndarray] = []  # the last max_delay + 1 states, for the delays
        self.last_measurement: np.ndarray | None = None

    def __getattr__(self, name: str) -> Any:
        if name in ("system", "measurement", "_state", "_est", "_history"):
            raise AttributeError(name)
        return getattr(self.system, name)

    @property
    def noise_std(self) -> np.ndarray:
        """``[dx]`` std of the additive Gaussian noise on each component of the returned state:
        that of the measurement model (``measurement.noise_std``) on measured components, 0 on
        estimated velocities, which get no additive noise (their error comes from the finite
        difference of the noisy positions). The wrapped system's own ``noise_std`` is not
        applied."""
        std = np.zeros(self.system.spec.dim)
        std[list(self.measurement.measured)] = self.measurement.noise_std
        return std

    @property
    def state(self) -> np.ndarray:
        """``[dx]`` the noiseless current state (a copy)."""
        if self._state is None:
            raise RuntimeError("MeasuredSystem.state: call reset() first")
        return self._state.copy()

    def reset(self, x0: np.ndarray | None, rng: np.random.Generator) -> np.ndarray:
        """Start an episode at ``x0`` (or a sampled state); returns the first estimate ``[dx]``."""
        x = self.system.sample_initial(rng) if x0 is None else x0
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        if x.shape != (self.system.spec.dim,):
            raise ValueError(
                f"initial state has shape {x.shape}, expected ({self.system.spec.dim},)"
            )
        self._state = x.copy()
        self._history = [self._state]
        self._est = self.measurement.estimator()
        self.last_measurement = self.measurement.measure(self._state, rng)
        return self._est.reset(self.last_measurement)

    def step(self, u: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Apply ``u`` (clipped) for one sample; returns the next estimate ``[dx]``."""
        if self._est is None or self._state is None:
            raise RuntimeError("MeasuredSystem.step: call reset() first")
        u = self.system.clip_input(u)
        self._state = np.asarray(self.system.transition(self._state, u), dtype=np.float64)
        self._history = [*self._history, self._state][-(self.measurement.max_delay + 1) :]
        self.last_measurement = self.measurement.measure(
            self.measurement.lagged(self._history), rng
        )
        return self._est.update(self.last_measurement)


def measured_system(system: Any, cfg: Any) -> Any:
    """``system`` wrapped in :class:`MeasuredSystem` when ``cfg`` (a
    :class:`~mcpilco.config.MeasurementConfig`) names the measured components, else unchanged."""
    if not cfg.measured:
        return system
    model = MeasurementModel.from_config(cfg, system.spec, system.dt, system.noise_std)
    return MeasuredSystem(system, model)


def check_config(cfg: Any) -> None:
    """Validate ``cfg.measurement`` of an :class:`~mcpilco.config.ExperimentConfig` against
    its system, raising :class:`~mcpilco.config.ConfigError` naming the field."""
    from mcpilco.errors import ConfigError

    m = cfg.measurement
    if not m.measured:
        if cfg.algorithm == "mcpilco4pms":
            raise ConfigError(
                "measurement.measured: algorithm 'mcpilco4pms' needs a partially measured "
                "system; list the measured components, e.g. measured = ['p', 'theta']"
            )
        return
    from mcpilco.systems import system_from_config

    sc = cfg.system
    try:
        system = system_from_config(sc)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    try:
        model = MeasurementModel.from_config(m, system.spec, system.dt, system.noise_std)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    if cfg.algorithm == "mcpilco4pms" and not model.partial:
        raise ConfigError(
            "measurement.measured: every component is measured, nothing to estimate; "
            "algorithm 'mcpilco4pms' needs unmeasured velocities"
        )


def _measured_indices(spec: StateSpec, measured: Sequence[str], field: str) -> tuple[int, ...]:
    """Sorted state indices of the ``measured`` names (every component when empty)."""
    names = list(spec.names)
    if not measured:
        return tuple(range(spec.dim))
    idx: list[int] = []
    for i, n in enumerate(measured):
        if n not in names:
            raise ValueError(
                f"{field}.measured[{i}]: {n!r} is not a state component; "
                f"the state has {', '.join(names)}"
            )
        if names.index(n) in idx:
            raise ValueError(f"{field}.measured[{i}]: {n!r} is listed twice")
        idx.append(names.index(n))
    return tuple(sorted(idx))


def _by_measured_name(
    spec: StateSpec, idx: tuple[int, ...], values: dict[str, Any], field: str, kind: type
) -> dict[int, Any]:
    """``values`` by measured component name as ``{state index: value}``; a name that is not
    measured, or a value that is not a non-negative ``kind``, is a ValueError naming it."""
    out = {}
    for name, v in values.items():
        if name not in spec.names or spec.names.index(name) not in idx:
            raise ValueError(f"{field}.{name}: not a measured component; measured: "
                             f"{', '.join(spec.names[j] for j in idx)}")  # fmt: skip
        ok = isinstance(v, int | float) and not isinstance(v, bool) and v >= 0
        if kind is int:
            ok = ok and isinstance(v, int)
        if not ok or not np.isfinite(v):
            what = "integer number of samples" if kind is int else "finite number"
            raise ValueError(f"{field}.{name}: expected a non-negative {what}, got {v!r}")
        out[spec.names.index(name)] = kind(v)
    return out


def _estimated_velocities(
    spec: StateSpec, idx: tuple[int, ...], field: str
) -> tuple[list[int], list[int]]:
    """The unmeasured components (each must be a velocity) and the positions they are
    estimated from."""
    estimated, sources = [], []
    for j in range(spec.dim):
        if j in idx:
            continue
        if j not in spec.velocities:
            raise ValueError(
                f"{field}.measured: {spec.names[j]!r} is not measured and is not a velocity, so "
                "it cannot be estimated; measure it or every position"
            )
        # Every unmeasured component is a velocity, so every position is measured.
        estimated.append(j)
        sources.append(spec.positions[spec.velocities.index(j)])
    return estimated, sources
