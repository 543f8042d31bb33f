"""optim.solved_stop: stop the policy optimisation once the model predicts success."""

import dataclasses

import numpy as np
import pytest
import torch

from conftest import fitted_pendulum_model, pendulum_policy, torch_roundtrip
from mcpilco import config
from mcpilco.algorithms.mcpilco import MCPILCO
from mcpilco.config import ConfigError, OptimConfig
from mcpilco.costs import make_cost
from mcpilco.optimize import optimize_policy, predicted_success
from mcpilco.rollout import rollout
from mcpilco.runs import RunDir


@pytest.fixture(scope="module")
def setup():
    return fitted_pendulum_model(60)


# checks every 2 steps (n_s // 4) from step 6 on
CFG = OptimConfig(particles=10, lr=0.05, min_steps=6, n_s=8, particles_saved=8)
COST = make_cost("pendulum")


def _run(setup, cfg, steps=20, success=None, **kw):
    system, model, init = setup
    pol = pendulum_policy(system)
    g = torch.Generator().manual_seed(3)
    res = optimize_policy(model, pol, init, COST, 10, cfg, steps, g, success=success, **kw)
    return res, pol, g


def _angle_above(threshold):
    """A criterion some particles meet and others do not: final angle above ``threshold``."""
    return lambda s: bool(s[-1, 0] > threshold)


def test_off_changes_nothing(setup):
    calls = []
    ok = lambda s: calls.append(1) or True  # noqa: E731
    a, pa, ga = _run(setup, CFG)
    b, pb, gb = _run(setup, CFG, success=ok)
    assert not calls and a.trace == b.trace and a.stop_reason == b.stop_reason == "max_steps"
    assert a.solved_checks == b.solved_checks == []
    assert torch.equal(ga.get_state(), gb.get_state())
    for k, v in pa.state_dict().items():
        assert torch.equal(v, pb.state_dict()[k]), k


def test_a_starting_policy_predicted_to_succeed_takes_no_step(setup):
    cfg = dataclasses.replace(CFG, solved_stop=0.9)
    system, *_ = setup
    start = pendulum_policy(system).state_dict()
    res, pol, _ = _run(setup, cfg, success=lambda s: True)
    assert res.stop_reason == "solved" and res.steps == 0 and res.trace == []
    assert res.solved_checks == [[0, 1.0]]
    assert not pol.training
    for k, v in pol.state_dict().items():
        assert torch.equal(v, start[k]), k


def test_stops_at_the_first_check_when_predicted_solved(setup):
    cfg = dataclasses.replace(CFG, solved_stop=0.9)
    calls = []

    def later(s):  # fails on the starting policy's 8 particles, succeeds afterwards
        calls.append(1)
        return len(calls) > 8

    res, pol, _ = _run(setup, cfg, success=later)
    assert res.stop_reason == "solved" and res.steps == cfg.min_steps
    assert res.solved_checks == [[0, 0.0], [cfg.min_steps, 1.0]]
    assert not pol.training


def test_the_start_check_draws_nothing_from_the_generator(setup):
    """A failed check of the starting policy leaves the optimisation as it was: the same steps
    as a run whose criterion never passes at the start."""
    cfg = dataclasses.replace(CFG, solved_stop=0.9)
    calls = []

    def later(s):
        calls.append(1)
        return len(calls) > 8

    a, _, ga = _run(setup, cfg, success=later)
    b, _, gb = _run(setup, cfg, steps=cfg.min_steps, success=lambda s: False)
    assert a.trace == b.trace and torch.equal(ga.get_state(), gb.get_state())


def test_keeps_going_while_not_predicted_solved(setup):
    cfg = dataclasses.replace(CFG, solved_stop=0.5)
    res, _, _ = _run(setup, cfg, success=lambda s: False)
    assert res.stop_reason == "max_steps" and res.steps == 20
    assert res.solved_checks == [[0, 0.0]] + [[k, 0.0] for k in range(6, 21, 2)]


