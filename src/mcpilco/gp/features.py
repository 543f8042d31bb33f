"""Physics-derived feature maps for semi-parametric GP kernels, by name.

A semi-parametric kernel ``SE + phi(z)^T diag(w) phi(z')`` (see
:class:`mcpilco.gp.kernels.LinearFeatureKernel`) puts a Bayesian linear regression on features
``phi`` that come from the equations of motion next to the nonparametric SE part: where the
physics holds, the linear part extrapolates far from the data; the SE part absorbs what the
features miss (unmodelled friction, wrong structure, discretisation).

A feature map works on the *GP inputs* of a dynamics model, ``z = [spec.features(x), u]``
(non-angle state components in state order, then sin and cos of each angle, then the inputs).
:func:`make_feature_map` resolves the columns it needs by their names in
``spec.feature_names()``, so it does not depend on the column order, and refuses a state it
does not know.

Example:
    >>> from mcpilco.systems import FURUTA_SPEC
    >>> fm = make_feature_map("furuta", FURUTA_SPEC, input_dim=1)
    >>> fm.num_features, fm(torch.zeros(5, 7)).shape
    (10, torch.Size([5, 10]))
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from mcpilco.settings import FEATURE_KERNEL
from mcpilco.spec import StateSpec

__all__ = [
    "FEATURE_MAPS",
    "FeatureMap",
    "TrigForm",
    "feature_vjp",
    "make_feature_map",
    "model_feature_map",
]


@dataclass(frozen=True)
class FeatureMap:
    """A named feature function ``z [..., D] -> phi [..., F]`` bound to its input columns.

    Attributes:
        name: Registry name.
        num_features: ``F``.
        columns: Index into ``z`` of every named quantity the map reads.
        fn: ``fn(columns, z) -> [..., F]``.
        feature_names: One readable name per feature.
        vjp_fn: Optional hand-written ``vjp_fn(columns, z [M, D], g [M, F]) -> [M, D]``, the
            gradient that ``g`` on the features sends to ``z``; the fused GP prediction uses it
            instead of autograd (:func:`feature_vjp`; ``tests/test_semiparametric.py``
            compares the two).
        trig: The map's :class:`TrigForm` where it has that form (``columns`` then hold, in
            order, the input, the two velocities, sin and cos), else None.
    """

    name: str
    num_features: int
    columns: dict[str, int]
    fn: Callable[[dict[str, int], Tensor], Tensor]
    feature_names: tuple[str, ...]
    vjp_fn: Callable[[dict[str, int], Tensor, Tensor], Tensor] | None = None
    trig: TrigForm | None = None

    def __call__(self, z: Tensor) -> Tensor:
        return self.fn(self.columns, z)


def feature_vjp(fn: Callable[[Tensor], Tensor], z: Tensor, g: Tensor) -> Tensor:
    """``g [M, F]``, a gradient on the features ``fn(z)``, taken back to ``z [M, D]``: by the
    map's ``vjp_fn`` where it has one, else by autograd (any differentiable callable)."""
    vjp_fn = getattr(fn, "vjp_fn", None)
    if vjp_fn is not None:
        return vjp_fn(fn.columns, z, g)  # type: ignore[attr-defined]
    with torch.enable_grad():
        zl = z.detach().requires_grad_()
        return torch.autograd.grad(fn(zl), zl, g)[0]


def _columns(spec: StateSpec, input_dim: int, needed: Sequence[str], name: str) -> dict[str, int]:
    cols = {n: i for i, n in enumerate(spec.feature_names())}
    for k in range(input_dim):
        cols[f"u{k}"] = spec.feature_dim + k
    missing = [n for n in needed if n not in cols]
    if missing:
        raise ValueError(
            f"model.features = {name!r} needs the GP input(s) {missing}; this system's GP inputs "
            f"are {list(cols)}"
        )
    return {n: cols[n] for n in needed}


# -- Maps linear in the velocities: [base, c base, s^2 base[4 - n_sq:]] / (1 + k s^2) --------
@dataclass(frozen=True)
class TrigForm:
    """The shape shared by the maps that are linear in the velocities (the ``furuta`` and
    ``cartpole`` maps; the compiled rollout kernel evaluates any map of this form).

    With ``base = (u, v1, v2, s)`` (the input, two velocities and ``s = sin`` of the pendulum
    angle, ``c`` its cosine; the map's ``columns`` in that order, then ``c``), the features are
    ``[base, c base, s^2 base[4 - n_sq:]] / (1 + ratio s^2)``: ``8 + n_sq`` of them.
    """

    n_sq: int
    ratio: float


