"""Tests of the cost functions and their registry."""

from __future__ import annotations

import math

import pytest
import torch

from mcpilco.costs import (
    COSTS,
    cartpole_cost,
    furuta_cost,
    make_cost,
    pendulum_cost,
    saturating_cost,
    trajectory_cost,
    wrap_angle,
)


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def test_cartpole_cost_hand_values():
    x = torch.tensor(
        [
            [0.0, math.pi, 0.0, 0.0],  # at the target
            [0.0, 0.0, 0.0, 0.0],  # hanging down
            [0.5, -math.pi, 3.0, 4.0],  # upright via the negative angle, cart off-centre
            [0.0, 3 * math.pi, 0.0, 0.0],  # raw angle: not wrapped
        ],
        dtype=torch.float64,
    )
    c = cartpole_cost(x)
    expected = [
        0.0,
        1 - math.exp(-((math.pi / 3.0) ** 2)),
        1 - math.exp(-(0.5**2)),
        1 - math.exp(-((2 * math.pi / 3.0) ** 2)),
    ]
    torch.testing.assert_close(c, torch.tensor(expected, dtype=torch.float64))
    c2 = cartpole_cost(x, l_theta=1.0, l_p=0.25)
    assert c2[2].item() == pytest.approx(1 - math.exp(-4.0))


def test_cartpole_goal_term_hand_values_and_errors():
    x = torch.tensor(
        [[0.0, math.pi, 0.0, 0.0], [0.05, math.pi - 0.1, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]],
        dtype=torch.float64,
    )
    wide = cartpole_cost(x)
    c = cartpole_cost(x, goal_weight=2.0, goal_theta=0.2, goal_p=0.1)
    goal = 1 - math.exp(-(0.5**2) - 0.5**2)  # the second state, on the goal term
    assert c[1].item() == pytest.approx((wide[1].item() + 2.0 * goal) / 3.0)
    assert c[0].item() == 0.0 and c[2].item() == pytest.approx((wide[2].item() + 2.0) / 3.0, 1e-9)
    torch.testing.assert_close(cartpole_cost(x, goal_weight=0.0, goal_theta=-1.0), wide)
    for field, bad in (("goal_weight", -0.5), ("goal_theta", 0.0), ("goal_p", math.inf)):
        with pytest.raises(ValueError, match=f"cost 'cartpole': {field} = "):
            make_cost("cartpole", **{"goal_weight": 1.0, field: bad})


def test_pendulum_cost_hand_values():
    x = torch.tensor([[math.pi, 1.0], [0.0, 0.0], [-math.pi + 0.3, 0.0]], dtype=torch.float64)
    expected = torch.tensor(
        [0.0, 1 - math.exp(-((math.pi / 2.0) ** 2)), 1 - math.exp(-((0.3 / 2.0) ** 2))],
        dtype=torch.float64,
    )
    torch.testing.assert_close(pendulum_cost(x, l_theta=2.0), expected)


def test_furuta_cost_hand_values():
    x = torch.tensor(
        [
            [0.0, math.pi, 0.0, 5.0],  # upright, arm centred: speeds are free
            [0.0, -math.pi, 0.0, 0.0],  # upright by the other swing
            [1.0, 0.0, 0.0, 0.0],  # hanging, arm turned
            [0.0, 2 * math.pi, 0.0, 0.0],  # hanging again after going on over the top
            [0.0, 3 * math.pi, 0.0, 0.0],  # upright once more: not wrapped, so not free
        ],
        dtype=torch.float64,
    )
    expected = [
        0.0,
        0.0,
        1 - math.exp(-((math.pi / 2.0) ** 2) - 0.25),
        1 - math.exp(-((math.pi / 2.0) ** 2)),
        1 - math.exp(-((2 * math.pi / 2.0) ** 2)),
    ]
    torch.testing.assert_close(furuta_cost(x), torch.tensor(expected, dtype=torch.float64))
    c = make_cost("furuta", l_alpha=1.0, l_theta=0.5)(x)
    assert c[2].item() == pytest.approx(1 - math.exp(-(math.pi**2) - 4.0))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_shapes_and_range(dtype):
    x = torch.randn(60, 400, 4, generator=_gen(), dtype=dtype) * 3
    for cost in (
        cartpole_cost,
        make_cost("saturating", target=[0, math.pi, 0, 0], lengthscales=1.0, angles=[1]),
    ):
        c = cost(x)
        assert c.shape == (60, 400) and c.dtype == dtype
        assert torch.all((c >= 0) & (c <= 1))
    assert pendulum_cost(x[..., :2]).shape == (60, 400)
    assert cartpole_cost(x[0, 0]).shape == ()
    assert cartpole_cost(x.reshape(6, 10, 400, 4)).shape == (6, 10, 400)
    ref = torch.zeros(60, 4, dtype=dtype)
    assert trajectory_cost(x, ref, 1.0).shape == (60, 400)
    assert trajectory_cost(x.reshape(60, 20, 20, 4), ref, 1.0).shape == (60, 20, 20)


