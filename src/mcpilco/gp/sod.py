"""Online subset-of-data (SoD) selection.

A point is kept only if the GP built on the points kept so far (current hyper-parameters)
is uncertain about it, which keeps the prediction cost of particle rollouts bounded as data
accumulate over trials.
"""

from __future__ import annotations

import logging

import torch
from torch import Tensor

from .exact import ExactGP

__all__ = ["select_subset"]

logger = logging.getLogger(__name__)

_CHUNK = 256


def _noise_and_thresholds(
    gp: ExactGP, threshold: float, relative: bool
) -> tuple[Tensor, list[float]]:
    """``[B]`` noise variances and the ``B`` squared std thresholds of :func:`select_subset`,
    both in standardised target units (float64)."""
    noise_var = gp.noise_std_model.detach().square().double()  # standardised units
    y_std = gp.y_std.double()
    if relative:
        thr = float(threshold) * gp.noise_std_model.detach().double()
    else:
        thr = float(threshold) / y_std  # target units -> standardised units
    return noise_var, thr.square().tolist()


def _visit_chunk(
    L: Tensor,
    kj: list[int],
    kept_j: Tensor,
    kc: Tensor,
    kdiag_j: Tensor,
    thr2_j: float,
    noise_var_j: Tensor,
    c0: int,
    c1: int,
) -> Tensor:
    """Visit points ``c0 .. c1 - 1`` for one GP, keeping each whose latent predictive variance
    given the points kept so far exceeds ``thr2_j``.

    Args:
        L: Cholesky factor of ``K_S + s_n^2 I`` for the ``len(kj)`` kept points, in the top
            left corner of a larger zero-padded square.
        kj: Kept point indices (appended to).
        kept_j: ``[N]`` the same indices as a tensor (written at ``len(kj)``).
        kc: ``[c1, c1 - c0]`` kernel between points ``0 .. c1 - 1`` and this chunk.
        kdiag_j: ``[N]`` prior variances of the points.
        thr2_j: Threshold on the predictive variance.
        noise_var_j: Noise variance (0-dim).

    Returns:
        The factor, grown (size doubled, a new tensor) whenever it was full.
    """
    for i in range(c0, c1):
        m = len(kj)
        k = kc[kept_j[:m], i - c0].unsqueeze(-1)  # [m, 1]
        v = torch.linalg.solve_triangular(L[:m, :m], k, upper=False)
        vv = float(v.square().sum())
        var = float(kdiag_j[i]) - vv
        if var > thr2_j:
            if m == L.shape[0]:
                grown = torch.zeros(2 * m, 2 * m, dtype=L.dtype, device=L.device)
                grown[:m, :m] = L
                L = grown
            L[m, :m] = v.squeeze(-1)
            d2 = float(kdiag_j[i]) + float(noise_var_j) - vv
            L[m, m] = max(d2, float(noise_var_j)) ** 0.5
            kept_j[m] = i
            kj.append(i)
    return L


@torch.no_grad()
def select_subset(gp: ExactGP, threshold: float = 0.5, relative: bool = True) -> list[Tensor]:
    """Online subset-of-data selection, one subset per GP.

    The points of ``gp`` are visited in their stored order. The first point is always kept;
    each later point is kept when the GP conditioned on the points kept so far (with the
    current hyper-parameters and noise) predicts it with a *latent* predictive std (the std
    of ``f``, without the observation noise) above the threshold.

    The posterior on the kept set is updated incrementally: the Cholesky factor of
    ``K_S + s_n^2 I`` grows by one row per kept point, so a pass costs
    ``O(N * n_kept^2)`` (one triangular solve per visited point), not a refit per point.

    Args:
        gp: A GP with data (``set_data``); its hyper-parameters are used as they are.
        threshold: Threshold on the predictive std.
        relative: If true the threshold is ``threshold * gp.noise_std[b]`` for GP ``b``
            (the MC-PILCO default 0.5 x noise std); otherwise ``threshold`` itself, in
            target units.

    Returns:
        ``indices[b]``: sorted ``LongTensor`` of kept point indices for GP ``b``, ready for
        ``gp.posterior(indices)``.
    """
    gp._require_data()
    if not threshold >= 0:
        raise ValueError(f"threshold must be >= 0, got {threshold}")
    x = gp.train_x
    n, b = x.shape[0], gp.num_outputs
    noise_var, thr2 = _noise_and_thresholds(gp, threshold, relative)
    kdiag = gp.kernel.diag(x).double()  # [B, N]

    kept: list[list[int]] = [[0] for _ in range(b)]
    kept_t = torch.zeros(b, n, dtype=torch.long, device=x.device)  # kept indices, as tensor
    caps = [min(n, _CHUNK)] * b
    chol = [torch.zeros(c, c, dtype=torch.float64, device=x.device) for c in caps]
    for j in range(b):
        chol[j][0, 0] = torch.sqrt(kdiag[j, 0] + noise_var[j])

    for c0 in range(1, n, _CHUNK):
        c1 = min(n, c0 + _CHUNK)
        # kernel between all earlier-or-current points and this chunk: [B, c1, c1 - c0]
        kcol = gp.kernel(x[:c1], x[c0:c1]).double()
        for j in range(b):
            chol[j] = _visit_chunk(
                chol[j], kept[j], kept_t[j], kcol[j], kdiag[j], thr2[j], noise_var[j], c0, c1
            )
    out = [torch.as_tensor(k, dtype=torch.long, device=x.device) for k in kept]
    logger.info(
        "select_subset: kept %s of %d points (threshold %g, %s)",
        [len(k) for k in kept],
        n,
        threshold,
        "relative to noise std" if relative else "absolute",
    )
    return out
