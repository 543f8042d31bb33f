"""Moment matching (mcpilco.moments) against Monte Carlo estimates and finite differences."""

import math

import numpy as np
import pytest
import torch

from mcpilco import moments as mm
from mcpilco.config import InitialConfig, ModelConfig
from mcpilco.distributions import InitialDistribution
from mcpilco.gp.exact import ExactGP
from mcpilco.gp.kernels import SEKernel
from mcpilco.models.dynamics import DeltaStateModel, make_kernel_factory
from mcpilco.policies.rbf import RBFPolicy
from mcpilco.systems.cartpole import CARTPOLE_SPEC
from mcpilco.systems.pendulum import PENDULUM_SPEC

D64 = torch.float64
N_MC = 200_000


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def random_cov(d, scale, g):
    a = torch.randn(d, d, generator=g, dtype=D64) * scale
    return a @ a.T + 0.01 * scale**2 * torch.eye(d, dtype=D64)


def sample(m, s, n, g):
    return m + torch.randn(n, m.shape[0], generator=g, dtype=D64) @ torch.linalg.cholesky(s).T


def check_mean(samples, value, k=5.0):
    """Every entry of ``value`` within k standard errors of the sample mean (plus a tiny slack)."""
    est = samples.mean(0)
    se = samples.std(0) / math.sqrt(samples.shape[0])
    assert torch.all((est - value).abs() <= k * se + 1e-9), (est, value, se)


def check_cov(a, b, value, k=5.0):
    """``cov(a, b)`` [p, q] from samples against ``value``, within k standard errors."""
    prod = (a - a.mean(0))[:, :, None] * (b - b.mean(0))[:, None, :]
    check_mean(prod.reshape(a.shape[0], -1), value.reshape(-1), k)


def test_feature_moments_match_monte_carlo():
    g = gen(1)
    spec = CARTPOLE_SPEC
    m = torch.tensor([0.3, 2.0, -0.5, 1.0], dtype=D64)
    s = random_cov(4, 0.4, g)
    x = sample(m, s, N_MC, g)
    f = spec.features(x)
    mf, sf, cxf = mm.feature_moments(spec, m, s)
    check_mean(f, mf)
    check_cov(f, f, sf)
    check_cov(x, f, cxf)


def test_feature_moments_two_correlated_angles():
    from mcpilco.spec import StateSpec

    spec = StateSpec(names=("a", "b", "v"), angles=(0, 1))
    g = gen(2)
    m = torch.tensor([0.5, -2.5, 0.2], dtype=D64)
    s = random_cov(3, 0.6, g)
    x = sample(m, s, N_MC, g)
    mf, sf, cxf = mm.feature_moments(spec, m, s)
    f = spec.features(x)
    check_mean(f, mf)
    check_cov(f, f, sf)
    check_cov(x, f, cxf)


def small_policy(spec=CARTPOLE_SPEC, nb=6, du=1, seed=3):
    p = RBFPolicy(spec, du, u_max=3.0, num_basis=nb, generator=gen(seed), weight_range=1.0)
    with torch.no_grad():
        p.log_lengthscales.copy_(torch.linspace(-0.3, 0.4, spec.feature_dim, dtype=D64))
    return p


@pytest.mark.parametrize("du", [1, 2])
def test_policy_and_squash_moments_match_monte_carlo(du):
    g = gen(4)
    pol = small_policy(du=du)
    F = CARTPOLE_SPEC.feature_dim
    mf = torch.tensor([0.2, -0.1, 0.3, 0.1, 0.9][:F], dtype=D64)
    sf = random_cov(F, 0.3, g)
    f = sample(mf, sf, N_MC, g)
    with torch.no_grad():
        phi = torch.exp(-0.5 * (((f[:, None, :] - pol.centres) / pol.lengthscales) ** 2).sum(-1))
        a = phi @ pol.weights
        pa = mm.policy_moments(pol, mf, sf)
        mu, su, dg = mm.squash_moments(pol.u_max, pa.mean, pa.cov)
    check_mean(a, pa.mean)
    check_cov(a, a, pa.cov)
    check_cov(f, a, sf @ pa.c)
    # the squash on a Gaussian input (its own exact statement), Stein's lemma for cov(a, u)
    ag = sample(pa.mean, pa.cov, N_MC, g)
    ug = pol.u_max * torch.tanh(ag / pol.u_max)
    check_mean(ug, mu)
    check_cov(ug, ug, su)
    check_cov(ag, ug, pa.cov * dg)