def test_fraction_is_that_of_fixed_particles_without_dropout(setup):
    system, model, init = setup
    pol = pendulum_policy(system)
    seen = []

    def recording(model, policy, x0, steps, generator, dropout=0.0):
        seen.append((x0.clone(), dropout, policy.training))
        return rollout(model, policy, x0, steps, generator, dropout=dropout)

    x0 = init.sample(8, torch.Generator().manual_seed(5))
    states, _ = rollout(model, pol, x0, 10, torch.Generator().manual_seed(6))
    thr = float(states[-1, :, 0].median().detach())  # about half the particles end above it
    crit = _angle_above(thr)
    a = predicted_success(model, pol, init, 10, 8, 5, recording, crit)
    b = predicted_success(model, pol, init, 10, 8, 5, recording, crit)
    assert a == b and 0.0 < a < 1.0
    assert torch.equal(seen[0][0], seen[1][0]) and seen[0][1] == 0.0 and not seen[0][2]
    pol.train()
    c = predicted_success(model, pol, init, 10, 8, 99, recording, crit)
    assert pol.training and not torch.equal(seen[2][0], seen[0][0]) and 0.0 <= c <= 1.0


def test_resume_across_a_check_gives_the_same_result(setup):
    system, model, init = setup
    # particles starting with a negative velocity never count, so the check never stops it
    x0 = init.sample(8, torch.Generator().manual_seed(5))
    states, _ = rollout(model, pendulum_policy(system), x0, 10, torch.Generator().manual_seed(6))
    above = _angle_above(float(states[-1, :, 0].median().detach()))
    crit = lambda s: bool(s[0, 1] > 0) and above(s)  # noqa: E731
    cfg = dataclasses.replace(CFG, solved_stop=1.0)
    ref, ref_pol, ref_g = _run(setup, cfg, steps=16, success=crit)
    assert [c[0] for c in ref.solved_checks] == [0, 6, 8, 10, 12, 14, 16]
    assert any(0.0 < c[1] < 1.0 for c in ref.solved_checks)

    states = []
    _run(setup, cfg, steps=16, success=crit, checkpoint=lambda s: states.append(torch_roundtrip(s)),
         checkpoint_every_s=0.0)  # fmt: skip
    cut = next(s for s in states if len(s["trace"]) == 7)  # after the check at step 6
    assert cut["solved_checks"] == ref.solved_checks[:2]
    res, pol, g = _run(setup, cfg, steps=16, success=crit, resume=cut)
    assert res.trace == ref.trace and res.solved_checks == ref.solved_checks
    assert res.stop_reason == ref.stop_reason
    assert torch.equal(g.get_state(), ref_g.get_state())
    for k, v in pol.state_dict().items():
        assert torch.equal(v, ref_pol.state_dict()[k]), k


def test_needs_a_success_criterion(setup):
    with pytest.raises(ValueError, match=r"optim\.solved_stop"):
        _run(setup, dataclasses.replace(CFG, solved_stop=0.9))


@pytest.mark.parametrize(
    ("override", "pattern"),
    [
        ({"success": "none", "optim": {"solved_stop": 0.9}}, r"optim\.solved_stop: .*'none'"),
        ({"optim": {"solved_stop": 1.5}}, r"optim\.solved_stop: 1\.5 is out of range"),
        ({"optim": {"solved_stop": -0.1}}, r"optim\.solved_stop: -0\.1 is out of range"),
        ({"optim": {"solved_stop": 0.9, "particles_saved": 0}}, r"optim\.solved_stop: .*0"),
        ({"algorithm": "blackdrops", "optim": {"solved_stop": 0.9}}, r"optim\.solved_stop"),
    ],
)
def test_config_validation(override, pattern):
    with pytest.raises(ConfigError, match=pattern):
        config.load("cartpole", override)
    config.load("cartpole", {"optim": {"solved_stop": 0.9}})  # fine with a criterion


