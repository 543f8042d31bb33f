import numpy as np
import pytest
import torch
from scipy.signal import butter, filtfilt, lfilter

from mcpilco import config
from mcpilco.config import ConfigError
from mcpilco.measurement import MeasuredSystem, MeasurementModel, offline_process
from mcpilco.policies.exploration import SinusoidPolicy, make_exploration
from mcpilco.systems import CARTPOLE_SPEC, CartPole, make_system, run_episode

DT = 1 / 30


def model(order=1, cutoff=7.5, measured=("p", "theta"), noise=3e-3, off_cut=10.0):
    return MeasurementModel.build(
        CARTPOLE_SPEC,
        DT,
        measured,
        position_noise_std=noise,
        velocity_filter_order=order,
        velocity_cutoff_hz=cutoff,
        offline_cutoff_hz=off_cut,
    )


@pytest.mark.parametrize("order", [1, 2, 3])
def test_online_estimator_is_finite_difference_then_lfilter(order):
    m = model(order=order, cutoff=5.0)
    rng = np.random.default_rng(0)
    y = np.cumsum(rng.normal(size=(40, 2)), axis=0) * 0.01
    est = m.estimator().run(y)
    b, a = butter(order, 5.0, fs=30.0)
    fd = np.vstack([np.zeros((1, 2)), np.diff(y, axis=0) / DT])
    want = lfilter(b, a, fd, axis=0)
    np.testing.assert_allclose(est[:, 2:], want, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(est[:, :2], y)  # positions pass through as measured


def test_estimator_tracks_a_constant_velocity():
    m = model(order=2, cutoff=5.0, noise=0.0)
    t = np.arange(200) * DT
    y = np.stack([0.3 * t, -1.2 * t], axis=1)
    est = m.estimator().run(y)
    np.testing.assert_allclose(est[-1, 2:], [0.3, -1.2], rtol=1e-6)


def test_torch_batch_equals_numpy_per_element_and_has_gradients():
    m = model(order=2)
    rng = np.random.default_rng(1)
    y = rng.normal(size=(15, 4, 2))
    yt = torch.tensor(y, requires_grad=True)
    est = m.estimator()
    outs = [est.reset(yt[0])] + [est.update(yt[t]) for t in range(1, 15)]
    out = torch.stack(outs)
    for k in range(4):
        np.testing.assert_allclose(out[:, k].detach().numpy(), m.estimator().run(y[:, k]), 1e-12)
    out[-1, :, 2:].sum().backward()
    assert yt.grad is not None and yt.grad.abs().sum() > 0


def test_offline_process_matches_filtfilt_and_central_differences():
    m = model(off_cut=6.0)
    rng = np.random.default_rng(2)
    T = 50
    states = rng.normal(size=(T + 1, 4))
    inputs = rng.normal(size=(T, 1))
    s, u = offline_process(m, states, inputs)
    assert s.shape == (T - 1, 4) and u.shape == (T - 2, 1)
    b, a = butter(2, 6.0, fs=30.0)
    q = filtfilt(b, a, states[:, :2], axis=0)
    np.testing.assert_allclose(s[:, :2], q[1:-1], atol=1e-12)
    np.testing.assert_allclose(s[:, 2:], (q[2:] - q[:-2]) / (2 * DT), atol=1e-10)
    np.testing.assert_array_equal(u, inputs[1:-1])


def test_offline_process_recovers_a_smooth_velocity():
    m = model(off_cut=5.0)
    t = np.arange(91) * DT
    x = np.stack([np.sin(t), 0.5 * np.cos(2 * t), np.cos(t), -np.sin(2 * t)], axis=1)
    y = x + np.concatenate([np.random.default_rng(3).normal(0, 3e-3, (91, 2)), 0 * x[:, 2:]], 1)
    s, _ = offline_process(m, y, np.zeros((90, 1)))
    err = np.abs(s[5:-5, 2:] - x[1:-1][5:-5, 2:]).max()
    assert err < 0.1


def test_offline_process_refuses_a_too_short_trial():
    with pytest.raises(ValueError, match="too short"):
        offline_process(model(), np.zeros((6, 4)), np.zeros((5, 1)))


def test_measured_system_policy_sees_estimate_and_state_stays_true():
    sys = make_system("cartpole", dt=DT, noise_std=0.0)
    m = model(noise=3e-3)
    ms = MeasuredSystem(sys, m)
    seen = []

    def policy(x, t):
        seen.append(x.copy())
        return np.array([np.sin(t / 5.0) * 5.0])

    traj = run_episode(ms, policy, 60, np.random.default_rng(4), x0=np.zeros(4))
    # Positions are the true positions plus measurement noise of the right size.
    err = traj.states[:, :2] - traj.true_states[:, :2]
    assert 1e-3 < err.std() < 6e-3
    # Velocities are the online estimate of the measured positions, exactly.
    np.testing.assert_allclose(traj.states, m.estimator().run(traj.states[:, :2]), atol=1e-12)
    np.testing.assert_allclose(np.array(seen), traj.states[:-1])
    # The true state follows the plant without noise.
    ref = make_system("cartpole", dt=DT, noise_std=0.0)
    x = np.zeros(4)
    for t in range(60):
        x = ref.transition(x, traj.inputs[t])
    np.testing.assert_allclose(traj.true_states[-1], x, atol=1e-12)


def test_measurement_model_errors_name_the_field():
    with pytest.raises(ValueError, match=r"measured\[1\]: 'q'"):
        model(measured=("p", "q"))
    with pytest.raises(ValueError, match="twice"):
        model(measured=("p", "p", "theta"))
    with pytest.raises(ValueError, match="'theta' is not measured and is not a velocity"):
        model(measured=("p",))
    with pytest.raises(ValueError, match="'p' is not measured"):
        model(measured=("theta", "dp"))
    assert model(measured=("p", "dtheta", "theta")).estimated == (2,)
    with pytest.raises(ValueError, match=r"velocity_cutoff_hz.*Nyquist"):
        model(cutoff=15.0)
    assert not model(measured=()).partial


def test_config_section_validated():
    cfg = config.load("cartpole-pms")
    assert cfg.measurement.measured == ["p", "theta"] and cfg.algorithm == "mcpilco4pms"
    with pytest.raises(ConfigError, match=r"measurement.measured\[0\]"):
        config.load("cartpole-pms", {"measurement": {"measured": ["x", "theta"]}})
    with pytest.raises(ConfigError, match=r"measurement\.offline_cutoff_hz"):
        config.load("cartpole-pms", {"measurement": {"offline_cutoff_hz": 20.0}})
    with pytest.raises(ConfigError, match="mcpilco4pms"):
        config.load("cartpole", {"algorithm": "mcpilco4pms"})
    with pytest.raises(ConfigError, match=r"measurement\.position_noise_std"):
        config.load("cartpole-pms", {"measurement": {"position_noise_std": -1.0}})
    with pytest.raises(ConfigError, match=r"exploration_params\.f_mid"):
        config.load("cartpole-pms", {"exploration_params": {"f_mid": 1.0}})


def test_sinusoid_exploration_per_sine_amplitude():
    rng = np.random.default_rng(5)
    p = make_exploration(
        "sinusoids", 10.0, DT, rng, {"amplitude": 1.0, "num_sines": 10, "per_sine": True}
    )
    assert isinstance(p, SinusoidPolicy)
    u = np.array([p(None, t) for t in range(300)])
    assert 1.0 < np.abs(u).max() <= 10.0
    q = SinusoidPolicy(1.0, DT, np.random.default_rng(5), num_sines=10)
    uq = np.array([q(None, t) for t in range(300)])
    np.testing.assert_allclose(u, 10 * uq)


# MeasuredSystem.noise_std is the measurement noise.
def test_measured_system_noise_std_is_the_applied_noise():
    plant = CartPole(noise_std=0.01)
    model = MeasurementModel.build(plant.spec, plant.dt, ["p", "theta"], position_noise_std=0.003)
    system = MeasuredSystem(plant, model)
    np.testing.assert_array_equal(system.noise_std, [0.003, 0.003, 0.0, 0.0])
    np.testing.assert_array_equal(plant.noise_std, [0.01] * 4)  # the plant is unchanged
    rng = np.random.default_rng(0)
    x0 = np.array([0.2, 1.0, 0.0, 0.0])
    err = np.stack([system.reset(x0, rng) - x0 for _ in range(4000)])
    np.testing.assert_allclose(err.std(axis=0)[:2], system.noise_std[:2], rtol=0.05)
    np.testing.assert_array_equal(err[:, 2:], 0.0)  # estimated velocities: zero at the start
    # Every component measured: positions get position_noise_std, the others the plant's.
    full = MeasuredSystem(
        plant, MeasurementModel.build(plant.spec, plant.dt, list(plant.spec.names), 0.003, 0.02)
    )
    np.testing.assert_array_equal(full.noise_std, [0.003, 0.003, 0.02, 0.02])


# A camera's latency (delay_steps) and its own noise (noise_std by name).
def test_delayed_measurements_lag_their_component_and_are_realigned_offline():
    plant = CartPole(noise_std=0.0, dt=DT)
    late = MeasurementModel.build(
        plant.spec, DT, ["p", "theta"], 0.0, delay_steps={"p": 2}, noise_std={"theta": 0.0}
    )
    assert late.delay == (2, 0) and late.max_delay == 2
    system = MeasuredSystem(plant, late)
    traj = run_episode(
        system, lambda x, t: np.array([4.0 * np.sin(t / 4.0)]), 40, np.random.default_rng(1),
        x0=np.array([0.1, 0.5, 0.0, 0.0]),
    )  # fmt: skip
    true = traj.true_states
    # p arrives two samples late (the initial state before that), theta on time
    np.testing.assert_array_equal(traj.states[2:, 0], true[:-2, 0])
    np.testing.assert_array_equal(traj.states[:2, 0], true[0, 0])
    np.testing.assert_array_equal(traj.states[:, 1], true[:, 1])
    # offline, the model learns from the components in line again: two samples fewer
    s, u = offline_process(late, traj.states, traj.inputs)
    ref = MeasurementModel.build(plant.spec, DT, ["p", "theta"], 0.0)
    s_ref, u_ref = offline_process(ref, true[:-2], traj.inputs[:-2])
    np.testing.assert_allclose(s, s_ref, atol=1e-12)
    np.testing.assert_array_equal(u, u_ref)
    # by name: the camera's noise beside the encoder's position_noise_std
    cam = MeasurementModel.build(plant.spec, DT, ["p", "theta"], 1e-3, noise_std={"p": 4e-3})
    np.testing.assert_array_equal(cam.noise_std, [4e-3, 1e-3])
    assert cam.delay == () and cam.max_delay == 0


def test_delay_and_noise_by_name_errors_name_the_field():
    with pytest.raises(ConfigError, match=r"measurement\.delay_steps\.dp: not a measured"):
        config.load("cartpole-pms", {"measurement": {"delay_steps": {"dp": 1}}})
    with pytest.raises(ConfigError, match=r"delay_steps\.p: expected a non-negative integer"):
        config.load("cartpole-pms", {"measurement": {"delay_steps": {"p": 0.5}}})
    with pytest.raises(ConfigError, match=r"measurement\.noise_std\.theta: expected a non-neg"):
        config.load("cartpole-pms", {"measurement": {"noise_std": {"theta": -1.0}}})
    with pytest.raises(ValueError, match="too short for a delay of 5"):
        offline_process(
            MeasurementModel.build(CARTPOLE_SPEC, DT, ["p", "theta"], delay_steps={"p": 5}),
            np.zeros((6, 4)),
            np.zeros((5, 1)),
        )