def test_saturating_cost_formula_and_inf_lengthscale():
    x = torch.tensor([[1.0, 2.0, 100.0]], dtype=torch.float64)
    target = torch.tensor([0.5, 1.0, 0.0], dtype=torch.float64)
    c = saturating_cost(x, target, [0.5, 2.0, math.inf])
    expected = 1 - math.exp(-(1.0**2) - 0.5**2)
    assert c.item() == pytest.approx(expected, rel=1e-14)


def test_saturating_cost_angle_wrapping():
    target = [math.pi, 0.0]
    ls = [1.0, 1.0]
    a = torch.tensor([[-math.pi + 0.2, 0.0]], dtype=torch.float64)  # 0.2 rad from pi
    b = torch.tensor([[math.pi - 0.1, 0.0]], dtype=torch.float64)  # 0.1 rad from pi
    c_wrapped = saturating_cost(a, target, ls, angles=[0])
    assert c_wrapped.item() == pytest.approx(1 - math.exp(-0.04), rel=1e-10)
    assert saturating_cost(b, target, ls, angles=[0]).item() == pytest.approx(
        1 - math.exp(-0.01), rel=1e-10
    )
    # without wrapping, the distance is 2 pi - 0.2
    assert saturating_cost(a, target, ls).item() == pytest.approx(
        1 - math.exp(-((2 * math.pi - 0.2) ** 2))
    )
    # multiples of 2 pi give identical costs
    many = torch.tensor(
        [[math.pi + 0.3 + 2 * math.pi * k, 0.0] for k in range(-3, 4)], dtype=torch.float64
    )
    c = saturating_cost(many, target, ls, angles=(0,))
    torch.testing.assert_close(c, torch.full_like(c, 1 - math.exp(-0.09)))


def test_wrap_angle_range():
    a = torch.linspace(-20, 20, 1001, dtype=torch.float64)
    w = wrap_angle(a)
    assert torch.all(w > -math.pi) and torch.all(w <= math.pi)
    torch.testing.assert_close(torch.sin(w), torch.sin(a))
    torch.testing.assert_close(torch.cos(w), torch.cos(a))
    assert wrap_angle(torch.tensor(-math.pi, dtype=torch.float64)).item() == pytest.approx(math.pi)


def test_trajectory_cost_per_time_step():
    T, M = 5, 3
    ref = torch.arange(T, dtype=torch.float64)[:, None].repeat(1, 2)
    x = ref[:, None, :].repeat(1, M, 1).clone()
    torch.testing.assert_close(trajectory_cost(x, ref, 1.0), torch.zeros(T, M, dtype=x.dtype))
    x[2, 1, 0] += 0.5
    c = trajectory_cost(x, ref, [0.25, 1.0])
    assert c[2, 1].item() == pytest.approx(1 - math.exp(-4.0))
    assert c.sum().item() == pytest.approx(1 - math.exp(-4.0))
    with pytest.raises(ValueError, match="reference"):
        trajectory_cost(x, ref[:4], 1.0)


def test_costs_are_differentiable():
    x = (torch.randn(10, 7, 4, generator=_gen(1), dtype=torch.float64) * 2).requires_grad_()
    for cost in (
        cartpole_cost,
        make_cost("saturating", target=[0, math.pi, 0, 0], lengthscales=[1, 3, 10, 10], angles=[1]),
        make_cost("trajectory", reference=torch.zeros(10, 4), lengthscales=2.0, angles=[1]),
    ):
        (g,) = torch.autograd.grad(cost(x).mean(), x)
        assert torch.all(torch.isfinite(g)) and g.abs().sum() > 0
    assert torch.autograd.gradcheck(
        lambda y: saturating_cost(y, [0.0, math.pi, 0, 0], [1.0, 3.0, 2.0, 2.0], angles=[1]),
        (x[:2, :2].detach().clone().requires_grad_(),),
    )


def test_registry_and_errors():
    assert set(COSTS) == {
        "saturating",
        "cartpole",
        "cartpole-tip",
        "pendulum",
        "furuta",
        "trajectory",
        "state",
        "planar-tip",
    }
    x = torch.randn(4, 3, 4, generator=_gen(2), dtype=torch.float64)
    torch.testing.assert_close(make_cost("cartpole", l_theta=2.0)(x), cartpole_cost(x, l_theta=2.0))
    torch.testing.assert_close(make_cost("cartpole")(x), cartpole_cost(x))
    with pytest.raises(ValueError, match=r"unknown cost 'foo'.*cartpole.*saturating"):
        make_cost("foo")
    with pytest.raises(ValueError, match=r"'l_x'.*allowed: l_theta, l_p, goal_weight"):
        make_cost("cartpole", l_x=1.0)
    with pytest.raises(ValueError, match="target"):
        make_cost("saturating", lengthscales=1.0)


# -- input terms ------------------------------------------------------------------------------
def _pendulum_state_cost(**params):
    from mcpilco.costs import cost_from_config
    from mcpilco.systems.pendulum import PENDULUM_SPEC

    base = {"target": {"theta": math.pi}, "widths": {"theta": 2.0, "dtheta": 8.0}}
    return cost_from_config("state", {**base, **params}, PENDULUM_SPEC)


