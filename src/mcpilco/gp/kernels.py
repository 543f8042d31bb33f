"""Covariance functions for batches of independent Gaussian processes.

Every kernel describes ``B`` independent GPs at once (``num_outputs``, one per predicted
quantity). Shapes used throughout:

* ``x1``: ``N1 x D`` (shared by all B GPs) or ``B x N1 x D`` (one input set per GP).
* ``x2``: ``N2 x D`` or ``B x N2 x D``.
* ``forward(x1, x2)``: ``B x N1 x N2``; ``diag(x)``: ``B x N``.

Kernels compose with ``+`` and ``*`` (``SumKernel`` / ``ProductKernel``, nested freely). Positive
hyper-parameters are stored as unconstrained raw ``nn.Parameter`` s and mapped through
``softplus(raw) + floor``; nothing is clamped. Computation follows the dtype and device of the
parameters (inputs are cast to the parameter dtype), so ``kernel.double()`` / ``kernel.to(dev)``
work as for any ``nn.Module``.

For the prediction hot path every kernel offers :meth:`Kernel.precompute`, which freezes the
current hyper-parameters and a fixed second input set ``x2`` (the training points) into a
:class:`CrossKernel`: a light object that evaluates ``k(x1, x2)`` for new ``x1`` with the
training-side work (scaling, norms, features) done once. Gradients flow to ``x1`` only.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mcpilco.numerics import floored_exp_

__all__ = [
    "CrossKernel",
    "Kernel",
    "LinearFeatureKernel",
    "PolynomialKernel",
    "ProductKernel",
    "SEKernel",
    "SumKernel",
]

#: Floor added after the softplus of every positive hyper-parameter.
POSITIVE_FLOOR = 1e-6


def _inv_softplus(y: Tensor) -> Tensor:
    """Inverse of softplus, stable for large ``y``."""
    return torch.where(y > 20.0, y, torch.log(torch.expm1(y.clamp_min(1e-30))))


def _positive(raw: Tensor, floor: float = POSITIVE_FLOOR) -> Tensor:
    return F.softplus(raw) + floor


def _init_raw(
    value: float | Tensor, shape: Sequence[int], name: str, floor: float = POSITIVE_FLOOR
) -> nn.Parameter:
    """Raw parameter of ``shape`` whose constrained value equals ``value`` (broadcast)."""
    dtype = torch.get_default_dtype()
    v = torch.as_tensor(value, dtype=dtype).detach().clone()
    if not torch.isfinite(v).all() or (v <= floor).any():
        raise ValueError(f"{name}: initial value must be finite and > {floor}, got {value}")
    try:
        v = torch.broadcast_to(v, tuple(shape)).clone()
    except RuntimeError as exc:
        raise ValueError(
            f"{name}: initial value of shape {tuple(v.shape)} does not broadcast to {tuple(shape)}"
        ) from exc
    return nn.Parameter(_inv_softplus(v - floor))


def _as_batch(x: Tensor, b: int, name: str) -> Tensor:
    """Validate ``x`` as ``N x D`` or ``B x N x D``; return unchanged."""
    if x.dim() == 2:
        return x
    if x.dim() == 3 and x.shape[0] == b:
        return x
    raise ValueError(f"{name}: expected shape N x D or {b} x N x D (B={b}), got {tuple(x.shape)}")


def _t(x: Tensor) -> Tensor:
    return x.transpose(-1, -2)


def fused_role(kernel: Kernel) -> str | None:
    """``kernel``'s :attr:`Kernel.fused_role` as its own class declares it (not inherited)."""
    return type(kernel).__dict__.get("fused_role")


class CrossKernel:
    """Kernel with frozen hyper-parameters and a fixed second argument ``x2``.

    ``ck(x1)`` equals ``kernel(x1, x2)`` (``B x N1 x N2``) and ``ck.diag(x1)`` equals
    ``kernel.diag(x1)`` (``B x N1``), both differentiable with respect to ``x1`` only.
    The generic implementation simply calls the (detached) kernel; subclasses do the
    ``x2``-side work once.
    """

    def __init__(self, kernel: Kernel, x2: Tensor) -> None:
        self.kernel = kernel
        self.x2 = x2

    def __call__(self, x1: Tensor) -> Tensor:
        return self.kernel(x1, self.x2)

    def diag(self, x1: Tensor) -> Tensor:
        return self.kernel.diag(x1)


