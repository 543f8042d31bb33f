"""ExactGP and Posterior: closed forms, gradients, fitting, jitter, subsets, errors, save/load."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mcpilco.gp import (
    JITTER_LEVELS,
    ExactGP,
    GPNumericalError,
    LinearFeatureKernel,
    PolynomialKernel,
    Posterior,
    SEKernel,
    robust_cholesky,
)

F64 = torch.float64


def tiny_gp(standardize: bool = True, b: int = 2) -> tuple[ExactGP, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    x = torch.rand(12, 2, generator=g, dtype=F64) * 4 - 2
    y = torch.stack([torch.sin(x[:, 0]) * 3 + 1, x[:, 1] ** 2 - 0.5 * x[:, 0]], -1)[:, :b]
    k = SEKernel(
        2, b, lengthscale=torch.tensor([0.8, 1.3]), outputscale=torch.tensor([1.2, 0.6])[:b]
    )
    k = k + PolynomialKernel(2, 2, b)
    gp = ExactGP(k, noise_std=torch.tensor([0.2, 0.3])[:b], standardize=standardize)
    gp.set_data(x, y)
    return gp, x, y


def np_posterior(gp: ExactGP, x, y, xq, b):
    """Closed form in numpy from the kernel matrices (standardised targets)."""
    kxx = gp.kernel(x, x)[b].detach().numpy()
    kqx = gp.kernel(xq, x)[b].detach().numpy()
    kqq = gp.kernel(xq, xq)[b].detach().numpy()
    mu, sd = gp.y_mean[b].item(), gp.y_std[b].item()
    sn2 = gp.noise_std_model[b].item() ** 2
    ys = (y[:, b].numpy() - mu) / sd
    a = kxx + sn2 * np.eye(len(ys))
    mean = kqx @ np.linalg.solve(a, ys) * sd + mu
    cov = (kqq - kqx @ np.linalg.solve(a, kqx.T)) * sd**2
    return mean, cov, sn2 * sd**2


@pytest.mark.parametrize("standardize", [True, False])
def test_posterior_matches_closed_form(standardize):
    gp, x, y = tiny_gp(standardize)
    xq = torch.randn(7, 2, dtype=F64)
    post = gp.posterior()
    mean, var = post.predict(xq)
    _, var_n = post.predict(xq, include_noise=True)
    mfull, cov = post.predict(xq, full_var=True)
    assert mean.shape == (7, 2) and var.shape == (7, 2) and cov.shape == (2, 7, 7)
    for b in range(2):
        m_ref, c_ref, noise = np_posterior(gp, x, y, xq, b)
        np.testing.assert_allclose(mean[:, b].numpy(), m_ref, rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(var[:, b].numpy(), np.diag(c_ref), rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(var_n[:, b].numpy(), np.diag(c_ref) + noise, rtol=1e-7)
        np.testing.assert_allclose(cov[b].numpy(), c_ref, rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(mfull, mean)
    np.testing.assert_allclose(
        gp.noise_std.numpy(), np.sqrt([np_posterior(gp, x, y, xq, b)[2] for b in range(2)])
    )


def test_nlml_matches_closed_form_and_finite_differences():
    gp, x, _ = tiny_gp()
    n = x.shape[0]
    nll = gp.neg_log_marginal_likelihood()
    ref = 0.0
    for b in range(2):
        a = gp.kernel(x, x)[b].detach().numpy() + gp.noise_std_model[b].item() ** 2 * np.eye(n)
        ys = gp._ys[b].numpy()
        _, logdet = np.linalg.slogdet(a)
        ref += 0.5 * ys @ np.linalg.solve(a, ys) + 0.5 * logdet + 0.5 * n * math.log(2 * math.pi)
    assert nll.item() == pytest.approx(ref / n, rel=1e-10)
    # analytic gradient vs central finite differences on every raw parameter
    params = list(gp.parameters())
    grads = torch.autograd.grad(nll, params)
    eps = 1e-6
    for p, g in zip(params, grads):
        flat, gflat = p.data.view(-1), g.view(-1)
        for i in range(flat.numel()):
            old = flat[i].item()
            flat[i] = old + eps
            up = gp.neg_log_marginal_likelihood().item()
            flat[i] = old - eps
            down = gp.neg_log_marginal_likelihood().item()
            flat[i] = old
            assert gflat[i].item() == pytest.approx((up - down) / (2 * eps), rel=1e-5, abs=1e-8)


def sample_prior(n=300, ls=(0.6, 1.5), s2=1.0, noise=0.1, seed=0):
    """Data drawn from a GP prior with known hyper-parameters (2-D inputs, one output)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 2, generator=g, dtype=F64) * 6 - 3
    k = SEKernel(2, 1, lengthscale=torch.tensor(ls), outputscale=s2).double()
    c = k(x, x)[0] + 1e-8 * torch.eye(n, dtype=F64)
    f = torch.linalg.cholesky(c) @ torch.randn(n, generator=g, dtype=F64)
    y = f + noise * torch.randn(n, generator=g, dtype=F64)
    return x, y.unsqueeze(-1)


