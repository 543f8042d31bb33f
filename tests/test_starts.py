"""optim.starts: several starting policies screened, the one of lowest predicted cost goes on."""

import dataclasses

import pytest
import torch

from conftest import fitted_pendulum_model, pendulum_policy, torch_roundtrip
from mcpilco import config
from mcpilco.algorithms.mcpilco import MCPILCO
from mcpilco.config import ConfigError, OptimConfig
from mcpilco.costs import make_cost
from mcpilco.optimize import optimize_policy
from mcpilco.runs import RunDir

CFG = OptimConfig(particles=10, lr=0.05, min_steps=100, n_s=8, particles_saved=8)
COST = make_cost("pendulum")


@pytest.fixture(scope="module")
def setup():
    return fitted_pendulum_model(60)


def _run(setup, cfg, steps=12, **kw):
    system, model, init = setup
    pol = pendulum_policy(system)
    g = torch.Generator().manual_seed(3)
    res = optimize_policy(model, pol, init, COST, 10, cfg, steps, g, **kw)
    return res, pol, g


def test_the_start_of_lowest_screen_cost_goes_on_as_a_single_start_would(setup):
    system, model, init = setup
    cfg = dataclasses.replace(CFG, starts=3, start_steps=5)
    res, pol, g = _run(setup, cfg)
    assert [s["steps"] for s in res.starts] == [5, 5, 5]
    costs = [s["screen_cost"] for s in res.starts]
    assert len(set(costs)) == 3 and res.start == costs.index(min(costs))
    assert res.steps == 12 and res.stop_reason == "max_steps"

    # The winner alone: its start (a fresh draw from its generator unless it is start 0) and
    # its generator, optimised with one start for the whole budget.
    seeds = torch.randint(0, 2**62, (4,), generator=torch.Generator().manual_seed(3)).tolist()
    alone = pendulum_policy(system)
    ga = torch.Generator().manual_seed(seeds[res.start])
    if res.start:
        alone.reinitialize(ga)
    ref = optimize_policy(model, alone, init, COST, 10, CFG, 12, ga)
    assert res.trace == ref.trace
    assert torch.equal(g.get_state(), ga.get_state())
    for k, v in pol.state_dict().items():
        assert torch.equal(v, alone.state_dict()[k]), k


def test_one_start_is_the_single_start(setup):
    ref, _, ref_g = _run(setup, CFG)
    res, _, g = _run(setup, dataclasses.replace(CFG, starts=1, start_steps=5))
    assert res.trace == ref.trace and res.starts == [] and res.start is None
    assert torch.equal(g.get_state(), ref_g.get_state())


def test_the_screen_is_capped_at_the_phase_budget(setup):
    res, _, _ = _run(setup, dataclasses.replace(CFG, starts=2, start_steps=50), steps=12)
    assert [s["steps"] for s in res.starts] == [12, 12]
    assert res.steps == 12 and res.stop_reason == "max_steps"


def test_a_start_stopped_by_the_schedule_keeps_its_stop(setup):
    # no minimum, a signal always under the threshold and the floor at the first rate: every
    # search converges after n_s = 8 steps, within the screen
    cfg = dataclasses.replace(CFG, starts=2, start_steps=10, min_steps=0, sigma_s=1e9, lr_min=0.05)
    res, _, _ = _run(setup, cfg, steps=30)
    assert [s["stop_reason"] for s in res.starts] == ["converged", "converged"]
    assert res.steps == len(res.trace) < 10 and res.stop_reason == "converged"


def test_resume_after_the_screen_gives_the_same_result(setup):
    cfg = dataclasses.replace(CFG, starts=3, start_steps=4)
    ref, ref_pol, ref_g = _run(setup, cfg)
    states = []
    _run(setup, cfg, checkpoint=lambda s: states.append(torch_roundtrip(s)), checkpoint_every_s=0.0)
    assert states and all(len(s["trace"]) > 4 for s in states)  # none within the screen
    cut = next(s for s in states if len(s["trace"]) == 8)
    res, pol, g = _run(setup, cfg, resume=cut)
    assert res.trace == ref.trace and res.starts == ref.starts and res.start == ref.start
    assert torch.equal(g.get_state(), ref_g.get_state())
    for k, v in pol.state_dict().items():
        assert torch.equal(v, ref_pol.state_dict()[k]), k


def test_a_start_whose_cost_is_not_finite_is_ranked_last():
    from mcpilco.optimize import _screen_rank

    assert _screen_rank(None, "solved") < _screen_rank(3.0, "max_steps") < _screen_rank(4.0, "")
    assert _screen_rank(float("nan"), "max_steps") == float("inf")
    assert _screen_rank(1.0, "non-finite cost after re-initialisation") == float("inf")


def test_a_start_predicted_solved_ends_the_screen(setup):
    cfg = dataclasses.replace(CFG, starts=4, start_steps=5, solved_stop=0.5)
    res, _, _ = _run(setup, cfg, success=lambda s: True)
    assert res.starts == [{"steps": 0, "screen_cost": None, "stop_reason": "solved"}]
    assert res.start == 0 and res.steps == 0 and res.stop_reason == "solved"


@pytest.mark.parametrize(
    ("override", "pattern"),
    [
        ({"optim": {"starts": 0}}, r"optim\.starts: 0 is out of range"),
        ({"optim": {"start_steps": 0}}, r"optim\.start_steps: 0 is out of range"),
        (
            {"algorithm": "pilco", "optim": {"starts": 2, "solved_stop": 0.0}},
            r"optim\.starts: algorithm 'pilco' does not use the Adam schedule",
        ),
    ],
)
def test_config_validation(override, pattern):
    with pytest.raises(ConfigError, match=pattern):
        config.load("cartpole", override)


def test_a_run_records_the_screen_in_the_policy_phase(tmp_path):
    over = {
        "trials": 1,
        "episode_steps": 20,
        "model": {"fit_iterations": 30, "fit_lr": 0.05},
        "policy": {"num_basis": 10},
        "optim": {"particles": 8, "max_steps_first": 6, "starts": 2, "start_steps": 3},
    }
    cfg = config.load("pendulum", over)
    run = RunDir.create(tmp_path / "r", config.to_toml(cfg))
    MCPILCO(cfg, run).run()
    row = next(m for m in RunDir.open(run.path).metrics() if m["phase"] == "policy")
    assert [s["steps"] for s in row["starts"]] == [3, 3] and row["start"] in (0, 1)
    assert row["steps"] == 6
