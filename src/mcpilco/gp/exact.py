"""Exact GP regression for B independent outputs, and its prediction cache.

:class:`ExactGP` holds one kernel describing ``B`` GPs (``kernel.num_outputs``), a Gaussian
noise std per GP and the training data ``X`` (``N x D``) and ``Y`` (``N x B``). It fits the
hyper-parameters by the marginal likelihood and builds a :class:`Posterior`, the detached
cache used in particle rollouts (``predict``: mean and variance for ``M`` queries, with
gradients to the queries).

Units. With ``standardize=True`` (default) every output column of ``Y`` is standardised
internally (``(y - mean) / std``). The kernel hyper-parameters and the noise parameter then
describe the *standardised* targets: ``ExactGP(noise_std=0.1)`` starts at a noise std of 10 %
of the target std, and ``noise_std_min`` is a floor relative to the target std. Everything a
caller sees is in original units: :attr:`ExactGP.noise_std` and all predictions.
"""

from __future__ import annotations

import copy
import logging
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mcpilco.errors import GPNumericalError
from mcpilco.recovery import note as note_recovery

from .fused import FusedPredictor
from .kernels import Kernel, _inv_softplus

__all__ = ["ExactGP", "GPNumericalError", "Posterior", "robust_cholesky"]

logger = logging.getLogger(__name__)

#: Jitter levels tried by :func:`robust_cholesky`, relative to the mean of the diagonal.
JITTER_LEVELS: tuple[float, ...] = (1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2)

#: Floor of the predictive variance, in standardised units (variance / target variance).
VAR_FLOOR = 1e-10


def robust_cholesky(a: Tensor, what: str = "covariance") -> Tensor:
    """Lower Cholesky factor of a batch of SPD matrices ``B x N x N``, adding jitter if needed.

    The plain factorisation is tried first; matrices that fail get ``j * mean(diag)`` added to
    their diagonal for ``j`` in :data:`JITTER_LEVELS` (only the failing ones, escalating).
    Differentiable (jitter is a constant).

    Raises:
        GPNumericalError: naming the first output index that still fails.
    """
    L, info = torch.linalg.cholesky_ex(a)
    fail = info > 0
    if not bool(fail.any()):
        return L
    eye = torch.eye(a.shape[-1], dtype=a.dtype, device=a.device)
    scale = (
        a.detach().diagonal(dim1=-2, dim2=-1).mean(-1).abs().clamp_min(torch.finfo(a.dtype).tiny)
    )
    jitter = torch.zeros_like(scale)
    for level in JITTER_LEVELS:
        jitter = torch.where(fail, level * scale, jitter)
        L, info = torch.linalg.cholesky_ex(a + jitter.view(-1, 1, 1) * eye)
        fail = info > 0
        if not bool(fail.any()):
            used = {int(b): float(jitter[b] / scale[b]) for b in torch.nonzero(jitter).flatten()}
            logger.debug("%s: Cholesky needed relative jitter %s (output: level)", what, used)
            note_recovery("jitter_retries")
            return L
    b = int(torch.nonzero(fail).flatten()[0])
    raise GPNumericalError(
        f"{what}: Cholesky factorisation failed for GP output {b} even with jitter "
        f"{JITTER_LEVELS[-1]:g} x mean(diag); the matrix is not positive definite "
        "(non-finite hyper-parameters or inputs?)",
        output=b,
    )


class _QuadDiag(torch.autograd.Function):
    """``q[b, m] = k_m^T Kinv_b k_m`` for ``K: B x M x N``; gradient to ``K`` only.

    The backward reuses ``A = K @ Kinv`` from the forward (``dq/dK = 2 A``, Kinv symmetric), so
    the whole forward + backward costs one ``M x N x N`` matmul per GP instead of two.
    """

    @staticmethod
    def forward(ctx: Any, k: Tensor, kinv: Tensor) -> Tensor:
        a = torch.bmm(k, kinv)
        ctx.save_for_backward(a)
        return (a * k).sum(-1)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, None]:
        (a,) = ctx.saved_tensors
        return a * (2.0 * grad).unsqueeze(-1), None


