"""Subset-of-data selection."""

from __future__ import annotations

import torch

from mcpilco.gp import ExactGP, PolynomialKernel, SEKernel, select_subset

F64 = torch.float64


def dense_1d(n=400, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.sort(torch.rand(n, generator=g, dtype=F64) * 10).values
    x = x[torch.randperm(n, generator=g)].unsqueeze(-1)  # stored order: random
    y = torch.stack([torch.sin(x[:, 0]), 0.5 * torch.cos(2 * x[:, 0])], -1)
    y = y + 0.05 * torch.randn(n, 2, generator=g, dtype=F64)
    gp = ExactGP(SEKernel(1, 2, lengthscale=torch.tensor([[1.0], [0.5]])), noise_std=0.1)
    gp.set_data(x, y)
    return gp, x, y


def naive_subset(gp: ExactGP, thr_std: torch.Tensor) -> list[list[int]]:
    """Reference: rebuild the posterior from scratch for every visited point."""
    out = []
    n = gp.num_data
    for b in range(gp.num_outputs):
        kept = [0]
        for i in range(1, n):
            post = gp.posterior([torch.tensor(kept)] * gp.num_outputs)
            _, var = post.predict(gp.train_x[i : i + 1])
            if var[0, b].sqrt() > thr_std[b]:
                kept.append(i)
        out.append(kept)
    return out


def test_matches_naive_reference():
    gp, _, _ = dense_1d(n=60)
    idx = select_subset(gp, threshold=0.5)
    ref = naive_subset(gp, 0.5 * gp.noise_std)
    assert [i.tolist() for i in idx] == ref
    idx_abs = select_subset(gp, threshold=0.02, relative=False)
    ref_abs = naive_subset(gp, torch.full((2,), 0.02, dtype=F64))
    assert [i.tolist() for i in idx_abs] == ref_abs


def test_dense_data_keeps_fewer_and_predicts_like_full_gp():
    """Dense 1-D data (400 points, noise std 0.05): SoD keeps < 25 % of the points; its
    mean stays within 1.5 noise std of the full GP's (max over a grid), and its latent std
    is no smaller and at most 0.5 noise std (the threshold) larger."""
    gp, _, _ = dense_1d()
    gp.fit("lbfgs", iterations=50)
    idx = select_subset(gp, threshold=0.5)
    n_kept = [len(i) for i in idx]
    assert all(n < 0.25 * gp.num_data for n in n_kept), n_kept
    assert all(i[0] == 0 for i in idx)
    assert all(torch.equal(i, torch.sort(i).values) for i in idx)
    assert all(len(torch.unique(i)) == len(i) for i in idx)
    xq = torch.linspace(0.2, 9.8, 200, dtype=F64).unsqueeze(-1)
    m_full, v_full = gp.posterior().predict(xq)
    m_sod, v_sod = gp.posterior(idx).predict(xq)
    sn = gp.noise_std
    assert ((m_full - m_sod).abs().max(0).values < 1.5 * sn).all()
    dsd = v_sod.sqrt() - v_full.sqrt()
    assert (dsd > -1e-9).all() and (dsd.max(0).values < 0.5 * sn).all()


def test_threshold_extremes_and_composite_kernel():
    gp, _, _ = dense_1d(n=80)
    assert [len(i) for i in select_subset(gp, threshold=0.0)] == [80, 80]
    assert [len(i) for i in select_subset(gp, threshold=100.0)] == [1, 1]
    x = torch.randn(300, 3, dtype=F64)
    y = torch.stack([x[:, 0] * x[:, 1], torch.sin(x[:, 2])], -1)
    gp2 = ExactGP(SEKernel(3, 2) + PolynomialKernel(3, 2, 2))
    gp2.set_data(x, y)  # more than one chunk of 256 points
    idx = select_subset(gp2, threshold=0.5)
    assert all(0 < len(i) <= 300 for i in idx)
    gp2.posterior(idx).predict(torch.randn(5, 3, dtype=F64))
