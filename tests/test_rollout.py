"""The fused rollout time step (:class:`mcpilco.rollout.FusedStep`) against calling the policy and
the model separately: same states, inputs and policy gradients."""

import numpy as np
import pytest
import torch

from mcpilco.config import ModelConfig
from mcpilco.models import DeltaStateModel, SpeedIntegrationModel, make_kernel_factory
from mcpilco.policies import RBFPolicy
from mcpilco.policies.exploration import RandomPolicy
from mcpilco.rollout import FusedStep, rollout
from mcpilco.spec import StateSpec
from mcpilco.systems import make_system, run_episode

CARTPOLE = StateSpec(
    ("p", "theta", "dp", "dtheta"), angles=(1,), positions=(0, 1), velocities=(2, 3)
)
# The same states seen as plain positions and velocities (no sin/cos features), and a state
# order that is not positions-then-velocities.
NO_ANGLES = StateSpec(("p", "theta", "dp", "dtheta"), positions=(0, 1), velocities=(2, 3))
SHUFFLED = StateSpec(
    ("dtheta", "p", "theta", "dp"), angles=(2,), positions=(1, 2), velocities=(3, 0)
)


def _data(order=(0, 1, 2, 3), du=1):
    rng = np.random.default_rng(3)
    if du > 1:  # smooth random trajectories: the GP does not care about the physics
        return [
            (np.cumsum(0.1 * rng.standard_normal((26, 4)), 0), rng.uniform(-1, 1, (25, du)))
            for _ in range(2)
        ]
    system = make_system("cartpole")
    trajs = [run_episode(system, RandomPolicy(system.u_max, rng), 25, rng) for _ in range(2)]
    return [(t.states[:, list(order)], t.inputs) for t in trajs]


class _Features:
    """Semi-parametric regressors of the cart-pole's GP inputs [p, dp, dtheta, sin, cos, u]."""

    num_features = 3

    def __call__(self, z):
        return torch.stack([z[..., 5] * z[..., 4], z[..., 2] * z[..., 3], z[..., 3]], -1)


def _setup(model_cls, spec, kernel, dtype, order=(0, 1, 2, 3), du=1):
    features = _Features() if kernel == "se+features" else None
    model = model_cls(
        spec,
        du,
        0.05,
        make_kernel_factory(kernel, features=features),
        ModelConfig(fit_iterations=30, fit_lr=0.05, sod=False),
        dtype=dtype,
    )
    model.fit(_data(order, du))
    g = torch.Generator().manual_seed(1)
    policy = RBFPolicy(spec, du, 10.0, num_basis=30, generator=g, dtype=dtype)
    return model, policy


def _run(model, policy, fused, dtype, dropout, sample):
    g = torch.Generator().manual_seed(7)
    x0 = 0.1 * torch.randn(40, 4, generator=g, dtype=dtype)
    policy.zero_grad()
    # kernel="torch": these tests are about the torch path's FusedStep (the compiled rollout
    # kernel is checked against it in tests/test_rollout_kernel.py)
    states, inputs = rollout(
        model, policy, x0, 12, g, dropout=dropout, sample=sample, fused=fused, kernel="torch"
    )
    # A cost on states and inputs, so that gradients enter through both outputs of a step.
    (states.square().sum() + 0.1 * inputs.square().sum()).backward()
    grads = [p.grad.clone() for p in policy.parameters()]
    return [states.detach(), inputs.detach(), *grads]