class _NegLogML(torch.autograd.Function):
    """Per-GP negative log marginal likelihood ``B`` of ``y`` (``B x N``) under
    ``N(0, K + diag(noise_var))`` with ``K``: ``B x N x N`` and ``noise_var``: ``B``.

    Backward uses the closed form ``dnll/dK = (K^-1 - alpha alpha^T) / 2``, which is several
    times cheaper than differentiating through the Cholesky factorisation.
    """

    @staticmethod
    def forward(ctx: Any, k: Tensor, noise_var: Tensor, y: Tensor) -> Tensor:
        k = k.clone()
        k.diagonal(dim1=-2, dim2=-1).add_(noise_var.unsqueeze(-1))
        L = robust_cholesky(k, "ExactGP marginal likelihood")
        y3 = y.unsqueeze(-1)
        alpha = torch.cholesky_solve(y3, L)
        n = k.shape[-1]
        logdet = torch.log(L.diagonal(dim1=-2, dim2=-1)).sum(-1)
        nll = 0.5 * (alpha * y3).sum((-1, -2)) + logdet + 0.5 * n * math.log(2 * math.pi)
        ctx.save_for_backward(L, alpha)
        return nll

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, Tensor, None]:
        L, alpha = ctx.saved_tensors
        gk = torch.cholesky_inverse(L)
        gk = torch.baddbmm(gk, alpha, alpha.transpose(-1, -2), alpha=-1.0)
        gk.mul_((0.5 * grad).view(-1, 1, 1))
        return gk, gk.diagonal(dim1=-2, dim2=-1).sum(-1), None


