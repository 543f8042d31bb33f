import dataclasses
import math

import numpy as np
import pytest
import torch

from conftest import fitted_pendulum_model, pendulum_policy
from mcpilco.config import OptimConfig
from mcpilco.costs import make_cost
from mcpilco.optimize import MonitoringSchedule, optimize_policy
from mcpilco.rollout import dropout_keep, rollout


def test_schedule_halves_lr_then_stops_at_floor():
    cfg = OptimConfig(
        lr=0.01, lr_min=0.0025, min_steps=10, n_s=5, sigma_s=0.08, dropout=0.25, dropout_step=0.125
    )
    s = MonitoringSchedule(cfg)
    changes, steps = [], 0
    rng = np.random.default_rng(0)
    stop = False
    while not stop and steps < 1000:
        before = (s.lr, s.dropout, s.sigma_s)
        stop = s.update(10.0 + 0.01 * rng.standard_normal())  # a flat, noisy cost
        steps += 1
        if (s.lr, s.dropout, s.sigma_s) != before:
            changes.append((steps, s.lr, s.dropout, s.sigma_s))
    assert stop
    assert [c[1:] for c in changes] == [(0.005, 0.125, 0.04), (0.0025, 0.0, 0.02)]
    assert changes[0][0] >= cfg.min_steps


def test_schedule_keeps_going_while_cost_falls():
    cfg = OptimConfig(min_steps=10, n_s=5)
    s = MonitoringSchedule(cfg)
    for j in range(300):
        assert not s.update(100.0 - j)  # steady descent: |signal| is large
    assert s.lr == cfg.lr and s.signal < -1


def test_floor_stop_tol_stops_a_slow_plateau_at_the_floor_only():
    # lr starts at its floor; the cost falls steadily by 0.01 % per step, so the paper's signal
    # (|mean / std| of the differences) never lets it stop, but the relative fall over n_s = 40
    # steps (0.4 %) is below a 1 % tolerance
    cfg = OptimConfig(lr=0.0025, lr_min=0.0025, n_s=40, min_steps=0, floor_stop_tol=0.01)
    s = MonitoringSchedule(cfg)
    cost, steps = 100.0, 0
    while not s.update(cost) and steps < 1000:
        cost *= 0.9999
        steps += 1
    assert s.stop_reason == "plateau" and steps == cfg.n_s + cfg.n_s // 4 - 1
    # a 2 % fall per n_s steps keeps going; so does the same slow fall above the floor or with
    # the option off (the paper's schedule)
    for tol, lr, rate in ((0.01, 0.0025, 0.9995), (0.01, 0.01, 0.9999), (0.0, 0.0025, 0.9999)):
        s = MonitoringSchedule(
            OptimConfig(lr=lr, lr_min=0.0025, n_s=40, min_steps=0, floor_stop_tol=tol)
        )
        cost = 100.0
        for _ in range(500):
            assert not s.update(cost)
            cost *= rate


def test_dropout_keep_rate_and_scale():
    g = torch.Generator().manual_seed(0)
    keep, scale = dropout_keep((200, 500), 0.25, g, torch.device("cpu"))
    assert keep.dtype == torch.bool and math.isclose(scale, 1 / 0.75)
    assert abs(keep.double().mean().item() - 0.75) < 0.01
    assert dropout_keep((3, 3), 0.0, g, torch.device("cpu")) is None
    a = dropout_keep((4, 6), 0.125, torch.Generator().manual_seed(1), torch.device("cpu"))[0]
    b = dropout_keep((4, 6), 0.125, torch.Generator().manual_seed(1), torch.device("cpu"))[0]
    assert torch.equal(a, b)


