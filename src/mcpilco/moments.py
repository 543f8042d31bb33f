"""Analytic moment matching for PILCO: Gaussian state distributions through features, the RBF
policy, the input saturation, SE-kernel GPs and saturating costs.

A state distribution is a Gaussian ``N(m, S)`` (``m [dx]``, ``S [dx, dx]``). One PILCO step maps
it to the next state's Gaussian by matching the first two moments of every intermediate
quantity:

1. :func:`feature_moments`: the features ``f = spec.features(x)`` (non-angle components, then
   ``sin`` and ``cos`` of each angle). Exact mean and covariance of ``f`` and ``cov(x, f)``.
2. :func:`se_moments` with :func:`policy_moments`: the RBF network before the squashing,
   ``a = sum_i w_i phi_i(f)``, is the mean of an SE-kernel GP without variance, so its moments
   under a Gaussian ``f`` are the same closed forms (Deisenroth & Rasmussen, 2011).
3. :func:`squash_moments`: ``u = u_max tanh(a / u_max)``. tanh has no closed-form Gaussian
   moments, so they are computed by Gauss-Hermite quadrature (:data:`GH_NODES` nodes per
   dimension, 2-D product rules for the covariance of two inputs). For the ``sigma / u_max``
   values of policy optimisation its error is far below Monte Carlo error (see
   ``tests/test_moments.py``). ``cov(., u)`` follows from Stein's lemma,
   ``cov(y, g(a)) = cov(y, a) E[g'(a)]``, exact for jointly Gaussian ``(y, a)``.
4. :func:`se_moments`: the GP outputs at a Gaussian input ``z = [f, u]``: predictive mean,
   covariance (latent variance and noise included) and ``cov(z, d)``.
5. :func:`propagate`: the delta-state update ``x' = x + d``.

Cross-covariances are passed on as PILCO does: when ``cov(z, y) = S_z C``, the covariance of an
earlier variable ``x`` with ``y`` is ``cov(x, z) C`` (exact when ``(x, z)`` is jointly Gaussian,
the moment-matching approximation otherwise). Every function is differentiable by autograd.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from mcpilco.costs import COSTS
from mcpilco.distributions import InitialDistribution
from mcpilco.gp.exact import Posterior
from mcpilco.gp.kernels import SEKernel
from mcpilco.spec import StateSpec

GH_NODES = 40
"""Gauss-Hermite nodes per dimension for the moments of the tanh saturation."""


@dataclass
class Moments:
    """Mean ``[d]``, covariance ``[d, d]`` and ``C [p, d]`` with ``cov(input, out) = S_in C``."""

    mean: Tensor
    cov: Tensor
    c: Tensor


def _sym(a: Tensor) -> Tensor:
    return 0.5 * (a + a.transpose(-1, -2))


def initial_moments(
    initial: InitialDistribution, dtype: torch.dtype = torch.float64, device: str = "cpu"
) -> tuple[Tensor, Tensor]:
    """Mean ``[dx]`` and covariance ``[dx, dx]`` of p(x0) (exact for every kind)."""
    a = torch.as_tensor(initial.a, dtype=dtype, device=device)
    b = torch.as_tensor(initial.b, dtype=dtype, device=device)
    if initial.kind == "uniform":
        return 0.5 * (a[0] + b[0]), torch.diag((b[0] - a[0]) ** 2 / 12.0)
    w = torch.as_tensor(initial.weights, dtype=dtype, device=device)
    m = w @ a
    second = torch.einsum("k,ki,kj->ij", w, a, a) + torch.diag(w @ b.square())
    return m, _sym(second - torch.outer(m, m))


def feature_moments(spec: StateSpec, m: Tensor, s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of ``f = spec.features(x)`` for ``x ~ N(m, s)``.

    Uses ``E[sin a] = exp(-v/2) sin mu`` and the product formulas for the covariances of the
    sines and cosines of several (correlated) angles; exact.

    Args:
        spec: State description.
        m: ``[dx]`` mean.
        s: ``[dx, dx]`` covariance.

    Returns:
        ``(mean [F], cov [F, F], cross [dx, F])`` with ``cross = cov(x, f)``.
    """
    if not spec.angles:
        return m, s, s
    ang = list(spec.angles)
    non = [i for i in range(spec.dim) if i not in set(ang)]
    mu, sa = m[ang], s[ang][:, ang]
    e = torch.exp(-0.5 * sa.diagonal())
    esin, ecos = e * torch.sin(mu), e * torch.cos(mu)
    vd = sa.diagonal()
    vsum = vd[:, None] + vd[None, :]
    em = torch.exp(-0.5 * (vsum - 2.0 * sa))  # E-factor of a_i - a_j
    ep = torch.exp(-0.5 * (vsum + 2.0 * sa))  # of a_i + a_j
    dmu, smu = mu[:, None] - mu[None, :], mu[:, None] + mu[None, :]
    ss = 0.5 * (em * torch.cos(dmu) - ep * torch.cos(smu)) - torch.outer(esin, esin)
    cc = 0.5 * (em * torch.cos(dmu) + ep * torch.cos(smu)) - torch.outer(ecos, ecos)
    sc = 0.5 * (ep * torch.sin(smu) + em * torch.sin(dmu)) - torch.outer(esin, ecos)
    trig = torch.cat([torch.cat([ss, sc], 1), torch.cat([sc.T, cc], 1)], 0)
    cross = torch.cat([s[:, non], s[:, ang] * ecos, -s[:, ang] * esin], 1)  # [dx, F]
    nn_ = len(non)
    top = cross[non]  # [nN, F]: cov(x_non, f)
    bottom = torch.cat([top[:, nn_:].T, trig], 1)
    cov = _sym(torch.cat([top, bottom], 0))
    return torch.cat([m[non], esin, ecos]), cov, cross