class Posterior:
    """Detached prediction cache of B GPs (possibly on different subsets of points).

    Build it with :meth:`ExactGP.posterior`. Holds a frozen copy of the kernel, the kept
    training inputs zero-padded to ``Nmax`` (``B x Nmax x D``), ``alpha = K^-1 y``
    (``B x Nmax``) and ``Kinv = (K + s_n^2 I)^-1`` (``B x Nmax x Nmax``), all in standardised
    target units; padded rows of ``alpha`` and rows/columns of ``Kinv`` are zero, so results
    are exact. ``Kinv`` rather than the Cholesky factor is kept because the variance term is
    then one GEMM and its backward reuses the product (see ``benchmarks/gp_predict.py``).

    Attributes:
        kernel: Frozen copy of the kernel (no gradients).
        train_x: ``B x Nmax x D`` kept inputs (padding repeats a kept point).
        alpha: ``B x Nmax``.
        kinv: ``B x Nmax x Nmax``.
        num_points: Kept points per GP.
        y_mean, y_std: ``B`` target standardisation.
        noise_var: ``B`` noise variance in standardised units.
        predictor: The fused prediction node built for this kernel
            (:class:`mcpilco.gp.fused.FusedPredictor`), or None where the kernel has none.
    """

    fused = True
    """Use the fused prediction node (:mod:`mcpilco.gp.fused`) where the kernel allows; set
    to False (on the class or an instance) to force the generic path."""

    def __init__(
        self,
        kernel: Kernel,
        train_x: Tensor,
        alpha: Tensor,
        kinv: Tensor,
        num_points: Sequence[int],
        y_mean: Tensor,
        y_std: Tensor,
        noise_var: Tensor,
        var_floor: float = VAR_FLOOR,
    ) -> None:
        self.kernel = kernel
        for p in self.kernel.parameters():
            p.requires_grad_(False)
        self.train_x = train_x.detach()
        self.alpha = alpha.detach()
        self.kinv = kinv.detach()
        self.num_points = [int(n) for n in num_points]
        self.y_mean = y_mean.detach()
        self.y_std = y_std.detach()
        self.noise_var = noise_var.detach()
        self.var_floor = float(var_floor)
        self._cross = self.kernel.precompute(self.train_x)
        self._alpha3 = self.alpha.unsqueeze(-1)
        self.predictor = FusedPredictor.build(self)

    @property
    def num_outputs(self) -> int:
        return len(self.num_points)

    @property
    def dtype(self) -> torch.dtype:
        return self.alpha.dtype

    @property
    def device(self) -> torch.device:
        return self.alpha.device

    def predict(
        self, xq: Tensor, full_var: bool = False, include_noise: bool = False
    ) -> tuple[Tensor, Tensor]:
        """Predictive mean and variance at ``xq``.

        Args:
            xq: Queries ``M x D`` (shared by all GPs, e.g. the particles) or ``B x M x D``.
                Gradients flow to ``xq``.
            full_var: Return the full ``B x M x M`` predictive covariance instead of the
                ``M x B`` variances (not for the hot path: ``M^2`` memory).
            include_noise: Add the noise variance (predict ``y``, not the latent ``f``).

        Returns:
            ``(mean, var)``: mean ``M x B``; var ``M x B`` (or ``B x M x M`` when
            ``full_var``), in original target units and in the dtype of ``xq``. Variances
            are floored at a tiny positive value.
        """
        out_dtype = xq.dtype if xq.is_floating_point() else self.dtype
        if self.predictor is not None and not full_var and xq.dim() == 2 and self.fused:
            mean, var = self.predictor(xq, include_noise)
            return mean.to(out_dtype), var.to(out_dtype)
        ks = self._cross(xq)  # [B, M, N]
        mean = torch.bmm(ks, self._alpha3).squeeze(-1)  # [B, M]
        mean = mean * self.y_std.unsqueeze(-1) + self.y_mean.unsqueeze(-1)
        scale2 = self.y_std.square()
        if full_var:
            kqq = self.kernel(xq, xq)
            cov = kqq - torch.bmm(torch.bmm(ks, self.kinv), ks.transpose(-1, -2))
            if include_noise:
                cov = cov + torch.diag_embed(self.noise_var.unsqueeze(-1).expand(-1, cov.shape[-1]))
            d = cov.diagonal(dim1=-2, dim2=-1)
            cov = cov + torch.diag_embed(d.clamp_min(self.var_floor) - d)
            return mean.mT.to(out_dtype), (cov * scale2.view(-1, 1, 1)).to(out_dtype)
        var = self._cross.diag(xq) - _QuadDiag.apply(ks, self.kinv)
        if include_noise:
            var = var + self.noise_var.unsqueeze(-1)
        var = var.clamp_min(self.var_floor) * scale2.unsqueeze(-1)
        return mean.mT.to(out_dtype), var.mT.to(out_dtype)

    def to(
        self, dtype: torch.dtype | None = None, device: torch.device | str | None = None
    ) -> Posterior:
        """A converted copy (the kernel copy is converted too)."""
        kernel = copy.deepcopy(self.kernel).to(dtype=dtype, device=device)

        def cv(t: Tensor) -> Tensor:
            return t.to(dtype=dtype, device=device)

        out = Posterior(
            kernel,
            cv(self.train_x),
            cv(self.alpha),
            cv(self.kinv),
            self.num_points,
            cv(self.y_mean),
            cv(self.y_std),
            cv(self.noise_var),
            self.var_floor,
        )
        if self.predictor is not None:  # keep the precision of the precomputed products
            out.predictor = self.predictor.to(dtype=dtype, device=device)
        return out

    def to_dict(self) -> dict[str, Any]:
        """Tensors and sizes needed by :meth:`from_dict` (with a kernel of the same structure)."""
        return {
            "kernel_state": {k: v.clone() for k, v in self.kernel.state_dict().items()},
            "train_x": self.train_x.clone(),
            "alpha": self.alpha.clone(),
            "kinv": self.kinv.clone(),
            "num_points": list(self.num_points),
            "y_mean": self.y_mean.clone(),
            "y_std": self.y_std.clone(),
            "noise_var": self.noise_var.clone(),
            "var_floor": self.var_floor,
        }

    @classmethod
    def from_dict(cls, state: dict[str, Any], kernel: Kernel) -> Posterior:
        """Rebuild from :meth:`to_dict`; ``kernel`` supplies the structure (it is copied)."""
        kernel = copy.deepcopy(kernel).to(dtype=state["alpha"].dtype)
        kernel.load_state_dict(state["kernel_state"])
        return cls(
            kernel,
            state["train_x"],
            state["alpha"],
            state["kinv"],
            state["num_points"],
            state["y_mean"],
            state["y_std"],
            state["noise_var"],
            state.get("var_floor", VAR_FLOOR),
        )