def test_state_cost_input_terms_hand_values():
    from mcpilco.costs import takes_inputs, trajectory_costs

    x = torch.tensor([[[0.0, 1.0]], [[3.0, -2.0]], [[math.pi, 0.0]]], dtype=torch.float64)
    u = torch.tensor([[[1.5]], [[-0.5]]], dtype=torch.float64)  # [T=2, M=1, du=1]
    plain = _pendulum_state_cost()
    state_part = plain(x)
    quad = _pendulum_state_cost(input_weight=0.2, input_widths=[2.0])
    sat = _pendulum_state_cost(input_weight=0.2, input_widths=2.0, input_penalty="saturating")
    assert takes_inputs(quad) and takes_inputs(plain) and not takes_inputs(make_cost("cartpole"))
    q = torch.tensor([[(1.5 / 2) ** 2], [(0.5 / 2) ** 2], [0.0]], dtype=torch.float64)
    torch.testing.assert_close(trajectory_costs(quad, x, u), state_part + 0.2 * q)
    torch.testing.assert_close(trajectory_costs(sat, x, u), state_part + 0.2 * -torch.expm1(-q))
    # no input term: the same numbers with or without the inputs, as every existing cost
    assert torch.equal(trajectory_costs(plain, x, u), state_part)
    xc = torch.randn(3, 5, 4, generator=_gen(3), dtype=torch.float64)
    uc = torch.randn(2, 5, 1, generator=_gen(4), dtype=torch.float64)
    for cost in (make_cost("cartpole"), make_cost("saturating", target=0.0, lengthscales=1.0)):
        assert torch.equal(trajectory_costs(cost, xc, uc), cost(xc))
    # the gradient reaches the inputs
    ug = u.clone().requires_grad_()
    (g,) = torch.autograd.grad(trajectory_costs(quad, x, ug).sum(), ug)
    torch.testing.assert_close(g, 0.2 * 2 * u / 4.0)


def test_state_cost_input_term_errors_name_the_field():
    from mcpilco.costs import trajectory_costs

    for params, match in (
        ({"input_weight": -1.0}, r"cost.params.input_weight: expected a number >= 0"),
        ({"input_weight": "big"}, r"cost.params.input_weight: expected a number"),
        ({"input_weight": 1.0, "input_widths": 0.0}, r"cost.params.input_widths: expected"),
        ({"input_weight": 1.0, "input_widths": []}, r"cost.params.input_widths: give one"),
        ({"input_penalty": "cubic"}, r"cost.params.input_penalty: 'cubic' is not allowed"),
        ({"input_gain": 1.0}, r"unknown parameter 'input_gain'"),
    ):
        with pytest.raises(ValueError, match=match):
            _pendulum_state_cost(**params)
    cost = _pendulum_state_cost(input_weight=1.0, input_widths=[1.0, 2.0])
    x, u = torch.zeros(3, 1, 2), torch.zeros(2, 1, 1)
    with pytest.raises(ValueError, match=r"cost.params.input_widths: 2 widths for 1 input"):
        trajectory_costs(cost, x, u)
    with pytest.raises(ValueError, match=r"cost.params.input_weight: the input term needs"):
        cost(x)
    with pytest.raises(ValueError, match=r"one time step fewer"):
        trajectory_costs(cost, x, torch.zeros(3, 1, 1))


def test_policy_optimiser_and_black_drops_pass_the_inputs_to_the_cost():
    from conftest import fitted_pendulum_model
    from mcpilco.algorithms.blackdrops import population_cost
    from mcpilco.config import OptimConfig
    from mcpilco.optimize import expected_cost, optimize_policy
    from mcpilco.policies.rbf import RBFPolicy
    from mcpilco.rollout import rollout

    system, model, init = fitted_pendulum_model(20)
    seen = []

    def spy(x, u=None):
        seen.append(u)
        return x[..., 0] * 0.0 + (u * u).sum(-1)

    pol = RBFPolicy(system.spec, 1, system.u_max, num_basis=5, generator=_gen(0))
    cfg = OptimConfig(particles=6, min_steps=100)
    optimize_policy(model, pol, init, spy, 8, cfg, 1, _gen(1))
    assert len(seen) == 1 and seen[0].shape == (9, 6, 1)
    x0 = init.sample(6, _gen(5))
    states, inputs = rollout(model, pol, x0, 8, _gen(6))
    assert torch.equal(seen[0][-1], torch.zeros(6, 1))  # no input at the last state
    j = expected_cost(states, spy, inputs)
    want = float((inputs.detach() ** 2).sum(-1).mean(1).sum())
    assert float(j.detach()) == pytest.approx(want)
    # Black-DROPS' batched population rollout: [T+1, P, M, du]
    theta = torch.nn.utils.parameters_to_vector(pol.parameters()).detach()[None].repeat(2, 1)
    eps = torch.randn(8, 6, model.num_outputs, generator=_gen(7), dtype=torch.float64)
    seen.clear()
    c = population_cost(model, pol, theta, x0, eps, spy)
    assert seen[0].shape == (9, 2, 6, 1) and c.shape == (2,) and float(c[0]) > 0