@pytest.mark.parametrize(
    "model_cls, spec, kernel, order, du",
    [
        (SpeedIntegrationModel, CARTPOLE, "se+poly", (0, 1, 2, 3), 1),
        (SpeedIntegrationModel, SHUFFLED, "se", (3, 0, 1, 2), 1),
        (DeltaStateModel, NO_ANGLES, "poly", (0, 1, 2, 3), 1),
        (SpeedIntegrationModel, CARTPOLE, "se+poly", (0, 1, 2, 3), 2),
        (SpeedIntegrationModel, CARTPOLE, "se+features", (0, 1, 2, 3), 1),
    ],
)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("dropout, sample", [(0.25, True), (0.0, True), (0.0, False)])
def test_fused_step_equals_separate_calls(
    model_cls, spec, kernel, order, du, dtype, dropout, sample
):
    model, policy = _setup(model_cls, spec, kernel, dtype, order, du)
    assert FusedStep.build(model, policy, dtype) is not None
    fused = _run(model, policy, True, dtype, dropout, sample)
    plain = _run(model, policy, False, dtype, dropout, sample)
    # float32: the paths round differently (x A^T + d B^T against q + dt (dq + d/2)), and the
    # sampled rollout amplifies that over the steps (up to about 6e-4 seen here)
    tol = {"rtol": 1e-9, "atol": 1e-10} if dtype == torch.float64 else {"rtol": 1e-2, "atol": 2e-3}
    for a, b in zip(fused, plain):
        torch.testing.assert_close(a, b, **tol)


def test_fused_step_only_where_it_applies():
    model, policy = _setup(SpeedIntegrationModel, CARTPOLE, "se+poly", torch.float64)
    assert FusedStep.build(model, policy, torch.float32) is None  # particles of another dtype
    model.posterior.fused = False
    assert FusedStep.build(model, policy, torch.float64) is None
    model.posterior.fused = True
    other = RBFPolicy(NO_ANGLES, 1, 10.0, num_basis=30)  # features differ from the model's
    assert FusedStep.build(model, other, torch.float64) is None


def test_output_bound_keeps_a_diverging_model_finite():
    """Off its data the polynomial kernel's quadratic growth, fed back through speed
    integration, drives particles to infinity (the failure of a real benchmark run); the bound
    on the sampled outputs keeps states and gradients finite, fused and separate alike, and
    leaves a rollout near the data unchanged."""
    model, policy = _setup(SpeedIntegrationModel, CARTPOLE, "se+poly", torch.float64)
    lo, hi = model.output_bounds
    y_lo, y_hi = model.Y.amin(0), model.Y.amax(0)
    torch.testing.assert_close(hi - y_hi, 10 * (y_hi - y_lo))
    torch.testing.assert_close(y_lo - lo, 10 * (y_hi - y_lo))
    near = _run(model, policy, True, torch.float64, 0.25, True)

    def far(fused):
        g = torch.Generator().manual_seed(7)
        x0 = 3 * torch.randn(40, 4, generator=g, dtype=torch.float64)
        policy.zero_grad()
        states, inputs = rollout(model, policy, x0, 40, g, fused=fused, kernel="torch")
        states.square().mean().backward()
        return [states.detach(), inputs.detach(), *(p.grad.clone() for p in policy.parameters())]

    bounded = far(True)
    assert all(torch.isfinite(t).all() for t in bounded)
    for a, b in zip(bounded, far(False)):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)
    assert 0 < model.beyond_bounds(bounded[0], bounded[1]) < 40 * 40

    model.settings = ModelConfig(fit_iterations=30, fit_lr=0.05, sod=False, output_bound=0)
    model.load_state_dict(model.state_dict())
    assert model.output_bounds is None
    assert not torch.isfinite(far(False)[0]).all()
    for a, b in zip(near, _run(model, policy, True, torch.float64, 0.25, True)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert model.beyond_bounds(bounded[0], bounded[1]) == 0


def test_output_bound_leaves_a_constant_output_unbounded():
    # a state component that never changed in the data: its GP may still predict noise there
    rng = np.random.default_rng(0)
    states = np.stack([np.cumsum(rng.standard_normal(11)), np.ones(11)], 1)
    spec = StateSpec(("q", "c"), positions=(0,), velocities=(1,))
    model = DeltaStateModel(
        spec, 1, 0.1, make_kernel_factory("se"), ModelConfig(fit_iterations=5, sod=False)
    )
    model.fit([(states, rng.standard_normal((10, 1)))])
    lo, hi = model.output_bounds
    assert torch.isfinite(lo[0]) and torch.isfinite(hi[0])
    assert lo[1] == -torch.inf and hi[1] == torch.inf
