"""Gymnasium adapter: spaces, refusals, state setting, fixed-length episodes, a learning run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

gym = pytest.importorskip("gymnasium")
pytest.importorskip("mujoco")

from mcpilco import config  # noqa: E402
from mcpilco.algorithms import make_algorithm  # noqa: E402
from mcpilco.runs import RunDir  # noqa: E402
from mcpilco.spec import StateSpec  # noqa: E402
from mcpilco.systems import build_system, run_episode  # noqa: E402
from mcpilco.systems.gym import GymEnvSystem, GymParams, GymSystem  # noqa: E402


def test_known_env_inferred():
    s = GymSystem(gym.make("InvertedPendulum-v5"), noise_std=0.0)
    assert s.dt == pytest.approx(0.04)
    assert s.state_dim == 4 and s.input_dim == 1
    assert s.u_max.tolist() == [3.0]
    assert s.spec.positions == (0, 1) and s.spec.velocities == (2, 3)


def test_discrete_action_space_refused():
    with pytest.raises(ValueError, match=r"CartPole-v1: action space Discrete\(2\)"):
        GymSystem(gym.make("CartPole-v1"), spec=StateSpec(("a", "b", "c", "d")))


def test_spec_size_mismatch_refused():
    with pytest.raises(ValueError, match=r"InvertedPendulum-v5: .*3 components.*\(4,\).*4 names"):
        GymSystem(gym.make("InvertedPendulum-v5"), spec=StateSpec(("a", "b", "c")))


def test_unknown_env_needs_spec_and_wrong_dt_refused():
    with pytest.raises(ValueError, match="MountainCarContinuous-v0: no known state description"):
        GymSystem(gym.make("MountainCarContinuous-v0"))
    with pytest.raises(ValueError, match=r"declared dt = 0.05 s .* 0.04 s"):
        build_system("gym", 0.05, 3.0, 0.0, {"env_id": "InvertedPendulum-v5"})
    with pytest.raises(ValueError, match="env_id"):
        build_system("gym", 0.04, 3.0, 0.0, {"env_id": "NoSuchEnv-v0"})


def test_starts_at_x0_and_matches_direct_env():
    s = GymEnvSystem(GymParams("InvertedPendulum-v5"), dt=0.04, u_max=3.0)
    x0 = np.array([0.1, 0.05, -0.2, 0.3])
    us = np.random.default_rng(1).uniform(-3, 3, size=(20, 1))
    traj = run_episode(s, lambda x, t: us[t], 20, np.random.default_rng(0), x0=x0)
    np.testing.assert_allclose(traj.true_states[0], x0)
    env = gym.make("InvertedPendulum-v5")
    env.reset(seed=0)
    env.unwrapped.set_state(x0[:2], x0[2:])
    for t in range(20):
        obs = env.step(us[t].astype(np.float32))[0]
        np.testing.assert_allclose(traj.true_states[t + 1], obs, atol=1e-9)


def test_fixed_length_without_termination_and_frozen_with_it():
    x0 = np.array([0.0, 0.15, 0.0, 0.0])  # falls past 0.2 rad: the env terminates
    push = lambda x, t: np.array([3.0])  # noqa: E731
    free = build_system("gym", 0.04, 3.0, 0.0, {"env_id": "InvertedPendulum-v5"})
    a = run_episode(free, push, 40, np.random.default_rng(0), x0=x0)
    assert a.states.shape == (41, 4)
    assert np.abs(a.true_states[-1, 1]) > 1.0  # kept falling after the env's termination
    stop = build_system("gym", 0.04, 3.0, 0.0, {"env_id": "InvertedPendulum-v5", "terminate": True})
    b = run_episode(stop, push, 40, np.random.default_rng(0), x0=x0)
    k = int(np.argmax(np.abs(b.true_states[:, 1]) > 0.2))
    assert 0 < k < 40
    np.testing.assert_array_equal(b.true_states[k:], np.broadcast_to(b.true_states[k], (41 - k, 4)))


def test_action_repeat_steps_the_environment_k_times_per_control_step():
    params = {"env_id": "InvertedPendulum-v5", "action_repeat": 3}
    s = build_system("gym", 0.12, 3.0, 0.0, params)
    assert s.dt == pytest.approx(0.12)
    x0 = np.array([0.05, 0.02, 0.1, -0.1])
    us = np.random.default_rng(2).uniform(-3, 3, size=(8, 1))
    traj = run_episode(s, lambda x, t: us[t], 8, np.random.default_rng(0), x0=x0)
    env = gym.make("InvertedPendulum-v5")
    env.reset(seed=0)
    env.unwrapped.set_state(x0[:2], x0[2:])
    for t in range(8):
        for _ in range(3):
            obs = env.step(us[t].astype(np.float32))[0]
        np.testing.assert_allclose(traj.true_states[t + 1], obs, atol=1e-9)
    with pytest.raises(ValueError, match=r"a control step is 3 steps of 0.04 s; set system.dt"):
        build_system("gym", 0.04, 3.0, 0.0, params)
    with pytest.raises(config.ConfigError, match=r"^gym-mountain-car.toml: system.params.action"):
        config.load("gym-mountain-car", {"system": {"params": {"action_repeat": 0}}})


def test_declared_state_setter_for_pendulum_v1():
    s = build_system("gym", 0.05, 2.0, 0.0, {"env_id": "Pendulum-v1"})
    x0 = np.array([np.cos(2.0), np.sin(2.0), 0.5])
    traj = run_episode(s, lambda x, t: np.zeros(1), 3, np.random.default_rng(0), x0=x0)
    np.testing.assert_allclose(traj.true_states[0], x0)
    assert np.arctan2(traj.true_states[1, 1], traj.true_states[1, 0]) > 2.0  # moved on from x0


def test_preset_loads():
    cfg = config.load("gym-inverted-pendulum")
    assert cfg.system.name == "gym" and cfg.system.params["env_id"] == "InvertedPendulum-v5"


def test_inverted_pendulum_cost_improves(tmp_path):
    """A short configuration of the preset: the learned policy beats random exploration."""
    torch.set_num_threads(1)
    over = {
        "seed": 1,
        "trials": 1,
        "episode_steps": 25,
        "success_params": {"window": 1.0},  # the preset's 2 s need 50 steps
        "model": {"fit_iterations": 150},
        "policy": {"num_basis": 20},
        "optim": {
            "particles": 20,
            "max_steps_first": 150,
            "min_steps": 50,
            "n_s": 50,
            "particles_saved": 5,
        },
    }
    cfg = config.load("gym-inverted-pendulum", over)
    run = RunDir.create(tmp_path / "r", config.to_toml(cfg))
    rows = make_algorithm(cfg, run).run()
    cost = {r["phase"]: r["cost"] for r in rows if r["phase"] in ("explore", "execute")}
    assert cost["execute"] < 0.5 * cost["explore"], cost
