import numpy as np
import pytest
import torch

from mcpilco.policies.exploration import RandomPolicy
from mcpilco.systems import Pendulum, run_episode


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