def test_squash_wide_input_is_accurate():
    g = gen(5)
    u_max = torch.tensor([2.0], dtype=D64)
    ma, sa = torch.tensor([1.0], dtype=D64), torch.tensor([[9.0]], dtype=D64)
    a = sample(ma, sa, N_MC, g)
    u = u_max * torch.tanh(a / u_max)
    mu, su, _ = mm.squash_moments(u_max, ma, sa)
    check_mean(u, mu)
    check_cov(u, u, su)


def fitted_gp(seed=6, n=40, d=3, b=2):
    g = gen(seed)
    X = torch.rand(n, d, generator=g, dtype=D64) * 4 - 2
    Y = torch.stack([torch.sin(X[:, 0]) + X[:, 1] * X[:, 2], torch.cos(X.sum(-1))], -1)[:, :b]
    Y = Y + 0.05 * torch.randn(Y.shape, generator=g, dtype=D64)
    gp = ExactGP(SEKernel(d, num_outputs=b, lengthscale=1.0), noise_std=0.1).to(D64)
    gp.set_data(X, Y)
    gp.fit(iterations=60, lr=0.05)
    return gp.posterior([torch.arange(n), torch.arange(0, n, 2)][:b])  # unequal kept sets


def test_gp_moments_match_monte_carlo():
    post = fitted_gp()
    g = gen(7)
    mz = torch.tensor([0.3, -0.4, 0.5], dtype=D64)
    sz = random_cov(3, 0.35, g)
    z = sample(mz, sz, N_MC, g)
    mean, var = post.predict(z, include_noise=True)
    y = mean + var.sqrt() * torch.randn(mean.shape, generator=g, dtype=D64)
    mom = mm.gp_moments(post, mz, sz)
    check_mean(y, mom.mean)
    check_cov(y, y, mom.cov)
    check_cov(z, y, sz @ mom.c)


def all_blocks_second_moment(mz, sz, x, beta, lengthscale, s2, kinv=None):
    """E[h h^T] of :func:`mm.se_moments` written plainly: every block ``Q_ab`` (also ``b < a``)
    from the textbook sum of broadcast exponent terms (Deisenroth's PILCO derivation)."""
    d = mz.shape[-1]
    lam = lengthscale.square()
    nu = x - mz
    za = nu / lam[:, None, :]
    logk = torch.log(s2)[:, None] - 0.5 * (nu * za).sum(-1)
    bsz = beta.shape[0]
    e2 = torch.zeros(bsz, bsz, dtype=mz.dtype)
    for a in range(bsz):
        for b in range(bsz):
            r = sz @ torch.diag(1 / lam[a] + 1 / lam[b]) + torch.eye(d, dtype=mz.dtype)
            m = torch.linalg.solve(r, sz)
            zij = za[a][:, None, :] + za[b][None, :, :]  # [N, N, D]
            logq = (
                logk[a][:, None]
                + logk[b][None, :]
                + 0.5 * torch.einsum("nmd,de,nme->nm", zij, m, zij)
                - 0.5 * torch.logdet(r)
            )
            q = torch.exp(logq)
            e2[a, b] = beta[a] @ q @ beta[b]
            if kinv is not None and a == b:
                e2[a, b] = e2[a, b] + s2[a] - (kinv[a] * q).sum()
    return e2


@pytest.mark.parametrize("latent", [False, True])
def test_se_moments_pairs_form_equals_all_blocks(latent):
    # se_moments computes only the pairs a <= b, with one batched exponent product; values and
    # gradients must be those of the plain all-blocks form
    g = gen(11)
    bsz, n, d = 3, 7, 4
    leaf = [
        torch.randn(d, generator=g, dtype=D64) * 0.3,
        torch.rand(bsz, n, d, generator=g, dtype=D64) * 2 - 1,
        torch.randn(bsz, n, generator=g, dtype=D64),
        0.5 + torch.rand(bsz, d, generator=g, dtype=D64),
        0.5 + torch.rand(bsz, generator=g, dtype=D64),
    ]
    for t in leaf:
        t.requires_grad_(True)
    mz, x, beta, ls, s2 = leaf
    sz = random_cov(d, 0.3, g)
    kinv = None
    if latent:
        k = torch.randn(bsz, n, n, generator=g, dtype=D64)
        kinv = 0.1 * (k @ k.transpose(-1, -2)) + torch.eye(n, dtype=D64)
    mom = mm.se_moments(mz, sz, x, beta, ls, s2, kinv)
    fast = mom.cov + torch.outer(mom.mean, mom.mean)
    plain = all_blocks_second_moment(mz, sz, x, beta, ls, s2, kinv)
    torch.testing.assert_close(fast, plain, rtol=1e-10, atol=1e-12)
    w = torch.randn(bsz, bsz, generator=g, dtype=D64)
    ga = torch.autograd.grad((w * fast).sum(), leaf)
    gb = torch.autograd.grad((w * plain).sum(), leaf)
    for u, v in zip(ga, gb, strict=True):
        torch.testing.assert_close(u, v, rtol=1e-9, atol=1e-11)


