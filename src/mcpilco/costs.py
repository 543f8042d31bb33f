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


COSTS: dict[str, Callable[..., torch.Tensor]] = {
    "saturating": saturating_cost,
    "cartpole": cartpole_cost,
    "pendulum": pendulum_cost,
    "furuta": furuta_cost,
    "trajectory": trajectory_cost,
}
"""Name -> cost function ``f(x, **params)``."""


def make_cost(name: str, **params: object) -> Cost:
    """Bind a registered cost's parameters: ``make_cost(name, **params)(x) -> [...]``.

    Raises:
        ValueError: for an unknown cost name, an unknown parameter or a missing required
            parameter; the message lists the allowed names.
    """
    try:
        fn = COSTS[name]
    except KeyError:
        raise ValueError(
            f"unknown cost {name!r}; known costs: {', '.join(sorted(COSTS))}"
        ) from None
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
    return functools.partial(fn, **params)
