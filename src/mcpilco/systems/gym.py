"""Any Gymnasium environment with Box observation and action spaces, as a :class:`System`.

The observation is the state, or the state is built from it by a declared
:class:`ObservationLayout` (``[system.layout]``: cos/sin pairs become unwrapped angles). The
user declares what its components are (a layout or a :class:`~mcpilco.spec.StateSpec`), or the
adapter takes the description of a known environment (:data:`KNOWN_ENVS`); the sampling
time is the environment's own ``dt`` when it has one; the
input bound is the action space's. Episodes have the fixed length the learner asks for: the
environment's ``terminated`` flag is ignored unless ``terminate=True`` (then the state stays
where it was when the environment terminated, until the end of the episode). The rewards are
not used: MC-PILCO learns with its own cost on the states.

Setting the initial state: MC-PILCO draws x0 itself and needs the environment to start there.
``set_state(env, x)`` does that; the default for MuJoCo environments whose observation is
``[qpos, qvel]`` calls ``env.unwrapped.set_state``; known environments bring their own.

Example:
    >>> import gymnasium as gym
    >>> system = GymSystem(gym.make("InvertedPendulum-v5"), noise_std=0.0)
    >>> system.dt, system.state_dim, system.u_max.tolist()
    (0.04, 4, [3.0])
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from mcpilco.spec import StateSpec
from mcpilco.systems.base import System

logger = logging.getLogger(__name__)

StateSetter = Callable[[Any, np.ndarray], None]
"""``set_state(env, x [dx])``: put the (reset) environment into state ``x``."""


def set_mujoco_state(env: Any, x: np.ndarray) -> None:
    """For MuJoCo environments observing ``[qpos, qvel]``: ``env.unwrapped.set_state``."""
    u = env.unwrapped
    nq = u.model.nq
    u.set_state(np.asarray(x[:nq], dtype=np.float64), np.asarray(x[nq:], dtype=np.float64))


def _set_pendulum_state(env: Any, x: np.ndarray) -> None:
    # Pendulum-v1 observes [cos theta, sin theta, dtheta] and keeps [theta, dtheta]
    env.unwrapped.state = np.array([math.atan2(x[1], x[0]), x[2]], dtype=np.float64)


@dataclass(frozen=True)
class KnownEnv:
    """What the adapter knows about an environment: its state description and state setter."""

    spec: StateSpec
    set_state: StateSetter | None = None


_INVERTED_PENDULUM = KnownEnv(
    StateSpec(names=("p", "theta", "dp", "dtheta"), positions=(0, 1), velocities=(2, 3)),
    set_mujoco_state,
)

KNOWN_ENVS: dict[str, KnownEnv] = {
    "InvertedPendulum-v5": _INVERTED_PENDULUM,
    "InvertedPendulum-v4": _INVERTED_PENDULUM,
    "Pendulum-v1": KnownEnv(
        StateSpec(names=("cos_theta", "sin_theta", "dtheta")), _set_pendulum_state
    ),
}
"""Environment id -> description. InvertedPendulum: cart position, pole angle (0 upright,
limited to +-90 degrees, so kept raw) and their velocities. Pendulum-v1 observes ``cos``,
``sin`` and the angular velocity: not a position/velocity layout, so use the delta model."""


_PAIR = re.compile(r"(cos|sin)\((.+)\)")


@dataclass(frozen=True)
class ObservationLayout:
    """A declared observation layout (``[system.layout]``): how observations map to states.

    Every observation component is a name, or ``cos(NAME)`` / ``sin(NAME)``; a complete pair
    becomes one angle ``NAME`` of the state, ``atan2(sin, cos)`` unwrapped to the branch nearest
    the previous state (so an angle is continuous along an episode and a raw-angle cost sees
    whole turns). The state holds the names in order of first appearance.

    Attributes:
        observation: The declared observation entries.
        spec: The state description (angles: raw angles and pairs; positions and velocities
            from ``velocities``).
        sources: Per state component, ``(i,)`` (observation component ``i``) or
            ``(i_cos, i_sin)`` (an angle from a pair).

    Example:
        >>> lay = ObservationLayout.parse(["cos(theta)", "sin(theta)", "dtheta"],
        ...                               velocities={"theta": "dtheta"})
        >>> lay.spec.names, lay.spec.angles, lay.spec.velocities
        (('theta', 'dtheta'), (0,), (1,))
        >>> x = lay.to_state(np.array([-1.0, 0.0, 0.5]), previous=np.array([-3.0, 0.0]))
        >>> x.round(3).tolist()  # the branch nearest the previous angle
        [-3.142, 0.5]
    """

    observation: tuple[str, ...]
    spec: StateSpec
    sources: tuple[tuple[int, ...], ...]

    @classmethod
    def parse(
        cls,
        observation: list[str] | tuple[str, ...],
        angles: list[str] | tuple[str, ...] = (),
        velocities: dict[str, str] | None = None,
        ignore: list[str] | tuple[str, ...] = (),
    ) -> ObservationLayout:
        """Build a layout; ``ValueError`` names the field (``observation``, ``angles``,
        ``velocities``, ``ignore``) and the offending entry. Names in ``ignore`` are observed
        but left out of the state (a quantity the cost computes from the state instead)."""
        velocities = dict(velocities or {})
        names: list[str] = []
        pairs: dict[str, dict[str, int]] = {}
        plain: dict[str, int] = {}
        for i, entry in enumerate(observation):
            if not isinstance(entry, str) or not entry.strip():
                raise ValueError(f"observation[{i}]: expected a name, got {entry!r}")
            m = _PAIR.fullmatch(entry.strip())
            name = m.group(2).strip() if m else entry.strip()
            if m:
                if m.group(1) in pairs.setdefault(name, {}) or name in plain:
                    raise ValueError(f"observation[{i}]: {entry!r} appears twice")
                pairs[name][m.group(1)] = i
            else:
                if name in plain or name in pairs:
                    raise ValueError(f"observation[{i}]: name {name!r} appears twice")
                plain[name] = i
            if name not in names:
                names.append(name)
        for name, pair in pairs.items():
            if len(pair) != 2:
                have = next(iter(pair))
                other = "sin" if have == "cos" else "cos"
                raise ValueError(
                    f"observation: {have}({name}) needs {other}({name}) as well (a cos/sin pair "
                    "makes one angle)"
                )
        names = _state_names(names, plain, {*pairs, *angles}, angles, velocities, ignore)
        idx = {n: k for k, n in enumerate(names)}
        spec = StateSpec(
            names=tuple(names),
            angles=tuple(sorted(idx[n] for n in {*pairs, *angles})),
            positions=tuple(idx[q] for q in velocities),
            velocities=tuple(idx[v] for v in velocities.values()),
        )
        sources = tuple(
            (pairs[n]["cos"], pairs[n]["sin"]) if n in pairs else (plain[n],) for n in names
        )
        return cls(tuple(observation), spec, sources)

    @property
    def obs_dim(self) -> int:
        return len(self.observation)

    def to_state(self, obs: np.ndarray, previous: np.ndarray | None = None) -> np.ndarray:
        """State ``[dx]`` of an observation; pair angles on the branch nearest ``previous``
        (in ``(-pi, pi]`` without one)."""
        obs = np.asarray(obs, dtype=np.float64)
        x = np.empty(self.spec.dim)
        for k, src in enumerate(self.sources):
            if len(src) == 1:
                x[k] = obs[src[0]]
                continue
            a = math.atan2(obs[src[1]], obs[src[0]])
            if previous is not None and np.isfinite(previous[k]):
                a = previous[k] + (a - previous[k] + math.pi) % (2 * math.pi) - math.pi
            x[k] = a
        return x

    def to_observation(self, x: np.ndarray) -> np.ndarray:
        """Observation ``[n]`` of a state (the inverse of :meth:`to_state`; NaN for the
        ignored components, which the state does not determine)."""
        obs = np.full(self.obs_dim, np.nan)
        for k, src in enumerate(self.sources):
            if len(src) == 1:
                obs[src[0]] = x[k]
            else:
                obs[src[0]], obs[src[1]] = math.cos(x[k]), math.sin(x[k])
        return obs


def _state_names(
    names: list[str],
    plain: dict[str, int],
    all_angles: set[str],
    angles: list[str] | tuple[str, ...],
    velocities: dict[str, str],
    ignore: list[str] | tuple[str, ...],
) -> list[str]:
    """The state's names (the observation's without ``ignore``), with the declared angles,
    velocities and ignored names checked against them (``ValueError`` names the field)."""
    for i, n in enumerate(ignore):
        if n not in plain:
            raise ValueError(f"ignore[{i}]: {n!r} is not a plain name of observation {names}")
        if n in angles or n in velocities or n in velocities.values():
            raise ValueError(f"ignore[{i}]: {n!r} is an angle or velocity of the state")
    names = [n for n in names if n not in ignore]
    for a in angles:
        if a not in names:
            raise ValueError(f"angles: {a!r} is not a name of observation {names}")
    for q, v in velocities.items():
        for what, n in (("position", q), ("velocity", v)):
            if not isinstance(n, str) or n not in names:
                raise ValueError(
                    f"velocities.{q}: {what} {n!r} is not a name of observation {names}"
                )
        if v in all_angles:
            raise ValueError(f"velocities.{q}: {v!r} is an angle, not a velocity")
    if len(set(velocities.values())) != len(velocities):
        raise ValueError("velocities: two positions share one velocity")
    return names


def set_state_attribute(env: Any, x: np.ndarray) -> None:
    """``env.unwrapped.state = x``: for environments whose internal state is the declared
    state (classic control: ``Pendulum-v1`` keeps ``[theta, dtheta]``,
    ``MountainCarContinuous-v0`` ``[position, velocity]``)."""
    env.unwrapped.state = np.array(x, dtype=np.float64)


SET_STATE_MODES = ("auto", "qpos_qvel", "attribute", "reset")
"""``[system.layout] set_state``: how a state is put into an environment (see
:class:`GymSystem`)."""


def _env_name(env: Any) -> str:
    spec = getattr(env, "spec", None)
    return getattr(spec, "id", None) or type(getattr(env, "unwrapped", env)).__name__


class GymSystem(System):
    """A Gymnasium environment as a plant (see the module docstring).

    Args:
        env: The environment (``gymnasium.Env``), Box observation and action spaces.
        spec: State description; default: :data:`KNOWN_ENVS` for the environment's id.
        dt: Sampling time (s); must equal the environment's ``dt`` when it has one.
        u_max: Input bound(s); default and upper limit: the action space's (symmetric) bounds.
        noise_std: Measurement noise std added to the observation, scalar or ``[dx]``.
        set_state: How to put the environment into a given state; default: the known
            environment's setter, or :func:`set_mujoco_state` for MuJoCo environments that
            observe ``[qpos, qvel]``.
        terminate: Honour the environment's ``terminated`` flag by freezing the state.
        action_repeat: Environment steps per control step, each with the same action (the
            sampling time is this many of the environment's steps; the model and the cost
            see every ``action_repeat``-th state).
        layout: Declared observation layout (then ``spec`` must be None): the state is built
            from each observation by :meth:`ObservationLayout.to_state`.
        set_state_mode: ``auto`` (``set_state`` or the default above), ``qpos_qvel`` (MuJoCo
            ``set_state``, the state must be ``[qpos, qvel]``), ``attribute``
            (:func:`set_state_attribute`) or ``reset`` (reset-only: a state cannot be set;
            :meth:`reset` ignores ``x0`` and every episode starts from ``env.reset()``).

    Raises:
        ValueError: for a non-Box (e.g. Discrete) action or observation space, a state
            description whose size differs from the observation's, a ``dt`` that differs from
            the environment's, or asymmetric or infinite action bounds. The message names the
            environment, the space and the expected size.
    """

    def __init__(
        self,
        env: Any,
        spec: StateSpec | None = None,
        dt: float | None = None,
        u_max: float | np.ndarray | None = None,
        noise_std: float | np.ndarray = 0.0,
        set_state: StateSetter | None = None,
        terminate: bool = False,
        layout: ObservationLayout | None = None,
        set_state_mode: str = "auto",
        action_repeat: int = 1,
    ) -> None:
        name = _env_name(env)
        self.env, self.env_name = env, name
        act, obs = _check_spaces(env, name)
        known = KNOWN_ENVS.get(name)
        self.layout = layout
        spec, known = _state_spec(name, obs, spec, layout, known)
        n = spec.dim
        bound = _input_bound(name, act, u_max)
        self.action_repeat = _action_repeat(action_repeat)
        dt = _sampling_time(name, env, dt, self.action_repeat)
        super().__init__(spec, dt, bound, noise_std, input_dim=act.shape[0])
        if set_state_mode not in SET_STATE_MODES:
            raise ValueError(
                f"system.layout.set_state: {set_state_mode!r} is not allowed; choose one of "
                f"{SET_STATE_MODES}"
            )
        self.reset_only = set_state_mode == "reset"
        if set_state_mode in ("qpos_qvel", "attribute"):
            set_state = _declared_setter(set_state_mode, env, name, n)
        elif set_state_mode == "reset":
            set_state = None
        elif set_state is None:
            set_state = known.set_state if known is not None else self._default_setter(env, n)
            if set_state is not None and layout is not None:
                # a declared layout is [qpos, qvel] only when it says so
                nq = env.unwrapped.model.nq
                s = layout.spec
                if s.positions != tuple(range(nq)) or s.velocities != tuple(range(nq, n)):
                    set_state = None
        self.set_state = set_state
        self.terminate = bool(terminate)
        self._action_dtype = act.dtype
        self._terminated = False

    @staticmethod
    def _default_setter(env: Any, n: int) -> StateSetter | None:
        u = env.unwrapped
        model = getattr(u, "model", None)
        if hasattr(u, "set_state") and model is not None and model.nq + model.nv == n:
            return set_mujoco_state
        return None

    def _state_of(self, obs: Any, previous: np.ndarray | None = None) -> np.ndarray:
        if self.layout is None:
            return np.asarray(obs, dtype=np.float64)
        return self.layout.to_state(obs, previous)

    def sample_initial(self, rng: np.random.Generator) -> np.ndarray:
        """The environment's own initial state (``env.reset`` seeded from ``rng``)."""
        obs, _ = self.env.reset(seed=int(rng.integers(2**31)))
        return self._state_of(obs)

    def reset(self, x0: np.ndarray | None, rng: np.random.Generator) -> np.ndarray:
        """Reset the environment, then put it into ``x0`` (when given) with ``set_state``; a
        reset-only environment ignores ``x0`` and starts where ``env.reset()`` puts it."""
        self._terminated = False
        if x0 is None or self.reset_only:
            x = self.sample_initial(rng)
            self._state = x
            return self.measure(x, rng)
        if self.set_state is None:
            raise ValueError(
                f"environment {self.env_name}: cannot start from a given state; declare "
                "[system.layout] set_state = 'reset' (start from reset()), 'attribute' or "
                "'qpos_qvel', or pass set_state=(env, x) -> None to GymSystem"
            )
        x = np.asarray(x0, dtype=np.float64).reshape(-1)
        if x.shape != (self.state_dim,):
            raise ValueError(f"initial state has shape {x.shape}, expected ({self.state_dim},)")
        self.env.reset(seed=int(rng.integers(2**31)))
        self.set_state(self.env, x)
        self._state = x.copy()
        return self.measure(x, rng)

    def transition(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``action_repeat`` calls of ``env.step(u)`` from ``x`` (set first when it is not the
        current state); a terminated episode stays where it ended when ``terminate``."""
        if self._state is None or not np.array_equal(x, self._state):
            if self.set_state is None:
                raise ValueError(
                    f"environment {self.env_name}: can only step from its current state "
                    "(no set_state)"
                )
            self.set_state(self.env, np.asarray(x, dtype=np.float64))
        x = np.asarray(x, dtype=np.float64)
        action = np.asarray(u).astype(self._action_dtype)
        for _ in range(self.action_repeat):
            if self.terminate and self._terminated:
                return x.copy()
            obs, _reward, terminated, _truncated, _info = self.env.step(action)
            self._terminated = bool(terminated)
            x = self._state_of(obs, x)
        return x


@dataclass(frozen=True)
class GymParams:
    """The ``[system.params]`` of ``system.name = "gym"``.

    Attributes:
        env_id: Gymnasium id passed to ``gymnasium.make``.
        names: State component names; empty: the known description of ``env_id``.
        angles: Indices of angles (with ``names``).
        positions: Indices of positions (with ``names``).
        velocities: Indices of the velocities of ``positions`` (with ``names``).
        terminate: Honour the environment's ``terminated`` flag.
        action_repeat: Environment steps per control step (``system.dt`` is that many of
            the environment's steps).
    """

    env_id: str = "InvertedPendulum-v5"
    names: tuple[str, ...] = ()
    angles: tuple[int, ...] = ()
    positions: tuple[int, ...] = ()
    velocities: tuple[int, ...] = ()
    terminate: bool = False
    action_repeat: int = 1

    def __post_init__(self) -> None:
        if not isinstance(self.env_id, str) or not self.env_id:
            raise ValueError(f"system.params.env_id: expected a Gymnasium id, got {self.env_id!r}")
        _action_repeat(self.action_repeat)
        for f in ("names", "angles", "positions", "velocities"):
            object.__setattr__(self, f, tuple(getattr(self, f)))
        if not self.names and (self.angles or self.positions or self.velocities):
            raise ValueError("system.params: angles/positions/velocities need names as well")

    def state_spec(self) -> StateSpec | None:
        if not self.names:
            return None
        return StateSpec(self.names, self.angles, self.positions, self.velocities)


class GymEnvSystem(GymSystem):
    """:class:`GymSystem` built from config values (``system.name = "gym"``).

    Args:
        params: Environment id and state description.
        dt: Sampling time (s); must be the environment's.
        u_max: Input bound (limited to the action space's).
        noise_std: Measurement noise std.
        layout: The ``[system.layout]`` table (``observation``, ``angles``, ``velocities``,
            ``set_state``, ``reset_samples``); with ``observation`` empty, the state
            description comes from ``params`` or :data:`KNOWN_ENVS`.
    """

    def __init__(
        self,
        params: GymParams | None = None,
        dt: float = 0.05,
        u_max: float = 10.0,
        noise_std: float | np.ndarray = 0.0,
        layout: dict[str, Any] | None = None,
    ) -> None:
        try:
            import gymnasium as gym
        except ImportError as e:
            raise ImportError(
                "system 'gym' needs the 'gymnasium' package: pip install 'mcpilco[mujoco]'"
            ) from e
        self.params = params if params is not None else GymParams()
        layout = dict(layout or {})
        parsed = None
        if layout.get("observation"):
            if self.params.names:
                raise ValueError(
                    "system.layout: declare the state by system.layout.observation or by "
                    "system.params.names, not both"
                )
            try:
                parsed = ObservationLayout.parse(
                    layout["observation"],
                    layout.get("angles", ()),
                    layout.get("velocities"),
                    layout.get("ignore", ()),
                )
            except ValueError as e:
                raise ValueError(f"system.layout.{e}") from None
        try:
            env = gym.make(self.params.env_id, disable_env_checker=True)
        except gym.error.Error as e:
            raise ValueError(f"system.params.env_id: {e}") from None
        super().__init__(
            env,
            spec=self.params.state_spec(),
            dt=dt,
            u_max=u_max,
            noise_std=noise_std,
            terminate=self.params.terminate,
            action_repeat=self.params.action_repeat,
            layout=parsed,
            set_state_mode=layout.get("set_state", "auto"),
        )
        self.reset_samples = int(layout.get("reset_samples", 100))

    def estimate_initial(self, samples: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std ``[dx]`` of the state after ``samples`` seeded ``env.reset()`` calls:
        the start distribution of an environment that sets its own initial state. A component
        that never varies gets std 1e-6 (a Gaussian needs a positive std)."""
        rng = np.random.default_rng(seed)
        xs = np.array([self.sample_initial(rng) for _ in range(samples)])
        return xs.mean(axis=0), np.maximum(xs.std(axis=0), 1e-6)


def _check_spaces(env: Any, name: str) -> tuple[Any, Any]:
    """The action and observation spaces, both one-dimensional Boxes (``ValueError``)."""
    from gymnasium import spaces

    act, obs = env.action_space, env.observation_space
    if not isinstance(act, spaces.Box) or len(act.shape) != 1:
        raise ValueError(
            f"environment {name}: action space {act} is not a one-dimensional Box; "
            "MC-PILCO needs continuous inputs (a Box of shape (du,))"
        )
    if not isinstance(obs, spaces.Box) or len(obs.shape) != 1:
        raise ValueError(
            f"environment {name}: observation space {obs} is not a one-dimensional Box; "
            "the observation is the state and must be a Box of shape (dx,)"
        )
    return act, obs


def _state_spec(
    name: str, obs: Any, spec: StateSpec | None, layout: ObservationLayout | None, known: Any
) -> tuple[StateSpec, Any]:
    """The state description (a declared layout's, the given one or the known environment's)
    and the known-environment entry still in use (None under a declared layout)."""
    n = obs.shape[0]
    if layout is not None:
        if spec is not None:
            raise ValueError(f"environment {name}: give a layout or a spec, not both")
        if layout.obs_dim != n:
            raise ValueError(
                f"environment {name}: system.layout.observation has {layout.obs_dim} entries "
                f"but observation space {obs} has {n}; expected {n} entries"
            )
        spec, known, n = layout.spec, None, layout.spec.dim
    if spec is None:
        if known is None:
            raise ValueError(
                f"environment {name}: no known state description; declare one (a StateSpec "
                f"with {n} names, the size of observation space {obs})"
            )
        spec = known.spec
    if spec.dim != n:
        raise ValueError(
            f"environment {name}: the state description has {spec.dim} components but "
            f"observation space {obs} has {n}; expected {n} names"
        )
    return spec, known


def _input_bound(name: str, act: Any, u_max: float | np.ndarray | None) -> np.ndarray:
    """The input bound applied: the action bound, or ``u_max`` where it is tighter."""
    low, high = np.asarray(act.low, np.float64), np.asarray(act.high, np.float64)
    if not (np.all(np.isfinite(high)) and np.allclose(low, -high)):
        raise ValueError(
            f"environment {name}: action space {act} must have finite bounds symmetric about 0"
        )
    if u_max is None:
        return high
    if np.any(np.asarray(u_max) > high):
        logger.warning(
            "%s: u_max %s exceeds the action bound %s; using the action bound", name, u_max, high
        )
    return np.minimum(np.broadcast_to(u_max, high.shape), high)


def _action_repeat(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(
            f"system.params.action_repeat: expected a whole number of environment steps "
            f"(1 or more), got {value!r}"
        )
    return value


def _sampling_time(name: str, env: Any, dt: float | None, repeat: int = 1) -> float:
    """The environment's ``dt`` times ``repeat``, or the declared one where the environment
    has none (they must agree)."""
    env_dt = getattr(env.unwrapped, "dt", None)
    if env_dt is None and dt is None:
        raise ValueError(f"environment {name}: has no dt; declare the sampling time")
    if env_dt is None:
        return float(dt)
    period = env_dt * repeat
    if dt is not None and not math.isclose(dt, period, rel_tol=1e-9):
        steps = f"{repeat} steps of {env_dt} s" if repeat > 1 else f"{env_dt} s"
        raise ValueError(
            f"environment {name}: declared dt = {dt} s but a control step is {steps}; "
            f"set system.dt = {period}"
        )
    return float(period)


def _declared_setter(mode: str, env: Any, name: str, n: int) -> StateSetter:
    """The state setter of ``system.layout.set_state = "qpos_qvel"`` or ``"attribute"``,
    refused (``ValueError``) where the environment does not fit it."""
    if mode == "qpos_qvel":
        model = getattr(env.unwrapped, "model", None)
        if model is None or model.nq + model.nv != n:
            size = (
                "not a MuJoCo environment"
                if model is None
                else f"nq + nv = {model.nq} + {model.nv}"
            )
            raise ValueError(
                f"system.layout.set_state: 'qpos_qvel' needs a MuJoCo environment whose state "
                f"is [qpos, qvel]; {name} is {size}, the state has {n} components; use "
                "set_state = 'reset'"
            )
        return set_mujoco_state
    env.reset(seed=0)
    inner = getattr(env.unwrapped, "state", None)
    if inner is None or np.shape(inner) != (n,):
        raise ValueError(
            f"system.layout.set_state: 'attribute' needs env.unwrapped.state of shape "
            f"({n},) (the state); {name} has "
            f"{'none' if inner is None else f'shape {np.shape(inner)}'}; use set_state = "
            "'reset'"
        )
    return set_state_attribute
