"""PILCO and Black-DROPS baselines: CMA-ES, batched policies, tiny runs, resume, refusals."""

import math

import numpy as np
import pytest
import torch

from mcpilco import config
from mcpilco.algorithms import ALGORITHMS, MCPILCO, make_algorithm
from mcpilco.algorithms.blackdrops import BlackDrops, cmaes, population_cost
from mcpilco.algorithms.pilco import PILCO, MomentLBFGS, PseudoTargets
from mcpilco.moments import feature_moments, policy_moments
from mcpilco.policies.rbf import RBFPolicy
from mcpilco.runs import RunDir, read_jsonl
from mcpilco.systems.cartpole import CARTPOLE_SPEC

TINY = {
    "trials": 1,
    "episode_steps": 40,
    "model": {"fit_iterations": 120, "fit_lr": 0.05},
    "policy": {"num_basis": 10},
    "optim": {"particles": 50, "particles_saved": 5, "save_trace": True},
    "pilco": {"iterations": 6},
    "blackdrops": {"max_evals": 300, "particles": 10, "restarts": 0},
}


def tiny(algorithm, **over):
    base = config.merge(TINY, {"algorithm": algorithm})
    if algorithm == "pilco":
        base = config.merge(base, {"model": {"kind": "delta", "kernel": "se"}})
    return config.load("pendulum", config.merge(base, over))


def run(path, cfg, events=None):
    rd = RunDir.create(path, config.to_toml(cfg))
    make_algorithm(cfg, rd, events).run()
    return RunDir.open(path)


def test_registered():
    assert ALGORITHMS["pilco"] is PILCO and ALGORITHMS["blackdrops"] is BlackDrops
    assert ALGORITHMS["pilco"].keywords["optimiser"] is MomentLBFGS
    for name in ("cartpole-pilco", "cartpole-blackdrops"):
        cfg, ref = config.load(name), config.load("cartpole-paper")
        assert (cfg.system, cfg.episode_steps, cfg.trials, cfg.exploration, cfg.cost) == (
            ref.system,
            ref.episode_steps,
            ref.trials,
            ref.exploration,
            ref.cost,
        )


@pytest.mark.parametrize(
    "over, words",
    [
        ({"model": {"kernel": "se+poly", "kind": "delta"}}, ["model.kernel = 'se+poly'"]),
        ({"model": {"kernel": "se", "kind": "speed"}}, ["model.kind = 'speed'"]),
        ({"model": {"kernel": "poly"}}, ["model.kernel = 'poly'", "model.kind = 'speed'"]),
    ],
)
def test_pilco_refuses_other_kernels_and_speed_integration(over, words):
    with pytest.raises(config.ConfigError) as e:
        config.load("cartpole-paper", config.merge({"algorithm": "pilco"}, over))
    msg = str(e.value)
    for w in [*words, "supports only squared-exponential", "model.kind = 'delta'"]:
        assert w in msg, msg


def test_pilco_refuses_a_cost_without_gaussian_expectation():
    with pytest.raises(config.ConfigError, match=r"cost.name: 'trajectory'.*supports the costs"):
        config.load("cartpole-pilco", {"cost": {"name": "trajectory"}})


def test_blackdrops_ranges():
    with pytest.raises(config.ConfigError, match=r"blackdrops\.particles"):
        config.load("cartpole-blackdrops", {"blackdrops": {"particles": 0}})


def test_cmaes_finds_the_optimum_of_a_known_problem():
    target = np.array([1.0, -2.0, 0.5, 3.0])
    scales = np.array([1.0, 10.0, 0.1, 3.0])

    def f(ys):  # ill-conditioned quadratic, whole population at once
        return (((ys - target) * scales) ** 2).sum(-1)

    res = cmaes(
        f,
        lambda r: np.zeros(4),
        1.0,
        np.random.default_rng(0),
        restarts=1,
        max_evals=3000,
        tolfun=1e-14,
    )
    assert len(res.means) == 2 and res.evaluations > 0
    for m in res.means:
        np.testing.assert_allclose(m, target, atol=1e-4)
    # reproducible from the generator alone, whatever numpy's global state
    np.random.seed(123)  # noqa: NPY002
    again = cmaes(
        f,
        lambda r: np.zeros(4),
        1.0,
        np.random.default_rng(0),
        restarts=1,
        max_evals=3000,
        tolfun=1e-14,
    )
    np.testing.assert_array_equal(again.means[1], res.means[1])
    assert [e["cost"] for e in again.trace] == [e["cost"] for e in res.trace]


def test_cmaes_penalises_non_finite_values():
    res = cmaes(
        lambda ys: np.where(ys[:, 0] > 0, np.nan, (ys**2).sum(-1)),
        lambda r: np.full(2, -1.0),
        0.5,
        np.random.default_rng(1),
        max_evals=400,
    )
    assert res.penalised > 0 and res.means[0][0] <= 0.1


