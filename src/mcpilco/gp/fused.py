"""One fused autograd node for the particle-prediction hot path of :class:`Posterior`.

For the kernels of the dynamics models (``SE``, ``MPK`` or ``SE + MPK``) the predictive mean
and variance of all B GPs at M shared query points, and their gradient with respect to the
queries, are computed by :class:`_FusedPredict` with a hand-written backward. The generic path
(kernel modules, then mean and variance by autograd) takes about 45 tensor operations and as
many autograd nodes per call; this takes about 20 of each, and never forms intermediate
``B x M x N`` tensors it does not need. It runs at every time step of every rollout, so on
small models, where operation count rather than FLOPs sets the time, this matters.

The maths, with ``a = x / l_b`` and ``c = X / l_b`` (training inputs ``X``), ``K = K_se + prod_j
F_j`` where ``K_se = s2 exp(a c^T - |a|^2/2 - |c|^2/2)`` and ``F_j = x W_j X^T + b_j``:
``mean = y_std K alpha + y_mean``, ``var = y_std^2 (diag(x) - rowsum((K Kinv) * K) [+ noise])``.
Backward: ``g_K = g_mean alpha^T - 2 g_var (K Kinv)`` (``Kinv`` symmetric), then through
``K_se`` (``g_a = (g_K K_se) c - a rowsum(g_K K_se)``) and each factor ``F_j``, plus the
derivative of the polynomial diagonal. ``tests/test_gp.py`` checks values and gradients
against the generic path.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from mcpilco.gp.kernels import PolynomialKernel, SEKernel, SumKernel

if TYPE_CHECKING:  # pragma: no cover
    from mcpilco.gp.exact import Posterior


class FusedPredictor:
    """Precomputed training-side terms of a posterior whose kernel is SE, MPK or SE + MPK.

    Build with :meth:`build`, which returns ``None`` for any other kernel structure (the
    caller then uses the generic path).
    """

    def __init__(self, post: Posterior, se: SEKernel | None, poly: PolynomialKernel | None):
        x2 = post.train_x  # [B, N, D]
        b, n, _ = x2.shape
        ones = torch.ones(b, n, 1, dtype=x2.dtype, device=x2.device)
        self.alpha = post.alpha
        self.kinv = post.kinv
        self.y_mean = post.y_mean
        self.y_std = post.y_std
        self.y_var = post.y_std.square()
        self.noise_var = post.noise_var
        self.var_floor = post.var_floor
        self.dtype = x2.dtype
        self.se = se is not None
        self.poly = poly is not None
        self.w: list[Tensor] = []
        self.x2w: list[Tensor] = []
        with torch.no_grad():
            if se is not None:
                self.il = (1.0 / se.lengthscale).detach()  # [B, D]
                self.s2 = se.outputscale.detach()  # [B]
                self.log_s2 = torch.log(self.s2).view(-1, 1, 1)
                c = x2 * self.il.unsqueeze(1)
                base = torch.log(self.s2).view(-1, 1, 1) - 0.5 * c.square().sum(-1, keepdim=True)
                # [a, 1, -|a|^2/2] . [c, log s2 - |c|^2/2, 1] = log K_se
                self.c_aug_t = torch.cat([c, base, ones], -1).transpose(-1, -2).contiguous()
                self.c1 = torch.cat([c, ones], -1).contiguous()  # [B, N, D+1]
            if poly is not None:
                w = poly.weight.detach()  # [P, B, D]
                bias = poly.bias.detach()  # [P, B]
                self.w = [w[j] for j in range(w.shape[0])]
                self.bias = [bias[j] for j in range(w.shape[0])]
                self.x2w = [(x2 * wj.unsqueeze(1)).contiguous() for wj in self.w]  # [B, N, D]
                # [x, 1] . [X w_j, b_j] = F_j
                self.x2wa_t = [
                    torch.cat([xw, bj.view(-1, 1, 1).expand(b, n, 1)], -1)
                    .transpose(-1, -2)
                    .contiguous()
                    for xw, bj in zip(self.x2w, self.bias)
                ]

    @classmethod
    def build(cls, post: Posterior) -> FusedPredictor | None:
        k = post.kernel
        parts = list(k.kernels) if isinstance(k, SumKernel) else [k]
        se = [p for p in parts if type(p) is SEKernel]
        poly = [p for p in parts if type(p) is PolynomialKernel]
        if len(se) + len(poly) != len(parts) or len(se) > 1 or len(poly) > 1:
            return None
        if post.train_x.dim() != 3:
            return None
        return cls(post, se[0] if se else None, poly[0] if poly else None)

    def __call__(self, xq: Tensor, include_noise: bool) -> tuple[Tensor, Tensor]:
        """``mean [M, B]``, ``var [M, B]`` at shared queries ``xq [M, D]``."""
        return _FusedPredict.apply(xq.to(self.dtype), self, include_noise)


def _prod(ts: list[Tensor], skip: int | None = None) -> Tensor | None:
    out = None
    for i, t in enumerate(ts):
        if i != skip:
            out = t if out is None else out * t
    return out


class _FusedPredict(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, xq: Tensor, fp: FusedPredictor, include_noise: bool):  # type: ignore[override]
        m = xq.shape[0]
        b = fp.alpha.shape[0]
        k = kse = a = None
        fs: list[Tensor] = []
        ds: list[Tensor] = []
        diag = None
        if fp.se:
            a = xq.unsqueeze(0) * fp.il.unsqueeze(1)  # [B, M, D]
            ones = torch.ones(b, m, 1, dtype=xq.dtype, device=xq.device)
            a_aug = torch.cat([a, ones, -0.5 * a.square().sum(-1, keepdim=True)], -1)
            kse = torch.bmm(a_aug, fp.c_aug_t)
            torch.clamp(kse, max=fp.log_s2, out=kse).exp_()
            k = kse
            diag = fp.s2.unsqueeze(-1).expand(b, m)
        if fp.poly:
            xa = torch.cat([xq, torch.ones(m, 1, dtype=xq.dtype, device=xq.device)], 1)
            fs = [torch.matmul(xa, t) for t in fp.x2wa_t]  # [B, M, N] each
            ds = [
                torch.addmm(bj.unsqueeze(0), xq.square(), wj.t()) for wj, bj in zip(fp.w, fp.bias)
            ]
            if k is None:
                k = _prod(fs)
            elif len(fs) == 2:
                k = torch.addcmul(kse, fs[0], fs[1])
            else:
                k = kse + _prod(fs)
            dp = _prod(ds).t()  # [B, M]
            diag = dp if diag is None else diag + dp
        mean = torch.bmm(k, fp.alpha.unsqueeze(-1)).squeeze(-1)  # [B, M]
        ak = torch.bmm(k, fp.kinv)
        var = diag - torch.linalg.vecdot(ak, k)
        if include_noise:
            var = var + fp.noise_var.unsqueeze(-1)
        keep = var > fp.var_floor
        var = var.clamp_min(fp.var_floor)
        ctx.fp = fp
        ctx.save_for_backward(xq, a, kse, ak, keep, *fs, *ds)
        ctx.n_poly = len(fs)
        mean = torch.addcmul(fp.y_mean.unsqueeze(-1), mean, fp.y_std.unsqueeze(-1))
        return mean.t(), (var * fp.y_var.unsqueeze(-1)).t()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, gmean: Tensor | None, gvar: Tensor | None):  # type: ignore[override]
        fp: FusedPredictor = ctx.fp
        xq, a, kse, ak, keep, *rest = ctx.saved_tensors
        fs, ds = rest[: ctx.n_poly], rest[ctx.n_poly :]
        d = xq.shape[1]
        gv = (
            torch.zeros_like(keep, dtype=xq.dtype)
            if gvar is None
            else gvar.t() * fp.y_var.unsqueeze(-1) * keep
        )  # [B, M]
        gk = ak * (-2.0 * gv).unsqueeze(-1)
        if gmean is not None:
            gm = gmean.t() * fp.y_std.unsqueeze(-1)
            gk.baddbmm_(gm.unsqueeze(-1), fp.alpha.unsqueeze(1))
        gx_b = None
        if kse is not None:
            s = torch.bmm(gk * kse, fp.c1)  # [B, M, D+1]: W c and rowsum(W)
            gx_b = (s[..., :d] - a * s[..., d:]) * fp.il.unsqueeze(1)
        for j, x2w in enumerate(fp.x2w):
            gf = gk * _prod(fs, skip=j) if len(fs) > 1 else gk
            gx_b = torch.bmm(gf, x2w) if gx_b is None else gx_b.baddbmm_(gf, x2w)
        gx = gx_b.sum(0)
        if ds:
            gvt = gv.t()  # [M, B]
            acc = None
            for j, wj in enumerate(fp.w):
                h = gvt if len(ds) == 1 else gvt * _prod(ds, skip=j)
                t = torch.mm(h, wj)
                acc = t if acc is None else acc + t
            gx = gx.addcmul_(acc, xq, value=2.0)
        return gx, None, None
