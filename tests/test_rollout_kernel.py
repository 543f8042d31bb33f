"""The compiled whole-rollout kernel (:mod:`mcpilco.rollout_kernel`) against the torch paths
(:class:`mcpilco.rollout.FusedStep` and separate policy and model calls): the same states,
inputs and gradients (policy parameters and initial states), over the kernels, models, state
layouts, dropout, sampling and output bounds it covers; where it does not apply the torch path
runs; ``optim.kernel`` chooses."""

import functools

import numpy as np
import pytest
import torch

from mcpilco import config
from mcpilco.config import ConfigError, ModelConfig, OptimConfig
from mcpilco.gp.features import make_feature_map
from mcpilco.models import DeltaStateModel, SpeedIntegrationModel, make_kernel_factory
from mcpilco.optimize import optimize_policy
from mcpilco.policies import RBFPolicy
from mcpilco.rollout import FusedStep, rollout
from mcpilco.rollout_kernel import RolloutKernel, available, check_kernel
from mcpilco.spec import StateSpec
from mcpilco.systems import FURUTA_SPEC

pytestmark = pytest.mark.skipif(not available(), reason="numba cannot be imported")

CARTPOLE = StateSpec(
    ("p", "theta", "dp", "dtheta"), angles=(1,), positions=(0, 1), velocities=(2, 3)
)
NO_ANGLES = StateSpec(("p", "theta", "dp", "dtheta"), positions=(0, 1), velocities=(2, 3))
SHUFFLED = StateSpec(
    ("dtheta", "p", "theta", "dp"), angles=(2,), positions=(1, 2), velocities=(3, 0)
)
M, T = 16, 5

# (model class, state spec, GP kernel, inputs, output bound)
CASES = {
    "speed-se+poly": (SpeedIntegrationModel, CARTPOLE, "se+poly", 1, 10.0),
    "speed-se-shuffled": (SpeedIntegrationModel, SHUFFLED, "se", 1, 10.0),
    "delta-poly-no-angles": (DeltaStateModel, NO_ANGLES, "poly", 1, 10.0),
    "speed-se+poly-2-inputs-unbounded": (SpeedIntegrationModel, CARTPOLE, "se+poly", 2, 0.0),
    "delta-se-angles-unbounded": (DeltaStateModel, CARTPOLE, "se", 1, 0.0),
    # the semi-parametric kernel: SE + a linear kernel on a feature map (kernel:map)
    "speed-se+furuta-features": (SpeedIntegrationModel, FURUTA_SPEC, "se+features:furuta", 1, 10.0),
    "speed-se+cartpole-features": (
        SpeedIntegrationModel,
        CARTPOLE,
        "se+features:cartpole",
        1,
        10.0,
    ),
}
# bounds 2 % of the targets' range beyond it: many samples are clipped
TIGHT = {"speed-se+poly-tight": (SpeedIntegrationModel, CARTPOLE, "se+poly", 1, 0.02)}


@functools.cache
def _setup(case: str, dtype: torch.dtype):
    """A model fitted on 20 points of smooth random trajectories and an RBF policy."""
    model_cls, spec, kernel, du, bound = {**CASES, **TIGHT}[case]
    rng = np.random.default_rng(3)
    data = [
        (np.cumsum(0.2 * rng.standard_normal((11, 4)), 0), rng.uniform(-3, 3, (10, du)))
        for _ in range(2)
    ]
    settings = ModelConfig(fit_iterations=15, fit_lr=0.05, sod=False, output_bound=bound)
    kernel, _, fmap = kernel.partition(":")
    feats = make_feature_map(fmap, spec, du) if fmap else None
    factory = make_kernel_factory(kernel, features=feats)
    model = model_cls(spec, du, 0.05, factory, settings, dtype=dtype)
    model.fit(data)
    g = torch.Generator().manual_seed(1)
    policy = RBFPolicy(spec, du, 3.0, num_basis=12, generator=g, dtype=dtype)
    return model, policy