def se_moments(
    mz: Tensor,
    sz: Tensor,
    x: Tensor,
    beta: Tensor,
    lengthscale: Tensor,
    s2: Tensor,
    kinv: Tensor | None = None,
) -> Moments:
    """Moments of ``B`` SE-kernel GP means (plus their latent variance) at ``z ~ N(mz, sz)``.

    Output ``b`` is ``h_b(z) = sum_i beta[b, i] k_b(x[b, i], z)`` with
    ``k_b(x, z) = s2[b] exp(-0.5 ||(x - z) / lengthscale[b]||^2)``; with ``kinv`` the outputs are
    GPs whose latent variance ``s2[b] - k^T kinv[b] k`` enters the diagonal of the covariance
    (without ``kinv`` they are deterministic, as the RBF policy).

    Args:
        mz: ``[D]`` input mean.
        sz: ``[D, D]`` input covariance.
        x: ``[B, N, D]`` points (training inputs or basis centres).
        beta: ``[B, N]`` weights (``K^-1 y``, or the policy weights).
        lengthscale: ``[B, D]``.
        s2: ``[B]`` signal variances.
        kinv: Optional ``[B, N, N]``.

    Returns:
        :class:`Moments` with ``mean [B]``, ``cov [B, B]`` and ``c [D, B]``
        (``cov(z, h) = sz c``).
    """
    lam = lengthscale.square()  # [B, D]
    il = 1.0 / lam  # (made here, before the first moments, as the gradient's order has it)
    nu = x - mz  # [B, N, D]
    mean, c = _se_first_moments(sz, nu, beta, lam, s2)
    e2, bigq_diag = _se_second_moments(sz, nu, beta, il, s2, kinv is not None)
    if kinv is not None:  # latent variances, from the Q_bb (in the order of b)
        e2 = e2 + torch.diag(s2 - (kinv * bigq_diag).sum((-1, -2)))
    cov = _sym(e2 - torch.outer(mean, mean))
    return Moments(mean, cov, c)