class Kernel(nn.Module):
    """Base class: ``B`` independent covariance functions evaluated together.

    Attributes:
        num_outputs: Number of independent GPs ``B``.
        input_dim: Input width ``D`` (``None`` when the kernel does not know it, e.g. a
            feature kernel built without ``input_dim``).
        fused_role: Which term of the fused prediction node (:mod:`mcpilco.gp.fused`) the
            kernel is: ``"se"`` (it has ``lengthscale [B, D]`` and ``outputscale [B]`` and is
            :class:`SEKernel`'s function of them), ``"polynomial"`` (``degree``, ``weight``,
            ``bias`` as :class:`PolynomialKernel`), ``"features"`` (``feature_fn``,
            ``num_features``, ``weight``, ``features`` as :class:`LinearFeatureKernel`), or
            None: predicted on the generic path. Read from the class's own body only
            (:func:`fused_role`), so a subclass that changes the function is not fused unless
            it says so again.
    """

    num_outputs: int
    input_dim: int | None
    fused_role: ClassVar[str | None] = None

    def __init__(self, num_outputs: int = 1, input_dim: int | None = None) -> None:
        super().__init__()
        if int(num_outputs) < 1:
            raise ValueError(f"num_outputs must be >= 1, got {num_outputs}")
        if input_dim is not None and int(input_dim) < 1:
            raise ValueError(f"input_dim must be >= 1, got {input_dim}")
        self.num_outputs = int(num_outputs)
        self.input_dim = None if input_dim is None else int(input_dim)

    # -- helpers -----------------------------------------------------------------------------
    def _ref(self) -> Tensor | None:
        for p in self.parameters():
            return p
        return None

    def _cast(self, x: Tensor) -> Tensor:
        ref = self._ref()
        if ref is not None and (x.dtype != ref.dtype or x.device != ref.device):
            x = x.to(dtype=ref.dtype, device=ref.device)
        return x

    def _check(self, x: Tensor, name: str) -> Tensor:
        x = _as_batch(x, self.num_outputs, name)
        if self.input_dim is not None and x.shape[-1] != self.input_dim:
            raise ValueError(
                f"{name}: expected input width D={self.input_dim}, got shape {tuple(x.shape)}"
            )
        return self._cast(x)

    # -- interface ---------------------------------------------------------------------------
    def forward(self, x1: Tensor, x2: Tensor) -> Tensor:  # pragma: no cover - abstract
        """Covariance ``B x N1 x N2`` between ``x1`` and ``x2``."""
        raise NotImplementedError

    def diag(self, x: Tensor) -> Tensor:  # pragma: no cover - abstract
        """Diagonal ``B x N`` of ``forward(x, x)``."""
        raise NotImplementedError

    def precompute(self, x2: Tensor) -> CrossKernel:
        """Freeze the current (detached) hyper-parameters and ``x2``; see :class:`CrossKernel`."""
        return CrossKernel(self, x2)

    def __add__(self, other: Kernel) -> SumKernel:
        if not isinstance(other, Kernel):
            return NotImplemented
        return SumKernel(self, other)

    def __mul__(self, other: Kernel) -> ProductKernel:
        if not isinstance(other, Kernel):
            return NotImplemented
        return ProductKernel(self, other)


