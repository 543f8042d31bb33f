"""One fused autograd node for the particle-prediction hot path of :class:`Posterior`.

For the kernels of the dynamics models (``SE``, ``MPK``, ``SE + MPK``, a linear kernel on
features or ``SE`` plus one: the semi-parametric models) the predictive mean
and variance of all B GPs at M shared query points, and their gradient with respect to the
queries, are computed by :class:`_FusedPredict` with a hand-written backward. Everything the
backward needs is reduced to ``B x M x (D + S)``-sized terms in the forward (S monomials,
below), so no ``B x M x N`` tensor is kept for the backward (the generic path keeps several per
call, and at every time step of a rollout they are written to and read back from memory), and
the forward makes six passes over ``B x M x N`` data instead of about thirty for forward and
backward together.

The maths. A polynomial kernel of degree p, ``prod_j ([x, 1] . (w~_j * [X, 1]))`` with
``w~_j = [w_j, b_j]``, is an inner product of monomials: ``phi(x) . Psi(X)`` with
``phi_S(x) = prod_{s in S} x~_s`` over the multisets S of size p of the ``D + 1`` components of
``x~ = [x, 1]`` (28 of them for D = 6, p = 2), ``Psi_S(X) = coef_S phi_S(X)`` and ``coef_S`` the
sum over the distinct orderings of S of ``prod_j w~_{j, s_j}``; its diagonal is
``sum_S coef_S phi_S(x)^2``. With ``K = K_se + phi Psi`` (rows: queries), ``A = K Kinv``:

* ``mean = K alpha``, ``var = diag - rowsum(K * A)`` (standardised units);
* ``A = K_se Kinv + phi (Psi Kinv)``, ``K alpha = K_se alpha + phi (Psi alpha)``, and the
  terms the backward needs, ``G = A Psi^T`` and ``Q = K_se (alpha * [c, 1])``, come from the
  same product: one ``K_se W1 + phi W2`` with precomputed ``W1 = [Kinv, alpha, Kinv Psi^T,
  alpha * [c, 1]]`` and ``W2 = [Psi Kinv, Psi alpha, Psi Kinv Psi^T, 0]``;
* ``rowsum(K * A) = rowsum(K_se * A) + phi . G``, and ``S = (K_se * A) [c, 1]`` gives the
  first sum as its last column.

Backward, with ``g_K = g_mean alpha^T - 2 g_var A`` (``Kinv`` symmetric) and ``a = x / l``,
``c = X / l``: through ``K_se`` (``d K_se[m, n] / d a_m = K_se[m, n] (c_n - a_m)``),
``g_a = g_mean (Q_c - a Q_1) - 2 g_var (S_c - a S_1)``; through the monomials
``g_phi = g_mean Psi alpha - 2 g_var G + 2 g_diag coef phi``. A polynomial-only kernel needs no
``N``-sized term at all: ``A Psi^T = phi Psi Kinv Psi^T``.

A linear kernel on features, ``phi(x) . (w * phi(X))``
(:class:`mcpilco.gp.kernels.LinearFeatureKernel`), has the same form with the feature map in
place of the monomials and ``coef = w``: everything above holds, and the backward takes
``g_phi`` back to the queries through the feature map (:func:`mcpilco.gp.features.feature_vjp`:
its hand-written gradient where it has one, else autograd on the ``M x D`` queries).

Which kernels: a kernel, or a sum of at most one of each, whose class declares a
:attr:`~mcpilco.gp.kernels.Kernel.fused_role` (``"se"``, ``"polynomial"`` or ``"features"``):
the shipped SE, polynomial and linear-feature kernels do, and a kernel of your own that is one
of these functions (another parameterisation of the SE, say) declares the role and gets the
fused node without a change here. The role is read from the class's own body, not inherited.

The precomputed matrices are formed in the posterior's dtype (float64 from a fit) and
converted by :meth:`FusedPredictor.to`, so a float32 rollout does not lose their precision.
``tests/test_gp.py`` checks values and gradients against the generic path.
"""

from __future__ import annotations

import copy
import itertools
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from mcpilco.gp.features import feature_vjp
from mcpilco.gp.kernels import Kernel, SumKernel, fused_role
from mcpilco.numerics import cached_ones, exp_floor

if TYPE_CHECKING:  # pragma: no cover
    from mcpilco.gp.exact import Posterior


def _monomials(d1: int, degree: int) -> tuple[Tensor, Tensor, Tensor]:
    """Multisets of size ``degree`` of ``range(d1)`` and their distinct orderings.

    Returns ``idx [S, degree]`` (sorted multisets), ``perms [R, degree]`` (every distinct
    ordering of every multiset) and ``owner [R]`` (the multiset of each ordering).
    """
    sets = list(itertools.combinations_with_replacement(range(d1), degree))
    perms, owner = [], []
    for i, s in enumerate(sets):
        for p in sorted(set(itertools.permutations(s))):
            perms.append(p)
            owner.append(i)
    return torch.tensor(sets), torch.tensor(perms), torch.tensor(owner)


