import numpy as np
import pytest
import torch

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