# --------------------------------------------------------------------------------------------
# Squared exponential
# --------------------------------------------------------------------------------------------
class SEKernel(Kernel):
    """Squared-exponential kernel with ARD lengthscales, one set per GP.

    ``k_b(x, x') = s_b^2 exp(-0.5 sum_d ((x_d - x'_d) / l_{b,d})^2)``.

    Args:
        input_dim: Input width ``D``.
        num_outputs: Number of GPs ``B``.
        lengthscale: Initial lengthscales; float or tensor broadcastable to ``B x D``.
        outputscale: Initial signal variance ``s^2`` (not the std, as in gpytorch's
            ``ScaleKernel``); float or tensor broadcastable to ``B``.

    The squared distance uses the expansion ``|a|^2 + |b|^2 - 2 a.b`` on lengthscale-scaled
    inputs (one batched matmul), clamped at zero; forward and backward are hand-fused
    (``_SEFunction``).
    """

    fused_role = "se"

    def __init__(
        self,
        input_dim: int,
        num_outputs: int = 1,
        lengthscale: float | Tensor = 1.0,
        outputscale: float | Tensor = 1.0,
    ) -> None:
        super().__init__(num_outputs, input_dim)
        b, d = self.num_outputs, self.input_dim
        self.raw_lengthscale = _init_raw(lengthscale, (b, d), "SEKernel.lengthscale")
        self.raw_outputscale = _init_raw(outputscale, (b,), "SEKernel.outputscale")

    @property
    def lengthscale(self) -> Tensor:
        """Constrained lengthscales ``B x D``."""
        return _positive(self.raw_lengthscale)

    @property
    def outputscale(self) -> Tensor:
        """Constrained signal variance ``B``."""
        return _positive(self.raw_outputscale)

    def forward(self, x1: Tensor, x2: Tensor) -> Tensor:
        x1 = self._check(x1, "x1")
        x2 = self._check(x2, "x2")
        return _SEFunction.apply(x1, x2, 1.0 / self.lengthscale, self.outputscale)

    def diag(self, x: Tensor) -> Tensor:
        x = self._check(x, "x")
        return self.outputscale.unsqueeze(-1).expand(self.num_outputs, x.shape[-2])

    def precompute(self, x2: Tensor) -> CrossKernel:
        return _SECross(self, x2)


class _SEFunction(torch.autograd.Function):
    """``K[b] = s2[b] exp(-0.5 max(0, |a_i|^2 + |c_j|^2 - 2 a_i.c_j))`` with ``a = x1 / l_b``,
    ``c = x2 / l_b``, plus a hand-written backward.

    Forward: one fused matmul-add, one clamp and one exp over ``B x N1 x N2``. Backward: one
    product ``W = G * K``, its row and column sums and two thin matmuls (``W @ c``,
    ``W^T @ a``) give the gradients to ``x1``, ``x2``, lengthscales and ``s2`` together.
    The clamp only acts where the true gradient is zero, so it is ignored in the backward.
    """

    @staticmethod
    def forward(ctx: Any, x1: Tensor, x2: Tensor, inv_l: Tensor, s2: Tensor) -> Tensor:
        il = inv_l.unsqueeze(-2)
        a = x1 * il  # [B, N1, D]
        c = x2 * il  # [B, N2, D]
        log_s2 = torch.log(s2)
        base = (log_s2.unsqueeze(-1) - 0.5 * c.square().sum(-1)).unsqueeze(-2)
        base = base - 0.5 * a.square().sum(-1).unsqueeze(-1)
        k = torch.baddbmm(base, a, c.transpose(-1, -2))
        torch.clamp(k, max=log_s2.view(-1, 1, 1), out=k)
        floored_exp_(k)
        ctx.save_for_backward(x1, x2, inv_l, s2, a, c, k)
        return k

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, g: Tensor) -> tuple[Tensor | None, ...]:
        x1, x2, inv_l, s2, a, c, k = ctx.saved_tensors
        n1, n2, nl, ns = ctx.needs_input_grad
        w = g * k
        gx1 = gx2 = gil = gs2 = None
        ga = gc = None
        if n1 or nl:
            # dK_ij/da_i = -K_ij (a_i - c_j)
            ga = torch.baddbmm(a * w.sum(-1, keepdim=True), w, c, beta=-1.0)
        if n2 or nl:
            gc = torch.baddbmm(c * w.sum(-2).unsqueeze(-1), w.transpose(-1, -2), a, beta=-1.0)
        il = inv_l.unsqueeze(-2)
        if n1:
            gx1 = ga * il
            if x1.dim() == 2:
                gx1 = gx1.sum(0)
        if n2:
            gx2 = gc * il
            if x2.dim() == 2:
                gx2 = gx2.sum(0)
        if nl:
            gil = (ga * x1).sum(-2) + (gc * x2).sum(-2)
        if ns:
            gs2 = w.sum((-1, -2)) / s2
        return gx1, gx2, gil, gs2