def _trig_fn(form: TrigForm) -> Callable[[dict[str, int], Tensor], Tensor]:
    def fn(c: dict[str, int], z: Tensor) -> Tensor:
        idx = _index(tuple(c.values()), z.device)
        q = z.index_select(-1, idx)  # one gather: (u, v1, v2, s, c)
        base, s, co = q[..., :4], q[..., 3:4], q[..., 4:5]
        s2 = s * s
        phi = torch.cat([base, base * co, base[..., 4 - form.n_sq :] * s2], dim=-1)
        return phi / (1.0 + form.ratio * s2)

    return fn


@functools.lru_cache(maxsize=64)
def _index(cols: tuple[int, ...], device: torch.device) -> Tensor:
    """An index tensor on ``device``, made once (no host-to-device copy per call on a GPU;
    ``index_select`` with an index tensor takes a quarter of the time of indexing with a
    list)."""
    return torch.tensor(cols, device=device)


def _trig_vjp(form: TrigForm) -> Callable[[dict[str, int], Tensor, Tensor], Tensor]:
    """Hand-written gradient of a :class:`TrigForm` map: with ``h = [base, c base, s^2
    base[4 - n_sq:]]`` and ``r = 1 / (1 + k s^2)``, ``phi = r h``.

    Written for few dispatched operations (it runs at every time step of every rollout): the
    gradients on ``base``, ``s`` and ``c`` are scattered into the queries' columns by one
    ``index_add_``."""
    n0, k = 4 - form.n_sq, form.ratio

    def vjp(c: dict[str, int], z: Tensor, g: Tensor) -> Tensor:
        cols = tuple(c.values())
        q = z.index_select(1, _index(cols, z.device))
        base, s, co = q[:, :4], q[:, 3:4], q[:, 4:5]
        s2 = s * s
        r = torch.reciprocal(k * s2 + 1.0)
        gr = g * r  # d phi / d h = r
        g0, g1, g2 = gr[:, :4], gr[:, 4:8], gr[:, 8:]
        g_base = torch.addcmul(g0, g1, co)
        g_base[:, n0:].addcmul_(g2, s2)
        g_co = (g1 * base).sum(1, keepdim=True)
        g_sq = (g2 * base[:, n0:]).sum(1, keepdim=True)  # r g . d h / d(s^2)
        rgh = (g0 * base).sum(1, keepdim=True).addcmul_(co, g_co).addcmul_(s2, g_sq)  # r g . h
        # through s^2 in h (2 s g_sq) and through r (d r / d s = -2 k s r^2: -2 k s r rgh)
        g_s = torch.addcmul(g_sq, r, rgh, value=-k).mul_(s).mul_(2.0)
        out_cols = _index((*cols[:4], cols[3], cols[4]), z.device)
        return torch.zeros_like(z).index_add_(1, out_cols, torch.cat([g_base, g_s, g_co], 1))

    return vjp


def _trig_builder(
    name: str, needs: tuple[str, ...], base: tuple[str, ...], form: TrigForm
) -> Callable[[StateSpec, int], FeatureMap]:
    names = base + tuple(f"c*{n}" for n in base) + tuple(f"s^2*{n}" for n in base[4 - form.n_sq :])

    def build(spec: StateSpec, input_dim: int) -> FeatureMap:
        cols = _columns(spec, input_dim, needs, name)
        return FeatureMap(name, len(names), cols, _trig_fn(form), names, _trig_vjp(form), form)

    return build


# -- Furuta pendulum --------------------------------------------------------------------------
_FURUTA_NEEDS = ("u0", "dtheta", "dalpha", "sin(alpha)", "cos(alpha)")
# Terms of the right-hand sides r1 (arm) and r2 (pendulum) of the equations of motion
_R1 = ("u", "dtheta", "s c dtheta dalpha", "s dalpha^2")
_R2 = ("dalpha", "s c dtheta^2", "s")


def _furuta_full_fn(c: dict[str, int], z: Tensor) -> Tensor:
    s, co = z[..., c["sin(alpha)"]], z[..., c["cos(alpha)"]]
    dth, dal = z[..., c["dtheta"]], z[..., c["dalpha"]]
    sc = s * co
    r1 = [z[..., c["u0"]], dth, sc * dth * dal, s * dal * dal]
    r2 = [dal, sc * dth * dth, s]
    base = torch.stack(r1 + r2, dim=-1)
    s2 = (s * s).unsqueeze(-1)
    # adj(M) has entries J_p, -m12 (~ cos alpha) and m11 (~ const + J_p sin^2 alpha): the
    # terms of r1 and r2, their cos multiples, and the sin^2 multiples of r2
    phi = torch.cat([base, base * co.unsqueeze(-1), base[..., len(r1) :] * s2], dim=-1)
    return phi / (1.0 + s2)


