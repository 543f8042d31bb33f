"""Tests of the simulated plants, zero-order hold, measurement noise and episodes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from conftest import reference_trajectory
from mcpilco.systems import (
    SYSTEMS,
    CartPole,
    CartPoleParams,
    Pendulum,
    PendulumParams,
    Trajectory,
    angular_distance,
    cartpole_energy,
    cartpole_success,
    cartpole_tip_success,
    make_system,
    pendulum_energy,
    pendulum_success,
    run_episode,
)


@pytest.mark.parametrize("cls", [CartPole, Pendulum])
def test_rk4_matches_solve_ivp(cls):
    system = cls(noise_std=0.0)
    rng = np.random.default_rng(3)
    steps = round(3.0 / system.dt)
    inputs = rng.uniform(-system.u_max, system.u_max, size=(steps, 1))
    x0 = system.sample_initial(rng)
    traj = run_episode(system, lambda x, t: inputs[t], steps, rng, x0=x0)
    ref = reference_trajectory(system, x0, inputs, rtol=1e-10, atol=1e-12)
    assert np.max(np.abs(traj.true_states - ref)) < 1e-6
    # the inputs were large enough to move the system substantially
    assert np.max(np.abs(ref[:, system.spec.velocities])) > 0.5


def test_batched_dynamics_equal_single():
    rng = np.random.default_rng(0)
    for system in (CartPole(), Pendulum()):
        x = rng.normal(size=(5, system.state_dim))
        u = rng.normal(size=(5, 1))
        batch = system.transition(x, u)
        singles = np.stack([system.transition(x[i], u[i]) for i in range(5)])
        np.testing.assert_allclose(batch, singles, rtol=0, atol=1e-13)


def test_zero_order_hold_and_clipping():
    system = CartPole(noise_std=0.0)
    rng = np.random.default_rng(0)
    x0 = np.array([0.0, 0.3, 0.1, -0.2])
    system.reset(x0, rng)
    system.step(np.array([25.0]), rng)
    clipped = system.state
    system.reset(x0, rng)
    system.step(np.array([10.0]), rng)
    np.testing.assert_array_equal(system.state, clipped)
    # one step equals integrating dt with the input held constant
    sol = solve_ivp(
        lambda t, y: system.dynamics(y, np.array([10.0]), system.params),
        (0.0, system.dt),
        x0,
        method="DOP853",
        rtol=1e-12,
        atol=1e-13,
    )
    np.testing.assert_allclose(system.state, sol.y[:, -1], atol=1e-9)
    # run_episode records the applied (clipped) inputs
    traj = run_episode(system, lambda x, t: np.array([-50.0]), 3, rng, x0=x0)
    np.testing.assert_array_equal(traj.inputs, -10.0 * np.ones((3, 1)))


def test_measurement_noise_std_and_noiseless_state():
    system = CartPole(noise_std=np.array([0.01, 0.02, 0.03, 0.04]))
    rng = np.random.default_rng(1)
    x0 = np.array([0.1, 0.2, 0.3, 0.4])
    ys = np.stack([system.reset(x0, rng) for _ in range(4000)])
    np.testing.assert_array_equal(system.state, x0)
    err = ys - x0
    np.testing.assert_allclose(err.std(axis=0), system.noise_std, rtol=0.05)
    np.testing.assert_allclose(err.mean(axis=0), 0.0, atol=4 * 0.04 / np.sqrt(4000))
    traj = run_episode(system, lambda x, t: np.zeros(1), 20, rng, x0=x0)
    assert not np.allclose(traj.states, traj.true_states)
    # the true states follow the noiseless dynamics exactly
    x = x0.copy()
    for t in range(20):
        x = system.transition(x, traj.inputs[t])
        np.testing.assert_allclose(traj.true_states[t + 1], x, atol=1e-14)


def test_reset_given_and_sampled():
    system = CartPole(noise_std=0.0, x0_std=0.01)
    rng = np.random.default_rng(2)
    x0 = np.array([0.5, 0.1, 0.0, 0.0])
    np.testing.assert_array_equal(system.reset(x0, rng), x0)
    np.testing.assert_array_equal(system.state, x0)
    samples = np.stack([system.reset(None, rng) for _ in range(3000)])
    np.testing.assert_allclose(samples.mean(0), 0.0, atol=2e-3)
    np.testing.assert_allclose(samples.var(0), 1e-4, rtol=0.1)
    with pytest.raises(ValueError, match="x0"):
        system.reset(np.zeros(3), rng)
    with pytest.raises(RuntimeError):
        CartPole().step(np.zeros(1), rng)


def test_same_seed_same_episode():
    a = run_episode(CartPole(), lambda x, t: np.array([np.sin(t)]), 30, np.random.default_rng(7))
    b = run_episode(CartPole(), lambda x, t: np.array([np.sin(t)]), 30, np.random.default_rng(7))
    for key, value in a.to_dict().items():
        np.testing.assert_array_equal(value, b.to_dict()[key])


def test_run_episode_shapes_and_roundtrip():
    system = Pendulum()
    traj = run_episode(system, lambda x, t: np.array([1.0]), 60, np.random.default_rng(0))
    assert traj.states.shape == (61, 2)
    assert traj.true_states.shape == (61, 2)
    assert traj.inputs.shape == (60, 1)
    np.testing.assert_allclose(traj.times, 0.05 * np.arange(61))
    assert traj.num_steps == 60
    back = Trajectory.from_dict(traj.to_dict())
    for key, value in traj.to_dict().items():
        np.testing.assert_array_equal(getattr(back, key), value)
    # scalar inputs are accepted for du = 1
    traj = run_episode(system, lambda x, t: 0.5, 2, np.random.default_rng(0))
    assert traj.inputs.shape == (2, 1)
    with pytest.raises(ValueError, match="missing"):
        Trajectory.from_dict({"states": traj.states})


def test_run_episode_bad_policy_output():
    system = CartPole()
    rng = np.random.default_rng(0)

    def nan_at_5(x, t):
        return np.array([np.nan]) if t == 5 else np.zeros(1)

    with pytest.raises(ValueError, match="t=5"):
        run_episode(system, nan_at_5, 10, rng)
    with pytest.raises(ValueError, match=r"t=0.*shape"):
        run_episode(system, lambda x, t: np.zeros(2), 10, rng)


def test_run_episode_non_finite_state():
    system = CartPole()

    def dynamics(x, u, params):
        return np.full_like(x, np.inf)

    system.dynamics = dynamics
    with pytest.raises(ValueError, match="t=1"):
        run_episode(system, lambda x, t: np.zeros(1), 5, np.random.default_rng(0))


def test_cartpole_energy_conserved_without_friction_or_input():
    params = CartPoleParams(friction=0.0)
    system = CartPole(params=params, noise_std=0.0)
    x0 = np.array([0.0, 2.5, 0.3, 1.0])
    traj = run_episode(system, lambda x, t: np.zeros(1), 100, np.random.default_rng(0), x0=x0)
    energy = cartpole_energy(traj.true_states, params)
    assert np.max(np.abs(energy - energy[0])) < 1e-8
    # horizontal momentum (M+m) dp + m l dtheta cos(theta) / 2 is conserved too
    x = traj.true_states
    mom = params.total_mass * x[:, 2] + 0.5 * params.m_pole * params.length * x[:, 3] * np.cos(
        x[:, 1]
    )
    assert np.max(np.abs(mom - mom[0])) < 1e-8
    # with friction, energy decreases
    damped = CartPole(params=CartPoleParams(friction=0.5), noise_std=0.0)
    traj = run_episode(damped, lambda x, t: np.zeros(1), 100, np.random.default_rng(0), x0=x0)
    e = cartpole_energy(traj.true_states, damped.params)
    assert e[-1] < e[0] - 0.01
    assert np.all(np.diff(e) <= 1e-12)


def test_cartpole_small_oscillation_period():
    p = CartPoleParams(friction=0.0)
    system = CartPole(params=p, noise_std=0.0, dt=0.005, substeps=4)
    traj = run_episode(
        system,
        lambda x, t: np.zeros(1),
        1000,
        np.random.default_rng(0),
        x0=np.array([0.0, 1e-3, 0.0, 0.0]),
    )
    th = traj.true_states[:, 1]
    # downward zero crossings, linearly interpolated
    idx = np.nonzero((th[:-1] > 0) & (th[1:] <= 0))[0]
    tc = traj.times[idx] + system.dt * th[idx] / (th[idx] - th[idx + 1])
    period = np.mean(np.diff(tc))
    omega2 = 6.0 * p.g * p.total_mass / (p.length * (4.0 * p.m_cart + p.m_pole))
    assert period == pytest.approx(2 * np.pi / np.sqrt(omega2), rel=1e-4)


def test_pendulum_energy_and_period():
    params = PendulumParams(friction=0.0)
    system = Pendulum(params=params, noise_std=0.0)
    traj = run_episode(
        system, lambda x, t: np.zeros(1), 100, np.random.default_rng(0), x0=np.array([2.0, 0.5])
    )
    e = pendulum_energy(traj.true_states, params)
    assert np.max(np.abs(e - e[0])) < 1e-8
    fine = Pendulum(params=params, noise_std=0.0, dt=0.005, substeps=2)
    traj = run_episode(
        fine, lambda x, t: np.zeros(1), 1000, np.random.default_rng(0), x0=np.array([1e-3, 0.0])
    )
    th = traj.true_states[:, 0]
    idx = np.nonzero((th[:-1] > 0) & (th[1:] <= 0))[0]
    tc = traj.times[idx] + fine.dt * th[idx] / (th[idx] - th[idx + 1])
    assert np.mean(np.diff(tc)) == pytest.approx(2 * np.pi * np.sqrt(1.0 / 9.81), rel=1e-4)


def test_pendulum_needs_swing_but_can_swing_up_in_3s():
    system = Pendulum(noise_std=0.0)
    p = system.params
    assert system.u_max[0] < p.mass * p.g * p.length
    # constant full torque cannot lift it past asin(u_max / mgl) * 2 (well below upright)
    traj = run_episode(system, lambda x, t: system.u_max, 60, np.random.default_rng(0))
    assert np.max(angular_distance(traj.true_states[:, 0], 0.0)) < 2.0
    # energy pumping: bang-bang torque in the direction of motion until the upright energy
    e_top = p.mass * p.g * p.length

    def pump(x, t):
        e = pendulum_energy(x, p)
        direction = np.sign(x[1]) if abs(x[1]) > 1e-6 else 1.0
        return np.array([system.u_max[0] * direction * np.sign(e_top - e)])

    traj = run_episode(system, pump, 60, np.random.default_rng(0), x0=np.zeros(2))
    assert np.min(angular_distance(traj.true_states[:, 0], np.pi)) < 0.3


def test_cartpole_success_crafted():
    dt = 0.05
    x = np.zeros((61, 4))
    x[:, 1] = np.pi
    assert cartpole_success(x, dt)
    x[:, 1] = -np.pi + 0.05  # the same angle as pi + 0.05 - 2 pi
    assert cartpole_success(x, dt)
    x[:, 1] = 3 * np.pi - 0.09
    assert cartpole_success(x, dt)
    x[-1, 1] = np.pi + 0.11
    assert not cartpole_success(x, dt)
    x[:, 1] = np.pi
    x[-5, 0] = 0.1
    assert not cartpole_success(x, dt)
    x[-5, 0] = -0.099
    assert cartpole_success(x, dt)
    # the window is the last second: 21 samples at dt = 0.05 (t in [2, 3])
    x[-21, 1] = 0.0
    assert not cartpole_success(x, dt)
    x[-21, 1] = np.pi
    x[-22, 1] = 0.0
    x[:30, 0] = 5.0
    assert cartpole_success(x, dt)
    with pytest.raises(ValueError):
        cartpole_success(x[:10], dt)


def test_cartpole_tip_success_crafted():
    dt = 0.1
    x = np.zeros((41, 4))
    x[:, 1] = 3 * np.pi  # upright (one turn more) over the origin
    assert cartpole_tip_success(x, dt)
    # tilted 0.15 rad with the cart under the tip: the tip criterion holds, the state one not
    x[:, 1] = np.pi + 0.15
    x[:, 0] = 0.5 * np.sin(0.15)
    assert cartpole_tip_success(x, dt) and not cartpole_success(x, dt)
    x[-11, 0] += 0.1  # the tip 0.1 m off at the first sample of the last second
    assert not cartpole_tip_success(x, dt)
    assert cartpole_tip_success(x, dt, tip_tol=0.11)
    x[-11, 0] -= 0.1
    x[-12, :2] = 0.0  # hanging just before the last second: not in the window
    assert cartpole_tip_success(x, dt)
    assert not cartpole_tip_success(x, dt, length=2.0)  # a longer pole's tip is elsewhere
    with pytest.raises(ValueError, match="true_states"):
        cartpole_tip_success(x[:, :2], dt)


def test_success_params_of_a_builtin_criterion_checked_at_load():
    from mcpilco import config
    from mcpilco.errors import ConfigError

    cfg = config.load("cartpole", {"success": "cartpole-tip", "success_params": {"tip_tol": 0.2}})
    assert cfg.success_params == {"tip_tol": 0.2}
    with pytest.raises(ConfigError, match=r"success_params.tip_toll: .*takes: last_seconds"):
        config.load("cartpole", {"success": "cartpole-tip", "success_params": {"tip_toll": 1}})


def test_pendulum_success_crafted():
    x = np.zeros((61, 2))
    x[:, 0] = -np.pi
    assert pendulum_success(x, 0.05)
    x[-1, 0] = 0.0
    assert not pendulum_success(x, 0.05)


def test_angular_distance():
    np.testing.assert_allclose(
        angular_distance(np.array([np.pi, -np.pi, 0.0, 3 * np.pi + 0.2, np.pi - 0.3]), np.pi),
        [0.0, 0.0, np.pi, 0.2, 0.3],
        atol=1e-12,
    )


def test_registry():
    assert {"cartpole", "pendulum"} <= set(SYSTEMS)
    s = make_system("cartpole", dt=0.02, u_max=5.0)
    assert isinstance(s, CartPole) and s.dt == 0.02 and s.u_max[0] == 5.0
    with pytest.raises(ValueError, match=", ".join(sorted(SYSTEMS))):
        make_system("acrobot")
    with pytest.raises(ValueError, match=r"'mass'.*allowed: params"):
        make_system("pendulum", mass=2.0)


def test_params_validation_and_derived():
    p = CartPoleParams(m_cart=1.0, m_pole=0.25)
    assert p.total_mass == 1.25
    assert dataclasses.replace(p, m_pole=0.5).total_mass == 1.5
    with pytest.raises(ValueError, match="length"):
        CartPoleParams(length=0.0)
    assert PendulumParams(mass=2.0, length=0.5).inertia == pytest.approx(0.5)
    with pytest.raises(ValueError, match="u_max"):
        CartPole(u_max=-1.0)