class _SECross(CrossKernel):
    def __init__(self, kernel: SEKernel, x2: Tensor) -> None:
        super().__init__(kernel, x2)
        with torch.no_grad():
            x2 = kernel._check(x2, "x2")
            self.inv_l = (1.0 / kernel.lengthscale).detach()
            self.s2 = kernel.outputscale.detach()
            if x2.dim() == 2:
                x2 = x2.unsqueeze(0).expand(kernel.num_outputs, -1, -1)
            self.x2c = x2.contiguous()

    def __call__(self, x1: Tensor) -> Tensor:
        x1 = self.kernel._check(x1, "x1")
        return _SEFunction.apply(x1, self.x2c, self.inv_l, self.s2)

    def diag(self, x1: Tensor) -> Tensor:
        x1 = self.kernel._check(x1, "x1")
        return self.s2.unsqueeze(-1).expand(self.kernel.num_outputs, x1.shape[-2])


# --------------------------------------------------------------------------------------------
# Multiplicative polynomial kernel
# --------------------------------------------------------------------------------------------
class PolynomialKernel(Kernel):
    """Multiplicative polynomial kernel ("MPK").

    ``k_b(x, x') = prod_{j=1..degree} (x^T diag(w_{j,b}) x' + c_{j,b})`` with non-negative
    diagonal weights ``w_j`` (``B x D`` per factor) and non-negative biases ``c_j`` (``B``).

    Args:
        input_dim: Input width ``D``.
        degree: Number of linear factors (>= 1).
        num_outputs: Number of GPs ``B``.
        weight: Initial weights, broadcastable to ``degree x B x D`` (default 1 / D, so
            that each factor is O(1) on standardised inputs).
        bias: Initial biases, broadcastable to ``degree x B`` (default 1).
    """

    fused_role = "polynomial"

    def __init__(
        self,
        input_dim: int,
        degree: int = 2,
        num_outputs: int = 1,
        weight: float | Tensor | None = None,
        bias: float | Tensor = 1.0,
    ) -> None:
        super().__init__(num_outputs, input_dim)
        if int(degree) < 1:
            raise ValueError(f"PolynomialKernel.degree must be >= 1, got {degree}")
        self.degree = int(degree)
        p, b, d = self.degree, self.num_outputs, self.input_dim
        w0 = 1.0 / d if weight is None else weight
        self.raw_weight = _init_raw(w0, (p, b, d), "PolynomialKernel.weight")
        self.raw_bias = _init_raw(bias, (p, b), "PolynomialKernel.bias")

    @property
    def weight(self) -> Tensor:
        """Constrained weights ``degree x B x D``."""
        return _positive(self.raw_weight)

    @property
    def bias(self) -> Tensor:
        """Constrained biases ``degree x B``."""
        return _positive(self.raw_bias)

    def forward(self, x1: Tensor, x2: Tensor) -> Tensor:
        x1 = self._check(x1, "x1")
        x2 = self._check(x2, "x2")
        return _poly_eval(x1, _t(x2), self.weight, self.bias, self.num_outputs)

    def diag(self, x: Tensor) -> Tensor:
        x = self._check(x, "x")
        x2 = x.square()  # [N, D] or [B, N, D]
        out = None
        for j in range(self.degree):
            f = (x2 * self.weight[j].unsqueeze(-2)).sum(-1) + self.bias[j].unsqueeze(-1)
            out = f if out is None else out * f
        return out

    def precompute(self, x2: Tensor) -> CrossKernel:
        return _PolyCross(self, x2)


def _poly_eval(x1: Tensor, x2t: Tensor, w: Tensor, c: Tensor, b: int) -> Tensor:
    """Product over factors of ``baddbmm(c_j, x1 * w_j, x2^T)``; ``w``: [P, B, D]."""
    out = None
    for j in range(w.shape[0]):
        xw = x1 * w[j].unsqueeze(-2)  # [B, N1, D]
        f = torch.baddbmm(c[j].view(-1, 1, 1), xw, x2t.expand(b, -1, -1))
        out = f if out is None else out * f
    return out


