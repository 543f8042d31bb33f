"""Tests of the RBF policy and the exploration policies."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mcpilco.policies import RandomPolicy, RBFPolicy, SinusoidPolicy, default_centre_range
from mcpilco.spec import StateSpec
from mcpilco.systems import CARTPOLE_SPEC, CartPole, run_episode


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _policy(seed=0, **kwargs):
    kwargs.setdefault("num_basis", 50)
    return RBFPolicy(CARTPOLE_SPEC, 1, 10.0, generator=_gen(seed), **kwargs)


def _reference_forward(policy, x):
    """Direct (non-matmul) evaluation of the documented formula."""
    f = CARTPOLE_SPEC.features(x)
    d = (f[..., None, :] - policy.centres) / policy.lengthscales
    phi = torch.exp(-0.5 * (d * d).sum(-1))
    return policy.u_max * torch.tanh(phi @ policy.weights / policy.u_max)


def test_shapes_bounds_and_formula():
    policy = _policy(weight_range=5.0)  # large weights: outputs saturate
    x = torch.randn(7, 400, 4, generator=_gen(1), dtype=torch.float64) * 2
    u = policy(x)
    assert u.shape == (7, 400, 1) and u.dtype == torch.float64
    assert torch.all(u.abs() <= 10.0)
    assert u.abs().max() > 5.0
    torch.testing.assert_close(u, _reference_forward(policy, x), rtol=1e-12, atol=1e-12)
    assert policy(x[0, 0]).shape == (1,)
    assert policy.basis(x).shape == (7, 400, 50)


def test_multi_input_and_u_max_vector():
    spec = StateSpec(
        names=("a", "b", "da", "db"), angles=(0, 1), positions=(0, 1), velocities=(2, 3)
    )
    policy = RBFPolicy(spec, 2, [1.0, 3.0], num_basis=20, generator=_gen(), weight_range=50.0)
    u = policy(torch.randn(1000, 4, generator=_gen(3), dtype=torch.float64))
    assert u.shape == (1000, 2)
    assert u[:, 0].abs().max() <= 1.0 and u[:, 1].abs().max() <= 3.0
    assert u[:, 1].abs().max() > 1.0


def test_initialisation_ranges_and_determinism():
    policy = _policy(num_basis=2000)
    ranges = torch.tensor(default_centre_range(CARTPOLE_SPEC), dtype=torch.float64)
    # features: p, dp, dtheta, sin, cos -> velocities get 2, others 1
    torch.testing.assert_close(ranges, torch.tensor([1.0, 2.0, 2.0, 1.0, 1.0], dtype=torch.float64))
    c = policy.centres.detach()
    assert torch.all(c.abs() <= ranges)
    assert torch.all(c.abs().amax(0) > 0.95 * ranges)
    assert torch.all(policy.weights.abs() <= 0.1 * 10.0)
    torch.testing.assert_close(policy.lengthscales, torch.ones(5, dtype=torch.float64))
    a, b = _policy(seed=4), _policy(seed=4)
    for pa, pb in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(pa, pb, rtol=0, atol=0)
    assert not torch.equal(_policy(seed=5).centres, a.centres)
    p2 = _policy(lengthscale_init=[1.0, 2.0, 3.0, 4.0, 5.0], centre_range=0.5)
    torch.testing.assert_close(
        p2.lengthscales, torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0], dtype=torch.float64)
    )
    assert p2.centres.abs().max() <= 0.5
    with pytest.raises(ValueError, match="centre_range"):
        _policy(centre_range=[1.0, 2.0])


def test_reinitialize():
    policy = _policy()
    with torch.no_grad():
        policy.log_lengthscales.fill_(3.0)
    old = policy.centres.detach().clone()
    policy.reinitialize(_gen(9))
    assert not torch.equal(policy.centres, old)
    torch.testing.assert_close(policy.lengthscales, torch.ones(5, dtype=torch.float64))
    ref = _policy(seed=9)
    torch.testing.assert_close(policy.centres, ref.centres, rtol=0, atol=0)


def test_dropout_mask_statistics():
    policy = _policy(num_basis=200)
    p = 0.25
    mask = policy.sample_dropout_mask((400,), p, _gen(2))
    assert mask.shape == (400, 200) and mask.dtype == torch.float64
    values = torch.unique(mask)
    torch.testing.assert_close(values, torch.tensor([0.0, 1 / 0.75], dtype=torch.float64))
    keep = (mask > 0).double().mean().item()
    assert keep == pytest.approx(0.75, abs=0.01)
    assert mask.mean().item() == pytest.approx(1.0, abs=0.015)
    torch.testing.assert_close(
        policy.sample_dropout_mask((3, 2), 0.0, _gen()), torch.ones(3, 2, 200, dtype=torch.float64)
    )
    torch.testing.assert_close(
        policy.sample_dropout_mask((5,), p, _gen(7)), policy.sample_dropout_mask((5,), p, _gen(7))
    )
    with pytest.raises(ValueError):
        policy.sample_dropout_mask((5,), 1.0, _gen())


def test_dropout_mask_applied_only_when_passed():
    policy = _policy(weight_range=1.0)
    x = torch.randn(400, 4, generator=_gen(3), dtype=torch.float64)
    mask = policy.sample_dropout_mask((400,), 0.5, _gen(4))
    u_drop = policy(x, dropout_mask=mask)
    phi = policy.basis(x) * mask
    expected = policy.u_max * torch.tanh(phi @ policy.weights / policy.u_max)
    torch.testing.assert_close(u_drop, expected)
    assert not torch.allclose(u_drop, policy(x))
    # boolean mask: keep/zero without rescaling
    bmask = mask > 0
    phi_b = policy.basis(x) * bmask
    torch.testing.assert_close(
        policy(x, dropout_mask=bmask),
        policy.u_max * torch.tanh(phi_b @ policy.weights / policy.u_max),
    )
    # a mask shared across particles broadcasts
    assert policy(x, dropout_mask=mask[0]).shape == (400, 1)


def test_act_never_applies_dropout_and_has_no_grad():
    policy = _policy(weight_range=1.0)
    policy.train()
    x = np.random.default_rng(0).normal(size=(30, 4))
    u = policy.act(x)
    assert isinstance(u, np.ndarray) and u.shape == (30, 1) and u.dtype == np.float64
    expected = policy(torch.as_tensor(x)).detach().numpy()
    np.testing.assert_array_equal(u, expected)
    np.testing.assert_array_equal(policy.act(x), u)  # deterministic: no random mask
    assert policy.act(x[0]).shape == (1,)
    # usable on a system through run_episode
    traj = run_episode(CartPole(), policy.controller(), 10, np.random.default_rng(0))
    assert np.all(np.abs(traj.inputs) <= 10.0)


def test_gradient_reaches_all_parameters():
    policy = _policy(weight_range=1.0)
    x = torch.randn(100, 4, generator=_gen(5), dtype=torch.float64)
    mask = policy.sample_dropout_mask((100,), 0.25, _gen(6))
    (policy(x, dropout_mask=mask) ** 2).sum().backward()
    for name, param in policy.named_parameters():
        assert param.grad is not None, name
        assert torch.all(torch.isfinite(param.grad)), name
        assert param.grad.abs().sum() > 0, name
    assert {n for n, _ in policy.named_parameters()} == {"centres", "log_lengthscales", "weights"}


def test_gradcheck_small():
    policy = RBFPolicy(CARTPOLE_SPEC, 1, 2.0, num_basis=5, generator=_gen(), weight_range=1.0)
    x = torch.randn(3, 4, generator=_gen(1), dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda y: policy(y), (x,))


def test_float32_and_state_dict_roundtrip():
    p32 = _policy(dtype=torch.float32)
    assert p32(torch.zeros(3, 4)).dtype == torch.float32
    assert p32.act(np.zeros(4)).dtype == np.float64
    a, b = _policy(seed=1), _policy(seed=2)
    b.load_state_dict(a.state_dict())
    x = torch.randn(5, 4, generator=_gen(), dtype=torch.float64)
    torch.testing.assert_close(a(x), b(x), rtol=0, atol=0)


def test_export_contents():
    policy = _policy()
    e = policy.export()
    assert e["kind"] == "rbf"
    assert StateSpec.from_dict(e["spec"]) == CARTPOLE_SPEC
    assert e["feature_names"] == ["p", "dp", "dtheta", "sin(theta)", "cos(theta)"]
    assert e["centres"].shape == (50, 5) and e["weights"].shape == (50, 1)
    assert e["lengthscales"].shape == (5,) and e["u_max"].shape == (1,)
    assert all(e[k].dtype == np.float64 for k in ("centres", "weights", "lengthscales", "u_max"))


def test_random_policy():
    rng = np.random.default_rng(0)
    policy = RandomPolicy(np.array([10.0, 2.0]), rng)
    u = np.stack([policy(np.zeros(4), t) for t in range(5000)])
    assert u.shape == (5000, 2)
    assert np.all(np.abs(u) <= [10.0, 2.0])
    np.testing.assert_allclose(u.std(0), np.array([10.0, 2.0]) / np.sqrt(3), rtol=0.05)
    assert len(np.unique(u[:, 0])) == 5000
    assert RandomPolicy(10.0, rng)(np.zeros(4), 0).shape == (1,)
    a = [RandomPolicy(1.0, np.random.default_rng(3))(None, t) for t in range(3)]
    b = [RandomPolicy(1.0, np.random.default_rng(3))(None, t) for t in range(3)]
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError):
        RandomPolicy(-1.0, rng)


def test_sinusoid_policy():
    dt = 1 / 30
    policy = SinusoidPolicy(1.0, dt, np.random.default_rng(0), num_sines=10, f_min=0.1, f_max=2.0)
    assert policy.frequencies.shape == (10, 1)
    assert np.all((policy.frequencies >= 0.1) & (policy.frequencies <= 2.0))
    u = np.stack([policy(np.zeros(4), t) for t in range(3000)])
    assert u.shape == (3000, 1)
    assert np.all(np.abs(u) <= 1.0)
    # reproducible, open loop, evaluated at time t * dt
    np.testing.assert_array_equal(policy(np.ones(4), 17), u[17])
    t = 17 * dt
    manual = np.sin(2 * np.pi * policy.frequencies[:, 0] * t + policy.phases[:, 0]).sum() / 10
    assert u[17, 0] == pytest.approx(manual)
    # smooth: bounded by the derivative bound 2 pi f_max * A
    assert np.max(np.abs(np.diff(u[:, 0]))) <= 2 * np.pi * 2.0 * dt + 1e-12
    # spectrum content within the band: no energy far above f_max
    spec = np.abs(np.fft.rfft(u[:, 0]))
    freqs = np.fft.rfftfreq(3000, dt)
    assert spec[freqs > 4.0].max() < 0.05 * spec.max()
    two = SinusoidPolicy(np.array([1.0, 2.0]), dt, np.random.default_rng(1))
    assert two(None, 3).shape == (2,)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("masked", ["none", "float", "bool"])
@pytest.mark.parametrize("far", [False, True])
def test_fused_forward_and_backward_equal_plain_autograd(dtype, masked, far):
    """``far``: half the states so far from every centre that their exponents lie below
    ``exp``'s underflow bound, which the fused path clamps (``mcpilco.numerics``)."""
    from mcpilco.spec import StateSpec

    spec = StateSpec(
        ("p", "theta", "dp", "dtheta"), angles=(1,), positions=(0, 1), velocities=(2, 3)
    )
    g = torch.Generator().manual_seed(3)
    pol = RBFPolicy(
        spec, 2, u_max=[10.0, 3.0], num_basis=30, generator=g, dtype=dtype, weight_range=2.0
    )
    x = torch.randn(50, 4, generator=g, dtype=dtype)
    if far:
        x[::2, 2:] *= 100.0
    x.requires_grad_()
    mask = pol.sample_dropout_mask((50,), 0.25, g) if masked != "none" else None
    w = torch.randn(50, 2, generator=g, dtype=dtype)
    grads = []
    for fn in (pol.forward, pol.forward_reference):
        if masked == "bool" and fn == pol.forward:
            out = fn(x, mask > 0, 4.0 / 3.0)  # keep mask + inverted-dropout scale, as rollouts do
        else:
            out = fn(x, mask)
        params = [x, *pol.parameters()]
        grads.append((out, torch.autograd.grad((out * w).sum(), params)))
    tol = {"rtol": 1e-10, "atol": 1e-12} if dtype == torch.float64 else {"rtol": 1e-4, "atol": 1e-5}
    torch.testing.assert_close(grads[0][0], grads[1][0], **tol)
    for a, b in zip(grads[0][1], grads[1][1]):
        torch.testing.assert_close(a, b, **tol)