def _run(model, policy, dtype, dropout, sample, kernel, fused=True, scale=0.5, no_grad=False):
    g = torch.Generator().manual_seed(7)
    x0 = (scale * torch.randn(M, 4, generator=g, dtype=dtype)).requires_grad_(not no_grad)
    policy.zero_grad()
    if no_grad:
        with torch.no_grad():
            states, inputs = rollout(
                model, policy, x0, T, g, dropout=dropout, sample=sample, fused=fused,
                kernel=kernel,
            )  # fmt: skip
        return [states, inputs], None
    states, inputs = rollout(
        model, policy, x0, T, g, dropout=dropout, sample=sample, fused=fused, kernel=kernel
    )
    # gradients enter through states and inputs of every step
    w = torch.linspace(0.5, 1.5, states.shape[-1], dtype=dtype)
    (torch.sin(states * w).sum() + 0.1 * inputs.square().sum()).backward()
    grads = [p.grad.clone() for p in policy.parameters()]
    return [states.detach(), inputs.detach(), x0.grad.clone(), *grads], states.grad_fn.name()


def _close(a, b, rtol):
    for x, y in zip(a, b):
        assert x.shape == y.shape and x.dtype == y.dtype
        scale = float(y.abs().max())
        err = float((x - y).abs().max())
        assert err <= rtol * max(scale, 1e-30), (err, scale)


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize(
    "dropout, sample", [(0.25, True), (0.0, True), (0.25, False), (0.0, False)]
)
def test_kernel_equals_torch_paths(case, dtype, dropout, sample):
    model, policy = _setup(case, dtype)
    step = FusedStep.build(model, policy, dtype)
    assert step is not None
    assert RolloutKernel.reason(model, policy, torch.zeros(1, 4, dtype=dtype), step, None) is None
    got, node = _run(model, policy, dtype, dropout, sample, "numba")
    assert node == "_KernelFnBackward"
    fused, node = _run(model, policy, dtype, dropout, sample, "torch")
    assert node == "StackBackward0"
    plain, _ = _run(model, policy, dtype, dropout, sample, "auto", fused=False)
    # float32: the kernel and torch round the features' models differently, up to 1.6e-4
    # of the largest gradient seen (2e-5 between the two torch paths; float64 agrees to 1e-10)
    f32_tol = 4e-4 if "features" in case else 1e-4
    rtol = 1e-10 if dtype == torch.float64 else f32_tol
    _close(got, fused, rtol)
    _close(got, plain, rtol)
    # without gradients: the same states and inputs
    states, _ = _run(model, policy, dtype, dropout, sample, "numba", no_grad=True)
    _close(states, got[:2], 0.0)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_kernel_clips_diverging_particles_like_torch(dtype):
    """Off the data the samples leave tight output bounds; the kernel clips the same ones
    (and passes no gradient through them) as the torch path."""
    model, policy = _setup("speed-se+poly-tight", dtype)
    got, _ = _run(model, policy, dtype, 0.25, True, "numba", scale=3.0)
    fused, _ = _run(model, policy, dtype, 0.25, True, "torch", scale=3.0)
    assert 0 < model.beyond_bounds(fused[0], fused[1]) < M * T
    _close(got, fused, 1e-10 if dtype == torch.float64 else 1e-4)


def test_kernel_exp_within_an_ulp():
    from mcpilco.rollout_kernel import _exp

    x = np.concatenate(
        [np.linspace(-708.0, 709.0, 3001), -np.geomspace(1e-300, 700, 500), [0.0, -0.0]]
    )
    got = np.array([_exp(float(v)) for v in x])
    ref = np.exp(x)
    ok = ref > 0
    assert np.all(np.abs(got[ok] - ref[ok]) <= 1.02 * np.spacing(ref[ok]))
    assert _exp(710.0) == np.inf and _exp(-710.0) == 0.0 and np.isnan(_exp(np.nan))


def test_kernel_float32_exp_within_an_ulp():
    from mcpilco.rollout_kernel import _exp32

    f32 = np.float32
    x = np.concatenate([np.linspace(-86.6, 88.7, 20001), -np.geomspace(1e-30, 80, 500), [0.0]])
    x = x.astype(f32)
    got = np.array([_exp32(f32(v)) for v in x], dtype=np.float64)
    ref = np.exp(x.astype(np.float64)).astype(f32)  # correctly rounded to float32
    assert np.all(np.abs(got - ref) <= 1.0 * np.spacing(ref))
    assert _exp32(f32(88.8)) == np.inf and _exp32(f32(-90.0)) == 0.0
    assert np.isnan(_exp32(f32(np.nan)))


