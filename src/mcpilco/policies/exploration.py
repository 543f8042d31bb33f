"""Exploration policies for the first trial (numpy, called as ``policy(x, t) -> u``)."""

from __future__ import annotations

import numpy as np


def _bounds(value: float | np.ndarray, name: str) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(value, dtype=np.float64)).copy()
    if arr.ndim != 1 or np.any(arr <= 0) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected positive finite value(s), got {value}")
    return arr


class RandomPolicy:
    """Independent uniform inputs in ``[-u_max, u_max]``, a new draw at every call.

    Args:
        u_max: Bound(s), scalar or ``[du]``; the output has shape ``[du]``.
        rng: Random source.
    """

    def __init__(self, u_max: float | np.ndarray, rng: np.random.Generator) -> None:
        self.u_max = _bounds(u_max, "u_max")
        self.rng = rng

    @property
    def input_dim(self) -> int:
        return self.u_max.shape[0]

    def __call__(self, x: np.ndarray, t: int) -> np.ndarray:
        """``[du]`` uniform input; ``x`` and ``t`` are ignored."""
        return self.rng.uniform(-self.u_max, self.u_max)


class SinusoidPolicy:
    """Open-loop sum of sinusoids.

    ``u_j(t) = (A_j / K) * sum_k sin(2 pi f_kj t dt + phase_kj)`` with ``K = num_sines``
    frequencies ``f_kj`` drawn uniformly in ``[f_min, f_max]`` Hz and phases uniformly in
    ``[0, 2 pi)``, independently per input ``j``. Hence ``|u_j| <= A_j``. With
    ``per_sine=True`` every sinusoid has amplitude ``A_j`` instead (no division by ``K``); the
    system clips the sum to its input bound.

    Args:
        amplitude: ``A``, scalar or ``[du]``.
        dt: Sampling time (s); the call at step ``t`` evaluates time ``t * dt``.
        rng: Random source for frequencies and phases (drawn once, at construction).
        num_sines: ``K``.
        f_min: Lowest frequency (Hz).
        f_max: Highest frequency (Hz).
        per_sine: ``A`` is the amplitude of each sinusoid rather than a bound on their sum.
    """

    def __init__(
        self,
        amplitude: float | np.ndarray,
        dt: float,
        rng: np.random.Generator,
        num_sines: int = 10,
        f_min: float = 0.1,
        f_max: float = 2.0,
        per_sine: bool = False,
    ) -> None:
        self.amplitude = _bounds(amplitude, "amplitude")
        if not dt > 0:
            raise ValueError(f"dt must be positive, got {dt}")
        if num_sines < 1:
            raise ValueError(f"num_sines must be at least 1, got {num_sines}")
        if not 0 <= f_min <= f_max:
            raise ValueError(f"need 0 <= f_min <= f_max, got f_min={f_min}, f_max={f_max}")
        du = self.amplitude.shape[0]
        self.dt = float(dt)
        self.num_sines = int(num_sines)
        self.per_sine = bool(per_sine)
        self.frequencies = rng.uniform(f_min, f_max, size=(num_sines, du))
        self.phases = rng.uniform(0.0, 2.0 * np.pi, size=(num_sines, du))

    @property
    def input_dim(self) -> int:
        return self.amplitude.shape[0]

    def __call__(self, x: np.ndarray, t: int) -> np.ndarray:
        """``[du]`` input at time ``t * dt``; ``x`` is ignored."""
        s = np.sin(2.0 * np.pi * self.frequencies * (t * self.dt) + self.phases)
        scale = self.amplitude if self.per_sine else self.amplitude / self.num_sines
        return scale * s.sum(axis=0)


EXPLORATION_PARAMS: dict[str, dict[str, type]] = {
    "random": {"amplitude": float},
    "sinusoids": {
        "amplitude": float,
        "num_sines": int,
        "f_min": float,
        "f_max": float,
        "per_sine": bool,
    },
    # PD controller on the system's reference (gains from the system, e.g. UR5Params.pd_kp);
    # built by mcpilco.algorithms.tracking, not by make_exploration
    "pd": {},
}
"""Exploration name (the config's ``exploration``) -> its parameters (``exploration_params``)."""


def check_exploration_params(name: str, params: dict) -> None:
    """Raise :class:`~mcpilco.config.ConfigError` naming ``exploration_params.KEY`` for a key
    the exploration ``name`` does not take or a value of the wrong type."""
    from mcpilco.errors import ConfigError

    allowed = EXPLORATION_PARAMS.get(name, {})
    for k, v in params.items():
        if k not in allowed:
            raise ConfigError(
                f"exploration_params.{k}: not a parameter of exploration {name!r}; allowed: "
                f"{', '.join(allowed) or 'none'}"
            )
        tp = allowed[k]
        if tp is bool:
            ok = isinstance(v, bool)
        else:
            ok = not isinstance(v, bool) and isinstance(v, int | float if tp is float else int)
        if not ok:
            raise ConfigError(f"exploration_params.{k}: expected {tp.__name__}, got {v!r}")
        if k == "amplitude" and not v > 0:
            raise ConfigError(f"exploration_params.amplitude: must be positive, got {v!r}")


def make_exploration(
    name: str, u_max: float | np.ndarray, dt: float, rng: np.random.Generator, params: dict
) -> RandomPolicy | SinusoidPolicy:
    """The exploration policy ``name`` (``random`` or ``sinusoids``); ``amplitude`` in
    ``params`` defaults to ``u_max``, the other ``params`` go to the policy's constructor."""
    kw = dict(params)
    amplitude = kw.pop("amplitude", u_max)
    if name == "random":
        return RandomPolicy(amplitude, rng)
    if name == "sinusoids":
        return SinusoidPolicy(amplitude, dt, rng, **kw)
    raise ValueError(f"unknown exploration {name!r}; known: {', '.join(EXPLORATION_PARAMS)}")