def test_run_records_the_checks_in_the_policy_phase(tmp_path):
    over = {
        "trials": 1,
        "episode_steps": 40,
        "model": {"fit_iterations": 60, "fit_lr": 0.05},
        "policy": {"num_basis": 10},
        "optim": {
            "particles": 10,
            "max_steps_first": 12,
            "min_steps": 4,
            "n_s": 8,
            "particles_saved": 4,
            "solved_stop": 1.0,
        },
    }
    cfg = config.load("pendulum", over)
    run = RunDir.create(tmp_path / "r", config.to_toml(cfg))
    MCPILCO(cfg, run).run()
    row = next(m for m in RunDir.open(run.path).metrics() if m["phase"] == "policy")
    checks = row["solved_checks"]
    # the starting policy, then every window from min_steps on
    assert [c[0] for c in checks] == [0, *range(4, row["steps"] + 1, 2)]
    assert all(0.0 <= c[1] <= 1.0 for c in checks)
    assert row["stop_reason"] == ("solved" if checks[-1][1] >= 1.0 else "max_steps")
    off = config.load("pendulum", {**over, "optim": {**over["optim"], "solved_stop": 0.0}})
    run = RunDir.create(tmp_path / "off", config.to_toml(off))
    MCPILCO(off, run).run()
    row = next(m for m in RunDir.open(run.path).metrics() if m["phase"] == "policy")
    assert "solved_checks" not in row
    assert np.isfinite(row["cost"])


def test_confirm_repeats_a_passing_check_on_fresh_particles(setup):
    # a criterion true on the fixed check particles only (told apart by their start states):
    # the confirmation on fresh particles fails, so the optimisation goes on
    cfg = dataclasses.replace(CFG, solved_stop=0.9, solved_confirm=True)
    fixed = set()

    def on_fixed(states):
        return round(float(states[0, 0]), 12) in fixed

    res0, _, _ = _run(setup, dataclasses.replace(cfg, solved_confirm=False), success=lambda s: True)
    assert res0.stop_reason == "solved" and res0.steps == 0
    res, _, _ = _run(setup, cfg, success=lambda s: True)  # both pass: stops as before
    assert res.stop_reason == "solved" and res.solved_checks == [[0, 1.0, 1.0]]

    seeds = []
    real = predicted_success

    def spy(model, policy, initial, horizon, particles, seed, rollout_fn, success):
        seeds.append(seed)
        if len(seeds) == 1:  # the first (fixed) set: remember its start states
            g = torch.Generator().manual_seed(seed)
            x0 = initial.sample(particles, g, dtype=torch.float64)
            fixed.update(round(float(v), 12) for v in x0[:, 0])
        return real(model, policy, initial, horizon, particles, seed, rollout_fn, success)

    import mcpilco.optimize as opt_mod

    mp = pytest.MonkeyPatch()
    mp.setattr(opt_mod, "predicted_success", spy)
    try:
        res, _, _ = _run(setup, cfg, success=on_fixed)
    finally:
        mp.undo()
    assert res.stop_reason == "max_steps"  # never confirmed
    assert all(len(c) == 3 and c[1] == 1.0 and c[2] < 0.9 for c in res.solved_checks)
    assert len(set(seeds[1::2])) == len(seeds[1::2])  # a fresh set at every confirmation
    with pytest.raises(ConfigError, match=r"optim\.solved_confirm: confirms the stop"):
        config.load("cartpole-paper", {"optim": {"solved_confirm": True}})


def test_a_phase_without_steps_runs_resumes_and_reports(tmp_path, capsys):
    """When the model predicts success for the starting policy, the policy phase takes no step:
    its files and metrics are written (cost None) and the run reads back like any other."""
    from conftest import tiny_config
    from mcpilco.cli import main

    cfg = tiny_config("pendulum", episode_steps=25, success="pendulum", optim={"solved_stop": 0.5})
    run = RunDir.create(tmp_path / "r", config.to_toml(cfg))
    algo = MCPILCO(cfg, run)
    algo.success = lambda states, dt: True  # every particle succeeds
    rows = algo.run()
    pol = next(r for r in rows if r["phase"] == "policy")
    assert pol["steps"] == 0 and pol["stop_reason"] == "solved" and pol["cost"] is None
    assert pol["solved_checks"] == [[0, 1.0]]
    assert run.read_torch("trial_001/policy.pt") is not None
    again = MCPILCO(cfg, RunDir.open(run.path))  # a finished run: nothing left to do
    again.success = algo.success
    assert again.run() == rows
    assert main(["status", str(run.path)]) == 0
    assert main(["report", str(run.path), "--out", str(tmp_path / "rep")]) == 0
    capsys.readouterr()