def _furuta_full_builder(spec: StateSpec, input_dim: int) -> FeatureMap:
    cols = _columns(spec, input_dim, _FURUTA_NEEDS, "furuta-full")
    names = (*_R1, *_R2, *(f"c*{n}" for n in _R1 + _R2), *(f"s^2*{n}" for n in _R2))
    return FeatureMap("furuta-full", len(names), cols, _furuta_full_fn, names)


# -- Cart-pole --------------------------------------------------------------------------------
CARTPOLE_DET_RATIO = 0.6
"""``b / a`` of the cart-pole's ``det(M) = a + b sin^2 theta`` (``4 M + m + 3 m sin^2 theta``
for a uniform rod on a cart: ``3 m / (4 M + m)``, 0.6 for equal cart and pole masses)."""


FEATURE_MAPS: dict[str, Callable[[StateSpec, int], FeatureMap]] = {
    "furuta": _trig_builder(
        "furuta", _FURUTA_NEEDS, ("u", "dtheta", "dalpha", "s"), TrigForm(n_sq=2, ratio=1.0)
    ),
    "furuta-full": _furuta_full_builder,
    "cartpole": _trig_builder(
        "cartpole",
        ("u0", "dp", "dtheta", "sin(theta)", "cos(theta)"),
        ("u", "dp", "dtheta", "s"),
        TrigForm(n_sq=0, ratio=CARTPOLE_DET_RATIO),
    ),
}
"""Name -> ``builder(spec, input_dim) -> FeatureMap``.

Furuta pendulum (:mod:`mcpilco.systems.furuta`; ``s, c`` are sin and cos of alpha). Its
accelerations are ``M(alpha)^{-1} r(x, u)`` with ``r1 = k_u u - k_1 dtheta - 2 J_p s c dtheta
dalpha + m_p L_r l s dalpha^2`` and ``r2 = -b_p dalpha + J_p s c dtheta^2 - m_p g l s``. Written
out through ``adj(M) / det(M)``, both accelerations are linear combinations of the terms of
``r1`` and ``r2``, the ``cos alpha`` multiples of both and the ``sin^2 alpha`` multiples of
``r2``, divided by ``det(M)``, which for a rod pendulum on an arm is ``a + b sin^2 alpha``; the
maps divide by ``1 + sin^2 alpha`` (``b / a`` = 0.967 for the default QUBE-like rig) and leave the
remaining mismatch, and the velocity change over one sample instead of the acceleration, to the
SE part.

* ``furuta-full``: all 17 such products, the Coriolis and centripetal terms included (exact up
  to the determinant). Their prior variance grows with the fourth power of the velocities, so
  with the data of one or two trials sampled particle trajectories can run away.
* ``furuta``: the 10 products without the velocity-quadratic terms (input, the two viscous
  terms, gravity, and their ``cos``/``sin^2`` multiples): linear in the velocities, so the
  semi-parametric part extrapolates without blowing up; the SE part learns the rest.

Cart-pole (:mod:`mcpilco.systems.cartpole`; ``s, c`` of theta). Times ``det(M) = 4 M + m + 3 m
s^2``, the cart's acceleration is ``4 u - 4 b dp + 3 m g s c + 2 m l s dtheta^2`` and the
pole's ``(-6 (M + m) g s - 6 u c + 6 b dp c - 3 m l s c dtheta^2) / l``.

* ``cartpole``: ``[u, dp, dtheta, s]`` and their ``c`` multiples divided by ``1 + 0.6 s^2``
  (:data:`CARTPOLE_DET_RATIO`): every term but the centripetal ones (left to the SE part, as
  for ``furuta``), with ``dtheta`` for a rig whose pivot has friction.
"""


def make_feature_map(name: str, spec: StateSpec, input_dim: int) -> FeatureMap:
    """Build a registered feature map for a system's GP inputs.

    Args:
        name: Registry name (a key of :data:`FEATURE_MAPS`).
        spec: The system's state description.
        input_dim: ``du``.

    Raises:
        ValueError: for an unknown name, or a state without the inputs the map needs.
    """
    try:
        builder = FEATURE_MAPS[name]
    except KeyError:
        raise ValueError(
            f"model.features: unknown feature map {name!r}; known: {', '.join(FEATURE_MAPS)}"
        ) from None
    return builder(spec, input_dim)


def model_feature_map(
    kernel: str, features: str, spec: StateSpec, input_dim: int
) -> FeatureMap | None:
    """The feature map of a model config (``model.kernel``, ``model.features``), or None when
    the kernel uses none (``features == "none"``)."""
    if features == "none":
        if kernel == FEATURE_KERNEL:
            raise ValueError(
                f"model.kernel {FEATURE_KERNEL!r} needs model.features (a feature map)"
            )
        return None
    return make_feature_map(features, spec, input_dim)