def test_mlp_policy_batched_flat_and_bounded():
    from mcpilco.policies.mlp import MLPPolicy

    g = torch.Generator().manual_seed(0)
    pol = MLPPolicy(CARTPOLE_SPEC, 1, 10.0, g, hidden=6, input_scale=[5, 5, 10, 1, 1])
    theta = pol.flatten()
    assert theta.shape == (pol.num_parameters,) == (6 * 6 + 1 * 7,)
    assert float(theta.abs().max()) <= 5.0  # drawn from [-weight_range, weight_range]
    others = [MLPPolicy(CARTPOLE_SPEC, 1, 10.0, torch.Generator().manual_seed(k), hidden=6,
                        input_scale=[5, 5, 10, 1, 1]) for k in (1, 2)]  # fmt: skip
    thetas = torch.stack([theta] + [p.flatten() for p in others])
    x = torch.randn(3, 7, 4, generator=g, dtype=torch.float64) * 3
    u = pol.batched(thetas, x)
    for k, p in enumerate([pol, *others]):
        torch.testing.assert_close(u[k], p(x[k]), rtol=1e-12, atol=1e-12)
    assert float(u.abs().max()) <= 10.0
    pol.load_vector(thetas[2])
    torch.testing.assert_close(pol(x[0]), others[1](x[0]))
    pol(x[0]).sum().backward()  # differentiable for MC-PILCO's Adam
    assert pol.w1.grad is not None and bool(torch.isfinite(pol.w1.grad).all())
    with pytest.raises(ValueError, match="input_scale: expected 5 positive values"):
        MLPPolicy(CARTPOLE_SPEC, 1, 10.0, g, input_scale=[1.0, 2.0])


def test_blackdrops_refuses_a_policy_it_cannot_search(tmp_path, monkeypatch):
    from mcpilco import config
    from mcpilco.algorithms import make_algorithm
    from mcpilco.runs import RunDir

    (tmp_path / "bd_policies_lin.py").write_text(
        "import torch\n"
        "class Lin(torch.nn.Module):\n"
        "    def __init__(self, spec, du, u_max, generator, dtype):\n"
        "        super().__init__()\n"
        "        self.w = torch.nn.Parameter(torch.zeros(du, spec.dim, dtype=dtype))\n"
        "    def forward(self, x):\n"
        "        return torch.tanh(x @ self.w.t())\n"
        "    def reinitialize(self, generator):\n"
        "        pass\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    plain = config.load("cartpole-blackdrops", {"policy": {"name": "bd_policies_lin:Lin"}})
    with pytest.raises(config.ConfigError, match="lacks flatten, load_vector, batched"):
        make_algorithm(plain, RunDir.create(tmp_path / "r", config.to_toml(plain)))
    native = config.load("cartpole-blackdrops-native")  # the MLP has them
    make_algorithm(native, RunDir.create(tmp_path / "n", config.to_toml(native)))
