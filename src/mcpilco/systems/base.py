"""Simulated plants: the abstract :class:`System`, ODE plants with zero-order hold, episodes.

Systems work in numpy (not torch): they stand in for the real rig, which the learning code only
sees through measured states.

Conventions:
    * ``dx`` is the state dimension (``system.spec.dim``), ``du`` the input dimension.
    * An input is held constant over one sampling interval ``dt`` (zero-order hold) and is
      clipped to ``[-u_max, u_max]`` before it is applied.
    * ``step`` and ``reset`` return the *measured* state (noiseless state plus Gaussian noise of
      std ``noise_std``); :attr:`System.state` is the noiseless state.
"""

from __future__ import annotations

import abc
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from mcpilco.spec import StateSpec

logger = logging.getLogger(__name__)

INPUT_TOLERANCE = 1e-3
"""A measured input may exceed the system's ``u_max`` by this fraction (rounding in the rig's
log); beyond it a data file from a rig is refused (:mod:`mcpilco.serve`)."""

STATE_LIMIT = 1e4
"""The largest magnitude a measured state component may have (metres, radians, their rates):
beyond it (or when not finite) a data file from a rig is refused as physically absurd."""

Controller = Callable[[np.ndarray, int], np.ndarray]
"""A policy as seen by :func:`run_episode`: ``(measured_state [dx], t) -> input [du]``."""