@pytest.mark.parametrize("p", [1 / 256, 0.125, 0.25, 0.3, 0.5, 0.9])
def test_dropout_keep_decisions_are_byte_comparisons(p):
    """The AND-and-cast shortcut for power-of-two thresholds gives the decisions of comparing
    each random byte with the threshold (and other thresholds still compare)."""
    shape = (7, 50, 33)  # not a multiple of 8 entries
    keep, scale = dropout_keep(shape, p, torch.Generator().manual_seed(3), torch.device("cpu"))
    n = math.prod(shape)
    words = torch.randint(
        -(2**63), 2**63 - 1, ((n + 7) // 8,), dtype=torch.int64,
        generator=torch.Generator().manual_seed(3),
    )  # fmt: skip
    thr = round(256 * p)
    assert torch.equal(keep, words.view(torch.uint8)[:n].view(shape) >= thr)
    assert math.isclose(scale, 256 / (256 - thr))


@pytest.fixture(scope="module")
def setup():
    return fitted_pendulum_model(100)


def test_rollout_shapes_and_determinism(setup):
    system, model, init = setup
    pol = pendulum_policy(system)
    x0 = init.sample(7, torch.Generator().manual_seed(0))
    a, ua = rollout(model, pol, x0, 5, torch.Generator().manual_seed(1), dropout=0.25)
    b, _ = rollout(model, pol, x0, 5, torch.Generator().manual_seed(1), dropout=0.25)
    assert a.shape == (6, 7, 2) and ua.shape == (5, 7, 1)
    assert torch.equal(a, b)
    mean_path, _ = rollout(model, pol, x0, 5, torch.Generator(), sample=False)
    assert not torch.equal(mean_path, a)


def test_optimisation_lowers_the_predicted_cost(setup):
    system, model, init = setup
    pol = pendulum_policy(system)
    cfg = OptimConfig(particles=30, lr=0.05, min_steps=1000)
    res = optimize_policy(
        model, pol, init, make_cost("pendulum"), 30, cfg, 40, torch.Generator().manual_seed(0)
    )
    costs = [e["cost"] for e in res.trace]
    assert res.steps == 40 and res.stop_reason == "max_steps"
    assert np.mean(costs[-5:]) < np.mean(costs[:5])
    assert not pol.training


def test_nan_cost_is_resampled_then_policy_reinitialised(setup):
    system, model, init = setup
    pol = pendulum_policy(system)
    calls = {"n": 0}
    base = make_cost("pendulum")

    def flaky(x):
        calls["n"] += 1
        c = base(x)
        return c * float("nan") if calls["n"] in (2, 3) else c

    cfg = OptimConfig(particles=10, nan_retries=5, min_steps=1000)
    res = optimize_policy(model, pol, init, flaky, 10, cfg, 5, torch.Generator().manual_seed(0))
    assert res.nan_resamples == 2 and res.reinitialisations == 0 and res.steps == 5

    before = pol.centres.detach().clone()
    calls["n"] = 0

    def stuck(x):
        calls["n"] += 1
        c = base(x)
        return c * float("nan") if calls["n"] <= 4 else c

    cfg = OptimConfig(particles=10, nan_retries=2, min_steps=1000)
    res = optimize_policy(model, pol, init, stuck, 10, cfg, 3, torch.Generator().manual_seed(0))
    assert res.reinitialisations == 1 and res.nan_resamples == 4 and res.steps == 3
    assert not torch.equal(pol.centres.detach(), before)

    cfg = OptimConfig(particles=10, nan_retries=1, min_steps=1000)
    res = optimize_policy(
        model,
        pol,
        init,
        lambda x: base(x) * float("nan"),
        10,
        cfg,
        3,
        torch.Generator().manual_seed(0),
    )
    assert res.steps == 0 and "non-finite" in res.stop_reason


def test_a_run_that_ends_far_above_its_best_window_returns_the_best_policy(setup):
    # the cost jumps up for good after 30 steps (as when Adam throws the policy into a flat,
    # saturated region): the policy of the best window's last step comes back, not the last one
    system, model, init = setup
    base = make_cost("pendulum")
    seen = []  # the parameters each cost was estimated for, in step order

    def tracked(model, policy, x0, steps, generator, dropout=0.0):
        seen.append({k: v.detach().clone() for k, v in policy.state_dict().items()})
        return rollout(model, policy, x0, steps, generator, dropout=dropout)

    def jumps(x):
        return base(x) + (1.0 if len(seen) > 30 else 0.0)

    cfg = OptimConfig(particles=10, lr=0.05, min_steps=1000, n_s=40)  # windows of 10 steps
    pol = pendulum_policy(system)
    res = optimize_policy(
        model, pol, init, jumps, 10, cfg, 50, torch.Generator().manual_seed(0), rollout_fn=tracked
    )
    costs = [e["cost"] for e in res.trace]
    means = [np.mean(costs[k - 9 : k + 1]) for k in range(9, len(costs))]
    assert res.restored_best == 9 + int(np.argmin(means)) <= 29
    assert res.restored_cost == pytest.approx(min(means), rel=1e-12)
    for k, v in pol.state_dict().items():
        assert torch.equal(v, seen[res.restored_best][k]), k
    # off, or within the margin: the last policy stays
    for cfg_off in (
        dataclasses.replace(cfg, restore_best=0.0),
        dataclasses.replace(cfg, restore_best=100.0),
    ):
        seen.clear()
        pol = pendulum_policy(system)
        res = optimize_policy(
            model, pol, init, jumps, 10, cfg_off, 50, torch.Generator().manual_seed(0),
            rollout_fn=tracked,
        )  # fmt: skip
        assert res.restored_best is None and res.restored_cost is None
        assert not torch.equal(pol.centres.detach(), seen[29]["centres"])


def test_optimism_averages_the_lowest_cost_particles_and_only_early():
    from mcpilco import config
    from mcpilco.optimize import expected_cost
    from mcpilco.settings import OptimConfig, trial_optim

    states = torch.tensor([[5.0], [1.0], [4.0], [2.0], [3.0]]).repeat(3, 1, 1).requires_grad_()

    def cost_fn(x):  # trajectory costs 75, 3, 48, 12, 27
        return x[..., 0] ** 2

    assert expected_cost(states, cost_fn).item() == pytest.approx(33.0)
    j = expected_cost(states, cost_fn, optimism=0.5)  # the best ceil(2.5) = 3 of 5
    assert j.item() == pytest.approx(14.0)
    j.backward()
    kept = states.grad[:, :, 0].abs().sum(0) > 0
    assert kept.tolist() == [False, True, False, True, True]
    assert expected_cost(states, cost_fn, optimism=0.99).item() == pytest.approx(3.0)
    oc = OptimConfig(optimism=0.5, early_trials=2)
    assert [trial_optim(oc, k).optimism for k in (1, 2, 3)] == [0.5, 0.5, 0.0]
    with pytest.raises(config.ConfigError, match=r"optim\.optimism: algorithm .pilco."):
        config.load("cartpole-pilco", {"optim": {"optimism": 0.5}})
    with pytest.raises(config.ConfigError, match=r"optim\.optimism: 1\.0 is out of range"):
        config.load("cartpole", {"optim": {"optimism": 1.0}})
    with pytest.raises(config.ConfigError, match=r"optim\.optimism: 0\.5 ranks the particles"):
        config.load("pendulum", {"processes": 2, "optim": {"optimism": 0.5}})
    with pytest.raises(ValueError, match=r"optim\.optimism: 0\.5 ranks the particles"):
        optimize_policy(
            None, None, None, None, 10, oc, 5, torch.Generator(), particle_cost=lambda g, d: 0
        )