def _stage_ends(trace):
    """The steps of a trace at which a new stage of the schedule began (lower learning rate)."""
    return [k for k in range(1, len(trace)) if trace[k]["lr"] < trace[k - 1]["lr"]]


def test_unsolved_stages_stops_at_the_end_of_a_stage_the_model_gives_no_chance(setup):
    full = dataclasses.replace(CFG, solved_stop=0.5)
    never = lambda s: False  # noqa: E731
    a, _, _ = _run(setup, full, steps=400, success=never)
    ends = _stage_ends(a.trace)
    assert len(ends) >= 2, "the fixture's schedule should decay twice within 400 steps"
    for k in (1, 2):
        cut = dataclasses.replace(full, unsolved_stages=k)
        b, _, _ = _run(setup, cut, steps=400, success=never)
        assert b.stop_reason == "unsolved" and b.steps == ends[k - 1]
        assert b.trace == a.trace[: ends[k - 1]]


def test_unsolved_stages_leaves_a_trial_with_a_predicted_success_to_the_schedule(setup):
    calls = []

    def once(s):  # one particle of the starting policy's check succeeds, none afterwards
        calls.append(1)
        return len(calls) == 1

    full = dataclasses.replace(CFG, solved_stop=0.5)
    a, _, _ = _run(setup, full, steps=400, success=lambda s: False)
    assert a.trace[-1]["lr"] < a.trace[0]["lr"]  # the schedule's stages ended, and
    b, _, _ = _run(setup, dataclasses.replace(full, unsolved_stages=1), steps=400, success=once)
    assert b.solved_checks[0] == [0, 1 / 8] and b.stop_reason == a.stop_reason
    assert b.trace == a.trace  # the option did not stop the optimisation at their end


def test_unsolved_stages_needs_the_solved_check():
    with pytest.raises(ConfigError, match=r"optim.unsolved_stages.*solved_stop is 0"):
        config.load("cartpole-paper", {"optim": {"unsolved_stages": 1}})
    assert config.load("cartpole", {"optim": {"unsolved_stages": 1}}).optim.unsolved_stages == 1


def test_unsolved_stages_applies_in_the_early_trials_only():
    from mcpilco.settings import trial_optim

    oc = config.load("cartpole", {"optim": {"unsolved_stages": 1, "early_trials": 2}}).optim
    assert [trial_optim(oc, k).unsolved_stages for k in range(1, 6)] == [1, 1, 0, 0, 0]
    assert [trial_optim(oc, k).particles for k in range(1, 6)] == [400] * 5


def test_unsolved_stages_counts_the_stages_across_a_resume(setup):
    cfg = dataclasses.replace(CFG, solved_stop=0.5, unsolved_stages=2)
    never = lambda s: False  # noqa: E731
    ref, ref_pol, _ = _run(setup, cfg, steps=400, success=never)
    assert ref.stop_reason == "unsolved"
    first_decay = _stage_ends(ref.trace)[0]
    states = []
    keep = lambda s: states.append(torch_roundtrip(s))  # noqa: E731
    _run(setup, cfg, steps=400, success=never, checkpoint=keep, checkpoint_every_s=0.0)
    cut = next(s for s in states if len(s["trace"]) == first_decay + 1)  # after the first decay
    assert cut["schedule"]["decays"] == 1
    res, pol, _ = _run(setup, cfg, steps=400, success=never, resume=cut)
    assert res.trace == ref.trace and res.stop_reason == "unsolved"
    for k, v in pol.state_dict().items():
        assert torch.equal(v, ref_pol.state_dict()[k]), k


def _scripted(counts, per_check=8):
    """A criterion whose ``k``-th check passes ``counts[k]`` of its particles (none after)."""
    calls = []

    def crit(s):
        k, j = divmod(len(calls), per_check)
        calls.append(1)
        return k < len(counts) and j < counts[k]

    return crit


