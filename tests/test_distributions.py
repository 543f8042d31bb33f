import numpy as np
import pytest
import torch

from mcpilco.config import InitialConfig
from mcpilco.distributions import InitialDistribution


def test_gaussian_moments():
    d = InitialDistribution.from_config(InitialConfig(mean=[1.0, -2.0], std=[0.1, 0.5]), 2)
    x = d.sample(20000, torch.Generator().manual_seed(0))
    np.testing.assert_allclose(x.mean(0).numpy(), [1, -2], atol=0.02)
    np.testing.assert_allclose(x.std(0).numpy(), [0.1, 0.5], rtol=0.03)
    assert d.sample_np(np.random.default_rng(0)).shape == (2,)


def test_uniform_bounds():
    d = InitialDistribution.from_config(
        InitialConfig(kind="uniform", low=[-1.0, 0.0], high=[1.0, 0.5]), 2
    )
    x = d.sample(5000, torch.Generator().manual_seed(0))
    assert (x[:, 0] >= -1).all() and (x[:, 0] <= 1).all() and (x[:, 1] <= 0.5).all()
    y = np.array([d.sample_np(np.random.default_rng(i)) for i in range(200)])
    assert (y[:, 1] >= 0).all() and (y[:, 1] <= 0.5).all()


def test_mixture_of_two_starts():
    cfg = InitialConfig(
        kind="mixture",
        means=[[-1.0, 0.0], [1.0, 0.0]],
        stds=[[0.01, 0.01], [0.01, 0.01]],
        weights=[1.0, 3.0],
    )
    d = InitialDistribution.from_config(cfg, 2)
    x = d.sample(8000, torch.Generator().manual_seed(0))[:, 0]
    assert ((x - 1).abs() < 0.1).double().mean().item() == pytest.approx(0.75, abs=0.02)
    assert (((x + 1).abs() < 0.1) | ((x - 1).abs() < 0.1)).all()


@pytest.mark.parametrize(
    ("cfg", "pattern"),
    [
        (InitialConfig(mean=[0.0]), r"initial\.mean: has 1 entries, the state has 2"),
        (InitialConfig(kind="uniform", low=[1.0, 1.0], high=[0.0, 2.0]), r"initial\.high\[0\]"),
        (InitialConfig(kind="mixture"), "at least one component"),
        (InitialConfig(kind="mixture", means=[[0.0, 0.0]], stds=[], weights=[1.0]), "needs 1 stds"),
        (InitialConfig(std=[-1.0, 1.0]), "non-negative"),
    ],
)
def test_bad_initial_config(cfg, pattern):
    with pytest.raises(ValueError, match=pattern):
        InitialDistribution.from_config(cfg, 2)
