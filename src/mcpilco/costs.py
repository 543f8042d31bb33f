"""Cost functions: pure, differentiable torch functions of particle states (and inputs).

Every cost maps states ``[..., dx]`` (typically ``T x M x dx``: time, particles, state) to costs
``[...]`` (``T x M``), with values in ``[0, 1)`` for the built-in state terms. Costs have no
state and no parameters to learn; :func:`make_cost` binds their keyword parameters by name for
configs. A cost whose function has a parameter ``u`` also sees the inputs: it is called as
``cost(x, u=u)`` with ``u [..., du]`` of the same leading shape, the input applied at each
state; every caller goes through :func:`trajectory_costs`, which gives the last state of a
trajectory (no input applied there) a zero input. The ``state`` cost has input terms
(``input_weight``, ``input_widths``, ``input_penalty``).

Example:
    >>> cost = make_cost("cartpole", l_theta=3.0, l_p=1.0)
    >>> cost(torch.zeros(60, 400, 4)).shape
    torch.Size([60, 400])
"""

from __future__ import annotations

import functools
import inspect
import math
from collections.abc import Callable, Sequence

import torch

from mcpilco.kinematics import PlanarArm
from mcpilco.spec import StateSpec

Cost = Callable[..., torch.Tensor]
"""``cost(x [..., dx]) -> [...]``, or ``cost(x, u=u [..., du])`` for a cost that takes inputs
(:func:`takes_inputs`); call costs through :func:`trajectory_costs`."""