def test_keep_best_check_returns_the_policy_checked_most_successful(setup):
    cfg = dataclasses.replace(CFG, solved_stop=0.9, keep_best_check=0.01)
    # checks at steps 0, 6, 8, ..., 20 and once more at the end: the best at step 8
    res, pol, _ = _run(setup, cfg, success=_scripted([0, 2, 6, 2, 2, 2, 2, 2, 2, 3]))
    off, never = dataclasses.replace(cfg, keep_best_check=0.0), lambda s: False
    plain, _, _ = _run(setup, off, success=never)
    _, pol_8, _ = _run(setup, off, steps=8, success=never)
    assert res.stop_reason == "max_steps" and res.trace == plain.trace and res.kept_check == 8
    assert res.solved_checks[-2:] == [[20, 0.25], [20, 3 / 8]]  # the last one at the end
    for k, v in pol.state_dict().items():
        assert torch.equal(v, pol_8.state_dict()[k]), k


def test_keep_best_check_keeps_the_last_policy_where_it_ties(setup):
    cfg = dataclasses.replace(CFG, solved_stop=0.9, keep_best_check=0.01)
    res, pol, _ = _run(setup, cfg, success=_scripted([0] + [2] * 9))
    off = dataclasses.replace(cfg, keep_best_check=0.0)
    plain, plain_pol, _ = _run(setup, off, success=lambda s: False)
    assert res.kept_check is None and res.trace == plain.trace
    for k, v in pol.state_dict().items():
        assert torch.equal(v, plain_pol.state_dict()[k]), k


def test_keep_best_check_keeps_the_last_policy_within_the_margin(setup):
    cfg = dataclasses.replace(CFG, solved_stop=0.9, keep_best_check=0.5)
    res, _, _ = _run(setup, cfg, success=_scripted([0, 2, 6, 2, 2, 2, 2, 2, 2, 3]))
    assert res.kept_check is None  # 6 / 8 at step 8 against 3 / 8 at the end
    cfg = dataclasses.replace(cfg, keep_best_check=3 / 8)
    res, _, _ = _run(setup, cfg, success=_scripted([0, 2, 6, 2, 2, 2, 2, 2, 2, 3]))
    assert res.kept_check == 8


def test_keep_best_check_leaves_a_solved_stop_alone(setup):
    cfg = dataclasses.replace(CFG, solved_stop=0.9, keep_best_check=0.01)
    res, _, _ = _run(setup, cfg, success=_scripted([0, 2, 6, 8]))
    assert res.stop_reason == "solved" and res.steps == 10 and res.kept_check is None
    assert res.solved_checks[-1] == [10, 1.0]


def test_keep_best_check_survives_a_resume(setup):
    cfg = dataclasses.replace(CFG, solved_stop=0.9, keep_best_check=0.01)
    counts = [0, 2, 6, 2, 2, 2, 2, 2, 2, 3]
    ref, ref_pol, _ = _run(setup, cfg, success=_scripted(counts))
    states = []
    keep = lambda s: states.append(torch_roundtrip(s))  # noqa: E731
    _run(setup, cfg, success=_scripted(counts), checkpoint=keep, checkpoint_every_s=0.0)
    cut = next(s for s in states if len(s["trace"]) == 12)  # after the best check (step 8)
    crit = _scripted(counts[len(cut["solved_checks"]) :])
    res, pol, _ = _run(setup, cfg, success=crit, resume=cut)
    assert res.trace == ref.trace and res.kept_check == 8
    for k, v in pol.state_dict().items():
        assert torch.equal(v, ref_pol.state_dict()[k]), k


def test_keep_best_check_needs_the_solved_check():
    with pytest.raises(ConfigError, match=r"optim.keep_best_check.*solved_stop.*0"):
        config.load("cartpole-paper", {"optim": {"keep_best_check": 0.1}})
    assert config.load("cartpole", {"optim": {"keep_best_check": 0.1}}).optim.keep_best_check == 0.1