def test_gp_moments_need_se_kernel():
    post = fitted_gp()
    post.kernel = post.kernel + post.kernel
    with pytest.raises(TypeError, match="SEKernel"):
        mm.gp_moments(post, torch.zeros(3, dtype=D64), torch.eye(3, dtype=D64))


def pendulum_model(seed=8):
    g = np.random.default_rng(seed)
    from mcpilco.systems.pendulum import Pendulum

    sysm = Pendulum(dt=0.05, u_max=6.0, noise_std=0.01)
    trajs = []
    for _ in range(2):
        x = sysm.reset(np.zeros(2), g)
        xs, us = [x], []
        for _ in range(40):
            u = g.uniform(-6, 6, size=1)
            us.append(u)
            xs.append(sysm.step(u, g))
        trajs.append((np.array(xs), np.array(us)))
    model = DeltaStateModel(
        PENDULUM_SPEC,
        1,
        0.05,
        make_kernel_factory("se"),
        ModelConfig(kind="delta", kernel="se", fit_iterations=80, fit_lr=0.05),
    )
    model.fit(trajs)
    return model


def test_propagate_matches_monte_carlo_for_a_narrow_state():
    model = pendulum_model()
    pol = small_policy(PENDULUM_SPEC, nb=5)
    g = gen(9)
    m = torch.tensor([0.4, 1.0], dtype=D64)
    s = torch.tensor([[0.02, 0.005], [0.005, 0.05]], dtype=D64)
    x = sample(m, s, N_MC, g)
    with torch.no_grad():
        u = pol(x)
        x1 = model.step(x, u, torch.randn(N_MC, 2, generator=g, dtype=D64))
        st = mm.propagate(model, pol, m, s)
    # The whole step stacks Gaussian approximations (the features sin/cos are not Gaussian),
    # so it is compared with tolerances relative to the spread, not the Monte Carlo error.
    assert abs(float(u.mean() - st.u_mean)) < 0.02 * float(u.std())
    assert abs(float(u.var() / st.u_cov) - 1) < 0.1
    assert torch.all((x1.mean(0) - st.mean).abs() < 0.02 * x1.std(0))
    cov = torch.cov(x1.T)
    assert torch.allclose(cov, st.cov, rtol=0.05, atol=0.02 * float(cov.diagonal().max()))


def test_expected_cost_matches_monte_carlo():
    g = gen(10)
    cost = mm.gaussian_cost(CARTPOLE_SPEC, "cartpole", {"l_theta": 1.0})
    mf = torch.tensor([0.3, 0.0, 0.0, 0.4, -0.8], dtype=D64)
    sf = random_cov(5, 0.3, g)
    f = sample(mf, sf, N_MC, g)
    d = f - cost.target
    c = -torch.expm1(-(d * d * cost.weights).sum(-1))
    check_mean(c[:, None], cost.expected(mf, sf)[None])


def test_gaussian_cost_refuses_the_cartpole_goal_term():
    with pytest.raises(ValueError, match=r"cost\.params\.goal_weight"):
        mm.gaussian_cost(CARTPOLE_SPEC, "cartpole", {"goal_weight": 1.0})


def test_gaussian_cost_is_the_configured_cost_near_the_target():
    cost = mm.gaussian_cost(CARTPOLE_SPEC, "cartpole", {"l_theta": 3.0, "l_p": 1.0})
    from mcpilco.costs import cartpole_cost

    x = torch.tensor([[0.05, math.pi - 0.02, 0.3, -1.0], [0.0, -math.pi + 0.01, 0.0, 0.0]])
    assert torch.allclose(cost(x.double()), cartpole_cost(x.double()), atol=1e-5)
    # zero-variance expectation equals the cost itself
    assert torch.isclose(
        cost.expected_state(x[0].double(), torch.zeros(4, 4, dtype=D64)), cost(x[0].double())
    )
    with pytest.raises(ValueError, match="PILCO supports"):
        mm.gaussian_cost(CARTPOLE_SPEC, "trajectory", {})