class FusedPredictor:
    """Precomputed training-side terms of a posterior whose kernel is SE, MPK, a linear kernel
    on features, or SE plus one of the other two (``poly`` below stands for either of them).

    Build with :meth:`build`, which returns ``None`` for any other kernel structure (the
    caller then uses the generic path).
    """

    _tensors = (
        "y_mean", "y_std", "y_var", "noise_var",
        "il", "s2", "c_aug_t", "c1t", "w1",
        "pick", "coef", "w2", "psi_alpha", "psi_kinv_psi",
    )  # fmt: skip

    def __init__(
        self,
        post: Posterior,
        se: Kernel | None,
        poly: Kernel | None,
    ):
        x2 = post.train_x  # [B, N, D]
        b, n, d = x2.shape
        ones = torch.ones(b, n, 1, dtype=x2.dtype, device=x2.device)
        for name in self._tensors:
            setattr(self, name, None)
        self.y_mean = post.y_mean
        self.y_std = post.y_std
        self.y_var = post.y_std.square()
        self.noise_var = post.noise_var
        self.var_floor = post.var_floor
        self.n = n
        self.d = d
        self.se = se is not None
        self.poly = poly is not None
        self.degree = 0
        self.num_mono = 0
        self.feature_fn = None
        kinv, alpha = post.kinv, post.alpha.unsqueeze(-1)  # [B, N, N], [B, N, 1]
        with torch.no_grad():
            psi = psi_kinv = None
            if poly is not None and fused_role(poly) == "features":
                psi = self._feature_terms(poly, x2)
            elif poly is not None:
                psi = self._polynomial_terms(poly, x2, ones)
            if psi is not None:
                psi = psi.transpose(-1, -2)  # [B, S, N]
                self.psi_alpha = torch.bmm(psi, alpha).squeeze(-1)  # [B, S]
                psi_kinv = torch.bmm(psi, kinv)  # [B, S, N]
                self.psi_kinv_psi = torch.bmm(psi_kinv, psi.transpose(-1, -2))  # [B, S, S]
            if se is not None:
                self._se_terms(se, x2, ones, kinv, alpha, psi_kinv)
        self._views()

    def _feature_terms(self, poly: Kernel, x2: Tensor) -> Tensor:
        """A linear kernel on features: its weights and the weighted features ``[B, N, F]``
        of the training inputs."""
        self.feature_fn = poly.feature_fn
        self.num_mono = poly.num_features
        self.coef = poly.weight.detach()  # [B, F]
        return poly.features(x2).to(x2) * self.coef.unsqueeze(1)

    def _polynomial_terms(self, poly: Kernel, x2: Tensor, ones: Tensor) -> Tensor:
        """MPK as a linear kernel on the monomials of ``[x, 1]``: their coefficients, the
        selection matrices of their factors and the weighted monomials ``[B, N, S]`` of the
        training inputs."""
        b, d = x2.shape[0], self.d
        self.degree = poly.degree
        idx, perms, owner = _monomials(d + 1, poly.degree)
        self.num_mono = idx.shape[0]
        w = torch.cat([poly.weight, poly.bias.unsqueeze(-1)], -1).detach()  # [p, B, D+1]
        vals = torch.ones(b, perms.shape[0], dtype=w.dtype, device=w.device)
        for j in range(poly.degree):
            vals = vals * w[j][:, perms[:, j].to(w.device)]
        coef = torch.zeros(b, self.num_mono, dtype=w.dtype, device=w.device)
        self.coef = coef.index_add_(1, owner.to(w.device), vals)  # [B, S]
        # selection matrices [D+1, S]: x~ @ pick[k] is the k-th factor of every monomial
        self.pick = [
            torch.nn.functional.one_hot(idx[:, k], d + 1).to(x2).t().contiguous()
            for k in range(poly.degree)
        ]
        return _phi(torch.cat([x2, ones], -1), self.pick)[0] * self.coef.unsqueeze(1)

    def _se_terms(
        self,
        se: Kernel,
        x2: Tensor,
        ones: Tensor,
        kinv: Tensor,
        alpha: Tensor,
        psi_kinv: Tensor | None,
    ) -> None:
        """The SE kernel's terms: scaled centres, the exponent layout and the weights ``W1``
        (and ``W2`` with a second kernel, whose ``psi_kinv [B, S, N]`` is given)."""
        b, _, d = x2.shape
        self.il = (1.0 / se.lengthscale).detach()  # [B, D]
        self.s2 = se.outputscale.detach()  # [B]
        s2 = self.s2.view(-1, 1, 1)
        c = x2 * self.il.unsqueeze(1)
        base = -0.5 * c.square().sum(-1, keepdim=True)
        # [a, 1, -|a|^2/2] . [c, -|c|^2/2, 1] = log (K_se / s2) <= 0: the node takes
        # exp of it and the outputscale s2 comes in through W1 and c1t (so the exponents
        # are clamped by scalars, several times faster than by per-GP bounds)
        self.c_aug_t = torch.cat([c, base, ones], -1).transpose(-1, -2).contiguous()
        c1 = torch.cat([c, ones], -1)  # [B, N, D+1]
        self.c1t = (c1 * s2).transpose(-1, -2).contiguous()
        cols = [kinv, alpha]
        if psi_kinv is not None:
            cols.append(psi_kinv.transpose(-1, -2))
        cols.append(alpha * c1)
        self.w1 = (torch.cat(cols, -1) * s2).contiguous()  # [B, N, N + 1 (+ S) + D + 1]
        if psi_kinv is not None:
            zeros = torch.zeros(b, self.num_mono, d + 1, dtype=x2.dtype, device=x2.device)
            self.w2 = torch.cat(
                [psi_kinv, self.psi_alpha.unsqueeze(-1), self.psi_kinv_psi, zeros], -1
            ).contiguous()  # [B, S, same width]

    def _views(self) -> None:
        """Broadcast views of the constants, made once instead of at every call."""
        self.y_mean_c = self.y_mean.unsqueeze(-1)  # [B, 1]
        self.y_std_c = self.y_std.unsqueeze(-1)
        self.y_var_c = self.y_var.unsqueeze(-1)
        self.noise_var_c = self.noise_var.unsqueeze(-1)
        self.s2_c = None if self.s2 is None else self.s2.unsqueeze(-1)
        self.il_b = None if self.il is None else self.il.unsqueeze(1)  # [B, 1, D]
        self.coef_t = None if self.coef is None else self.coef.t()
        self.pick_t = None if self.pick is None else [pk.t() for pk in self.pick]

    @classmethod
    def build(cls, post: Posterior) -> FusedPredictor | None:
        k = post.kernel
        parts = list(k.kernels) if isinstance(k, SumKernel) else [k]
        se = [p for p in parts if fused_role(p) == "se"]
        poly = [p for p in parts if fused_role(p) in ("polynomial", "features")]
        if len(se) + len(poly) != len(parts) or len(se) > 1 or len(poly) > 1:
            return None
        if post.train_x.dim() != 3:
            return None
        return cls(post, se[0] if se else None, poly[0] if poly else None)

    def to(self, dtype: torch.dtype | None = None, device: Any = None) -> FusedPredictor:
        """A converted copy."""
        out = object.__new__(FusedPredictor)
        out.__dict__.update(self.__dict__)
        for name in self._tensors:
            v = getattr(self, name)
            if isinstance(v, list):
                setattr(out, name, [t.to(dtype=dtype, device=device) for t in v])
            elif v is not None:
                setattr(out, name, v.to(dtype=dtype, device=device))
        if isinstance(self.feature_fn, torch.nn.Module):
            out.feature_fn = copy.deepcopy(self.feature_fn).to(dtype=dtype, device=device)
        out._views()
        return out

    @property
    def dtype(self) -> torch.dtype:
        return self.y_std.dtype

    def __call__(self, xq: Tensor, include_noise: bool) -> tuple[Tensor, Tensor]:
        """``mean [M, B]``, ``var [M, B]`` at shared queries ``xq [M, D]``."""
        return _FusedPredict.apply(xq.to(self.dtype), self, include_noise)


