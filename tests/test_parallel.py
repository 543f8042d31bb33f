"""Policy optimisation on several processes (:mod:`mcpilco.parallel`): the same optimisation as
on one, clear errors when a worker dies, workers that end with the main process, and configs
that cannot be split refused."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
import torch

from conftest import TINY, fitted_pendulum_model, pendulum_policy
from mcpilco import config
from mcpilco.algorithms import make_algorithm
from mcpilco.config import ConfigError, OptimConfig
from mcpilco.costs import make_cost
from mcpilco.optimize import optimize_policy
from mcpilco.parallel import ParticlePool, WorkerError, slices
from mcpilco.rollout import FusedStep
from mcpilco.runs import RunDir, read_jsonl, trace_file

HORIZON = 15


@pytest.fixture(scope="module")
def setup():
    return fitted_pendulum_model(40, steps=40)


TRACE = {"save_trace": True}  # the per-step costs compared below


def _optimise(setup, processes, steps=10, particles=21):
    system, model, init = setup
    pol, cost = pendulum_policy(system), make_cost("pendulum")
    # lr halves (and dropout falls from 0.25 to 0.125 to 0) within the 10 steps
    cfg = OptimConfig(particles=particles, lr=0.05, min_steps=2, n_s=2, sigma_s=10.0)
    g = torch.Generator().manual_seed(3)
    if processes == 1:
        res = optimize_policy(model, pol, init, cost, HORIZON, cfg, steps, g)
    else:
        with ParticlePool(processes, model, pol, init, cost, HORIZON, particles) as pool:
            res = optimize_policy(
                model, pol, init, cost, HORIZON, cfg, steps, g, particle_cost=pool.cost
            )
    return res, pol


def test_slices_cover_the_particles():
    assert slices(10, 3) == [(0, 3), (3, 7), (7, 10)]
    assert slices(5, 5) == [(k, k + 1) for k in range(5)]
    assert slices(400, 1) == [(0, 400)]


@pytest.mark.parametrize(("processes", "fused"), [(2, True), (3, True), (2, False)])
def test_split_optimisation_equals_one_process(setup, processes, fused, monkeypatch):
    if not fused:  # policy and model called apart, as for time-varying (tracking) policies
        monkeypatch.setattr(FusedStep, "build", classmethod(lambda cls, *a: None))
    one, p1 = _optimise(setup, 1)
    many, pn = _optimise(setup, processes)
    assert many.steps == one.steps == 10
    assert {e["dropout"] for e in one.trace} == {0.25, 0.125, 0.0}  # masks on and off
    for a, b in zip(one.trace, many.trace):
        assert a["lr"] == b["lr"] and a["dropout"] == b["dropout"]
        assert b["cost"] == pytest.approx(a["cost"], rel=1e-9, abs=0)
    assert one.trace[0]["cost"] != one.trace[-1]["cost"]  # the policy moved
    for k, v in p1.state_dict().items():
        torch.testing.assert_close(pn.state_dict()[k], v, rtol=1e-9, atol=1e-12)


def test_one_process_pool_is_the_plain_step(setup):
    # a pool of one forks nothing and sums nothing: the very numbers of the plain loop
    system, model, init = setup
    pol, cost = pendulum_policy(system), make_cost("pendulum")
    with ParticlePool(1, model, pol, init, cost, HORIZON, 9) as pool:
        assert pool.workers == []
        j = pool.cost(torch.Generator().manual_seed(1), 0.25)
        j.backward()
    g1 = [p.grad.clone() for p in pol.parameters()]
    pol2 = pendulum_policy(system)
    from mcpilco.optimize import expected_cost
    from mcpilco.rollout import rollout

    gen = torch.Generator().manual_seed(1)
    x0 = init.sample(9, gen)
    states, _ = rollout(model, pol2, x0, HORIZON, gen, dropout=0.25)
    j2 = expected_cost(states, cost)
    j2.backward()
    assert float(j.detach()) == pytest.approx(float(j2.detach()), rel=1e-12)
    for a, p in zip(g1, pol2.parameters()):
        torch.testing.assert_close(a, p.grad, rtol=1e-10, atol=1e-14)


def test_a_killed_worker_is_a_clear_error(setup):
    system, model, init = setup
    pol = pendulum_policy(system)
    pool = ParticlePool(3, model, pol, init, make_cost("pendulum"), HORIZON, 12)
    try:
        pool.cost(torch.Generator().manual_seed(0), 0.0).backward()  # works
        proc = pool.workers[1][0]
        os.kill(proc.pid, signal.SIGKILL)
        proc.join(5)
        t0 = time.monotonic()
        with pytest.raises(WorkerError, match=r"processes: worker process 2 of 3 .* died"):
            pool.cost(torch.Generator().manual_seed(0), 0.0)
        assert time.monotonic() - t0 < 5
    finally:
        pool.close()
    assert pool.workers == []


def test_a_failing_worker_names_its_error(setup, monkeypatch):
    system, model, init = setup
    pol = pendulum_policy(system)
    calls = []

    def bad_cost(states):
        calls.append(os.getpid())
        if os.getpid() != main:
            raise RuntimeError("boom in the worker")
        return make_cost("pendulum")(states)

    main = os.getpid()
    with ParticlePool(2, model, pol, init, bad_cost, HORIZON, 6) as pool:
        with pytest.raises(WorkerError, match="worker process 1 failed: RuntimeError: boom"):
            pool.cost(torch.Generator().manual_seed(0), 0.0)


def test_workers_end_with_the_main_process(tmp_path):
    # a main process that forks a pool and is then killed: its workers must not outlive it
    script = textwrap.dedent(
        """
        import time, types, torch
        from mcpilco.parallel import ParticlePool
        from mcpilco.policies.rbf import RBFPolicy
        from mcpilco.spec import StateSpec
        # the pool only looks at the model's device and outputs before a step
        model = types.SimpleNamespace(device=torch.device("cpu"), num_outputs=1)
        spec = StateSpec(("theta", "dtheta"), angles=(0,), positions=(0,), velocities=(1,))
        pol = RBFPolicy(spec, 1, 2.0, num_basis=4, generator=torch.Generator().manual_seed(0))
        init = types.SimpleNamespace(dim=2)
        pool = ParticlePool(3, model, pol, init, None, 5, 6)
        print(" ".join(str(p.pid) for p, _ in pool.workers), flush=True)
        time.sleep(60)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        pids = [int(p) for p in proc.stdout.readline().split()]
        assert len(pids) == 2
        proc.kill()
        proc.wait(10)
        deadline = time.monotonic() + 10
        alive = pids
        while alive and time.monotonic() < deadline:
            time.sleep(0.05)
            alive = [p for p in pids if _alive(p)]
        assert not alive
    finally:
        proc.kill()
        proc.stdout.close()


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (dead, not yet reaped by init) counts as ended
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[1][0] != "Z"
    except FileNotFoundError:
        return False