def _first_nonfinite(a: Tensor) -> tuple[int, int, float]:
    bad = torch.nonzero(~torch.isfinite(a))[0].tolist()
    row = int(bad[0])
    col = int(bad[1]) if len(bad) > 1 else 0
    return row, col, float(a[tuple(bad)])


def _checked_data(X: Any, Y: Any, b: int, d: int | None) -> tuple[Tensor, Tensor]:
    """:meth:`ExactGP.set_data`'s checks of ``X [N, D]`` and ``Y [N, B]`` (``[N]`` when
    ``B == 1``); returns them as tensors, ``Y`` two-dimensional."""
    X = torch.as_tensor(X)
    Y = torch.as_tensor(Y)
    if X.dim() != 2:
        raise ValueError(f"X: expected shape N x D, got shape {tuple(X.shape)}")
    if Y.dim() == 1 and b == 1:
        Y = Y.unsqueeze(-1)
    if Y.dim() != 2:
        raise ValueError(f"Y: expected shape N x B (B={b}), got shape {tuple(Y.shape)}")
    if X.shape[0] == 0 or X.shape[1] == 0:
        raise ValueError(f"X: empty data set, got shape {tuple(X.shape)}")
    if d is not None and X.shape[1] != d:
        raise ValueError(
            f"X: expected D={d} columns (kernel input_dim), got shape {tuple(X.shape)}"
        )
    if Y.shape[1] != b:
        raise ValueError(f"Y: expected B={b} columns (one per GP), got shape {tuple(Y.shape)}")
    if Y.shape[0] != X.shape[0]:
        raise ValueError(
            f"X and Y: different numbers of rows, X has shape {tuple(X.shape)} and Y has "
            f"shape {tuple(Y.shape)}"
        )
    for name, a in (("X", X), ("Y", Y)):
        if not (a.is_floating_point() or a.dtype in (torch.int32, torch.int64)):
            raise ValueError(f"{name}: expected a real-valued array, got dtype {a.dtype}")
        if a.is_floating_point() and not bool(torch.isfinite(a).all()):
            row, col, val = _first_nonfinite(a)
            raise ValueError(
                f"{name}: non-finite value {val} at row {row}, column {col} "
                f"(shape {tuple(a.shape)})"
            )
    return X, Y


def _minimise(
    optimizer: str,
    params: list[Tensor],
    iterations: int,
    lr: float | None,
    tol: float | None,
    evaluate: Callable[[torch.optim.Optimizer], Tensor],
    record: Callable[[Tensor], list[float]],
) -> None:
    """The loop of :meth:`ExactGP.fit`: Adam steps, or torch L-BFGS with strong-Wolfe line
    search (``evaluate``: the loss with its gradient; ``record``: appends it to the trace and
    returns the trace)."""
    if optimizer == "adam":
        opt: torch.optim.Optimizer = torch.optim.Adam(params, lr=0.01 if lr is None else lr)
        for _ in range(int(iterations)):
            loss = evaluate(opt)
            opt.step()
            trace = record(loss)
            if tol is not None and len(trace) > 1 and abs(trace[-2] - trace[-1]) < tol:
                break
        return
    opt = torch.optim.LBFGS(
        params,
        lr=1.0 if lr is None else lr,
        max_iter=int(iterations),
        max_eval=int(iterations) * 2,
        tolerance_change=1e-9 if tol is None else tol,
        tolerance_grad=1e-7,
        history_size=50,
        line_search_fn="strong_wolfe",
    )

    def closure() -> Tensor:
        loss = evaluate(opt)
        record(loss)
        return loss

    opt.step(closure)