def _phi(xt: Tensor, pick: list[Tensor]) -> tuple[Tensor, list[Tensor]]:
    """Monomials ``[..., S]`` of ``xt [..., D+1]`` and their factors (one matmul per factor:
    much cheaper than gathering the columns by index)."""
    cols = [torch.matmul(xt, pk) for pk in pick]
    phi = cols[0]
    for c in cols[1:]:
        phi = phi * c
    return phi, cols


def _se_part(xq: Tensor, phi: Tensor | None, fp: FusedPredictor):
    """SE (+ MPK) terms at queries ``xq [M, D]``: ``a``, ``K alpha``, ``Q``, ``S``, ``G`` (or None).

    (Splitting the particles into chunks whose ``N``-sized intermediates fit the L2 cache was
    tried: 0.93x at N = 300, not kept.)"""
    n, d = fp.n, fp.d
    a = xq.unsqueeze(0) * fp.il_b  # [B, m, D]
    one = cached_ones((a.shape[0], a.shape[1], 1), xq.dtype, xq.device)
    a_aug = torch.cat([a, one, -0.5 * a.square().sum(-1, keepdim=True)], -1)
    kse = torch.bmm(a_aug, fp.c_aug_t)
    kse.clamp_(exp_floor(kse.dtype), 0.0).exp_()  # K_se / s2; see exp_floor
    if phi is not None:
        r = torch.bmm(phi.expand(kse.shape[0], -1, -1), fp.w2).baddbmm_(kse, fp.w1)
    else:
        r = torch.bmm(kse, fp.w1)
    ak = r[..., :n]
    # (K_se * A) [c, 1], computed transposed (few columns: 1.4-3.6x faster, see rbf_backward)
    s = torch.bmm(fp.c1t, kse.mul_(ak).transpose(1, 2)).transpose(1, 2)
    g = None if phi is None else r[..., n + 1 : n + 1 + fp.num_mono]  # A Psi^T
    return a, r[..., n], r[..., -(d + 1) :], s, g