@pytest.mark.parametrize(("optimizer", "iters", "lr"), [("adam", 1500, 0.02), ("lbfgs", 200, None)])
def test_fit_recovers_hyperparameters(optimizer, iters, lr):
    """Recovers lengthscales (within 25 %) and noise std (within 25 %) of the generating GP."""
    x, y = sample_prior()
    gp = ExactGP(SEKernel(2, 1), noise_std=0.3, standardize=False)
    gp.set_data(x, y)
    trace = gp.fit(optimizer, iterations=iters, lr=lr)
    assert trace[-1] < trace[0]
    ls = gp.kernel.lengthscale.detach()[0].numpy()
    np.testing.assert_allclose(ls, [0.6, 1.5], rtol=0.25)
    assert gp.noise_std.item() == pytest.approx(0.1, rel=0.25)


def test_fit_standardized_noise_in_original_units():
    x, y = sample_prior(n=200, seed=1)
    gp = ExactGP(SEKernel(2, 1))
    gp.set_data(x, 5.0 * y + 3.0)  # noise std 0.5 in these units
    gp.fit("lbfgs", iterations=100)
    assert gp.noise_std.item() == pytest.approx(0.5, rel=0.25)
    with pytest.raises(ValueError, match="optimizer"):
        gp.fit("sgd")


def test_fit_tol_stops_early():
    x, y = sample_prior(n=50)
    gp = ExactGP(SEKernel(2, 1))
    gp.set_data(x, y)
    trace = gp.fit("adam", iterations=5000, lr=0.05, tol=1e-4)
    assert len(trace) < 5000


def test_jitter_escalation_on_duplicated_points():
    x = torch.tensor([[0.0], [1.0], [1.0], [2.0], [2.0]], dtype=F64)
    k = SEKernel(1, 2).double()(x, x)  # exactly singular (duplicates), no noise
    assert (torch.linalg.cholesky_ex(k)[1] > 0).any()
    L = robust_cholesky(k)
    assert torch.isfinite(L).all()
    rel = (L @ L.mT - k).abs().max() / k.diagonal(dim1=-2, dim2=-1).mean()
    assert rel <= 2 * JITTER_LEVELS[-1]


def test_jitter_gives_clear_error():
    a = torch.eye(3, dtype=F64).repeat(3, 1, 1)
    a[1] = -a[1]  # output 1 not positive definite
    with pytest.raises(GPNumericalError, match="GP output 1") as info:
        robust_cholesky(a, "test matrix")
    assert info.value.output == 1
    assert "test matrix" in str(info.value)