def _se_first_moments(
    sz: Tensor, nu: Tensor, beta: Tensor, lam: Tensor, s2: Tensor
) -> tuple[Tensor, Tensor]:
    """:func:`se_moments`' means ``[B]`` and ``c [D, B]`` from the differences ``nu = x - mz
    [B, N, D]`` and the squared lengthscales ``lam [B, D]``."""
    a = sz + torch.diag_embed(lam)  # [B, D, D]
    la = torch.linalg.cholesky(a)
    t = torch.cholesky_solve(nu.transpose(-1, -2), la)  # [B, D, N]
    quad = (nu * t.transpose(-1, -2)).sum(-1)  # [B, N]
    logdet = 2.0 * torch.log(la.diagonal(dim1=-2, dim2=-1)).sum(-1) - torch.log(lam).sum(-1)
    q = s2[:, None] * torch.exp(-0.5 * (quad + logdet[:, None]))  # [B, N]
    bq = beta * q
    return bq.sum(-1), (t @ bq.unsqueeze(-1)).squeeze(-1).T


def _se_second_moments(
    sz: Tensor, nu: Tensor, beta: Tensor, il: Tensor, s2: Tensor, diagonal: bool
) -> tuple[Tensor, Tensor | None]:
    """:func:`se_moments`' second moments ``E[h_a h_b] = beta_a^T Q_ab beta_b`` ``[B, B]``
    (``il = 1 / lengthscale^2``) and, with ``diagonal``, the blocks ``Q_bb [B, N, N]``."""
    eye = torch.eye(sz.shape[-1], dtype=sz.dtype, device=sz.device)
    # for the pairs a <= b only (Q_ba = Q_ab^T)
    b = beta.shape[0]
    ia, ib = torch.triu_indices(b, b, device=sz.device)  # pairs p = (a, b)
    za = nu * il[:, None, :]  # [B, N, D]
    logk = torch.log(s2)[:, None] - 0.5 * (nu * za).sum(-1)  # [B, N]
    r = sz * (il[ia] + il[ib])[:, None, :] + eye  # [P, D, D]
    mab = _sym(torch.linalg.solve(r, sz.expand_as(r)))  # R^-1 S
    logdet_r = torch.linalg.slogdet(r)[1]  # [P]
    za_a, za_b = za[ia], za[ib]  # [P, N, D]
    am = za_a @ mab  # [P, N, D]: za_a M_ab
    # log Q_ab[n, m] = u_ab[n] + v_ab[m] + za_a[n] M_ab za_b[m]^T, as one product of
    # [za_a M_ab, u, 1] and [za_b, 1, v] (a single pass writes the N x N blocks; summing the
    # terms by broadcasting took five more passes and as many saved tensors)
    u = logk[ia] + 0.5 * (am * za_a).sum(-1) - 0.5 * logdet_r[:, None]  # [P, N]
    v = logk[ib] + 0.5 * ((za_b @ mab) * za_b).sum(-1)
    ones = torch.ones_like(u).unsqueeze(-1)
    left = torch.cat([am, u.unsqueeze(-1), ones], -1)  # [P, N, D + 2]
    right = torch.cat([za_b, ones, v.unsqueeze(-1)], -1)
    bigq = torch.exp(left @ right.transpose(-1, -2))  # [P, N, N]
    e2p = (beta[ia].unsqueeze(1) @ bigq @ beta[ib].unsqueeze(-1)).view(-1)  # [P]
    upper = torch.zeros(b, b, dtype=e2p.dtype, device=e2p.device).index_put((ia, ib), e2p)
    return upper + upper.T - torch.diag(upper.diagonal()), bigq[ia == ib] if diagonal else None


def policy_moments(policy: torch.nn.Module, mf: Tensor, sf: Tensor) -> Moments:
    """Moments of the RBF policy's pre-squash output ``a = phi(f) W`` at ``f ~ N(mf, sf)``.

    Returns:
        :class:`Moments` with ``mean [du]``, ``cov [du, du]``, ``c [F, du]``.
    """
    du = policy.input_dim
    ls = policy.lengthscales.expand(du, -1)
    centres = policy.centres.expand(du, -1, -1)
    ones = torch.ones(du, dtype=mf.dtype, device=mf.device)
    return se_moments(mf, sf, centres, policy.weights.T, ls, ones)