def _as_vector(value: Any, dim: int, name: str) -> np.ndarray:
    """Broadcast a scalar or a length-``dim`` sequence to a float64 vector ``[dim]``."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(dim, float(arr))
    if arr.shape != (dim,):
        raise ValueError(f"{name}: expected a scalar or shape ({dim},), got shape {arr.shape}")
    return arr.copy()


@dataclass
class Trajectory:
    """One episode on a system.

    Attributes:
        states: ``[T+1, dx]`` measured states (what the learner sees).
        true_states: ``[T+1, dx]`` noiseless states (for evaluation only).
        inputs: ``[T, du]`` inputs actually applied (after clipping); ``inputs[t]`` is held
            between ``times[t]`` and ``times[t+1]``.
        times: ``[T+1]`` sample times in seconds.
    """

    states: np.ndarray
    true_states: np.ndarray
    inputs: np.ndarray
    times: np.ndarray

    def __post_init__(self) -> None:
        self.states = np.asarray(self.states, dtype=np.float64)
        self.true_states = np.asarray(self.true_states, dtype=np.float64)
        self.inputs = np.asarray(self.inputs, dtype=np.float64)
        self.times = np.asarray(self.times, dtype=np.float64)
        if self.states.ndim != 2 or self.true_states.shape != self.states.shape:
            raise ValueError(
                f"Trajectory: states {self.states.shape} and true_states "
                f"{self.true_states.shape} must both be [T+1, dx]"
            )
        n = self.states.shape[0]
        if self.inputs.ndim != 2 or self.inputs.shape[0] != n - 1:
            raise ValueError(f"Trajectory: inputs {self.inputs.shape} must be [T, du], T = {n - 1}")
        if self.times.shape != (n,):
            raise ValueError(f"Trajectory: times {self.times.shape} must be [T+1] = [{n}]")

    @property
    def num_steps(self) -> int:
        """``T``, the number of transitions."""
        return self.inputs.shape[0]

    def to_dict(self) -> dict[str, np.ndarray]:
        """The four arrays by name (e.g. for ``np.savez``)."""
        return {
            "states": self.states,
            "true_states": self.true_states,
            "inputs": self.inputs,
            "times": self.times,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Trajectory:
        """Inverse of :meth:`to_dict`; accepts any mapping with the four keys (e.g. an NpzFile)."""
        missing = [k for k in ("states", "true_states", "inputs", "times") if k not in d]
        if missing:
            raise ValueError(f"Trajectory.from_dict: missing key(s) {missing}")
        return cls(
            states=np.array(d["states"]),
            true_states=np.array(d["true_states"]),
            inputs=np.array(d["inputs"]),
            times=np.array(d["times"]),
        )


class System(abc.ABC):
    """A sampled plant with measurement noise.

    Subclasses implement :meth:`transition` (noiseless ZOH step) and :meth:`sample_initial`.

    Attributes:
        spec: What each state component is.
        dt: Sampling time in seconds.
        input_dim: ``du``.
        u_max: ``[du]`` input bounds; inputs are clipped to ``[-u_max, u_max]``.
        noise_std: ``[dx]`` std of the additive Gaussian measurement noise.
    """

    def __init__(
        self,
        spec: StateSpec,
        dt: float,
        u_max: float | np.ndarray,
        noise_std: float | np.ndarray,
        input_dim: int = 1,
    ) -> None:
        if not dt > 0:
            raise ValueError(f"dt must be positive, got {dt}")
        if input_dim < 1:
            raise ValueError(f"input_dim must be at least 1, got {input_dim}")
        self.spec = spec
        self.dt = float(dt)
        self.input_dim = int(input_dim)
        self.u_max = _as_vector(u_max, self.input_dim, "u_max")
        if np.any(self.u_max <= 0):
            raise ValueError(f"u_max must be positive, got {self.u_max}")
        self.noise_std = _as_vector(noise_std, spec.dim, "noise_std")
        if np.any(self.noise_std < 0):
            raise ValueError(f"noise_std must be non-negative, got {self.noise_std}")
        self._state: np.ndarray | None = None

    @property
    def state_dim(self) -> int:
        """``dx``."""
        return self.spec.dim

    @property
    def state(self) -> np.ndarray:
        """``[dx]`` the noiseless current state (a copy)."""
        if self._state is None:
            raise RuntimeError("System.state: call reset() first")
        return self._state.copy()

    @abc.abstractmethod
    def sample_initial(self, rng: np.random.Generator) -> np.ndarray:
        """Draw a noiseless initial state ``[dx]`` from the default initial distribution."""

    @abc.abstractmethod
    def transition(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Noiseless state after one sampling interval with input ``u`` held constant.

        Args:
            x: ``[dx]`` state.
            u: ``[du]`` input, already within bounds.

        Returns:
            ``[dx]`` next state.
        """

    def clip_input(self, u: np.ndarray) -> np.ndarray:
        """``[du]`` input clipped to ``[-u_max, u_max]``."""
        u = np.asarray(u, dtype=np.float64).reshape(self.input_dim)
        return np.clip(u, -self.u_max, self.u_max)

    def measure(self, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``x + noise_std * eps``, ``eps ~ N(0, I)``; ``x`` is ``[..., dx]``."""
        x = np.asarray(x, dtype=np.float64)
        return x + self.noise_std * rng.standard_normal(x.shape)

    def reset(self, x0: np.ndarray | None, rng: np.random.Generator) -> np.ndarray:
        """Start an episode.

        Args:
            x0: ``[dx]`` noiseless initial state, or None to draw it with :meth:`sample_initial`.
            rng: Source of the initial state (when sampled) and of the measurement noise.

        Returns:
            ``[dx]`` the measured initial state.
        """
        if x0 is None:
            x = np.asarray(self.sample_initial(rng), dtype=np.float64)
        else:
            x = _as_vector(x0, self.state_dim, "x0")
        if x.shape != (self.state_dim,):
            raise ValueError(f"initial state has shape {x.shape}, expected ({self.state_dim},)")
        self._state = x.copy()
        return self.measure(x, rng)

    def step(self, u: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Apply ``u`` (clipped) for ``dt`` seconds and return the measured next state ``[dx]``."""
        if self._state is None:
            raise RuntimeError("System.step: call reset() first")
        self._state = np.asarray(self.transition(self._state, self.clip_input(u)), np.float64)
        return self.measure(self._state, rng)


def run_episode(
    system: System,
    policy: Controller,
    steps: int,
    rng: np.random.Generator,
    x0: np.ndarray | None = None,
) -> Trajectory:
    """Run ``policy`` on ``system`` for ``steps`` sampling intervals.

    Args:
        system: The plant; it is reset at the start.
        policy: ``policy(measured_state [dx], t) -> input [du]`` (a scalar is accepted when
            ``du == 1``). It only ever sees measured states.
        steps: ``T``, number of inputs applied.
        rng: Source of the initial state (when ``x0`` is None) and of the measurement noise.
        x0: ``[dx]`` noiseless initial state, or None to sample it.

    Returns:
        The :class:`Trajectory` with ``T + 1`` states and ``T`` (clipped) inputs.

    Raises:
        ValueError: if the policy returns an input of the wrong shape or a non-finite input,
            or the state becomes non-finite; the message names the time step ``t``.
    """
    if steps < 0:
        raise ValueError(f"steps must be non-negative, got {steps}")
    dx, du = system.state_dim, system.input_dim
    states = np.empty((steps + 1, dx))
    true_states = np.empty((steps + 1, dx))
    inputs = np.empty((steps, du))
    y = system.reset(x0, rng)
    states[0], true_states[0] = y, system.state
    for t in range(steps):
        u = np.asarray(policy(states[t].copy(), t), dtype=np.float64)
        if u.shape != (du,) and not (du == 1 and u.shape == ()):
            raise ValueError(f"policy output at t={t} has shape {u.shape}, expected ({du},)")
        u = u.reshape(du)
        if not np.all(np.isfinite(u)):
            raise ValueError(f"policy output at t={t} is not finite: {u}")
        inputs[t] = system.clip_input(u)
        y = system.step(inputs[t], rng)
        if not (np.all(np.isfinite(y)) and np.all(np.isfinite(system.state))):
            raise ValueError(
                f"state became non-finite at t={t + 1} (after input {inputs[t]} at t={t})"
            )
        states[t + 1], true_states[t + 1] = y, system.state
    times = system.dt * np.arange(steps + 1)
    return Trajectory(states=states, true_states=true_states, inputs=inputs, times=times)


class ODESystem(System):
    """A continuous-time plant ``dx/dt = f(x, u, params)`` sampled with zero-order hold.

    Each interval ``dt`` is integrated with ``substeps`` fixed steps of classical RK4 (no step
    size control: deterministic and fast, 4 * substeps calls of ``f`` per :meth:`step`).

    Args:
        spec: State description.
        dynamics: Pure function ``f(x [..., dx], u [..., du], params) -> dx/dt [..., dx]``
            (numpy).
        params: Parameter object passed to ``dynamics`` unchanged.
        dt: Sampling time in seconds.
        u_max: Input bound(s), scalar or ``[du]``.
        noise_std: Measurement noise std, scalar or ``[dx]``.
        x0_mean: Mean of the default initial distribution, scalar or ``[dx]``.
        x0_std: Std of the default (Gaussian, diagonal) initial distribution, scalar or ``[dx]``.
        substeps: RK4 steps per sampling interval.
        input_dim: ``du``.
    """

    def __init__(
        self,
        spec: StateSpec,
        dynamics: Callable[[np.ndarray, np.ndarray, Any], np.ndarray],
        params: Any,
        dt: float,
        u_max: float | np.ndarray,
        noise_std: float | np.ndarray,
        x0_mean: float | np.ndarray = 0.0,
        x0_std: float | np.ndarray = 0.0,
        substeps: int = 10,
        input_dim: int = 1,
    ) -> None:
        super().__init__(spec, dt, u_max, noise_std, input_dim=input_dim)
        if substeps < 1:
            raise ValueError(f"substeps must be at least 1, got {substeps}")
        self.dynamics = dynamics
        self.params = params
        self.substeps = int(substeps)
        self.x0_mean = _as_vector(x0_mean, spec.dim, "x0_mean")
        self.x0_std = _as_vector(x0_std, spec.dim, "x0_std")
        if np.any(self.x0_std < 0):
            raise ValueError(f"x0_std must be non-negative, got {self.x0_std}")

    def sample_initial(self, rng: np.random.Generator) -> np.ndarray:
        """``x0_mean + x0_std * eps``, ``eps ~ N(0, I)``: ``[dx]``."""
        return self.x0_mean + self.x0_std * rng.standard_normal(self.state_dim)

    def derivative(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``f(x, u, params)``: ``[..., dx]``."""
        return self.dynamics(x, u, self.params)

    def transition(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """RK4 integration of one ZOH interval; works on ``[..., dx]`` / ``[..., du]`` batches."""
        x = np.asarray(x, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        return rk4(self.dynamics, x, u, self.params, self.dt, self.substeps)


@dataclass(frozen=True)
class PlantDefaults:
    """A plant's default construction settings (see :class:`ODESystem` for each field)."""

    dt: float
    u_max: float | tuple[float, ...]
    noise_std: float
    substeps: int
    x0_mean: float | tuple[float, ...] = 0.0
    x0_std: float = 0.01


class ODEPlant(ODESystem):
    """A named ODE plant: the class declares its model, every setting may be overridden.

    A subclass sets ``plant_spec``, ``plant_dynamics`` (a ``staticmethod``), ``plant_params``
    (the parameter dataclass, built with its defaults when ``params`` is None),
    ``plant_inputs`` (``du``) and ``plant_defaults``; a keyword left None takes the default.

    Args:
        params: Physical parameters (default: ``plant_params()``).
        dt, u_max, noise_std, x0_mean, x0_std, substeps: as :class:`ODESystem`.
    """

    plant_spec: ClassVar[StateSpec]
    plant_dynamics: ClassVar[Callable[[np.ndarray, np.ndarray, Any], np.ndarray]]
    plant_params: ClassVar[type]
    plant_inputs: ClassVar[int] = 1
    plant_defaults: ClassVar[PlantDefaults]

    def __init__(
        self,
        params: Any = None,
        dt: float | None = None,
        u_max: float | np.ndarray | None = None,
        noise_std: float | np.ndarray | None = None,
        x0_mean: float | np.ndarray | None = None,
        x0_std: float | np.ndarray | None = None,
        substeps: int | None = None,
    ) -> None:
        names = ("dt", "u_max", "noise_std", "x0_mean", "x0_std", "substeps")
        given = (dt, u_max, noise_std, x0_mean, x0_std, substeps)
        d = self.plant_defaults
        settings = {k: getattr(d, k) if v is None else v for k, v in zip(names, given, strict=True)}
        super().__init__(
            spec=self.plant_spec,
            dynamics=self.plant_dynamics,
            params=self.plant_params() if params is None else params,
            input_dim=self.plant_inputs,
            **settings,
        )


def _is_tensor(x: Any) -> bool:
    return type(x).__module__.startswith("torch")


def sin_cos(a: Any) -> tuple[Any, Any]:
    """``sin(a), cos(a)`` of a numpy array or a torch tensor (the batch path of the plants'
    dynamics, which also run on torch tensors as a differentiable simulation)."""
    return (a.sin(), a.cos()) if _is_tensor(a) else (np.sin(a), np.cos(a))


def stack_last(parts: Sequence[Any]) -> Any:
    """``parts`` broadcast against each other and stacked along a new last axis, in numpy or
    torch as they come."""
    if _is_tensor(parts[0]):
        import torch

        return torch.stack(torch.broadcast_tensors(*parts), -1)
    return np.stack(np.broadcast_arrays(*parts), axis=-1)


def rk4(f: Callable, x: Any, u: Any, params: Any, dt: float, substeps: int) -> Any:
    """``substeps`` classical RK4 steps of ``dx/dt = f(x, u, params)`` over ``dt`` with ``u``
    held; ``x`` and ``u`` may be numpy arrays or torch tensors (whatever ``f`` takes)."""
    h = dt / substeps
    for _ in range(substeps):
        k1 = f(x, u, params)
        k2 = f(x + (0.5 * h) * k1, u, params)
        k3 = f(x + (0.5 * h) * k2, u, params)
        k4 = f(x + h * k3, u, params)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def final_window(
    true_states: np.ndarray, dt: float, seconds: float, dim: int, who: str
) -> np.ndarray:
    """The samples ``[n, dim]`` of the last ``seconds`` (``n = round(seconds / dt) + 1``, times
    in ``[t_end - seconds, t_end]``) of ``true_states [T+1, dim]``, the window every success
    criterion checks.

    Raises:
        ValueError: naming ``who`` for another shape, or for a trajectory shorter than the window.
    """
    x = np.asarray(true_states, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != dim:
        raise ValueError(f"{who}: true_states must be [T+1, {dim}], got {x.shape}")
    n = round(seconds / dt) + 1
    if n > x.shape[0]:
        raise ValueError(
            f"trajectory has {x.shape[0]} samples, the last {seconds} s at dt={dt} need {n}"
        )
    return x[-n:]