def predict_forward(
    xq: Tensor, fp: FusedPredictor, include_noise: bool
) -> tuple[Tensor, Tensor, tuple]:
    """``mean [M, B]``, ``var [M, B]`` and the tensors :func:`predict_backward` needs."""
    m, d = xq.shape[0], fp.d
    a = q = s = phi = g = None
    cols: list[Tensor] = []
    diag = None
    if fp.feature_fn is not None:
        phi, cols = fp.feature_fn(xq), [xq]  # [M, F]; the backward needs the queries
    elif fp.poly:
        xt = torch.cat([xq, cached_ones((m, 1), xq.dtype, xq.device)], 1)
        phi, cols = _phi(xt, fp.pick)  # [M, S], p x [M, S]
    if fp.poly:
        diag = torch.mm(phi.square(), fp.coef_t).t()  # [B, M]
    if fp.se:
        a, mean, q, s, g = _se_part(xq, phi, fp)
        quad = s[..., d]
        if fp.poly:
            quad = quad + torch.linalg.vecdot(g, phi)
        diag = fp.s2_c if diag is None else diag + fp.s2_c  # broadcast to [B, M] below
    else:
        mean = torch.mm(phi, fp.psi_alpha.t()).t()  # [B, M]
        g = torch.bmm(phi.expand(fp.psi_kinv_psi.shape[0], -1, -1), fp.psi_kinv_psi)  # [B, M, S]
        quad = torch.linalg.vecdot(g, phi)
    var = diag - quad
    if include_noise:
        var = var + fp.noise_var_c
    keep = var > fp.var_floor
    var = var.clamp_min(fp.var_floor)
    mean = torch.addcmul(fp.y_mean_c, mean, fp.y_std_c)
    return mean.t(), (var * fp.y_var_c).t(), (a, q, s, phi, g, keep, *cols)


def predict_backward(
    fp: FusedPredictor, saved: tuple, gmean: Tensor | None, gvar: Tensor | None
) -> Tensor:
    """Gradient ``[M, D]`` with respect to the queries, from those of the mean and variance."""
    a, q, s, phi, g, keep, *cols = saved
    d = fp.d
    zero = torch.zeros_like(keep, dtype=fp.y_std.dtype) if gvar is None or gmean is None else None
    gv = zero if gvar is None else gvar.t() * fp.y_var_c * keep  # [B, M]
    gm = zero if gmean is None else gmean.t() * fp.y_std_c
    gv2 = (-2.0 * gv).unsqueeze(-1)
    gx = None
    if fp.se:
        ga = gm.unsqueeze(-1) * (q[..., :d] - a * q[..., d:]) + gv2 * (s[..., :d] - a * s[..., d:])
        gx = (ga * fp.il_b).sum(0)  # [M, D]
    if fp.poly:
        # d/d phi of mean, of -quad and of the diagonal, summed over the GPs: [M, S]
        gphi = torch.mm(gm.t(), fp.psi_alpha)
        gphi = gphi + (gv2 * g).sum(0)
        gphi = gphi + 2.0 * phi * torch.mm(gv.t(), fp.coef)
        if fp.feature_fn is not None:
            gp = feature_vjp(fp.feature_fn, cols[0], gphi)
        else:
            gxt = None
            for k, pk_t in enumerate(fp.pick_t):
                h = gphi
                for j, c in enumerate(cols):
                    if j != k:
                        h = h * c
                t = torch.mm(h, pk_t)
                gxt = t if gxt is None else gxt + t
            gp = gxt[:, :d]
        gx = gp if gx is None else gx + gp
    return gx


class _FusedPredict(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, xq: Tensor, fp: FusedPredictor, include_noise: bool):  # type: ignore[override]
        mean, var, saved = predict_forward(xq, fp, include_noise)
        ctx.fp = fp
        ctx.save_for_backward(*saved)
        return mean, var

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, gmean: Tensor | None, gvar: Tensor | None):  # type: ignore[override]
        return predict_backward(ctx.fp, ctx.saved_tensors, gmean, gvar), None, None
