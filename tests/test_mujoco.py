"""MuJoCo plants: MJCF files, control period, cart-pole against the ODE model, UR5 figures,
PD exploration, a tiny tracking run, headless rendering."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
import torch

mujoco = pytest.importorskip("mujoco")

from conftest import tiny_config  # noqa: E402
from mcpilco import config  # noqa: E402
from mcpilco.algorithms import make_algorithm  # noqa: E402
from mcpilco.policies.tracking import TrackingPolicy, tracking_errors_deg  # noqa: E402
from mcpilco.runs import RunDir  # noqa: E402
from mcpilco.systems import CartPole, build_system, run_episode  # noqa: E402
from mcpilco.systems.mujoco_plants import (  # noqa: E402
    ASSET_DIR,
    UR5_DH,
    UR5_MASSES,
    MujocoCartPole,
    MujocoCartPoleParams,
    UR5Arm,
    UR5Params,
    ur5_forward_kinematics,
)


@pytest.mark.parametrize("name", ["cartpole.xml", "ur5.xml"])
def test_mjcf_loads(name):
    m = mujoco.MjModel.from_xml_path(str(ASSET_DIR / name))
    assert m.nq == m.nv and m.nu >= 1


def test_cartpole_control_period_and_ode_agreement():
    sim = MujocoCartPole(noise_std=0.0)
    assert sim.frame_skip == 10 and sim.model.opt.timestep == pytest.approx(0.005)
    ode = CartPole(noise_std=0.0)
    x0 = np.array([0.1, 0.5, 0.2, -0.3])
    pol = lambda x, t: np.array([3.0 * np.sin(0.3 * t)])  # noqa: E731
    a = run_episode(sim, pol, 60, np.random.default_rng(0), x0)
    b = run_episode(ode, pol, 60, np.random.default_rng(0), x0)
    np.testing.assert_allclose(a.true_states, b.true_states, atol=1e-4)
    with pytest.raises(ValueError, match=r"not a whole multiple of the physics timestep 0\.005"):
        MujocoCartPole(dt=0.0523)


def test_cartpole_params_override_the_model():
    s = build_system("mujoco_cartpole", 0.05, 10.0, 0.0, {"m_cart": 1.0, "friction": 0.3})
    assert isinstance(s.params, MujocoCartPoleParams)
    assert s.model.body("cart").mass[0] == pytest.approx(1.0)
    assert s.model.dof_damping[0] == pytest.approx(0.3)
    heavy = run_episode(s, lambda x, t: np.ones(1), 10, np.random.default_rng(0), np.zeros(4))
    light = run_episode(MujocoCartPole(noise_std=0.0), lambda x, t: np.ones(1), 10,
                        np.random.default_rng(0), np.zeros(4))  # fmt: skip
    assert heavy.true_states[-1, 0] < light.true_states[-1, 0]


def test_ur5_masses_and_kinematics_match_declared_figures():
    ur = UR5Arm()
    assert ur.frame_skip == 10 and ur.dt == pytest.approx(0.02)
    masses = [ur.model.body(f"link{i}").mass[0] for i in range(1, 7)]
    np.testing.assert_allclose(masses, UR5_MASSES)
    assert UR5_DH["a"][1:3] == (-0.425, -0.39225)
    r0 = ur5_forward_kinematics(np.zeros(6))[:3, :3]
    for q in [np.zeros(6), *np.random.default_rng(0).uniform(-3, 3, size=(5, 6))]:
        T = ur5_forward_kinematics(q)
        np.testing.assert_allclose(ur.flange_position(np.r_[q, np.zeros(6)]), T[:3, 3], atol=1e-9)
        R = ur.data.site("flange").xmat.reshape(3, 3)
        np.testing.assert_allclose(R @ r0, T[:3, :3], atol=1e-9)
    # fully stretched: flange at |a2| + |a3| from the shoulder axis
    assert abs(ur5_forward_kinematics(np.zeros(6))[0, 3]) == pytest.approx(0.81725)
    np.testing.assert_allclose(ur.u_max, [150, 150, 150, 28, 28, 28])


def test_ur5_pd_exploration_tracks_poorly_but_stably():
    ur = UR5Arm(noise_std=0.0)
    traj = run_episode(ur, ur.pd_controller(200), 200, np.random.default_rng(0))
    ref = ur.reference(ur.dt * np.arange(201))
    np.testing.assert_allclose(ref[0, 6:], 0.0)
    err = tracking_errors_deg(traj.true_states, ref, range(6))
    assert np.all(err["max"] < 30.0)  # stays near the reference...
    assert err["rms"].max() > 5.0  # ...but far from tracking it well
    stiff = UR5Arm(UR5Params(pd_kp=[2000.0] * 3 + [300.0] * 3, pd_kd=[100.0] * 3 + [10.0] * 3),
                   noise_std=0.0)  # fmt: skip
    better = run_episode(stiff, stiff.pd_controller(200), 200, np.random.default_rng(0))
    assert tracking_errors_deg(better.true_states, ref, range(6))["rms"].max() < err["rms"].max()


def test_tracking_policy_sees_the_error_at_step_t():
    ur = UR5Arm()
    ref = ur.reference(ur.dt * np.arange(11))
    pol = TrackingPolicy(ur.spec, 6, ur.u_max, ref, num_basis=5)
    x = torch.as_tensor(ref[3:4]).clone()
    z = pol.augment(x, 3)
    assert z.shape == (1, 24) and torch.all(z[:, 12:] == 0)
    assert not torch.allclose(pol(x, t=0), pol(x, t=3))


def test_tiny_tracking_run(tmp_path):
    torch.set_num_threads(1)
    cfg = tiny_config("ur5-tracking", episode_steps=15)
    run = RunDir.create(tmp_path / "r", config.to_toml(cfg))
    algo = make_algorithm(cfg, run)
    rows = algo.run()
    assert [(r["trial"], r["phase"]) for r in rows] == [
        (0, "explore"), (1, "model"), (1, "policy"), (1, "execute")
    ]  # fmt: skip
    explore = run.read_npz("trial_000/data.npz")
    pd = algo.system.pd_controller(15)
    np.testing.assert_allclose(explore["inputs"][0], pd(explore["states"][0], 0))
    with pytest.raises(config.ConfigError, match="exploration: 'pd'"):
        config.load("ur5-tracking", {"algorithm": "mcpilco"})


def _backend_starts(backend: str) -> str | None:
    code = (
        'import mujoco; m = mujoco.MjModel.from_xml_string(\'<mujoco><worldbody><geom size=".1"/>'
        "</worldbody></mujoco>'); mujoco.Renderer(m, 16, 16)"
    )
    env = {**os.environ, "MUJOCO_GL": backend}
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=60)  # fmt: skip
    return None if p.returncode == 0 else (p.stderr.strip().splitlines() or ["?"])[-1]


def test_headless_animate_gif(tmp_path):
    errors = {}
    for backend in ("egl", "osmesa"):
        err = _backend_starts(backend)
        if err is None:
            break
        errors[backend] = err
    else:
        pytest.skip(f"no offscreen OpenGL backend starts here: {errors}")
    cfg = config.load("mujoco-cartpole", {"episode_steps": 6})
    run = RunDir.create(tmp_path / "r", config.to_toml(cfg))
    x = np.zeros((7, 4))
    x[:, 1] = np.linspace(0, 1, 7)
    run.write_npz("trial_000/data.npz", states=x, true_states=x, inputs=np.zeros((6, 1)),
                  times=0.05 * np.arange(7))  # fmt: skip
    out = tmp_path / "a.gif"
    code = (
        "import sys; from mcpilco.cli import main; "
        f"sys.exit(main(['animate', {str(run.path)!r}, '--trial', '0', '--out', {str(out)!r}]))"
    )
    p = subprocess.run([sys.executable, "-c", code], env={**os.environ, "MUJOCO_GL": backend},
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert p.returncode == 0, p.stderr
    from PIL import Image

    im = Image.open(out)
    assert im.n_frames == 7 and im.size == (480, 360)
    first = np.asarray(im.convert("RGB"), dtype=float)
    im.seek(6)
    assert np.abs(np.asarray(im.convert("RGB"), dtype=float) - first).mean() > 0.1  # pole moved


def test_tiny_mujoco_cartpole_run(tmp_path):
    torch.set_num_threads(1)
    over = {
        "trials": 1,
        "episode_steps": 20,  # the success criterion looks at the last second
        "model": {"fit_iterations": 20},
        "policy": {"num_basis": 10},
        "optim": {"particles": 5, "max_steps_first": 5, "min_steps": 2, "n_s": 2,
                  "particles_saved": 2},
    }  # fmt: skip
    cfg = config.load("mujoco-cartpole", over)
    run = RunDir.create(tmp_path / "r", config.to_toml(cfg))
    algo = make_algorithm(cfg, run)
    assert isinstance(algo.system, MujocoCartPole)
    rows = algo.run()
    assert [r["phase"] for r in rows] == ["explore", "model", "policy", "execute"]
    d = run.read_npz("trial_000/data.npz")  # replayed on the ODE cart-pole: the same motion
    ode = CartPole(noise_std=0.0)
    replay = run_episode(ode, lambda x, t: d["inputs"][t], 20, np.random.default_rng(0),
                         d["true_states"][0])  # fmt: skip
    np.testing.assert_allclose(d["true_states"], replay.true_states, atol=1e-4)