class _PolyCross(CrossKernel):
    def __init__(self, kernel: PolynomialKernel, x2: Tensor) -> None:
        super().__init__(kernel, x2)
        with torch.no_grad():
            x2 = kernel._check(x2, "x2")
            self.w = kernel.weight.detach()
            self.c = kernel.bias.detach()
            b = kernel.num_outputs
            x2b = x2.unsqueeze(0).expand(b, -1, -1) if x2.dim() == 2 else x2
            self.x2t = _t(x2b).contiguous()
            # (x1 * w_j) @ x2^T == x1 @ (x2 * w_j)^T: fold the weights into the fixed side once.
            self.x2wt = [
                _t(x2b * self.w[j].unsqueeze(-2)).contiguous() for j in range(self.w.shape[0])
            ]

    def __call__(self, x1: Tensor) -> Tensor:
        x1 = self.kernel._check(x1, "x1")
        b = self.kernel.num_outputs
        x1b = x1.unsqueeze(0).expand(b, -1, -1) if x1.dim() == 2 else x1
        out = None
        for j, x2wt in enumerate(self.x2wt):
            f = torch.baddbmm(self.c[j].view(-1, 1, 1), x1b, x2wt)
            out = f if out is None else out * f
        return out

    def diag(self, x1: Tensor) -> Tensor:
        x1 = self.kernel._check(x1, "x1")
        xsq = x1.square()
        out = None
        for j in range(self.w.shape[0]):
            f = (xsq * self.w[j].unsqueeze(-2)).sum(-1) + self.c[j].unsqueeze(-1)
            out = f if out is None else out * f
        return out


# --------------------------------------------------------------------------------------------
# Linear kernel on user features (semi-parametric models)
# --------------------------------------------------------------------------------------------
class LinearFeatureKernel(Kernel):
    """Linear kernel on features: ``k_b(x, x') = phi(x)^T diag(w_b) phi(x')``.

    Args:
        feature_fn: Maps inputs ``... x D`` to features ``... x F`` (e.g. physics-derived
            regressors of a semi-parametric model). Must be differentiable in its input for
            gradients to reach the particles. If it is an ``nn.Module`` its parameters are
            part of the kernel (and trained by ``ExactGP.fit``).
        num_features: Feature width ``F``.
        num_outputs: Number of GPs ``B``.
        weight: Initial non-negative weights broadcastable to ``B x F`` (default 1).
        input_dim: Optional input width ``D``, used for validation only.
    """

    fused_role = "features"

    def __init__(
        self,
        feature_fn: Callable[[Tensor], Tensor],
        num_features: int,
        num_outputs: int = 1,
        weight: float | Tensor = 1.0,
        input_dim: int | None = None,
    ) -> None:
        super().__init__(num_outputs, input_dim)
        if int(num_features) < 1:
            raise ValueError(f"LinearFeatureKernel.num_features must be >= 1, got {num_features}")
        self.feature_fn = feature_fn
        self.num_features = int(num_features)
        self.raw_weight = _init_raw(
            weight, (self.num_outputs, self.num_features), "LinearFeatureKernel.weight"
        )

    @property
    def weight(self) -> Tensor:
        """Constrained feature weights ``B x F``."""
        return _positive(self.raw_weight)

    def features(self, x: Tensor) -> Tensor:
        """Features ``... x F`` of ``x``, with the width checked."""
        phi = self.feature_fn(x)
        if phi.shape[-1] != self.num_features or phi.shape[:-1] != x.shape[:-1]:
            raise ValueError(
                f"LinearFeatureKernel.feature_fn: expected output shape "
                f"{(*x.shape[:-1], self.num_features)}, got {tuple(phi.shape)}"
            )
        return self._cast(phi)

    def _ref(self) -> Tensor | None:
        return self.raw_weight

    def forward(self, x1: Tensor, x2: Tensor) -> Tensor:
        x1 = self._check(x1, "x1")
        x2 = self._check(x2, "x2")
        p1 = self.features(x1) * self.weight.unsqueeze(-2)  # [B, N1, F]
        p2 = self.features(x2)
        if p2.dim() == 2:
            p2 = p2.unsqueeze(0).expand(self.num_outputs, -1, -1)
        return torch.bmm(p1, _t(p2))

    def diag(self, x: Tensor) -> Tensor:
        x = self._check(x, "x")
        p = self.features(x)
        return (p.square() * self.weight.unsqueeze(-2)).sum(-1).expand(self.num_outputs, -1)

    def precompute(self, x2: Tensor) -> CrossKernel:
        return _FeatureCross(self, x2)