def test_batched_policy_equals_each_policy():
    g = torch.Generator().manual_seed(0)
    pols = [RBFPolicy(CARTPOLE_SPEC, 1, 10.0, num_basis=7, generator=g) for _ in range(3)]
    theta = torch.stack([p.flatten() for p in pols])
    x = torch.randn(3, 11, 4, generator=g, dtype=torch.float64)
    u = pols[0].batched(theta, x)
    for k, p in enumerate(pols):
        torch.testing.assert_close(u[k], p(x[k]))
    q = RBFPolicy(CARTPOLE_SPEC, 1, 10.0, num_basis=7)
    q.load_vector(theta[2])
    torch.testing.assert_close(q(x[0]), pols[2](x[0]))


def test_population_cost_equals_separate_rollouts(tmp_path):
    cfg = tiny("blackdrops", trials=0)
    rd = run(tmp_path / "r", cfg)
    alg = BlackDrops(cfg, rd)
    alg._fit_model(1)
    g = torch.Generator().manual_seed(3)
    x0, eps = alg.optimiser.noise(6, g)
    pols = [alg.policy]
    pols.append(RBFPolicy(alg.spec, 1, 6.0, num_basis=10, generator=g, weight_range=1.0))
    theta = torch.stack([p.flatten() for p in pols])
    both = population_cost(alg.model, alg.policy, theta, x0, eps, alg.cost_fn)
    for k, p in enumerate(pols):
        xs, x = [x0], x0
        with torch.no_grad():
            for t in range(cfg.episode_steps):
                x = alg.model.step(x, p(x), eps[t])
                xs.append(x)
        single = alg.cost_fn(torch.stack(xs)).mean(-1).sum()
        torch.testing.assert_close(both[k], single)


def test_blackdrops_tiny_pendulum_beats_exploration(tmp_path):
    torch.set_num_threads(1)
    rd = run(tmp_path / "bd", tiny("blackdrops"))
    rows = {(m["trial"], m["phase"]): m for m in rd.metrics()}
    assert rows[(1, "execute")]["cost"] < rows[(0, "explore")]["cost"] - 5
    pol = rows[(1, "policy")]
    assert pol["evaluations"] >= 300 and pol["steps"] == len(
        read_jsonl(rd.path / "trial_001/optim.jsonl")
    )
    assert rd.read_npz("trial_001/particles.npz")["states"].shape == (41, 5, 2)


def test_blackdrops_resume_equals_uninterrupted(tmp_path):
    cfg = tiny("blackdrops", blackdrops={"max_evals": 60, "restarts": 1})
    ref = run(tmp_path / "ref", cfg)

    class Stop(Exception):
        pass

    def crash(kind, info):
        if kind == "optim_step" and info["step"] == 3:
            raise Stop

    rd = RunDir.create(tmp_path / "cut", config.to_toml(cfg))
    with pytest.raises(Stop):
        make_algorithm(cfg, rd, crash).run()
    make_algorithm(config.load(rd.path / "config.toml"), RunDir.open(rd.path)).run()
    a = ref.read_torch("trial_001/policy.pt")
    b = RunDir.open(rd.path).read_torch("trial_001/policy.pt")
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_pilco_tiny_run_end_to_end(tmp_path):
    torch.set_num_threads(1)
    cfg = tiny("pilco", episode_steps=25, pilco={"iterations": 4, "restarts": 1})
    rd = run(tmp_path / "p", cfg)
    rows = {(m["trial"], m["phase"]): m for m in rd.metrics()}
    pol = rows[(1, "policy")]
    trace = read_jsonl(rd.path / "trial_001/optim.jsonl")
    # one restart, plus one more for each stalled start (a fresh policy of this tiny setting
    # can end its 4 iterations dead)
    stalled = pol["stalled_starts"]
    assert pol["steps"] == len(trace) > 0 and pol["reinitialisations"] == 1 + stalled
    assert {e["start"] for e in trace} == set(range(2 + stalled))
    # the chosen policy is the best start and not worse than where L-BFGS began
    first = next(e["cost"] for e in trace if e["start"] == 0)
    assert pol["cost"] <= first + 1e-9
    p = rd.read_npz("trial_001/particles.npz")
    assert p["mean"].shape == (26, 2) and p["cov"].shape == (26, 2, 2)
    assert np.all(np.linalg.eigvalsh(p["cov"]) > -1e-9)
    assert rows[(1, "execute")]["cost"] > 0