def test_posterior_subsets_equal_gp_on_subset():
    gp, x, y = tiny_gp(standardize=False)
    idx = [torch.tensor([0, 2, 3, 7, 11]), torch.tensor([1, 4, 5, 6, 8, 9, 10])]
    post = gp.posterior(idx)
    assert post.num_points == [5, 7]
    xq = torch.randn(9, 2, dtype=F64)
    mean, var = post.predict(xq)
    for b in range(2):
        sub = ExactGP(SEKernel(2, 2) + PolynomialKernel(2, 2, 2), standardize=False)
        sub.set_data(x[idx[b]], y[idx[b]])
        sub.load_state_dict(gp.state_dict())
        m_b, v_b = sub.posterior().predict(xq)
        torch.testing.assert_close(mean[:, b], m_b[:, b], rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(var[:, b], v_b[:, b], rtol=1e-9, atol=1e-12)
    # padded entries are exactly zero
    assert (post.alpha[0, 5:] == 0).all() and (post.kinv[0, 5:] == 0).all()
    assert (post.kinv[0, :, 5:] == 0).all()


def test_fit_on_rows_uses_only_those_points_with_all_points_standardisation():
    gp, x, y = tiny_gp()
    rows = torch.tensor([0, 2, 3, 7, 11])
    # the same likelihood as a GP holding only those (already standardised) targets
    sub = ExactGP(SEKernel(2, 2) + PolynomialKernel(2, 2, 2), standardize=False)
    sub.set_data(x[rows], (y[rows] - gp.y_mean) / gp.y_std)
    sub.load_state_dict(gp.state_dict())
    torch.testing.assert_close(
        gp.neg_log_marginal_likelihood(rows), sub.neg_log_marginal_likelihood(), rtol=1e-12, atol=0
    )
    trace = gp.fit("adam", iterations=30, lr=0.05, rows=rows)
    sub.fit("adam", iterations=30, lr=0.05)
    for a, b in zip(gp.parameters(), sub.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)
    assert len(trace) == 30 and gp.num_data == 12  # the stored data stay whole
    for bad in (torch.tensor([0, 12]), torch.tensor([-1]), torch.tensor([], dtype=torch.long)):
        with pytest.raises(ValueError, match="rows: expected a non-empty 1-D index into 12"):
            gp.fit(rows=bad)


def test_query_gradient_finite_differences():
    gp, _, _ = tiny_gp()
    post = gp.posterior([torch.arange(12), torch.arange(0, 12, 2)])
    xq = torch.randn(6, 2, dtype=F64, requires_grad=True)

    def f(q):
        m, v = post.predict(q)
        return m, v

    assert torch.autograd.gradcheck(f, (xq,))
    assert torch.autograd.gradcheck(lambda q: post.predict(q, include_noise=True)[1], (xq,))
    assert torch.autograd.gradcheck(lambda q: post.predict(q, full_var=True)[1], (xq,))


def test_posterior_is_detached_and_dtype_conversion():
    gp, _, _ = tiny_gp()
    post = gp.posterior()
    xq = torch.randn(5, 2, dtype=F64)
    m, v = post.predict(xq)
    assert not m.requires_grad and not v.requires_grad
    # later changes to the GP do not touch an existing posterior
    with torch.no_grad():
        for p in gp.parameters():
            p.add_(0.3)
    m2, _ = post.predict(xq)
    torch.testing.assert_close(m, m2)
    p32 = post.to(torch.float32)
    m32, v32 = p32.predict(xq.float())
    assert m32.dtype == torch.float32
    torch.testing.assert_close(m32.double(), m, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(v32.double(), v, rtol=1e-2, atol=1e-4)
    assert (v32 > 0).all()
    rebuilt = Posterior.from_dict(post.to_dict(), gp.kernel)
    m3, v3 = rebuilt.predict(xq)
    assert torch.equal(m3, m) and torch.equal(v3, v)


def test_float32_gp():
    _, x, y = tiny_gp()
    gp32 = ExactGP(SEKernel(2, 2) + PolynomialKernel(2, 2, 2))
    gp32.set_data(x.float(), y.float())
    assert gp32.raw_noise.dtype == torch.float32
    gp32.fit(iterations=20)
    m, v = gp32.posterior().predict(torch.randn(4, 2))
    assert m.dtype == torch.float32 and torch.isfinite(v).all()


@pytest.mark.parametrize("order", ["data_first", "state_first"])
def test_state_dict_round_trip_exact(order):
    gp, x, y = tiny_gp()
    gp.fit(iterations=30)
    idx = [torch.tensor([0, 1, 5, 9]), torch.arange(12)]
    xq = torch.randn(8, 2, dtype=F64)
    ref = gp.posterior(idx).predict(xq)
    state = {k: v.clone() for k, v in gp.state_dict().items()}
    assert not any(k.startswith("train_") for k in state)
    new = ExactGP(SEKernel(2, 2) + PolynomialKernel(2, 2, 2))  # float32 when built
    if order == "data_first":
        new.set_data(x, y)
        new.load_state_dict(state)
    else:
        new.load_state_dict(state)
        new.set_data(x, y)
    out = new.posterior(idx).predict(xq)
    assert torch.equal(out[0], ref[0]) and torch.equal(out[1], ref[1])


def test_noise_floor():
    gp = ExactGP(SEKernel(1, 1), noise_std=0.01, noise_std_min=5e-3)
    with torch.no_grad():
        gp.raw_noise.fill_(-100.0)
    assert gp.noise_std_model.item() == pytest.approx(5e-3)
    with pytest.raises(ValueError, match="noise_std"):
        ExactGP(SEKernel(1, 1), noise_std=1e-4, noise_std_min=1e-3)


def test_bad_inputs_named():
    gp = ExactGP(SEKernel(3, 2))
    x, y = torch.randn(10, 3), torch.randn(10, 2)
    xb = x.clone()
    xb[4, 1] = float("nan")
    with pytest.raises(ValueError, match=r"X: non-finite value nan at row 4, column 1"):
        gp.set_data(xb, y)
    yb = y.clone()
    yb[7, 0] = float("inf")
    with pytest.raises(ValueError, match=r"Y: non-finite value inf at row 7, column 0"):
        gp.set_data(x, yb)
    with pytest.raises(ValueError, match=r"X: expected D=3 columns .* got shape \(10, 4\)"):
        gp.set_data(torch.randn(10, 4), y)
    with pytest.raises(ValueError, match=r"Y: expected B=2 columns .* got shape \(10, 3\)"):
        gp.set_data(x, torch.randn(10, 3))
    with pytest.raises(
        ValueError, match=r"X and Y: different numbers of rows.*\(10, 3\).*\(9, 2\)"
    ):
        gp.set_data(x, y[:9])
    with pytest.raises(ValueError, match=r"X: empty data set, got shape \(0, 3\)"):
        gp.set_data(torch.zeros(0, 3), torch.zeros(0, 2))
    with pytest.raises(ValueError, match=r"X: expected shape N x D, got shape \(10,\)"):
        gp.set_data(torch.randn(10), y)
    with pytest.raises(RuntimeError, match="set_data"):
        gp.posterior()
    gp.set_data(x, y)
    with pytest.raises(ValueError, match=r"indices\[1\]"):
        gp.posterior([torch.arange(3), torch.tensor([0, 10])])
    with pytest.raises(ValueError, match="2 index tensors"):
        gp.posterior([torch.arange(3)])


def _features(z):
    """A nonlinear feature map of 4 inputs (semi-parametric kernels' kind: products, sines)."""
    return torch.stack([z[..., 0], torch.sin(z[..., 1]) * z[..., 2], z[..., 3] * z[..., 0]], -1)


def _feature_module(d, g):
    """A feature map with parameters of its own, drawn from ``g``."""
    lin = torch.nn.Linear(d, 3)
    with torch.no_grad():
        lin.weight.copy_(torch.randn(3, d, generator=g))
        lin.bias.copy_(torch.randn(3, generator=g))
    return torch.nn.Sequential(lin, torch.nn.Tanh())


@pytest.mark.parametrize(
    "kernel",
    ["se", "poly1", "poly2", "poly3", "se+poly", "features", "se+features", "se+module"],
)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("include_noise", [False, True])
@pytest.mark.parametrize("far", [False, True])
def test_fused_prediction_equals_generic_path(kernel, dtype, include_noise, far):
    """The fused prediction node (values and query gradients, through mean and variance
    separately) agrees with the kernel-module path in float64, with per-GP subsets,
    different weights per polynomial factor and per feature; in float32 it stays within float32
    accuracy of the float64 result (closer than the generic float32 path, whose variance loses
    about 1e-4). ``far``: some queries so far from the data that their SE exponents lie below
    ``exp``'s underflow bound, which the fused path clamps (``mcpilco.numerics``)."""
    g = torch.Generator().manual_seed(5)
    d, b, n = 4, 2, 30
    X = torch.randn(n, d, generator=g, dtype=torch.float64)
    Y = torch.randn(n, b, generator=g, dtype=torch.float64)
    k = {
        "se": lambda: SEKernel(d, b, lengthscale=0.8),
        "poly1": lambda: PolynomialKernel(d, 1, b),
        "poly2": lambda: PolynomialKernel(d, 2, b),
        "poly3": lambda: PolynomialKernel(d, 3, b),
        "se+poly": lambda: SEKernel(d, b) + PolynomialKernel(d, 2, b),
        "features": lambda: LinearFeatureKernel(_features, 3, b),
        "se+features": lambda: SEKernel(d, b) + LinearFeatureKernel(_features, 3, b),
        # a feature map with parameters of its own (converted with the posterior)
        "se+module": lambda: SEKernel(d, b) + LinearFeatureKernel(_feature_module(d, g), 3, b),
    }[kernel]()
    gp = ExactGP(k).double()
    with torch.no_grad():
        for name, p in gp.named_parameters():
            if "kernel" in name and p.dim() >= 2:  # per-factor, per-GP or per-feature weights
                p.add_(0.5 * torch.randn(p.shape, generator=g, dtype=p.dtype))
    gp.set_data(X, Y)
    post64 = gp.posterior([torch.arange(20), torch.arange(n)])
    post = post64 if dtype == torch.float64 else post64.to(dtype=dtype)
    assert post.predictor is not None
    xq = torch.randn(25, d, generator=g, dtype=torch.float64)
    if far:
        xq[::3] *= 60.0
    w = torch.randn(25, b, generator=g, dtype=torch.float64)
    out = {}
    for fused, p, dt in ((True, post, dtype), (False, post64, torch.float64)):
        p.fused = fused
        x = xq.to(dt).requires_grad_()
        mean, var = p.predict(x, include_noise=include_noise)
        (gm,) = torch.autograd.grad((mean * w.to(dt)).sum(), x)
        mean, var = p.predict(x, include_noise=include_noise)
        (gv,) = torch.autograd.grad((var * w.to(dt)).sum(), x)
        out[fused] = [t.double() for t in (mean, var, gm, gv)]
    post64.fused = True
    tol = {"rtol": 1e-9, "atol": 1e-11} if dtype == torch.float64 else {"rtol": 1e-3, "atol": 1e-4}
    for a, c in zip(out[True], out[False]):
        torch.testing.assert_close(a, c, **tol)


def test_fused_prediction_only_for_supported_kernels():
    X = torch.randn(10, 3, dtype=torch.float64)
    Y = torch.randn(10, 1, dtype=torch.float64)
    for k, supported in [
        (SEKernel(3, 1) * PolynomialKernel(3, 1, 1), False),
        (SEKernel(3, 1) + SEKernel(3, 1), False),
        (SEKernel(3, 1) + PolynomialKernel(3, 2, 1), True),
        (SEKernel(3, 1) + LinearFeatureKernel(lambda z: z[..., :2] ** 2, 2, 1), True),
        (PolynomialKernel(3, 1, 1) + LinearFeatureKernel(lambda z: z[..., :2] ** 2, 2, 1), False),
    ]:
        gp = ExactGP(k).double()
        gp.set_data(X, Y)
        assert (gp.posterior().predictor is not None) == supported


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_floored_exp_clamps_only_below_the_underflow_bound(dtype):
    from mcpilco.numerics import exp_floor, floored_exp_

    e = torch.tensor([0.0, -3.0, -50.0, exp_floor(dtype) + 1.0, -1e4], dtype=dtype)
    out = floored_exp_(e.clone())
    torch.testing.assert_close(out[:4], torch.exp(e[:4]), rtol=0, atol=0)
    assert out[4] == torch.exp(torch.tensor(exp_floor(dtype), dtype=dtype)) < 1e-30


def test_fused_role_is_declared_by_the_class_itself():
    """A subclass that changes the covariance is not fused unless its own class declares a
    role; one that declares it (an SE with another parameterisation) is, with the same
    numbers as the generic path."""

    class ScaledSE(SEKernel):  # inherits no role: its function differs
        def forward(self, x1, x2):
            return 2.0 * super().forward(x1, x2)

        def diag(self, x):
            return 2.0 * super().diag(x)

    class LogSE(SEKernel):  # the same function, declared as such
        fused_role = "se"

    X = torch.randn(12, 3, dtype=torch.float64)
    Y = torch.randn(12, 1, dtype=torch.float64)
    xq = torch.randn(5, 3, dtype=torch.float64)
    for k, fused in [(ScaledSE(3, 1), False), (LogSE(3, 1) + PolynomialKernel(3, 2, 1), True)]:
        gp = ExactGP(k).double()
        gp.set_data(X, Y)
        post = gp.posterior()
        assert (post.predictor is not None) == fused
        if fused:
            post.fused = True
            m1, v1 = post.predict(xq)
            post.fused = False
            m2, v2 = post.predict(xq)
            torch.testing.assert_close((m1, v1), (m2, v2), rtol=1e-10, atol=1e-12)