class _FeatureCross(CrossKernel):
    def __init__(self, kernel: LinearFeatureKernel, x2: Tensor) -> None:
        super().__init__(kernel, x2)
        with torch.no_grad():
            x2 = kernel._check(x2, "x2")
            self.w = kernel.weight.detach()
            p2 = kernel.features(x2)
            if p2.dim() == 2:
                p2 = p2.unsqueeze(0).expand(kernel.num_outputs, -1, -1)
            self.p2wt = _t(p2 * self.w.unsqueeze(-2)).contiguous()  # [B, F, N2]

    def __call__(self, x1: Tensor) -> Tensor:
        x1 = self.kernel._check(x1, "x1")
        p1 = self.kernel.features(x1)
        if p1.dim() == 2:
            p1 = p1.unsqueeze(0).expand(self.kernel.num_outputs, -1, -1)
        return torch.bmm(p1, self.p2wt)

    def diag(self, x1: Tensor) -> Tensor:
        x1 = self.kernel._check(x1, "x1")
        p = self.kernel.features(x1)
        return (p.square() * self.w.unsqueeze(-2)).sum(-1).expand(self.kernel.num_outputs, -1)


# --------------------------------------------------------------------------------------------
# Composition
# --------------------------------------------------------------------------------------------
class _Composite(Kernel):
    _op_name = ""

    def __init__(self, *kernels: Kernel) -> None:
        flat: list[Kernel] = []
        for k in kernels:
            if not isinstance(k, Kernel):
                raise TypeError(f"{type(self).__name__}: expected Kernel, got {type(k).__name__}")
            flat.extend(k.kernels if type(k) is type(self) else [k])
        if len(flat) < 2:
            raise ValueError(f"{type(self).__name__}: needs at least two kernels")
        b = {k.num_outputs for k in flat}
        if len(b) != 1:
            raise ValueError(
                f"{type(self).__name__}: all kernels need the same num_outputs, got {sorted(b)}"
            )
        dims = {k.input_dim for k in flat if k.input_dim is not None}
        if len(dims) > 1:
            raise ValueError(
                f"{type(self).__name__}: kernels disagree on input_dim: {sorted(dims)}"
            )
        super().__init__(flat[0].num_outputs, dims.pop() if dims else None)
        self.kernels = nn.ModuleList(flat)

    @staticmethod
    def _combine(parts: list[Tensor]) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def forward(self, x1: Tensor, x2: Tensor) -> Tensor:
        return self._combine([k(x1, x2) for k in self.kernels])

    def diag(self, x: Tensor) -> Tensor:
        return self._combine([k.diag(x) for k in self.kernels])

    def precompute(self, x2: Tensor) -> CrossKernel:
        return _CompositeCross(self, [k.precompute(x2) for k in self.kernels])


class SumKernel(_Composite):
    """Sum of kernels (nested sums are flattened)."""

    @staticmethod
    def _combine(parts: list[Tensor]) -> Tensor:
        out = parts[0]
        for p in parts[1:]:
            out = out + p
        return out


class ProductKernel(_Composite):
    """Element-wise product of kernels (nested products are flattened)."""

    @staticmethod
    def _combine(parts: list[Tensor]) -> Tensor:
        out = parts[0]
        for p in parts[1:]:
            out = out * p
        return out


class _CompositeCross(CrossKernel):
    def __init__(self, kernel: _Composite, parts: list[CrossKernel]) -> None:
        super().__init__(kernel, parts[0].x2)
        self.parts = parts

    def __call__(self, x1: Tensor) -> Tensor:
        return self.kernel._combine([p(x1) for p in self.parts])

    def diag(self, x1: Tensor) -> Tensor:
        return self.kernel._combine([p.diag(x1) for p in self.parts])
