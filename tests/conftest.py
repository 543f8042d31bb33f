import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from mcpilco.policies.exploration import RandomPolicy
from mcpilco.systems import Pendulum, run_episode

# A pendulum run that takes a second or two: for tests of the run machinery (faults, recovery),
# not of learning. Use as ``config.load("pendulum", TINY)``.
TINY = {
    "trials": 2,
    "episode_steps": 10,
    "success": "none",
    "model": {"fit_iterations": 8, "fit_lr": 0.05},
    "policy": {"num_basis": 4},
    "optim": {
        "particles": 4,
        "max_steps_first": 5,
        "max_steps": 5,
        "min_steps": 2,
        "n_s": 2,
        "particles_saved": 2,
    },
}


def tiny_config(preset: str, **over):
    """``preset`` shrunk to a one-trial run of a second or two (``TINY`` with one trial), then
    the overrides ``over`` (config sections as dicts)."""
    from mcpilco import config

    return config.load(preset, config.merge({**TINY, "trials": 1}, over))


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def pendulum_data(episodes: int, steps: int = 60, seed: int = 0):
    """Measured (states, inputs) of random-input episodes on the pendulum, and the trajectories."""
    rng = np.random.default_rng(seed)
    system = Pendulum()
    trajs = [
        run_episode(system, RandomPolicy(system.u_max, rng), steps, rng) for _ in range(episodes)
    ]
    return system, trajs


CC = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler (cc, gcc or clang) on PATH")


def compile_c(folder: Path, header: str, main: str) -> Path:
    """Write ``policy.h`` and ``main.c`` into ``folder`` and compile them strictly (C99, all
    warnings as errors); returns the executable."""
    (folder / "policy.h").write_text(header)
    (folder / "main.c").write_text(main)
    exe = folder / "policy_test"
    flags = ["-std=c99", "-O2", "-Wall", "-Wextra", "-pedantic", "-Werror"]
    res = subprocess.run(
        [CC, *flags, "-o", str(exe), str(folder / "main.c"), "-lm"],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    return exe


def fitted_pendulum_model(fit_iterations: int, steps: int = 60):
    """(system, speed-integration SE model fitted on 2 random pendulum episodes, initial
    distribution): the small setting of the policy-optimisation tests."""
    from mcpilco.config import InitialConfig, ModelConfig
    from mcpilco.distributions import InitialDistribution
    from mcpilco.models import SpeedIntegrationModel, make_kernel_factory

    system, trajs = pendulum_data(2, steps=steps)
    model_cfg = ModelConfig(fit_iterations=fit_iterations, fit_lr=0.05)
    model = SpeedIntegrationModel(system.spec, 1, system.dt, make_kernel_factory("se"), model_cfg)
    model.fit([(t.states, t.inputs) for t in trajs])
    return system, model, InitialDistribution.from_config(InitialConfig(), 2)


def pendulum_policy(system, seed: int = 0):
    """The 10-basis RBF policy of the policy-optimisation tests, drawn from ``seed``."""
    from mcpilco.policies.rbf import RBFPolicy

    g = torch.Generator().manual_seed(seed)
    return RBFPolicy(system.spec, 1, system.u_max, num_basis=10, generator=g)


def torch_roundtrip(state):
    """``state`` written by ``torch.save`` and read back, as a checkpoint would be."""
    import io

    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    return torch.load(buf, weights_only=False)


def reference_trajectory(system, x0, inputs, rtol: float, atol: float) -> np.ndarray:
    """Tight-tolerance DOP853 solution of an ODE plant, restarted at every zero-order-hold
    interval: ``[T+1, dx]``."""
    xs = [np.asarray(x0, dtype=float)]
    for u in inputs:
        sol = solve_ivp(
            lambda t, y, u=u: system.dynamics(y, u, system.params),
            (0.0, system.dt),
            xs[-1],
            method="DOP853",
            rtol=rtol,
            atol=atol,
        )
        xs.append(sol.y[:, -1])
    return np.array(xs)


# A cart-pole MC-PILCO4PMS run of a few seconds, for the PMS and serve tests: in float64 with
# the paper's SE + polynomial model and no solved stop, as the tests compare numbers closely
# (the preset's own model, dtype and stop: test_pms.py::test_the_preset_as_shipped_runs).
TINY_PMS = {
    "trials": 1,
    "episode_steps": 30,
    "dtype": "float64",
    "model": {"fit_iterations": 30, "fit_lr": 0.05, "kernel": "se+poly", "features": "none"},
    "policy": {"num_basis": 10},
    "optim": {
        "solved_stop": 0.0,
        "particles": 8,
        "max_steps_first": 6,
        "max_steps": 6,
        "min_steps": 2,
        "n_s": 2,
        "particles_saved": 3,
    },
}


@pytest.fixture(scope="session")
def _finished_tiny(tmp_path_factory):
    """One finished TINY pendulum run (exploration and two learning trials), made once."""
    from mcpilco import config
    from mcpilco.algorithms import MCPILCO
    from mcpilco.runs import RunDir

    torch.set_num_threads(1)
    cfg = config.load("pendulum", TINY)
    path = tmp_path_factory.mktemp("finished") / "run"
    MCPILCO(cfg, RunDir.create(path, config.to_toml(cfg))).run()
    return path


@pytest.fixture
def tiny_run(_finished_tiny, tmp_path):
    """A private copy of a finished TINY pendulum run (``trial_000`` .. ``trial_002``)."""
    import shutil

    path = tmp_path / "run"
    shutil.copytree(_finished_tiny, path)
    (path / ".lock").unlink(missing_ok=True)
    return path


@pytest.fixture
def tiny_config_file(tmp_path):
    """The TINY pendulum config as a TOML file, for ``mcpilco run --config``."""
    from mcpilco import config

    path = tmp_path / "tiny.toml"
    path.write_text(config.to_toml(config.load("pendulum", TINY)))
    return path