def test_cmaes_needs_no_working_directory(tmp_path, monkeypatch):
    # cma builds a file logger even with logging off and resolves its file prefix against the
    # working directory; a sweep whose working directory was removed must still run
    gone = tmp_path / "gone"
    gone.mkdir()
    monkeypatch.chdir(gone)
    gone.rmdir()
    res = cmaes(lambda ys: (ys**2).sum(-1), lambda r: np.ones(3), 0.5, np.random.default_rng(0))
    assert res.evaluations > 0 and np.abs(res.means[0]).max() < 1e-3


@pytest.mark.parametrize("failure", ["linalg", "nan"])
def test_pilco_recovers_from_a_failed_line_search_evaluation(tmp_path, monkeypatch, failure):
    # the moment matching can break (an indefinite state covariance) or give a NaN at a long
    # line-search step; L-BFGS must go on from the best point instead of dying or accepting it
    torch.set_num_threads(1)
    plain = MomentLBFGS.expected_cost
    calls = []

    def flaky(self, policy=None):
        calls.append(len(calls))
        if len(calls) == 3:
            if failure == "linalg":
                raise torch.linalg.LinAlgError("linalg.cholesky: not positive-definite")
            return plain(self, policy) * float("nan")
        return plain(self, policy)

    monkeypatch.setattr(MomentLBFGS, "expected_cost", flaky)
    cfg = tiny("pilco", episode_steps=25, pilco={"iterations": 6, "restarts": 0})
    rd = run(tmp_path / "p", cfg)
    pol = next(m for m in rd.metrics() if m["trial"] == 1 and m["phase"] == "policy")
    trace = read_jsonl(rd.path / "trial_001/optim.jsonl")
    assert pol["nan_resamples"] == 1 and math.isfinite(pol["cost"])
    # the failed evaluation is not in the trace; the rest of the start ran at half the step
    assert len(trace) == len(calls) - 2  # minus the failure and the final evaluation
    lrs = [e["lr"] for e in trace]
    assert lrs[:2] == [cfg.pilco.lr] * 2 and set(lrs[2:]) == {cfg.pilco.lr / 2}
    assert all(math.isfinite(e["cost"]) for e in trace)
    assert pol["cost"] <= min(e["cost"] for e in trace[:2]) + 1e-9


def test_pilco_draws_a_fresh_policy_when_the_warm_start_stalls(tmp_path, monkeypatch):
    # a policy that is flat along the whole predicted trajectory (all basis functions far away,
    # zero weights) has a zero gradient: L-BFGS stops at its first point, and warm-starting
    # from it would hand the dead policy on from trial to trial
    torch.set_num_threads(1)
    plain = MCPILCO.load_policy

    def dead(self, trial):
        plain(self, trial)
        with torch.no_grad():
            self.policy.centres.fill_(1e3)
            self.policy.weights.zero_()

    monkeypatch.setattr(MCPILCO, "load_policy", dead)
    cfg = tiny("pilco", trials=2, episode_steps=25, pilco={"iterations": 6, "restarts": 0})
    rd = run(tmp_path / "p", cfg)
    rows = {(m["trial"], m["phase"]): m for m in rd.metrics()}
    assert rows[(1, "policy")]["stalled_starts"] == 0  # the first trial begins from scratch
    pol = rows[(2, "policy")]
    trace = read_jsonl(rd.path / "trial_002/optim.jsonl")
    assert pol["stalled_starts"] == 1 and pol["reinitialisations"] == 1
    flat = [e for e in trace if e["start"] == 0]
    fresh = [e for e in trace if e["start"] == 1]
    assert len(flat) == 1 and len(fresh) > 1
    assert pol["cost"] < flat[0]["cost"]
    assert pol["cost"] <= min(e["cost"] for e in fresh) + 1e-9
    w = rd.read_torch("trial_002/policy.pt")["weights"]
    assert bool((w != 0).any())


@pytest.mark.parametrize("failures", [0, 1], ids=["clean", "after-a-failed-evaluation"])
def test_pilco_draws_a_fresh_policy_when_a_start_ends_dead(tmp_path, monkeypatch, failures):
    # a start that takes several L-BFGS steps but ends with a policy doing nothing along the
    # predicted trajectory (its basis functions moved away from the visited states) counts as
    # stalled too, also when it recovered from a failed evaluation on the way: one more start
    # from a fresh policy, the better of the two is kept
    torch.set_num_threads(1)
    real = MomentLBFGS._lbfgs
    seen = {}

    def deadening(self, trial, start, trace):
        cost, failed = real(self, trial, start, trace)
        seen[(trial, start)] = self.dead_policy()  # what the optimiser left: alive
        if trial == 2 and start == 0:
            with torch.no_grad():
                self.policy.centres.add_(1e3)
            cost = float(self.expected_cost().detach())
            seen["dead"] = self.dead_policy()
            failed += failures
        return cost, failed

    monkeypatch.setattr(MomentLBFGS, "_lbfgs", deadening)
    cfg = tiny("pilco", trials=2, episode_steps=25, pilco={"iterations": 6, "restarts": 0})
    rd = run(tmp_path / "p", cfg)
    rows = {(m["trial"], m["phase"]): m for m in rd.metrics()}
    assert not seen[(1, 0)] and not seen[(2, 0)] and seen["dead"]
    assert rows[(1, "policy")]["stalled_starts"] == 0  # a live policy: one start only
    pol = rows[(2, "policy")]
    assert pol["stalled_starts"] == 1 and pol["reinitialisations"] == 1
    trace = read_jsonl(rd.path / "trial_002/optim.jsonl")
    assert len([e for e in trace if e["start"] == 0]) > 1  # not the first-point stall
    assert len([e for e in trace if e["start"] == 1]) > 1
    centres = rd.read_torch("trial_002/policy.pt")["centres"]
    assert bool((centres.abs() < 100).all())  # the fresh start won over the dead policy