def test_kernel_applies_only_where_it_covers():
    model, policy = _setup("speed-se+poly", torch.float64)
    x0 = torch.zeros(3, 4, dtype=torch.float64)
    step = FusedStep.build(model, policy, torch.float64)
    assert RolloutKernel.reason(model, policy, x0, step, None) is None
    assert "observe" in RolloutKernel.reason(model, policy, x0, step, lambda t, x: x)
    assert RolloutKernel.reason(model, policy, x0, None, None) is not None
    # a linear kernel on features: the torch path
    spec = CARTPOLE

    class Feats:
        num_features = 2

        def __call__(self, z):
            return torch.stack([z[..., 5] * z[..., 4], z[..., 3]], -1)

    rng = np.random.default_rng(0)
    data = [(np.cumsum(0.2 * rng.standard_normal((11, 4)), 0), rng.uniform(-3, 3, (10, 1)))]
    sp = SpeedIntegrationModel(
        spec, 1, 0.05, make_kernel_factory("se+features", features=Feats()),
        ModelConfig(fit_iterations=3, sod=False),
    )  # fmt: skip
    sp.fit(data)
    step = FusedStep.build(sp, policy, torch.float64)
    assert step is not None and "another form than TrigForm" in RolloutKernel.reason(
        sp, policy, x0, step, None
    )
    states, _ = rollout(sp, policy, x0.requires_grad_(), 3, torch.Generator(), kernel="numba")
    assert states.grad_fn.name() == "StackBackward0"


def test_kernel_option_validated():
    for v in ("auto", "numba", "torch"):
        assert config.load("pendulum", {"optim": {"kernel": v}}).optim.kernel == v
    with pytest.raises(ConfigError, match=r"optim\.kernel: 'fast' is not allowed"):
        config.load("pendulum", {"optim": {"kernel": "fast"}})
    with pytest.raises(ValueError, match="kernel: 'jit' is not allowed"):
        check_kernel("jit", "kernel")
    model, policy = _setup("speed-se+poly", torch.float64)
    with pytest.raises(ValueError, match="kernel"):
        rollout(
            model, policy, torch.zeros(2, 4, dtype=torch.float64), 2, torch.Generator(), kernel="x"
        )


def test_optimisation_same_with_either_kernel():
    from mcpilco.config import InitialConfig
    from mcpilco.distributions import InitialDistribution

    model, _ = _setup("speed-se+poly", torch.float64)
    initial = InitialDistribution.from_config(InitialConfig(std=[0.1] * 4), 4)
    target = torch.tensor([0.0, 3.0, 0.0, 0.0], dtype=torch.float64)

    def cost(states):
        return 1.0 - torch.exp(-0.5 * (states - target).square().sum(-1))

    traces = []
    for kernel in ("numba", "torch"):
        policy = RBFPolicy(
            CARTPOLE, 1, 3.0, num_basis=12, generator=torch.Generator().manual_seed(2)
        )
        cfg = OptimConfig(particles=M, min_steps=2, n_s=2, kernel=kernel)
        res = optimize_policy(
            model, policy, initial, cost, T, cfg, 6, torch.Generator().manual_seed(5)
        )
        traces.append(
            [e["cost"] for e in res.trace] + [float(p.detach().sum()) for p in policy.parameters()]
        )
    np.testing.assert_allclose(traces[0], traces[1], rtol=1e-8, atol=0)


@pytest.mark.skipif(not available(), reason="numba not importable")
def test_kernel_blas_core_reported_after_first_call():
    import subprocess
    import sys

    code = (
        "import torch, mcpilco.rollout_kernel as rk; rk._set_blas_threads(1); print(rk.blas_core())"
    )
    core = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.strip()
    wanted = __import__("os").environ.get("OPENBLAS_CORETYPE")
    assert core not in ("", "None")
    if wanted:  # the environment's choice, which the kernel keeps
        assert core.lower() == wanted.lower()
