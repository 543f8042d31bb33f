"""Kernels: values against independent numpy loops, PSD, batching, diag, dtypes, composition."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mcpilco.gp import (
    Kernel,
    LinearFeatureKernel,
    PolynomialKernel,
    ProductKernel,
    SEKernel,
    SumKernel,
)

DTYPES = [torch.float32, torch.float64]
TOL = {torch.float32: 1e-4, torch.float64: 1e-10}


def _rng() -> np.random.Generator:
    return np.random.default_rng(0)


def np_se(x1, x2, ls, s2):
    out = np.zeros((x1.shape[0], x2.shape[0]))
    for i in range(x1.shape[0]):
        for j in range(x2.shape[0]):
            r2 = 0.0
            for d in range(x1.shape[1]):
                r2 += ((x1[i, d] - x2[j, d]) / ls[d]) ** 2
            out[i, j] = s2 * np.exp(-0.5 * r2)
    return out


def np_poly(x1, x2, w, c):
    """w: [P, D], c: [P]."""
    out = np.ones((x1.shape[0], x2.shape[0]))
    for i in range(x1.shape[0]):
        for j in range(x2.shape[0]):
            for p in range(w.shape[0]):
                dot = 0.0
                for d in range(x1.shape[1]):
                    dot += x1[i, d] * w[p, d] * x2[j, d]
                out[i, j] *= dot + c[p]
    return out


def feats(x: torch.Tensor) -> torch.Tensor:
    return torch.stack(
        [torch.sin(x[..., 0]), x[..., 1] * x[..., 0], torch.ones_like(x[..., 0])], -1
    )


def np_feats(x):
    return np.stack([np.sin(x[:, 0]), x[:, 1] * x[:, 0], np.ones(x.shape[0])], -1)


def make_se(b=2, d=3, dtype=torch.float64):
    ls = torch.tensor([[0.5, 1.0, 2.0], [1.5, 0.7, 0.9]])[:b, :d]
    return SEKernel(d, b, lengthscale=ls, outputscale=torch.tensor([1.3, 0.4])[:b]).to(dtype)


def make_poly(b=2, d=3, dtype=torch.float64):
    g = torch.Generator().manual_seed(1)
    w = 0.2 + torch.rand(2, b, d, generator=g)
    c = 0.1 + torch.rand(2, b, generator=g)
    return PolynomialKernel(d, 2, b, weight=w, bias=c).to(dtype)


def make_feat(b=2, dtype=torch.float64):
    w = torch.tensor([[0.5, 2.0, 0.3], [1.0, 0.1, 0.7]])[:b]
    return LinearFeatureKernel(feats, 3, b, weight=w).to(dtype)


def all_kernels(dtype):
    se, poly, fe = make_se(dtype=dtype), make_poly(dtype=dtype), make_feat(dtype=dtype)
    return {
        "se": se,
        "poly": poly,
        "feat": fe,
        "sum": se + poly,
        "prod": se * poly,
        "nested": (se + poly) * make_se(dtype=dtype) + fe,
    }


@pytest.mark.parametrize("dtype", DTYPES)
def test_se_matches_numpy(dtype):
    rng = _rng()
    x1, x2 = rng.normal(size=(5, 3)), rng.normal(size=(4, 3))
    k = make_se(dtype=dtype)
    out = k(torch.tensor(x1, dtype=dtype), torch.tensor(x2, dtype=dtype))
    assert out.shape == (2, 5, 4) and out.dtype == dtype
    for b in range(2):
        ref = np_se(
            x1, x2, k.lengthscale[b].detach().double().numpy(), float(k.outputscale[b].detach())
        )
        np.testing.assert_allclose(out[b].detach().double().numpy(), ref, rtol=TOL[dtype] * 10)


def test_se_constrained_values_equal_init():
    # initialised in the default dtype (float32), hence the tolerance
    k = SEKernel(2, 2, lengthscale=torch.tensor([0.3, 4.0]), outputscale=2.5).double()
    np.testing.assert_allclose(k.lengthscale.detach().numpy(), [[0.3, 4.0]] * 2, rtol=1e-6)
    np.testing.assert_allclose(k.outputscale.detach().numpy(), [2.5, 2.5], rtol=1e-6)
    with pytest.raises(ValueError, match="lengthscale"):
        SEKernel(2, 1, lengthscale=-1.0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_poly_matches_numpy(dtype):
    rng = _rng()
    x1, x2 = rng.normal(size=(5, 3)), rng.normal(size=(4, 3))
    k = make_poly(dtype=dtype)
    out = k(torch.tensor(x1, dtype=dtype), torch.tensor(x2, dtype=dtype))
    w, c = k.weight.detach().double().numpy(), k.bias.detach().double().numpy()
    for b in range(2):
        ref = np_poly(x1, x2, w[:, b], c[:, b])
        np.testing.assert_allclose(out[b].detach().double().numpy(), ref, rtol=TOL[dtype] * 10)


@pytest.mark.parametrize("dtype", DTYPES)
def test_feature_kernel_matches_numpy(dtype):
    rng = _rng()
    x1, x2 = rng.normal(size=(5, 2)), rng.normal(size=(4, 2))
    k = make_feat().to(dtype)
    out = k(torch.tensor(x1, dtype=dtype), torch.tensor(x2, dtype=dtype))
    w = k.weight.detach().double().numpy()
    p1, p2 = np_feats(x1), np_feats(x2)
    for b in range(2):
        ref = np.zeros((5, 4))
        for i in range(5):
            for j in range(4):
                ref[i, j] = sum(p1[i, f] * w[b, f] * p2[j, f] for f in range(3))
        np.testing.assert_allclose(out[b].detach().double().numpy(), ref, rtol=TOL[dtype] * 10)


@pytest.mark.parametrize("dtype", DTYPES)
def test_sum_product_match_numpy(dtype):
    rng = _rng()
    x1, x2 = rng.normal(size=(4, 3)), rng.normal(size=(6, 3))
    se, poly = make_se(dtype=dtype), make_poly(dtype=dtype)
    t1, t2 = torch.tensor(x1, dtype=dtype), torch.tensor(x2, dtype=dtype)
    s, p = se + poly, se * poly
    assert isinstance(s, SumKernel) and isinstance(p, ProductKernel)
    w, c = poly.weight.detach().double().numpy(), poly.bias.detach().double().numpy()
    for b in range(2):
        kse = np_se(
            x1, x2, se.lengthscale[b].detach().double().numpy(), float(se.outputscale[b].detach())
        )
        kp = np_poly(x1, x2, w[:, b], c[:, b])
        tol = TOL[dtype] * 10
        np.testing.assert_allclose(s(t1, t2)[b].detach().double().numpy(), kse + kp, rtol=tol)
        np.testing.assert_allclose(p(t1, t2)[b].detach().double().numpy(), kse * kp, rtol=tol)
    # nested sums flatten; parameters registered once each
    nested = se + poly + se
    assert len(nested.kernels) == 3
    assert len(list((se + poly).parameters())) == 4


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("name", ["se", "poly", "feat", "sum", "prod", "nested"])
def test_psd_diag_and_shapes(dtype, name):
    k = all_kernels(dtype)[name]
    x = torch.randn(30, 3, generator=torch.Generator().manual_seed(2), dtype=dtype)
    if name == "feat":
        x = x[:, :2]
    if name == "nested":
        x = x[:, :3]
    kk = k(x, x).detach()
    assert kk.shape == (2, 30, 30) and kk.dtype == dtype
    assert torch.allclose(kk, kk.transpose(-1, -2), atol=TOL[dtype] * kk.abs().max())
    eig = torch.linalg.eigvalsh(kk.double())
    assert (eig >= -1e-5 * eig.abs().max()).all()
    d = k.diag(x).detach()
    assert d.shape == (2, 30)
    torch.testing.assert_close(d, kk.diagonal(dim1=-2, dim2=-1), rtol=TOL[dtype] * 10, atol=0)


@pytest.mark.parametrize("name", ["se", "poly", "sum", "prod"])
def test_batched_equals_stacked_singles(name):
    """A B-output kernel equals B single-output kernels with the same parameters."""
    kb = all_kernels(torch.float64)[name]
    x1 = torch.randn(7, 3, dtype=torch.float64)
    x2 = torch.randn(5, 3, dtype=torch.float64)
    full = kb(x1, x2)
    state = kb.state_dict()
    for b in range(2):
        single = {
            "se": lambda: SEKernel(3, 1),
            "poly": lambda: PolynomialKernel(3, 2, 1),
            "sum": lambda: SEKernel(3, 1) + PolynomialKernel(3, 2, 1),
            "prod": lambda: SEKernel(3, 1) * PolynomialKernel(3, 2, 1),
        }[name]().double()
        sub = {}
        for key, v in state.items():
            # batch dim of raw_weight/raw_bias of PolynomialKernel is dim 1 (dim 0: factor)
            axis = 1 if key.endswith(("raw_weight", "raw_bias")) else 0
            sub[key] = v.narrow(axis, b, 1)
        single.load_state_dict(sub)
        torch.testing.assert_close(single(x1, x2)[0], full[b])
        torch.testing.assert_close(single.diag(x1)[0], kb.diag(x1)[b])


@pytest.mark.parametrize("name", ["se", "poly", "feat", "sum", "nested"])
def test_batched_inputs_and_precompute(name):
    """3-D inputs (one set per GP) and the precomputed cross kernel agree with forward."""
    k = all_kernels(torch.float64)[name]
    d = 2 if name == "feat" else 3
    x1 = torch.randn(2, 6, d, dtype=torch.float64)
    x2 = torch.randn(2, 4, d, dtype=torch.float64)
    out = k(x1, x2)
    for b in range(2):
        torch.testing.assert_close(out[b], k(x1[b], x2[b])[b])
    ck = k.precompute(x2)
    torch.testing.assert_close(ck(x1), out)
    torch.testing.assert_close(ck.diag(x1), k.diag(x1))
    ck2 = k.precompute(x2[0])
    torch.testing.assert_close(ck2(x1[0]), k(x1[0], x2[0]))


def test_se_gradients_gradcheck():
    k = make_se()
    x1 = torch.randn(5, 3, dtype=torch.float64, requires_grad=True)
    x2 = torch.randn(2, 4, 3, dtype=torch.float64, requires_grad=True)
    params = list(k.parameters())
    assert torch.autograd.gradcheck(lambda a, b, *p: k(a, b), (x1, x2, *params))
    ck = k.precompute(x2.detach())
    assert torch.autograd.gradcheck(ck, (x1,))


def test_poly_feature_gradcheck():
    for k in (make_poly(), make_feat()):
        d = 2 if isinstance(k, LinearFeatureKernel) else 3
        x1 = torch.randn(5, d, dtype=torch.float64, requires_grad=True)
        x2 = torch.randn(4, d, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda a, b, *p, k=k: k(a, b), (x1, x2, *k.parameters()))


def test_dtype_conversion_and_input_cast():
    k = (make_se(dtype=torch.float32) + make_poly(dtype=torch.float32)).double()
    assert all(p.dtype == torch.float64 for p in k.parameters())
    out = k(torch.randn(3, 3), torch.randn(2, 3))  # float32 inputs follow the parameters
    assert out.dtype == torch.float64


def test_errors():
    k = make_se()
    with pytest.raises(ValueError, match=r"x1: expected input width D=3, got shape \(4, 2\)"):
        k(torch.randn(4, 2), torch.randn(4, 3))
    with pytest.raises(ValueError, match=r"x2: expected shape N x D or 2 x N x D"):
        k(torch.randn(4, 3), torch.randn(3, 4, 3))
    with pytest.raises(ValueError, match="same num_outputs"):
        SEKernel(3, 2) + SEKernel(3, 1)
    with pytest.raises(ValueError, match="input_dim"):
        SEKernel(3, 1) + SEKernel(2, 1)
    with pytest.raises(ValueError, match="feature_fn"):
        LinearFeatureKernel(feats, 4)(torch.randn(3, 2), torch.randn(3, 2))
    assert isinstance(k, Kernel) and k.num_outputs == 2