def test_whole_run_with_two_processes_equals_one(tmp_path, monkeypatch):
    calls = []
    cost = ParticlePool.cost
    monkeypatch.setattr(ParticlePool, "cost", lambda self, *a: calls.append(1) or cost(self, *a))
    rows = {}
    for n in (1, 2):
        cfg = config.load("pendulum", config.merge(TINY, {"processes": n, "optim": TRACE}))
        run = RunDir.create(tmp_path / f"p{n}", config.to_toml(cfg))
        make_algorithm(cfg, run).run()
        rows[n] = [read_jsonl(run.path / trace_file(t)) for t in (1, 2)]
    assert len(calls) == sum(len(r) for r in rows[2])  # the second run was split
    for a, b in zip(rows[1], rows[2]):
        assert len(a) == len(b) > 0
        for x, y in zip(a, b):
            assert y["cost"] == pytest.approx(x["cost"], rel=1e-8, abs=0)


@pytest.mark.parametrize(
    ("over", "match"),
    [
        ("cartpole-pilco", "processes: 2 processes need an algorithm .* not 'pilco'"),
        ("cartpole-blackdrops", "not 'blackdrops'"),
        ({"device": "cuda"}, "processes: 2 processes need device 'cpu'"),
        ({"optim": {"particles": 1}}, r"processes: 2 processes for 1 particles"),
    ],
)
def test_configs_that_cannot_be_split_are_refused(over, match):
    preset, over = (over, {}) if isinstance(over, str) else ("pendulum", over)
    with pytest.raises(ConfigError, match=match):
        config.load(preset, config.merge({"processes": 2}, over))
    assert config.load(preset, {"processes": 1}).processes == 1


def test_pms_run_with_two_processes_equals_one(tmp_path, monkeypatch):
    # MC-PILCO4PMS: the measurement noise is drawn for the whole batch and sliced too
    from conftest import TINY_PMS

    calls = []
    cost = ParticlePool.cost
    monkeypatch.setattr(ParticlePool, "cost", lambda self, *a: calls.append(1) or cost(self, *a))
    rows = {}
    for n in (1, 2):
        over = {"processes": n, "optim": TRACE}
        cfg = config.load("cartpole-pms", config.merge(TINY_PMS, over))
        run = RunDir.create(tmp_path / f"p{n}", config.to_toml(cfg))
        make_algorithm(cfg, run).run()
        rows[n] = read_jsonl(tmp_path / f"p{n}" / "trial_001" / "optim.jsonl")
    assert len(rows[1]) == len(rows[2]) == len(calls) > 0
    for x, y in zip(rows[1], rows[2]):
        assert y["cost"] == pytest.approx(x["cost"], rel=1e-8, abs=0)


def test_split_seeds_of_a_sweep(tmp_path):
    # sweep workers are daemonic processes, which multiprocessing forbids children: the pool
    # forks its workers itself
    from mcpilco.experiments.sweep import sweep

    over = config.merge(TINY, {"processes": 2, "trials": 1})
    res = sweep("pendulum", 2, tmp_path / "sw", over, workers=2)
    assert [r.status for r in res] == ["done", "done"], [r.error for r in res]


def test_processes_option_of_the_command_line():
    from mcpilco.cli import _load_config, build_parser

    for cmd in ("run", "sweep"):
        extra = ["--seeds", "2", "--workers", "1"] if cmd == "sweep" else []
        args = build_parser().parse_args([cmd, "pendulum", "--processes", "3", *extra])
        assert _load_config(args).processes == 3
    with pytest.raises(ConfigError, match="processes: 0 is out of range"):
        config.load("pendulum", {"processes": 0})  # the option itself: test_cli_options.py
    assert config.load("pendulum").processes == 1


def test_a_stuck_worker_times_out(setup):
    system, model, init = setup
    main = os.getpid()

    def slow_cost(states):
        if os.getpid() != main:
            time.sleep(30)
        return make_cost("pendulum")(states)

    pol = pendulum_policy(system)
    pool = ParticlePool(2, model, pol, init, slow_cost, HORIZON, 6, timeout_s=0.5)
    t0 = time.monotonic()
    with pytest.raises(WorkerError, match=r"worker process 1 of 2 .* did not answer within 0.5 s"):
        pool.cost(torch.Generator().manual_seed(0), 0.0)
    pool.close()  # terminates the sleeping worker
    assert time.monotonic() - t0 < 10 and pool.workers == []
