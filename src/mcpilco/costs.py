"""Cost functions: pure, differentiable torch functions of particle states.

Every cost maps states ``[..., dx]`` (typically ``T x M x dx``: time, particles, state) to costs
``[...]`` (``T x M``), with values in ``[0, 1)``. Costs have no state and no parameters to learn;
:func:`make_cost` binds their keyword parameters by name for configs.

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

from mcpilco.spec import StateSpec

Cost = Callable[[torch.Tensor], torch.Tensor]
"""``cost(x [..., dx]) -> [...]``."""


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Wrap angles to ``(-pi, pi]`` (gradient 1 almost everywhere)."""
    return math.pi - torch.remainder(math.pi - a, 2.0 * math.pi)


def _vector(value: float | Sequence[float] | torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(value, dtype=like.dtype, device=like.device)


def _saturate(diff: torch.Tensor, lengthscales: torch.Tensor) -> torch.Tensor:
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
    diff = x - _vector(target, x)
    if angles:
        idx = list(angles)
        diff = diff.clone()
        diff[..., idx] = wrap_angle(diff[..., idx])
    return _saturate(diff, _vector(lengthscales, x))


def cartpole_cost(x: torch.Tensor, l_theta: float = 3.0, l_p: float = 1.0) -> torch.Tensor:
    """MC-PILCO cart-pole swing-up cost.

    ``c = 1 - exp(-((|theta| - pi) / l_theta)^2 - (p / l_p)^2)`` on the raw (unwrapped) angle;
    the wide default lengthscales give a gradient far from the target.

    Args:
        x: ``[..., 4]`` states ``[p, theta, dp, dtheta]``.
        l_theta: Angle lengthscale (rad).
        l_p: Cart position lengthscale (m).

    Returns:
        ``[...]`` costs.
    """
    return _raw_upright(x[..., 1], l_theta, x[..., 0], l_p)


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
    diff = x - ref
    if angles:
        idx = list(angles)
        diff = diff.clone()
        diff[..., idx] = wrap_angle(diff[..., idx])
    return _saturate(diff, _vector(lengthscales, x))


def state_cost(
    x: torch.Tensor,
    target: dict[str, float] | None = None,
    widths: dict[str, float] | None = None,
    angle_distance: str = "circle",
    spec: StateSpec | None = None,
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

    Args:
        x: ``[..., dx]`` states.
        target: State name -> target value.
        widths: State name -> lengthscale (> 0; ``inf`` leaves the component out).
        angle_distance: ``circle`` or ``raw``.
        spec: The state description (bound by :func:`cost_from_config`).

    Returns:
        ``[...]`` costs in ``[0, 1)``.
    """
    idx, tgt, wid, ang = _state_terms(target, widths, angle_distance, spec)
    diff = x[..., idx] - _vector(tgt, x)
    if ang:
        diff = diff.clone()
        diff[..., ang] = wrap_angle(diff[..., ang])
    return _saturate(diff, _vector(wid, x))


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
    "pendulum": pendulum_cost,
    "furuta": furuta_cost,
    "trajectory": trajectory_cost,
    "state": state_cost,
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
    allowed = [p for p in sig.parameters if p != "x"]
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
    if fn is state_cost:
        _state_terms(
            params.get("target"),  # type: ignore[arg-type]
            params.get("widths"),  # type: ignore[arg-type]
            params.get("angle_distance", "circle"),  # type: ignore[arg-type]
            params.get("spec"),  # type: ignore[arg-type]
        )
    return functools.partial(fn, **params)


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