def test_pseudo_targets_are_the_network_in_other_coordinates():
    # the view's weights are the network's until its targets move; the moment matching
    # differentiates through the centres, the lengthscales and the targets, and write_back
    # hands the moved weights to the network
    g = torch.Generator().manual_seed(0)
    policy = RBFPolicy(CARTPOLE_SPEC, 1, 10.0, num_basis=6, generator=g)
    view = PseudoTargets(policy, 0.01)
    assert torch.allclose(view.weights, policy.weights, atol=1e-9)
    assert view.centres is policy.centres and view.u_max is policy.u_max
    names = {id(p) for p in view.parameters_to_search()}
    assert names == {id(policy.centres), id(policy.log_lengthscales), id(view.targets)}
    m = torch.tensor([0.0, 0.3, 0.0, 0.0], dtype=torch.float64)
    s = 0.01 * torch.eye(4, dtype=torch.float64)
    mf, sf, _ = feature_moments(CARTPOLE_SPEC, m, s)
    policy_moments(view, mf, sf).mean.sum().backward()
    assert all(
        p.grad is not None and bool(p.grad.abs().sum() > 0) for p in view.parameters_to_search()
    )
    with torch.no_grad():
        view.targets.add_(1.0)
    moved = view.weights.detach().clone()
    assert not torch.allclose(moved, policy.weights)
    view.write_back()
    assert torch.equal(policy.weights.detach(), moved)


def test_pilco_initial_policy_sits_at_the_initial_states(tmp_path):
    # PILCO's own first policy: centres at the features of start states (the cart-pole
    # hangs: cos theta near 1), lengthscales as configured, inputs near zero at the start
    cfg = config.load("cartpole-pilco-native")
    loop = make_algorithm(cfg, RunDir.create(tmp_path / "r", config.to_toml(cfg)))
    loop.optimiser.fresh_policy(torch.Generator().manual_seed(0))
    pol = loop.policy
    cos = pol.centres[:, 4]
    assert bool((cos > 0.9).all()) and bool((pol.centres[:, :3].abs() < 0.5).all())
    assert torch.allclose(
        pol.lengthscales, torch.tensor([1.0, 1.0, 1.0, 0.7, 0.7], dtype=torch.float64)
    )
    with torch.no_grad():
        u = pol(loop.initial.sample(1000, torch.Generator().manual_seed(1))).abs()
    # pseudo-targets of 0.1 N, the network between its centres up to about 1 N
    assert float(u.median()) < 0.02 * cfg.system.u_max and float(u.max()) < 0.2 * cfg.system.u_max


@pytest.mark.parametrize(
    ("search", "init", "runs_off"),
    [("targets", "initial", False), ("weights", "box", True)],
    ids=["pilco-coordinates", "weights-from-a-box"],
)
def test_pilco_lengthscales_stay_finite_in_pilco_coordinates(tmp_path, search, init, runs_off):
    # on its own cart-pole, L-BFGS in the network's weights follows a valley where lengthscales
    # and weights grow together without end (after trial 1 the policy ignored three of its
    # five features and PILCO never learned); in PILCO's coordinates it does not
    torch.set_num_threads(1)
    cfg = config.load(
        "cartpole-pilco-native",
        {"trials": 1, "pilco": {"iterations": 40, "search": search, "init": init},
         "optim": {"particles_saved": 2}},
    )  # fmt: skip
    rd = run(tmp_path / "p", cfg)
    log_l = rd.read_torch("trial_001/policy.pt")["log_lengthscales"]
    assert bool((log_l.abs() > 5).any()) == runs_off, log_l.tolist()


def test_pilco_search_settings_are_checked():
    with pytest.raises(config.ConfigError, match=r"pilco\.search"):
        config.load("cartpole-pilco-native", {"pilco": {"search": "raw"}})
    with pytest.raises(config.ConfigError, match=r"pilco\.target_noise"):
        config.load("cartpole-pilco-native", {"pilco": {"target_noise": 0.0}})