def test_initial_moments_of_every_kind():
    g = np.random.default_rng(0)
    for cfg in (
        InitialConfig(kind="gaussian", mean=[1.0, 2.0], std=[0.1, 0.3]),
        InitialConfig(kind="uniform", low=[0.0, -1.0], high=[1.0, 3.0]),
        InitialConfig(
            kind="mixture",
            means=[[-1.0, 0.0], [1.0, 0.5]],
            stds=[[0.1, 0.2], [0.3, 0.1]],
            weights=[1.0, 3.0],
        ),
    ):
        dist = InitialDistribution.from_config(cfg, 2)
        m, s = mm.initial_moments(dist)
        x = torch.as_tensor(np.stack([dist.sample_np(g) for _ in range(40000)]))
        check_mean(x, m)
        check_cov(x, x, s)


def test_expected_cost_gradient_matches_finite_differences():
    model = pendulum_model()
    pol = small_policy(PENDULUM_SPEC, nb=3)
    cost = mm.gaussian_cost(PENDULUM_SPEC, "pendulum", {"l_theta": 2.0})
    m0 = torch.tensor([0.1, 0.0], dtype=D64)
    s0 = torch.diag(torch.tensor([0.01, 0.01], dtype=D64))

    def j(centres, log_l, weights):
        with torch.no_grad():
            pol.centres.copy_(centres)
            pol.log_lengthscales.copy_(log_l)
            pol.weights.copy_(weights)
        return total(pol)

    def total(p):
        ms, ss = mm.rollout_moments(model, p, m0, s0, 3)
        return sum(cost.expected_state(ms[t], ss[t]) for t in range(4))

    params = [
        pol.centres.detach().clone(),
        pol.log_lengthscales.detach().clone(),
        pol.weights.detach().clone(),
    ]
    grads = torch.autograd.grad(total(pol), [pol.centres, pol.log_lengthscales, pol.weights])
    h = 1e-6
    for k, p in enumerate(params):
        for idx in np.ndindex(*p.shape):
            up = [q.clone() for q in params]
            dn = [q.clone() for q in params]
            up[k][idx] += h
            dn[k][idx] -= h
            fd = float((j(*up) - j(*dn)).detach()) / (2 * h)
            assert abs(fd - float(grads[k][idx])) <= 1e-6 + 1e-4 * abs(fd), (k, idx)


def test_cartpole_tip_cost_is_the_pole_tip_distance_and_its_expectation():
    from mcpilco.costs import cartpole_tip_cost

    cost = mm.gaussian_cost(CARTPOLE_SPEC, "cartpole-tip", {"width": 0.25, "length": 0.5})
    g = gen(11)
    x = torch.randn(500, 4, generator=g, dtype=D64) * 2.0
    assert torch.allclose(cost(x), cartpole_tip_cost(x), atol=1e-14)
    # the geometry: tip at (p + l sin theta, -l cos theta), target (0, l)
    up = torch.tensor([[0.0, math.pi, 0.0, 0.0]], dtype=D64)
    assert float(cartpole_tip_cost(up)) < 1e-30
    side = torch.tensor([[0.5, math.pi / 2, 0.0, 0.0]], dtype=D64)  # tip at (1, 0): d^2 = 1.25
    assert math.isclose(float(cartpole_tip_cost(side)), 1 - math.exp(-1.25 / 0.125), rel_tol=1e-12)
    # exact for Gaussian features (the coupled weight matrix), as Monte Carlo gives it
    mf = torch.tensor([0.3, 0.0, 0.0, 0.4, -0.8], dtype=D64)
    sf = random_cov(5, 0.3, g)
    f = sample(mf, sf, N_MC, g)
    d = f - cost.target
    c = -torch.expm1(-((d @ cost.weights) * d).sum(-1))
    check_mean(c[:, None], cost.expected(mf, sf)[None])
    with pytest.raises(ValueError, match="must be > 0"):
        cartpole_tip_cost(up, width=0.0)