def _gh(dtype: torch.dtype, device: torch.device, n: int = GH_NODES) -> tuple[Tensor, Tensor]:
    x, w = np.polynomial.hermite_e.hermegauss(n)
    w = w / math.sqrt(2.0 * math.pi)
    return torch.as_tensor(x, dtype=dtype, device=device), torch.as_tensor(
        w, dtype=dtype, device=device
    )


def squash_moments(u_max: Tensor, ma: Tensor, sa: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of ``u = u_max tanh(a / u_max)`` for ``a ~ N(ma, sa)`` by Gauss-Hermite quadrature.

    Args:
        u_max: ``[du]`` bounds.
        ma: ``[du]`` mean of ``a``.
        sa: ``[du, du]`` covariance of ``a``.

    Returns:
        ``(mean [du], cov [du, du], dg [du])`` with ``dg = E[g'(a)]``, so that
        ``cov(y, u) = cov(y, a) diag(dg)`` for any ``y`` jointly Gaussian with ``a``.
    """
    xi, w = _gh(ma.dtype, ma.device)
    var = sa.diagonal().clamp_min(1e-300)
    sd = var.sqrt()
    pts = ma[:, None] + sd[:, None] * xi  # [du, n]
    th = torch.tanh(pts / u_max[:, None])
    g = u_max[:, None] * th
    mean = g @ w
    dg = (1.0 - th * th) @ w
    second = torch.diag(g.square() @ w)
    du = ma.shape[0]
    if du > 1:
        # a_l = ma_l + rho_kl xi_i + tau_kl xi_j with rho = S_kl / sd_k, tau^2 = S_ll - rho^2
        rho = sa / sd[:, None]  # [k, l]
        tau = (var[None, :] - rho.square()).clamp_min(1e-300).sqrt()
        al = (
            ma[None, :, None, None]
            + rho[:, :, None, None] * xi[:, None]
            + tau[:, :, None, None] * xi[None, :]
        )  # [k, l, i, j]
        gl = u_max[None, :, None, None] * torch.tanh(al / u_max[None, :, None, None])
        gk = g[:, None, :, None]  # [k, 1, i, 1]
        pair = torch.einsum("klij,i,j->kl", gk * gl, w, w)
        off = ~torch.eye(du, dtype=torch.bool, device=ma.device)
        second = torch.where(off, _sym(pair), second)
    return mean, _sym(second - torch.outer(mean, mean)), dg


def gp_moments(posterior: Posterior, mz: Tensor, sz: Tensor) -> Moments:
    """Moments of the GP predictions (noise included, original units) at ``z ~ N(mz, sz)``.

    Raises:
        TypeError: when the posterior's kernel is not a single :class:`SEKernel`.
    """
    k = posterior.kernel
    if not isinstance(k, SEKernel):
        raise TypeError(f"moment matching needs an SEKernel GP, the model has a {type(k).__name__}")
    dt = mz.dtype
    mom = se_moments(
        mz,
        sz,
        posterior.train_x.to(dt),
        posterior.alpha.to(dt),
        k.lengthscale.to(dt),
        k.outputscale.to(dt),
        posterior.kinv.to(dt),
    )
    ys = posterior.y_std.to(dt)
    mean = posterior.y_mean.to(dt) + ys * mom.mean
    cov = mom.cov * torch.outer(ys, ys) + torch.diag(posterior.noise_var.to(dt) * ys.square())
    return Moments(mean, cov, mom.c * ys)


@dataclass
class StepMoments:
    """One moment-matched step: next state ``N(mean, cov)`` and the input's ``N(u_mean, u_cov)``."""

    mean: Tensor
    cov: Tensor
    u_mean: Tensor
    u_cov: Tensor


def propagate(model, policy: torch.nn.Module, m: Tensor, s: Tensor) -> StepMoments:
    """Moment-matched next state of a delta-state model under the squashed RBF policy.

    Args:
        model: A fitted :class:`~mcpilco.models.dynamics.DeltaStateModel` with an SE kernel.
        policy: :class:`~mcpilco.policies.rbf.RBFPolicy`.
        m: ``[dx]`` state mean.
        s: ``[dx, dx]`` state covariance.
    """
    if model.kind != "delta":
        raise ValueError(f"moment matching supports the delta-state model, not {model.kind!r}")
    mf, sf, cxf = feature_moments(model.spec, m, s)
    pa = policy_moments(policy, mf, sf)
    mu, su, dg = squash_moments(policy.u_max.to(m.dtype), pa.mean, pa.cov)
    cfu = pa.c * dg  # cov(f, u) = sf cfu
    sfu = sf @ cfu
    mz = torch.cat([mf, mu])
    sz = _sym(torch.cat([torch.cat([sf, sfu], 1), torch.cat([sfu.T, su], 1)], 0))
    cxz = torch.cat([cxf, cxf @ cfu], 1)  # cov(x, z)
    pd = gp_moments(model.posterior, mz, sz)
    cxd = cxz @ pd.c  # cov(x, d)
    mean = m + pd.mean
    cov = _sym(s + pd.cov + cxd + cxd.T)
    return StepMoments(mean, cov, mu, su)


def rollout_moments(
    model, policy: torch.nn.Module, m0: Tensor, s0: Tensor, steps: int
) -> tuple[Tensor, Tensor]:
    """Moment-matched state distributions ``means [T+1, dx]``, ``covs [T+1, dx, dx]``."""
    ms, ss = [m0], [s0]
    m, s = m0, s0
    for _ in range(steps):
        st = propagate(model, policy, m, s)
        m, s = st.mean, st.cov
        ms.append(m)
        ss.append(s)
    return torch.stack(ms), torch.stack(ss)


@dataclass
class GaussianCost:
    """Saturating cost on the features: ``c(x) = 1 - exp(-(f - t)^T W (f - t))``.

    ``f = spec.features(x)``; an angle's distance to its target enters through the chord
    ``(sin a - sin t)^2 + (cos a - cos t)^2 = 4 sin^2((a - t) / 2)``, which equals the squared
    angle difference near the target. ``W`` is ``diag(weights)``, or ``weights`` itself when
    it is a matrix (PILCO's pole-tip distance couples the cart position and the angle).

    Attributes:
        spec: State description.
        target: ``[F]`` target features.
        weights: ``[F]`` non-negative weights (``1 / l^2``; 0 ignores a feature), or a
            positive semi-definite ``[F, F]`` matrix.
    """

    spec: StateSpec
    target: Tensor
    weights: Tensor

    def _matrix(self, like: Tensor) -> Tensor:
        w = self.weights.to(dtype=like.dtype, device=like.device)
        return torch.diag(w) if w.dim() == 1 else w

    def __call__(self, x: Tensor) -> Tensor:
        """The cost at states ``[..., dx]`` -> ``[...]`` (for checks and Monte Carlo)."""
        d = self.spec.features(x) - self.target.to(x.dtype)
        return -torch.expm1(-((d @ self._matrix(d)) * d).sum(-1))

    def expected(self, mf: Tensor, sf: Tensor) -> Tensor:
        """``E[c]`` for features ``f ~ N(mf, sf)``: ``1 - |I + 2 S W|^-1/2 exp(-d^T W (I +
        2 S W)^-1 d)`` with ``d = mf - t``."""
        w = self._matrix(mf)
        d = mf - self.target.to(mf.dtype)
        a = torch.eye(mf.shape[0], dtype=mf.dtype, device=mf.device) + 2.0 * sf @ w
        v = torch.linalg.solve(a, d)
        return 1.0 - torch.exp(-0.5 * torch.linalg.slogdet(a)[1] - d @ (w @ v))

    def expected_state(self, m: Tensor, s: Tensor) -> Tensor:
        """``E[c]`` for ``x ~ N(m, s)`` (the features moment-matched first)."""
        mf, sf, _ = feature_moments(self.spec, m, s)
        return self.expected(mf, sf)


def _defaults(name: str, params: dict) -> dict:
    sig = inspect.signature(COSTS[name])
    out = {k: p.default for k, p in sig.parameters.items() if k != "x"}
    out.update(params)
    return out


def gaussian_cost(spec: StateSpec, name: str, params: dict | None = None) -> GaussianCost:
    """The :class:`GaussianCost` PILCO optimises for the registered cost ``name``.

    ``cartpole`` and ``pendulum`` (``|theta| - pi`` on the raw angle) become the chord distance
    of the angle to upright with the same lengthscales; ``saturating`` keeps its target and
    lengthscales, angle components through their chord; ``cartpole-tip`` is exactly a quadratic
    form in ``(p, sin theta, cos theta)`` (:func:`_tip_cost`).

    Raises:
        ValueError: for any other cost (it has no closed-form expectation here).
    """
    p = _defaults(name, dict(params or {})) if name in COSTS else {}
    nf = spec.feature_dim
    non = [i for i in range(spec.dim) if i not in set(spec.angles)]
    k = len(spec.angles)
    target = torch.zeros(nf, dtype=torch.float64)
    weights = torch.zeros(nf, dtype=torch.float64)

    def put(i: int, t: float, ls: float) -> None:
        w = 0.0 if math.isinf(ls) else 1.0 / ls**2
        if i in spec.angles:
            j = spec.angles.index(i)
            target[len(non) + j], target[len(non) + k + j] = math.sin(t), math.cos(t)
            weights[len(non) + j] = weights[len(non) + k + j] = w
        else:
            target[non.index(i)] = t
            weights[non.index(i)] = w

    if name == "cartpole-tip":
        return _tip_cost(spec, float(p["width"]), float(p["length"]))
    if name == "cartpole":
        if float(p["goal_weight"]):
            raise ValueError(
                "cost.params.goal_weight: the cart-pole cost's goal term is a second saturating "
                "term, which PILCO's Gaussian expectation does not cover; leave it at 0"
            )
        put(1, math.pi, float(p["l_theta"]))
        put(0, 0.0, float(p["l_p"]))
    elif name == "pendulum":
        put(0, math.pi, float(p["l_theta"]))
    elif name == "saturating":
        tg = np.broadcast_to(np.asarray(p["target"], dtype=float), (spec.dim,))
        ls = np.broadcast_to(np.asarray(p["lengthscales"], dtype=float), (spec.dim,))
        angles = tuple(int(i) for i in p.get("angles", ()))
        if set(angles) != set(spec.angles):
            raise ValueError(
                f"cost 'saturating': angles {angles} must be the system's angles {spec.angles} "
                "for PILCO (angles enter as sin/cos)"
            )
        for i in range(spec.dim):
            put(i, float(tg[i]), float(ls[i]))
    else:
        raise ValueError(
            f"cost {name!r} has no expectation under a Gaussian state; PILCO supports "
            "'cartpole', 'cartpole-tip', 'pendulum' and 'saturating'"
        )
    return GaussianCost(spec, target, weights)


def _tip_cost(spec: StateSpec, width: float, length: float) -> GaussianCost:
    """:func:`mcpilco.costs.cartpole_tip_cost` as a :class:`GaussianCost`: with features
    ``f = (p, dp, dtheta, sin theta, cos theta)`` the tip's offset from its target is
    ``C (f - t)``, ``C`` picking ``p + l sin theta`` and ``l (cos theta + 1)``, ``t`` at
    ``cos theta = -1``; so ``W = C^T C / (2 width^2)``."""
    if tuple(spec.angles) != (1,) or spec.dim != 4:
        raise ValueError(
            "cost 'cartpole-tip' is written for the cart-pole state [p, theta, dp, dtheta]"
        )
    nf = spec.feature_dim  # non-angles (p, dp, dtheta), then sin theta, cos theta
    p_i, sin_i, cos_i = spec.non_angles.index(0), nf - 2, nf - 1
    c = torch.zeros(2, nf, dtype=torch.float64)
    c[0, p_i], c[0, sin_i], c[1, cos_i] = 1.0, length, length
    target = torch.zeros(nf, dtype=torch.float64)
    target[cos_i] = -1.0
    return GaussianCost(spec, target, c.t() @ c / (2.0 * width**2))