INPUT_PENALTIES = ("quadratic", "saturating")
"""``state`` cost ``input_penalty`` choices."""


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Wrap angles to ``(-pi, pi]`` (gradient 1 almost everywhere)."""
    return math.pi - torch.remainder(math.pi - a, 2.0 * math.pi)


def _vector(value: float | Sequence[float] | torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(value, dtype=like.dtype, device=like.device)


def _saturate(
    diff: torch.Tensor, lengthscales: torch.Tensor, angles: Sequence[int] = ()
) -> torch.Tensor:
    """``1 - exp(-sum ((diff / l)^2))`` over the last axis, the ``angles`` components of
    ``diff`` first wrapped to ``(-pi, pi]``."""
    if angles:
        idx = list(angles)
        diff = diff.clone()
        diff[..., idx] = wrap_angle(diff[..., idx])
    scaled = diff * (1.0 / lengthscales)
    return -torch.expm1(-(scaled * scaled).sum(dim=-1))


def saturating_cost(
    x: torch.Tensor,
    target: float | Sequence[float] | torch.Tensor,
    lengthscales: float | Sequence[float] | torch.Tensor,
    angles: Sequence[int] = (),
) -> torch.Tensor:
    """Saturating distance to a target state.

    ``c(x) = 1 - exp(-sum_d ((x_d - target_d) / l_d)^2)`` (no factor 1/2), where for ``d`` in
    ``angles`` the difference ``x_d - target_d`` is first wrapped to ``(-pi, pi]``. A lengthscale
    of ``inf`` removes that component from the cost.

    Args:
        x: ``[..., dx]`` states.
        target: ``[dx]`` target state (or a scalar).
        lengthscales: ``[dx]`` positive lengthscales (or a scalar); ``inf`` ignores a component.
        angles: Indices of angle components.

    Returns:
        ``[...]`` costs in ``[0, 1)``.
    """
    return _saturate(x - _vector(target, x), _vector(lengthscales, x), angles)


def cartpole_cost(
    x: torch.Tensor,
    l_theta: float = 3.0,
    l_p: float = 1.0,
    goal_weight: float = 0.0,
    goal_theta: float = 0.1,
    goal_p: float = 0.1,
) -> torch.Tensor:
    """MC-PILCO cart-pole swing-up cost, with an optional narrow goal term.

    ``c = 1 - exp(-((|theta| - pi) / l_theta)^2 - (p / l_p)^2)`` on the raw (unwrapped) angle;
    the wide default lengthscales give a gradient far from the target. With ``goal_weight = w
    > 0`` the cost is ``(c + w c_goal) / (1 + w)``, ``c_goal`` the same form with the
    lengthscales ``goal_theta`` and ``goal_p`` (by default the size of the swing-up's success
    window, 0.1 rad and 0.1 m): flat far from the target, it pulls a particle that is near it
    into the window, where the wide term hardly changes. ``w = 0`` is the plain cost.

    Args:
        x: ``[..., 4]`` states ``[p, theta, dp, dtheta]``.
        l_theta: Angle lengthscale (rad).
        l_p: Cart position lengthscale (m).
        goal_weight: Weight ``w >= 0`` of the goal term.
        goal_theta: Angle lengthscale of the goal term (rad).
        goal_p: Cart position lengthscale of the goal term (m).

    Returns:
        ``[...]`` costs in ``[0, 1)``.

    Raises:
        ValueError: a negative weight or a lengthscale that is not positive, named.
    """
    c = _raw_upright(x[..., 1], l_theta, x[..., 0], l_p)
    if not goal_weight:
        return c
    terms = {"goal_weight": goal_weight, "goal_theta": goal_theta, "goal_p": goal_p}
    for name, v in terms.items():
        if not 0 < v < math.inf:
            raise ValueError(f"cost 'cartpole': {name} = {v} must be finite and > 0")
    goal = _raw_upright(x[..., 1], goal_theta, x[..., 0], goal_p)
    return (c + goal_weight * goal) / (1.0 + goal_weight)


def cartpole_tip_cost(x: torch.Tensor, width: float = 0.25, length: float = 0.5) -> torch.Tensor:
    """PILCO's cart-pole cost: saturating in the distance of the pole tip to its upright
    position above the origin.

    ``c = 1 - exp(-d^2 / (2 width^2))`` with ``d^2 = (p + l sin theta)^2 + (l cos theta + l)^2``
    (``theta = 0`` hanging, the tip at ``(p + l sin theta, -l cos theta)``, the target ``(0, l)``);
    PILCO's own settings are ``width = 0.25`` and ``length = 0.5``, the pole length.

    Args:
        x: ``[..., 4]`` states ``[p, theta, dp, dtheta]``.
        width: Width of the saturation (m).
        length: Pole length ``l`` (m).

    Returns:
        ``[...]`` costs in ``[0, 1)``.
    """
    if not width > 0 or not length > 0:
        raise ValueError(f"cost 'cartpole-tip': width {width} and length {length} must be > 0")
    dx = x[..., 0] + length * torch.sin(x[..., 1])
    dy = length * (torch.cos(x[..., 1]) + 1.0)
    return -torch.expm1(-(dx * dx + dy * dy) / (2.0 * width**2))


def _raw_upright(
    angle: torch.Tensor, l_angle: float, offset: torch.Tensor, l_offset: float
) -> torch.Tensor:
    """``1 - exp(-((|angle| - pi) / l_angle)^2 - (offset / l_offset)^2)`` (raw angle)."""
    a = (angle.abs() - math.pi) / l_angle
    b = offset / l_offset
    return -torch.expm1(-(a * a) - (b * b))


def pendulum_cost(x: torch.Tensor, l_theta: float = 3.0) -> torch.Tensor:
    """Pendulum swing-up cost ``c = 1 - exp(-((|theta| - pi) / l_theta)^2)``, raw angle.

    Args:
        x: ``[..., 2]`` states ``[theta, dtheta]``.
        l_theta: Angle lengthscale (rad).

    Returns:
        ``[...]`` costs.
    """
    a = (x[..., 0].abs() - math.pi) / l_theta
    return -torch.expm1(-(a * a))


def furuta_cost(x: torch.Tensor, l_alpha: float = 2.0, l_theta: float = 2.0) -> torch.Tensor:
    """Furuta pendulum swing-up cost on the raw (unwrapped) angles, as :func:`cartpole_cost`.

    ``c = 1 - exp(-((|alpha| - pi) / l_alpha)^2 - (theta / l_theta)^2)``: upright is reached by
    a swing either way (``alpha = +-pi``), and a pendulum that goes on over the top costs more
    again, so turning it round and round is no cheap way to pass upright now and then (with the
    angle wrapped it is).

    Args:
        x: ``[..., 4]`` states ``[theta, alpha, dtheta, dalpha]``.
        l_alpha: Pendulum angle lengthscale (rad).
        l_theta: Arm angle lengthscale (rad).

    Returns:
        ``[...]`` costs.
    """
    return _raw_upright(x[..., 1], l_alpha, x[..., 0], l_theta)


def trajectory_cost(
    x: torch.Tensor,
    reference: torch.Tensor | Sequence[Sequence[float]],
    lengthscales: float | Sequence[float] | torch.Tensor,
    angles: Sequence[int] = (),
) -> torch.Tensor:
    """Saturating distance to a reference trajectory, one reference state per time step.

    ``c_t(x) = 1 - exp(-sum_d ((x_{t,d} - r_{t,d}) / l_d)^2)``, angle differences wrapped as in
    :func:`saturating_cost`.

    Args:
        x: ``[T, ..., dx]`` states, time first (e.g. ``T x M x dx``).
        reference: ``[T, dx]`` reference states.
        lengthscales: ``[dx]`` lengthscales (or a scalar); ``inf`` ignores a component.
        angles: Indices of angle components.

    Returns:
        ``[T, ...]`` costs.
    """
    ref = _vector(reference, x)
    if ref.ndim != 2 or ref.shape[0] != x.shape[0] or ref.shape[1] != x.shape[-1]:
        raise ValueError(
            f"trajectory_cost: reference has shape {tuple(ref.shape)}, expected "
            f"[{x.shape[0]}, {x.shape[-1]}] for states of shape {tuple(x.shape)}"
        )
    ref = ref.reshape(ref.shape[0], *([1] * (x.ndim - 2)), ref.shape[1])
    return _saturate(x - ref, _vector(lengthscales, x), angles)


def state_cost(
    x: torch.Tensor,
    target: dict[str, float] | None = None,
    widths: dict[str, float] | None = None,
    angle_distance: str = "circle",
    input_weight: float = 0.0,
    input_widths: float | Sequence[float] = 1.0,
    input_penalty: str = "quadratic",
    spec: StateSpec | None = None,
    u: torch.Tensor | None = None,
) -> torch.Tensor:
    """Saturating distance to a target state, components by name (``cost.name = "state"``).

    ``c(x) = 1 - exp(-sum_k ((x_k - target_k) / width_k)^2)`` over the components named in
    ``widths`` (others are not in the cost; a target left out is 0). For angle components of
    ``spec`` (raw angles and cos/sin pairs of a declared layout) the difference is taken on
    the circle, wrapped to ``(-pi, pi]``, with ``angle_distance = "circle"`` (any number of
    turns reaches the target), or as it is with ``"raw"`` (a turn too many costs again). A
    width on a velocity is the velocity term (it asks the target to be reached at rest). The
    distance in angle space keeps a gradient at the point opposite the target, where a
    saturating cost on ``cos``/``sin`` has none.

    With ``input_weight > 0`` an input term is added: ``input_weight * q(u)`` with
    ``q(u) = sum_j (u_j / w_j)^2`` (``input_penalty = "quadratic"``) or
    ``q(u) = 1 - exp(-sum_j (u_j / w_j)^2)`` (``"saturating"``, at most 1), ``w`` the
    ``input_widths`` (one per input component, or one for all). The cost then lies in
    ``[0, 1 + input_weight * q)``; the input of the last state of a trajectory is zero.

    Args:
        x: ``[..., dx]`` states.
        target: State name -> target value.
        widths: State name -> lengthscale (> 0; ``inf`` leaves the component out).
        angle_distance: ``circle`` or ``raw``.
        input_weight: Weight of the input term (>= 0; 0, the default, leaves it out).
        input_widths: Input scale(s) ``w`` (> 0), a number or one per input component.
        input_penalty: ``quadratic`` or ``saturating``.
        spec: The state description (bound by :func:`cost_from_config`).
        u: ``[..., du]`` inputs applied at ``x`` (passed by :func:`trajectory_costs`); needed
            when ``input_weight > 0``.

    Returns:
        ``[...]`` costs.
    """
    idx, tgt, wid, ang = _state_terms(target, widths, angle_distance, spec)
    c = _saturate(x[..., idx] - _vector(tgt, x), _vector(wid, x), ang)
    return _with_input(c, u, input_weight, input_widths, input_penalty)


def planar_tip_cost(
    x: torch.Tensor,
    joints: Sequence[str] = (),
    lengths: Sequence[float] = (),
    target: Sequence[str | float] = (0.0, 0.0),
    width: float = 0.1,
    input_weight: float = 0.0,
    input_widths: float | Sequence[float] = 1.0,
    input_penalty: str = "quadratic",
    spec: StateSpec | None = None,
    u: torch.Tensor | None = None,
) -> torch.Tensor:
    """Saturating distance of a planar arm's tip to a target (``cost.name = "planar-tip"``).

    ``c(x) = 1 - exp(-|tip(x) - target(x)|^2 / width^2)``, the tip from the joint angles named
    in ``joints`` (base first, each relative to the link before) and the link ``lengths``, the
    target ``[x, y]`` two state component names or two numbers (see
    :mod:`mcpilco.kinematics`); the input term as in :func:`state_cost`.
    """
    arm = _planar_arm(spec, joints, lengths, target, width)
    c = -torch.expm1(-arm.squared_distance(x) / (width * width))
    return _with_input(c, u, input_weight, input_widths, input_penalty)


def _planar_arm(
    spec: StateSpec | None, joints: object, lengths: object, target: object, width: object
) -> PlanarArm:
    """The arm of :func:`planar_tip_cost`; ``ValueError`` names the parameter."""
    if isinstance(width, bool) or not isinstance(width, int | float) or not 0 < width < math.inf:
        raise ValueError(f"cost.params.width: expected a number > 0, got {width!r}")
    return PlanarArm.parse(spec, joints, lengths, target, "cost.params")


def _with_input(
    c: torch.Tensor,
    u: torch.Tensor | None,
    weight: float,
    widths: float | Sequence[float],
    penalty: str,
) -> torch.Tensor:
    """``c + weight * q(u)`` (the input term of :func:`state_cost`), ``c`` when ``weight`` is 0."""
    if not weight:
        return c
    if u is None:
        raise ValueError("cost.params.input_weight: the input term needs the inputs (u)")
    return c + weight * _input_term(u, widths, penalty)


def _input_term(u: torch.Tensor, widths: float | Sequence[float], penalty: str) -> torch.Tensor:
    """``q(u) [...]`` of :func:`state_cost` for inputs ``u [..., du]``."""
    w = _vector(widths, u)
    if w.ndim > 1 or (w.ndim == 1 and w.shape[0] not in (1, u.shape[-1])):
        raise ValueError(
            f"cost.params.input_widths: {w.shape[0] if w.ndim == 1 else tuple(w.shape)} "
            f"widths for {u.shape[-1]} input component(s); give one, or one per component"
        )
    scaled = u * (1.0 / w)
    s = (scaled * scaled).sum(dim=-1)
    return s if penalty == "quadratic" else -torch.expm1(-s)


def _input_params(weight: object, widths: object, penalty: object) -> None:
    """Check the input-term parameters of :func:`state_cost`; ``ValueError`` names the field."""
    if isinstance(weight, bool) or not isinstance(weight, int | float) or not weight >= 0:
        raise ValueError(f"cost.params.input_weight: expected a number >= 0, got {weight!r}")
    if not math.isfinite(weight):
        raise ValueError(f"cost.params.input_weight: must be finite, got {weight!r}")
    items = widths if isinstance(widths, list | tuple) else [widths]
    if not items:
        raise ValueError("cost.params.input_widths: give one width, or one per input component")
    for v in items:
        if isinstance(v, bool) or not isinstance(v, int | float) or not (0 < v < math.inf):
            raise ValueError(
                f"cost.params.input_widths: expected finite numbers > 0, got {widths!r}"
            )
    if penalty not in INPUT_PENALTIES:
        raise ValueError(
            f"cost.params.input_penalty: {penalty!r} is not allowed; choose one of "
            f"{', '.join(INPUT_PENALTIES)}"
        )


def _state_terms(
    target: dict[str, float] | None,
    widths: dict[str, float] | None,
    angle_distance: str,
    spec: StateSpec | None,
) -> tuple[list[int], list[float], list[float], list[int]]:
    """Indices, targets, widths and (positions among them of) wrapped angles of
    :func:`state_cost`; ``ValueError`` names the parameter."""
    if spec is None:
        raise ValueError("cost 'state' needs the state description (spec)")
    names = spec.names
    target, widths = dict(target or {}), dict(widths or {})
    for field, table in (("target", target), ("widths", widths)):
        if not isinstance(table, dict):
            raise ValueError(f"cost.params.{field}: expected a table of state name = number")
        for k, v in table.items():
            if k not in names:
                raise ValueError(
                    f"cost.params.{field}.{k}: not a state component; the state is {list(names)}"
                )
            if isinstance(v, bool) or not isinstance(v, int | float) or math.isnan(v):
                raise ValueError(f"cost.params.{field}.{k}: expected a number, got {v!r}")
    if not widths:
        raise ValueError("cost.params.widths: name at least one state component")
    bad = [k for k, v in widths.items() if not v > 0]
    if bad:
        raise ValueError(f"cost.params.widths.{bad[0]}: must be > 0 (inf leaves it out)")
    if angle_distance not in ("circle", "raw"):
        raise ValueError(
            f"cost.params.angle_distance: {angle_distance!r} is not allowed; choose circle or raw"
        )
    idx = [names.index(k) for k in widths]
    ang = [j for j, i in enumerate(idx) if i in spec.angles] if angle_distance == "circle" else []
    return idx, [float(target.get(k, 0.0)) for k in widths], [float(widths[k]) for k in widths], ang


COSTS: dict[str, Callable[..., torch.Tensor]] = {
    "saturating": saturating_cost,
    "cartpole": cartpole_cost,
    "cartpole-tip": cartpole_tip_cost,
    "pendulum": pendulum_cost,
    "furuta": furuta_cost,
    "trajectory": trajectory_cost,
    "state": state_cost,
    "planar-tip": planar_tip_cost,
}
"""Name -> cost function ``f(x, **params)``."""


def make_cost(name: str, **params: object) -> Cost:
    """Bind a registered cost's parameters: ``make_cost(name, **params)(x) -> [...]``.

    Raises:
        ValueError: for an unknown cost name, an unknown parameter or a missing required
            parameter; the message lists the allowed names.
    """
    fn = resolve_cost(name)
    sig = inspect.signature(fn)
    allowed = [p for p in sig.parameters if p not in ("x", "u")]
    for key in params:
        if key not in allowed:
            raise ValueError(
                f"cost {name!r}: unknown parameter {key!r}; allowed: {', '.join(allowed)}"
            )
    missing = [
        p
        for p in allowed
        if sig.parameters[p].default is inspect.Parameter.empty and p not in params
    ]
    if missing:
        raise ValueError(f"cost {name!r}: missing required parameter(s) {', '.join(missing)}")
    if "angles" in params:
        params["angles"] = tuple(int(i) for i in params["angles"])  # type: ignore[union-attr]
    if fn is planar_tip_cost:
        b = sig.bind_partial(None, **params)
        b.apply_defaults()
        a = b.arguments
        _planar_arm(a["spec"], a["joints"], a["lengths"], a["target"], a["width"])
    if fn is state_cost:
        _state_terms(
            params.get("target"),  # type: ignore[arg-type]
            params.get("widths"),  # type: ignore[arg-type]
            params.get("angle_distance", "circle"),  # type: ignore[arg-type]
            params.get("spec"),  # type: ignore[arg-type]
        )
    if fn is cartpole_cost:
        fn(torch.zeros(4), **params)  # refuses a bad goal term now, not at the first rollout
    if fn in (state_cost, planar_tip_cost):
        _input_params(
            params.get("input_weight", 0.0),
            params.get("input_widths", 1.0),
            params.get("input_penalty", "quadratic"),
        )
    return functools.partial(fn, **params)


def takes_inputs(cost: Cost) -> bool:
    """True when ``cost`` (a function, or one bound by :func:`make_cost`) has a parameter
    ``u``: :func:`trajectory_costs` then passes it the inputs."""
    fn = cost.func if isinstance(cost, functools.partial) else cost
    try:
        return "u" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def trajectory_costs(
    cost: Cost, states: torch.Tensor, inputs: torch.Tensor | None = None
) -> torch.Tensor:
    """Per-step costs ``[T+1, ...]`` of states ``[T+1, ..., dx]`` and the inputs ``[T, ...,
    du]`` applied at the first ``T`` of them: ``cost(states)``, or for a cost that
    :func:`takes_inputs`, ``cost(states, u=...)`` with the inputs and a zero input at the last
    state. Every place a run evaluates its cost (particle rollouts, real episodes) calls this.
    Without ``inputs`` the cost is called on the states alone (the ``state`` cost then refuses
    an input term).

    Raises:
        ValueError: inputs whose leading shape is not ``states``' with one time step fewer.
    """
    if inputs is None or not takes_inputs(cost):
        return cost(states)
    if inputs.shape[0] != states.shape[0] - 1 or inputs.shape[1:-1] != states.shape[1:-1]:
        raise ValueError(
            f"inputs of shape {tuple(inputs.shape)} for states of shape {tuple(states.shape)}; "
            "expected one time step fewer and the same particle dimensions"
        )
    u = torch.cat([inputs, torch.zeros_like(inputs[:1])])
    return cost(states, u=u.to(states.dtype))


def cost_from_config(name: str, params: dict[str, object], spec: StateSpec) -> Cost:
    """:func:`make_cost` for a config: a cost with a ``spec`` parameter (``state``, or user
    code by reference) gets the system's state description bound to it."""
    params = dict(params)
    if "spec" in params:
        raise ValueError("cost.params.spec: set by the system, not by the config")
    fn = resolve_cost(name)
    if "spec" in inspect.signature(fn).parameters:
        params["spec"] = spec
    return make_cost(name, **params)


def resolve_cost(name: str) -> Callable[..., torch.Tensor]:
    """The cost function a config's ``cost.name`` names (registry name or reference)."""
    if ":" in name:
        from mcpilco.references import resolve

        return resolve("cost.name", name)
    try:
        return COSTS[name]
    except KeyError:
        raise ValueError(
            f"unknown cost {name!r}; known costs: {', '.join(sorted(COSTS))}"
        ) from None
