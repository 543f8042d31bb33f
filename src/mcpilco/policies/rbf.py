"""Squashed radial-basis-function policy (the MC-PILCO policy).

``u(x) = u_max * tanh(sum_i w_i phi_i(f(x)) / u_max)`` with Gaussian basis functions
``phi_i(f) = exp(-0.5 * ||(f - c_i) / lambda||^2)`` on the features ``f(x) = spec.features(x)``
(non-angle components in state order, then sin and cos of each angle). Centres ``c_i`` ``[nb, F]``,
ARD lengthscales ``lambda`` ``[F]`` (shared by all basis functions, stored as their logarithm) and
weights ``w`` ``[nb, du]`` are all trainable.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
import torch

from mcpilco.numerics import cached_ones, floored_exp_
from mcpilco.spec import StateSpec

logger = logging.getLogger(__name__)

DEFAULT_WEIGHT_RANGE = 0.1
"""Default half-width of the uniform initial weights, relative to ``u_max``."""


def _per_feature(value: float | Sequence[float], width: int, name: str) -> torch.Tensor:
    t = torch.as_tensor(value, dtype=torch.float64)
    if t.ndim == 0:
        t = t.expand(width).clone()
    if t.shape != (width,):
        raise ValueError(f"{name}: expected a scalar or {width} values, got shape {tuple(t.shape)}")
    if not torch.all(t > 0):
        raise ValueError(f"{name}: values must be positive, got {t.tolist()}")
    return t


def default_centre_range(spec: StateSpec) -> list[float]:
    """Half-widths of the initial centre box, one per feature.

    1 for sin/cos features and for non-velocity components, 2 for velocities (state units).
    """
    vel = set(spec.velocities)
    non_angles = [i for i in range(spec.dim) if i not in set(spec.angles)]
    ranges = [2.0 if i in vel else 1.0 for i in non_angles]
    return ranges + [1.0] * (2 * len(spec.angles))


class _RBFFunction(torch.autograd.Function):
    """Fused forward and hand-written backward of the squashed RBF network on features.

    Forward: with ``z = f / lambda`` and ``c' = c / lambda`` the exponents
    ``E = z c'^T - |z|^2/2 - |c'|^2/2`` come from one matmul of the augmented matrices
    ``[z, 1, -|z|^2/2]`` and ``[c', -|c'|^2/2, 1]``; ``P = exp(E) * keep`` (``keep`` a boolean or
    floating mask, or None) and ``u = u_max tanh(P W' / u_max)`` with ``W' = scale W`` (inverted
    dropout folded into the weights).

    Backward, with ``g_a = g_u (1 - (u/u_max)^2)`` and ``g_E = P * (g_a W'^T)``: ``g_z = g_E c' -
    z rowsum(g_E)``, ``g_c' = g_E^T z - c' colsum(g_E)`` and ``g_W = scale P^T g_a``. ``g_E`` is
    never formed: ``g_E [c', 1] = sum_k g_a[:, k] * (P (W'_k [c', 1]))`` and ``g_E^T [z, 1] =
    sum_k W'_k * (P^T (g_a[:, k] [z, 1]))``, so the backward reads the ``M x nb`` activations in
    exactly two matmuls (the forward makes three passes over them). The policy runs at every step
    of every particle rollout, where these passes over ``M x nb`` dominate its cost.
    """

    @staticmethod
    def forward(ctx, f, log_l, centres, weights, u_max, mask, scale):  # type: ignore[override]
        k = rbf_constants(log_l, centres, weights, scale)
        u, saved = rbf_forward(f, k, u_max, mask)
        ctx.scale = scale
        ctx.save_for_backward(*saved, *k)
        return u

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gu):  # type: ignore[override]
        *saved, inv, cz, w_eff, ca_t, c1, r = ctx.saved_tensors
        k = RBFConstants(inv, cz, w_eff, ca_t, c1, r)
        gf, g_inv, g_cz, g_w = rbf_backward(saved, k, gu)
        # through inv = exp(-log_l), cz = centres * inv and w_eff = scale * weights
        g_inv = g_inv + (g_cz * cz).sum(0) / inv
        return gf, -g_inv * inv, g_cz * inv, g_w * ctx.scale, None, None, None


class RBFConstants(NamedTuple):
    """What the RBF network's forward and backward need of its parameters, for one rollout.

    ``inv = 1 / lambda`` ``[F]``, ``cz = c / lambda`` ``[nb, F]`` and ``w_eff = scale W``
    ``[nb, du]`` (inverted dropout folded in) keep the autograd graph to the parameters;
    ``ca_t = [cz, -|cz|^2/2, 1]^T`` (contiguous), ``c1 = [cz, 1]`` and ``r = [w_eff_k c1 for
    k]`` ``[nb, du (F+1)]`` are constants of the forward and backward formulas (no graph). Made
    once per rollout by :func:`rbf_constants` instead of at every time step; the hand-written
    backward returns gradients with respect to ``inv``, ``cz`` and ``w_eff``, which autograd
    sums over the steps and takes back to the parameters once.
    """

    inv: torch.Tensor
    cz: torch.Tensor
    w_eff: torch.Tensor
    ca_t: torch.Tensor
    c1: torch.Tensor
    r: torch.Tensor


def rbf_constants(log_l, centres, weights, scale) -> RBFConstants:
    inv = torch.exp(-log_l)
    cz = centres * inv
    w_eff = weights * scale
    with torch.no_grad():
        c, w = cz.detach(), w_eff.detach()
        ones = torch.ones_like(c[:, :1])
        ca_t = torch.cat([c, -0.5 * (c * c).sum(-1, keepdim=True), ones], 1).t().contiguous()
        c1 = torch.cat([c, ones], 1)
        r = (w.unsqueeze(-1) * c1.unsqueeze(1)).reshape(w.shape[0], -1)
    return RBFConstants(inv, cz, w_eff, ca_t, c1, r)


def rbf_forward(f, k: RBFConstants, u_max, mask):
    """Forward of :class:`_RBFFunction`: ``u`` and the tensors :func:`rbf_backward` needs."""
    z = f * k.inv
    ones_z = cached_ones((z.shape[0], 1), z.dtype, z.device)
    za = torch.cat([z, ones_z, -0.5 * (z * z).sum(-1, keepdim=True)], 1)
    p = floored_exp_(torch.mm(za, k.ca_t))
    if mask is not None:
        p.mul_(mask)
    su = torch.tanh(torch.mm(p, k.w_eff) / u_max)
    return u_max * su, (f, torch.cat([z, ones_z], 1), p, su)


def rbf_backward(saved, k: RBFConstants, gu):
    """Gradients with respect to ``f``, ``k.inv``, ``k.cz`` and ``k.w_eff``."""
    f, z1, p, su = saved
    m, k1 = z1.shape  # k1 = F + 1
    du = k.w_eff.shape[1]
    ga = gu * (1.0 - su * su)  # [M, du]
    # R = [W'_k [c', 1] for k]: [nb, du (F+1)]; P R gives g_E [c', 1] per input k.
    # Both products have few columns; MKL computes them 1.4-4.5x faster as the transposed
    # products (R^T P^T, G^T P: few rows, many columns), whose results are read transposed.
    pr = torch.mm(k.r.t(), p.t())  # (P R)^T [du (F+1), M]
    s1 = (pr.view(du, k1, m) * ga.t().unsqueeze(1)).sum(0).t()  # [M, F+1]
    # G = [g_a, g_a[:, k] [z, 1] for k]: [M, du + du (F+1)]; P^T G gives g_W' and the rest.
    g = torch.cat([ga, (ga.unsqueeze(-1) * z1.unsqueeze(1)).reshape(m, du * k1)], 1)
    v = torch.mm(g.t(), p).t()
    s2 = (v[:, du:].view(-1, du, k1) * k.w_eff.unsqueeze(-1)).sum(1)  # [nb, F+1]
    z, cz = z1[:, :-1], k.c1[:, :-1]
    gz = s1[:, :-1] - z * s1[:, -1:]
    gcz = s2[:, :-1] - cz * s2[:, -1:]
    return gz * k.inv, (gz * f).sum(0), gcz, v[:, :du]


class RBFPolicy(torch.nn.Module):
    """RBF network with a tanh squashing to ``[-u_max, u_max]``.

    Args:
        spec: State description (angles become sin/cos features).
        input_dim: ``du``.
        u_max: Input bound(s), scalar or ``[du]``.
        num_basis: ``nb``, number of basis functions.
        lengthscale_init: Initial lengthscale(s), scalar or ``[F]``.
        centre_range: Half-widths ``[F]`` (or a scalar) of the box in which the initial centres
            are drawn uniformly, per feature; default :func:`default_centre_range`.
        weight_range: Initial weights are uniform in ``[-weight_range * u_max, weight_range *
            u_max]`` (per input); default 0.1.
        generator: Source of the initial parameters (CPU generator). None: a fresh generator
            seeded with 0, so construction is deterministic.
        dtype: Parameter dtype.

    Shapes: ``F = spec.feature_dim``; forward maps ``[..., dx]`` to ``[..., du]``.
    """

    def __init__(
        self,
        spec: StateSpec,
        input_dim: int,
        u_max: float | Sequence[float],
        num_basis: int = 200,
        lengthscale_init: float | Sequence[float] = 1.0,
        centre_range: float | Sequence[float] | None = None,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float64,
        weight_range: float = DEFAULT_WEIGHT_RANGE,
    ) -> None:
        super().__init__()
        if input_dim < 1:
            raise ValueError(f"input_dim must be at least 1, got {input_dim}")
        if num_basis < 1:
            raise ValueError(f"num_basis must be at least 1, got {num_basis}")
        if weight_range < 0:
            raise ValueError(f"weight_range must be non-negative, got {weight_range}")
        self.spec = spec
        self.input_dim = int(input_dim)
        self.num_basis = int(num_basis)
        self.feature_dim = spec.feature_dim
        self.weight_range = float(weight_range)
        umax = torch.as_tensor(u_max, dtype=torch.float64)
        if umax.ndim == 0:
            umax = umax.expand(self.input_dim).clone()
        if umax.shape != (self.input_dim,) or not torch.all(umax > 0):
            raise ValueError(f"u_max: expected {self.input_dim} positive values, got {u_max}")
        F = self.feature_dim
        self._lengthscale_init = _per_feature(lengthscale_init, F, "lengthscale_init")
        self._centre_range = _per_feature(
            default_centre_range(spec) if centre_range is None else centre_range, F, "centre_range"
        )
        self.register_buffer("u_max", umax.to(dtype))
        self.centres = torch.nn.Parameter(torch.empty(num_basis, F, dtype=dtype))
        self.log_lengthscales = torch.nn.Parameter(torch.empty(F, dtype=dtype))
        self.weights = torch.nn.Parameter(torch.empty(num_basis, input_dim, dtype=dtype))
        if generator is None:
            generator = torch.Generator().manual_seed(0)
        self.reinitialize(generator)

    @property
    def lengthscales(self) -> torch.Tensor:
        """``[F]`` ARD lengthscales."""
        return self.log_lengthscales.exp()

    @torch.no_grad()
    def reinitialize(self, generator: torch.Generator) -> None:
        """Draw fresh parameters (centres, weights) and reset the lengthscales to their init.

        Used at construction and when optimisation hits a persistent NaN.
        """
        nb, F, du = self.num_basis, self.feature_dim, self.input_dim
        r = self._centre_range
        centres = (2.0 * torch.rand(nb, F, generator=generator, dtype=torch.float64) - 1.0) * r
        wr = self.weight_range * self.u_max.detach().cpu().to(torch.float64)
        weights = (2.0 * torch.rand(nb, du, generator=generator, dtype=torch.float64) - 1.0) * wr
        self.centres.copy_(centres)
        self.weights.copy_(weights)
        self.reset_lengthscales()

    @torch.no_grad()
    def reset_lengthscales(self) -> None:
        """Set the lengthscales back to ``lengthscale_init``."""
        self.log_lengthscales.copy_(self._lengthscale_init.log())

    def basis(self, x: torch.Tensor) -> torch.Tensor:
        """Basis activations ``phi`` ``[..., nb]`` of states ``x`` ``[..., dx]``.

        With ``z = f(x) / lambda`` and ``c'_i = c_i / lambda``, the exponent
        ``-0.5 ||z - c'_i||^2 = z . c'_i - 0.5 ||z||^2 - 0.5 ||c'_i||^2`` is computed as a single
        matmul of augmented matrices ``[z, -0.5 ||z||^2, 1]`` ``[..., F+2]`` and
        ``[c', 1, -0.5 ||c'||^2]`` ``[nb, F+2]`` (about twice as fast, forward and backward, as
        forming the squared distances and far faster than broadcasting ``[..., nb, F]``).
        """
        f = self.spec.features(x)
        inv = torch.exp(-self.log_lengthscales)
        z = f * inv  # [..., F]
        cz = self.centres * inv  # [nb, F]
        a = torch.cat([z, -0.5 * (z * z).sum(-1, keepdim=True), torch.ones_like(z[..., :1])], -1)
        b = torch.cat([cz, torch.ones_like(cz[:, :1]), -0.5 * (cz * cz).sum(-1, keepdim=True)], -1)
        return torch.exp(torch.matmul(a, b.transpose(0, 1)))

    def forward(
        self,
        x: torch.Tensor,
        dropout_mask: torch.Tensor | None = None,
        dropout_scale: float = 1.0,
    ) -> torch.Tensor:
        """Policy inputs for states.

        Args:
            x: ``[..., dx]`` states (the policy's dtype).
            dropout_mask: Optional ``[..., nb]`` mask (broadcastable) multiplying the basis
                activations. A floating mask is used as given (e.g. from
                :meth:`sample_dropout_mask`, already scaled by ``1/(1-p)``); a boolean mask keeps
                the activations where True and zeroes them elsewhere, and the kept ones are
                multiplied by ``dropout_scale`` (inverted dropout: ``1 / (1 - p)``).
                None: no dropout (the policy never applies dropout on its own).
            dropout_scale: Scale of the kept activations for a boolean mask (ignored otherwise).

        Returns:
            ``[..., du]`` inputs in ``[-u_max, u_max]``.
        """
        scale = 1.0
        if dropout_mask is not None and dropout_mask.dtype == torch.bool:
            scale = float(dropout_scale)
        f = self.spec.features(x)
        if f.dim() == 2 and (
            dropout_mask is None or dropout_mask.shape == (f.shape[0], self.num_basis)
        ):
            # A boolean mask is multiplied in as its bytes (a zero-copy view): multiplying by a
            # uint8 tensor is cheaper than by a bool one, which is first converted.
            mask = dropout_mask
            if mask is not None and mask.dtype == torch.bool:
                mask = mask.view(torch.uint8)
            return _RBFFunction.apply(
                f, self.log_lengthscales, self.centres, self.weights, self.u_max, mask, scale
            )
        if dropout_mask is not None and dropout_mask.dtype == torch.bool:
            dropout_mask = dropout_mask.to(self.centres.dtype) * scale
        return self.forward_reference(x, dropout_mask)

    def forward_reference(
        self, x: torch.Tensor, dropout_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The same map with plain autograd (any leading shape); tests check both agree."""
        phi = self.basis(x)
        if dropout_mask is not None:
            phi = phi * dropout_mask
        a = torch.matmul(phi, self.weights)
        return self.u_max * torch.tanh(a / self.u_max)

    # -- the parameters as one vector (Black-DROPS's CMA-ES) -----------------------------
    def flatten(self) -> torch.Tensor:
        """The parameters as one vector ``[centres (nb*F), log_lengthscales (F), weights
        (nb*du)]``."""
        return torch.cat(
            [
                self.centres.detach().reshape(-1),
                self.log_lengthscales.detach(),
                self.weights.detach().reshape(-1),
            ]
        )

    def _split(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``theta [P, n]`` -> centres ``[P, nb, F]``, log-lengthscales ``[P, F]``, weights
        ``[P, nb, du]`` (the :meth:`flatten` layout)."""
        nb, f, du = self.num_basis, self.feature_dim, self.input_dim
        p = theta.shape[0]
        c = theta[:, : nb * f].reshape(p, nb, f)
        ll = theta[:, nb * f : nb * f + f]
        w = theta[:, nb * f + f :].reshape(p, nb, du)
        return c, ll, w

    def load_vector(self, theta: torch.Tensor) -> None:
        """Copy one parameter vector ``[n]`` (the :meth:`flatten` layout) into the policy."""
        c, ll, w = self._split(theta[None].to(self.centres.dtype))
        with torch.no_grad():
            self.centres.copy_(c[0])
            self.log_lengthscales.copy_(ll[0])
            self.weights.copy_(w[0])

    def batched(self, theta: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """The policy with ``P`` parameter vectors ``theta [P, n]`` at states ``x [P, M, dx]``
        -> inputs ``[P, M, du]``."""
        c, ll, w = self._split(theta)
        inv = torch.exp(-ll)[:, None, :]  # [P, 1, F]
        z = self.spec.features(x) * inv  # [P, M, F]
        cz = c * inv  # [P, nb, F]
        e = z @ cz.transpose(-1, -2) - 0.5 * (z * z).sum(-1, keepdim=True)
        e = e - 0.5 * (cz * cz).sum(-1)[:, None, :]
        a = torch.exp(e) @ w  # [P, M, du]
        return self.u_max * torch.tanh(a / self.u_max)

    def search_scale(self, centre_range: list[float] | None = None) -> torch.Tensor:
        """Scale ``[n]`` of the CMA-ES search coordinates: the centre box half-width
        (``centre_range``, default :func:`default_centre_range`) for centres, 1 for
        log-lengthscales, ``u_max`` for weights."""
        r = torch.as_tensor(centre_range or default_centre_range(self.spec), dtype=torch.float64)
        nb = self.num_basis
        return torch.cat(
            [
                r.expand(nb, -1).reshape(-1),
                torch.ones(self.feature_dim, dtype=torch.float64),
                self.u_max.detach().cpu().to(torch.float64).expand(nb, -1).reshape(-1),
            ]
        )

    def sample_dropout_mask(
        self, shape_prefix: Sequence[int] | torch.Size, p: float, generator: torch.Generator
    ) -> torch.Tensor:
        """Inverted-dropout mask ``[*shape_prefix, nb]``.

        Each entry is ``1/(1-p)`` with probability ``1 - p`` and 0 otherwise, so that the mask
        has mean 1. ``p = 0`` gives all ones.

        Args:
            shape_prefix: Leading shape, e.g. ``(M,)`` for one mask per particle.
            p: Drop probability in ``[0, 1)``.
            generator: Random source; must live on the policy's device.
        """
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout probability must be in [0, 1), got {p}")
        shape = (*tuple(shape_prefix), self.num_basis)
        dtype, device = self.centres.dtype, self.centres.device
        if p == 0.0:
            return torch.ones(shape, dtype=dtype, device=device)
        # float32 uniforms are enough for a Bernoulli draw and faster to generate
        keep = torch.rand(shape, generator=generator, dtype=torch.float32, device=device) >= p
        return keep.to(dtype) * (1.0 / (1.0 - p))

    @torch.no_grad()
    def act(self, x: np.ndarray) -> np.ndarray:
        """Evaluate on the real system: no gradient and never any dropout.

        Args:
            x: ``[dx]`` or ``[M, dx]`` states.

        Returns:
            ``[du]`` or ``[M, du]`` inputs (float64 numpy).
        """
        xt = torch.as_tensor(np.asarray(x), dtype=self.centres.dtype, device=self.centres.device)
        return self.forward(xt).cpu().numpy().astype(np.float64)

    def controller(self) -> Callable[[np.ndarray, int], np.ndarray]:
        """A ``(measured_state, t) -> input`` callable for :func:`mcpilco.systems.run_episode`."""
        return lambda x, t: self.act(x)

    def export(self) -> dict:
        """Everything needed to evaluate the policy without torch (see :mod:`mcpilco.deploy`).

        Returns:
            A dict with ``kind`` ("rbf"), ``spec`` (:meth:`StateSpec.to_dict`), ``input_dim``,
            ``num_basis``, ``feature_names`` and ``feature_layout`` (a description), and float64
            numpy arrays ``u_max [du]``, ``centres [nb, F]``, ``lengthscales [F]``,
            ``weights [nb, du]``.
        """
        return {
            "kind": "rbf",
            "spec": self.spec.to_dict(),
            "input_dim": self.input_dim,
            "num_basis": self.num_basis,
            "feature_names": self.spec.feature_names(),
            "feature_layout": "non-angle state components in state order, then sin of each "
            "angle, then cos of each angle",
            "formula": "u = u_max * tanh(sum_i w_i exp(-0.5 ||(f(x) - c_i) / lengthscales||^2)"
            " / u_max)",
            "u_max": self.u_max.detach().cpu().numpy().astype(np.float64),
            "centres": self.centres.detach().cpu().numpy().astype(np.float64),
            "lengthscales": self.lengthscales.detach().cpu().numpy().astype(np.float64),
            "weights": self.weights.detach().cpu().numpy().astype(np.float64),
        }