class ExactGP(nn.Module):
    """B independent exact GPs sharing training inputs, with per-output noise.

    Args:
        kernel: Kernel over ``B = kernel.num_outputs`` GPs.
        noise_std: Initial noise std per GP (float or ``B`` tensor), in standardised units
            when ``standardize`` (fraction of the target std), else in target units.
        noise_std_min: Floor of the noise std (same units), enforced by
            ``softplus(raw) + noise_std_min`` so it cannot collapse during fitting.
        standardize: Standardise each target column internally (transparent to callers).

    The module adopts the dtype and device of the data given to :meth:`set_data` (e.g. the
    whole GP becomes float64 for float64 data). The training data are buffers that are not
    saved by ``state_dict()``: save ``state_dict()``, ``X``, ``Y`` (and SoD indices) and
    rebuild with ``set_data`` + ``load_state_dict`` + ``posterior(indices)``, in either order;
    the result is identical.
    """

    def __init__(
        self,
        kernel: Kernel,
        noise_std: float | Tensor = 0.1,
        noise_std_min: float = 1e-3,
        *,
        standardize: bool = True,
    ) -> None:
        super().__init__()
        if not isinstance(kernel, Kernel):
            raise TypeError(f"kernel: expected a mcpilco Kernel, got {type(kernel).__name__}")
        if not noise_std_min > 0:
            raise ValueError(f"noise_std_min must be > 0, got {noise_std_min}")
        self.kernel = kernel
        self.noise_std_min = float(noise_std_min)
        self.standardize = bool(standardize)
        b = kernel.num_outputs
        ref = next(iter(kernel.parameters()), None)
        dtype = ref.dtype if ref is not None else torch.get_default_dtype()
        device = ref.device if ref is not None else None
        v = torch.as_tensor(noise_std, dtype=dtype, device=device).detach().clone()
        if v.numel() not in (1, b) or not torch.isfinite(v).all():
            raise ValueError(f"noise_std: expected a finite float or {b} values, got {noise_std}")
        v = v.reshape(-1).expand(b).clone()
        if (v <= self.noise_std_min).any():
            raise ValueError(
                f"noise_std: initial value {v.tolist()} must exceed noise_std_min="
                f"{self.noise_std_min}"
            )
        self.raw_noise = nn.Parameter(_inv_softplus(v - self.noise_std_min))
        for name in ("train_x", "train_y", "y_mean", "y_std", "_ys"):
            self.register_buffer(name, None, persistent=False)

    # -- properties --------------------------------------------------------------------------
    @property
    def num_outputs(self) -> int:
        return self.kernel.num_outputs

    @property
    def num_data(self) -> int:
        return 0 if self.train_x is None else int(self.train_x.shape[0])

    @property
    def noise_std_model(self) -> Tensor:
        """Noise std ``B`` in model (standardised) units; differentiable."""
        return F.softplus(self.raw_noise) + self.noise_std_min

    @property
    def noise_std(self) -> Tensor:
        """Noise std ``B`` in original target units (detached)."""
        s = self.noise_std_model.detach()
        return s * self.y_std if self.y_std is not None else s

    # -- data --------------------------------------------------------------------------------
    def set_data(self, X: Tensor, Y: Tensor) -> None:
        """Store training data.

        Args:
            X: Inputs ``N x D``.
            Y: Targets ``N x B`` (``N`` accepted when ``B == 1``).

        Raises:
            ValueError: empty data, wrong shapes, or non-finite values (the message names the
                array, its shape, and the first offending row and column).
        """
        X, Y = _checked_data(X, Y, self.num_outputs, self.kernel.input_dim)
        b = self.num_outputs
        ref = self.raw_noise
        dtype = X.dtype if X.is_floating_point() else ref.dtype
        if dtype != ref.dtype or X.device != ref.device:
            logger.debug("ExactGP: converting the model to %s on %s", dtype, X.device)
            self.to(dtype=dtype, device=X.device)
        X = X.to(dtype=dtype, device=self.raw_noise.device)
        Y = Y.to(dtype=dtype, device=self.raw_noise.device)
        self.train_x = X.detach().clone()
        self.train_y = Y.detach().clone()
        if self.standardize:
            mean = Y.mean(0)
            std = Y.std(0, unbiased=False) if Y.shape[0] > 1 else torch.ones_like(mean)
            std = torch.where(std > 1e-12 * (1 + mean.abs()), std, torch.ones_like(std))
        else:
            mean = torch.zeros(b, dtype=dtype, device=Y.device)
            std = torch.ones(b, dtype=dtype, device=Y.device)
        self.y_mean = mean.detach()
        self.y_std = std.detach()
        self._ys = ((Y - mean) / std).T.contiguous().detach()  # [B, N]

    def _require_data(self) -> None:
        if self.train_x is None:
            raise RuntimeError("ExactGP: no training data; call set_data(X, Y) first")

    def load_state_dict(self, state_dict: Any, strict: bool = True, assign: bool = False) -> Any:
        """As ``nn.Module.load_state_dict``, but first adopts the dtype of the saved tensors,
        so a float64 state loads exactly into a freshly built (float32) model."""
        for v in state_dict.values():
            if torch.is_tensor(v) and v.is_floating_point():
                if v.dtype != self.raw_noise.dtype:
                    self.to(dtype=v.dtype)
                break
        return super().load_state_dict(state_dict, strict=strict, assign=assign)

    # -- likelihood --------------------------------------------------------------------------
    def neg_log_marginal_likelihood(self, rows: Tensor | None = None) -> Tensor:
        """Negative log marginal likelihood of the (standardised) targets.

        Summed over the B GPs and divided by N (a per-point value; constants included).
        ``rows``: only these stored points (an index tensor; the standardisation stays that of
        all stored targets).
        """
        self._require_data()
        x, ys = self.train_x, self._ys
        if rows is not None:
            x, ys = x[rows], ys[:, rows]
        n = x.shape[0]
        k = self.kernel(x, x)
        return _NegLogML.apply(k, self.noise_std_model.square(), ys).sum() / n

    def fit(
        self,
        optimizer: str = "adam",
        iterations: int = 1500,
        lr: float | None = None,
        tol: float | None = None,
        callback: Callable[[int, float], None] | None = None,
        rows: Tensor | None = None,
    ) -> list[float]:
        """Fit kernel and noise hyper-parameters by maximising the marginal likelihood.

        Args:
            optimizer: ``"adam"`` or ``"lbfgs"`` (torch L-BFGS with strong-Wolfe line search).
            iterations: Adam steps, or the maximum number of L-BFGS iterations.
            lr: Learning rate; ``None`` means 0.01 for Adam and 1.0 for L-BFGS.
            tol: Stop when the loss changes by less than ``tol`` between iterations
                (Adam) / L-BFGS ``tolerance_change``. ``None``: run all iterations (Adam),
                L-BFGS default 1e-9.
            callback: Called as ``callback(evaluation, loss)`` after every loss evaluation
                (progress reporting).
            rows: Fit on the marginal likelihood of these stored points only (an index tensor
                into the data of :meth:`set_data`); ``None``: all of them.

        Returns:
            The loss trace (one entry per Adam step / per L-BFGS function evaluation).
        """
        self._require_data()
        rows = self._check_rows(rows)
        if optimizer not in ("adam", "lbfgs"):
            raise ValueError(f"optimizer: expected 'adam' or 'lbfgs', got {optimizer!r}")
        params = [p for p in self.parameters() if p.requires_grad]
        trace: list[float] = []

        def evaluate(opt: torch.optim.Optimizer) -> Tensor:  # the loss, with its gradient
            opt.zero_grad(set_to_none=True)
            loss = self.neg_log_marginal_likelihood(rows)
            if not torch.isfinite(loss):
                raise GPNumericalError(f"ExactGP.fit: non-finite loss {loss.item()}")
            loss.backward()
            return loss

        def record(loss: Tensor) -> list[float]:
            trace.append(loss.item())
            if callback is not None:
                callback(len(trace), trace[-1])
            return trace

        _minimise(optimizer, params, iterations, lr, tol, evaluate, record)
        logger.info(
            "ExactGP.fit(%s): %d evaluations, loss %.4f -> %.4f, noise std %s",
            optimizer,
            len(trace),
            trace[0] if trace else float("nan"),
            trace[-1] if trace else float("nan"),
            np.array2string(self.noise_std.cpu().numpy(), precision=4),
        )
        return trace

    def _check_rows(self, rows: Tensor | None) -> Tensor | None:
        """``rows`` of :meth:`fit` as a long tensor on the data's device (ValueError when it is
        not a non-empty 1-D index into the stored points)."""
        if rows is None:
            return None
        rows = torch.as_tensor(rows, dtype=torch.long, device=self.train_x.device)
        n = self.train_x.shape[0]
        if rows.dim() != 1 or rows.numel() == 0 or int(rows.min()) < 0 or int(rows.max()) >= n:
            raise ValueError(f"rows: expected a non-empty 1-D index into {n} points")
        return rows

    # -- prediction cache --------------------------------------------------------------------
    def _check_indices(self, indices: Sequence[Tensor] | None) -> list[Tensor]:
        n, b = self.num_data, self.num_outputs
        dev = self.train_x.device
        if indices is None:
            full = torch.arange(n, device=dev)
            return [full] * b
        if len(indices) != b:
            raise ValueError(
                f"indices: expected {b} index tensors (one per GP), got {len(indices)}"
            )
        out = []
        for i, idx in enumerate(indices):
            idx = torch.as_tensor(idx, device=dev)
            if idx.dim() != 1 or idx.numel() == 0 or idx.is_floating_point():
                raise ValueError(
                    f"indices[{i}]: expected a non-empty 1-D integer tensor, got shape "
                    f"{tuple(idx.shape)} dtype {idx.dtype}"
                )
            if int(idx.min()) < 0 or int(idx.max()) >= n:
                raise ValueError(f"indices[{i}]: values must lie in 0..{n - 1} (N={n})")
            out.append(idx.long())
        return out

    @torch.no_grad()
    def posterior(self, indices: Sequence[Tensor] | None = None) -> Posterior:
        """Prediction cache from the current hyper-parameters (detached).

        Args:
            indices: Optional ``indices[b]``: the training points GP ``b`` uses (e.g. from
                :func:`mcpilco.gp.select_subset`); sizes may differ per GP. ``None``: all.
        """
        self._require_data()
        idx = self._check_indices(indices)
        b, d = self.num_outputs, self.train_x.shape[1]
        sizes = [int(i.numel()) for i in idx]
        nmax = max(sizes)
        dtype, dev = self.train_x.dtype, self.train_x.device
        xp = torch.empty(b, nmax, d, dtype=dtype, device=dev)
        yp = torch.zeros(b, nmax, dtype=dtype, device=dev)
        mask = torch.zeros(b, nmax, dtype=dtype, device=dev)
        for j, ij in enumerate(idx):
            nj = sizes[j]
            xp[j, :nj] = self.train_x[ij]
            xp[j, nj:] = self.train_x[ij[0]]
            yp[j, :nj] = self._ys[j, ij]
            mask[j, :nj] = 1.0
        kernel = copy.deepcopy(self.kernel)
        for p in kernel.parameters():
            p.requires_grad_(False)
        noise_var = self.noise_std_model.square()
        k = kernel(xp, xp)
        mm = mask.unsqueeze(-1) * mask.unsqueeze(-2)
        k = k * mm + torch.diag_embed(noise_var.unsqueeze(-1) * mask + (1.0 - mask))
        L = robust_cholesky(k, "ExactGP.posterior")
        kinv = torch.cholesky_inverse(L) * mm
        kinv = 0.5 * (kinv + kinv.transpose(-1, -2))
        alpha = torch.cholesky_solve(yp.unsqueeze(-1), L).squeeze(-1) * mask
        return Posterior(kernel, xp, alpha, kinv, sizes, self.y_mean, self.y_std, noise_var)
