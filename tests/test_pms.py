import numpy as np
import pytest
import torch

from conftest import TINY_PMS, tiny_config
from mcpilco import config, rollout_kernel
from mcpilco.algorithms import ALGORITHMS, make_algorithm
from mcpilco.algorithms.pms import MCPILCO4PMS
from mcpilco.measurement import MeasuredSystem, MeasurementModel, offline_process
from mcpilco.rollout import FusedStep, pms_rollout
from mcpilco.runs import RunDir


def tiny(preset="cartpole-pms", **over):
    return config.load(preset, config.merge(TINY_PMS, over))


def run_tiny(path, cfg):
    run = RunDir.create(path, config.to_toml(cfg))
    algo = make_algorithm(cfg, run)
    algo.run()
    return algo, RunDir.open(path)


@pytest.fixture(scope="module")
def pms_run(tmp_path_factory):
    torch.set_num_threads(1)
    return run_tiny(tmp_path_factory.mktemp("pms") / "run", tiny())


@pytest.fixture(scope="module")
def pms_run32(tmp_path_factory):
    torch.set_num_threads(1)
    return run_tiny(tmp_path_factory.mktemp("pms32") / "run", tiny(dtype="float32"))


def test_registered_and_presets_load():
    assert ALGORITHMS["mcpilco4pms"] is MCPILCO4PMS
    plain = config.load("cartpole-pms-plain")
    pms = config.load("cartpole-pms")
    assert plain.algorithm == "mcpilco" and pms.algorithm == "mcpilco4pms"
    assert plain.measurement == pms.measurement and plain.system == pms.system
    assert abs(pms.system.dt - 1 / 30) < 1e-12 and pms.measurement.position_noise_std == 3e-3


def test_the_preset_as_shipped_runs(tmp_path):
    # TINY_PMS pins the paper's model in float64; the preset ships the default cart-pole's
    # semi-parametric model, float32 rollouts and solved stop, measured in docs/pms.md
    s = config.load("cartpole-pms")
    own = (s.dtype, s.model.kernel, s.model.features, s.optim.solved_stop)
    assert own == ("float32", "se+features", "cartpole", 0.98)
    model = {"kernel": s.model.kernel, "features": s.model.features}
    over = {"dtype": s.dtype, "model": model, "optim": {"solved_stop": s.optim.solved_stop}}
    _, run = run_tiny(tmp_path / "run", tiny(**over))
    rows = run.metrics()
    assert [r["phase"] for r in rows] == ["explore", "model", "policy", "execute"]
    assert np.isfinite(rows[2]["cost"]) and 0 <= rows[2]["predicted_success"] <= 1
    assert np.isfinite(rows[3]["cost"])


def test_pms_run_end_to_end(pms_run):
    algo, run = pms_run
    assert isinstance(algo.system, MeasuredSystem)
    rows = run.metrics()
    assert [(r["trial"], r["phase"]) for r in rows] == [
        (0, "explore"),
        (1, "model"),
        (1, "policy"),
        (1, "execute"),
    ]
    # The model saw the offline-processed data: first and last samples dropped per trial.
    assert rows[1]["transitions"] == 30 - 2
    d = run.read_npz("trial_000/data.npz")
    # Recorded states are the online estimate: noisy positions, estimated velocities.
    err = d["states"][:, :2] - d["true_states"][:, :2]
    assert 5e-4 < err.std() < 1e-2
    est = algo.chain.measurement.estimator().run(d["states"][:, :2])
    np.testing.assert_allclose(d["states"], est, atol=1e-12)
    # Exploration: sum of sinusoids, 1 N each, so larger than 1 N at times.
    assert np.abs(d["inputs"]).max() > 1.0
    p = run.read_npz("trial_001/particles.npz")
    assert p["states"].shape == (31, 3, 4)
    X = algo.model.X
    s, _ = offline_process(algo.chain.measurement, d["states"], d["inputs"])
    np.testing.assert_allclose(X[:, 0].numpy(), s[:-1, 0])


def test_pms_resume_reaches_the_same_policy(pms_run, tmp_path):
    _, ref = pms_run
    cfg = config.load(ref.path / "config.toml")
    run = RunDir.create(tmp_path / "cut", config.to_toml(cfg))
    algo = make_algorithm(cfg, run)
    algo._explore(0)
    algo._fit_model(1)
    make_algorithm(cfg, RunDir.open(run.path)).run()
    a = ref.read_torch("trial_001/policy.pt")
    b = RunDir.open(run.path).read_torch("trial_001/policy.pt")
    for k, v in a.items():
        assert torch.equal(v, b[k]), k


@pytest.mark.parametrize("delay", [None, {"p": 2, "theta": 1}])
def test_particle_chain_equals_numpy_chain_for_one_particle(pms_run, delay):
    algo, _ = pms_run
    m, policy, meas = algo.model, algo.policy, algo.chain.measurement
    if delay:  # the same chain with late measurements
        meas = MeasurementModel.build(
            algo.spec, meas.dt, ["p", "theta"], 3e-3, velocity_cutoff_hz=7.5, delay_steps=delay
        )
    T = 12
    x0 = torch.tensor([[0.01, -0.02, 0.0, 0.03]], dtype=torch.float64)
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        states, inputs, est = pms_rollout(m, policy, x0, T, g, meas, return_estimates=True)
    # The same random numbers, drawn in the documented order.
    g = torch.Generator().manual_seed(7)
    noise = torch.randn((T + 1, 1, 2), generator=g, dtype=torch.float64).numpy()[:, 0]
    eps = torch.randn((T, 1, m.num_outputs), generator=g, dtype=torch.float64)
    noise = noise * meas.noise_std
    ne = meas.estimator()
    x = x0[0].numpy()
    history = [x]
    xh = ne.reset(x[:2] + noise[0])
    for t in range(T):
        np.testing.assert_allclose(est[t, 0].numpy(), xh, atol=1e-12)
        u = policy.act(xh)
        np.testing.assert_allclose(inputs[t, 0].numpy(), u, atol=1e-10)
        with torch.no_grad():
            xt = m.step(torch.tensor(x)[None], torch.tensor(u)[None], eps[t])[0].numpy()
        x = xt
        np.testing.assert_allclose(states[t + 1, 0].numpy(), x, atol=1e-10)
        history.append(x)
        late = [
            history[max(t + 1 - (delay or {}).get(n, 0), 0)][j]
            for j, n in enumerate(("p", "theta"))
        ]
        np.testing.assert_array_equal(meas.lagged(history)[:2], late)
        xh = ne.update(meas.lagged(history)[:2] + noise[t + 1])


def test_policy_sees_estimate_and_gradient_flows_through_filter(pms_run):
    algo, _ = pms_run
    x0 = torch.zeros(4, 4, dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    states, inputs, est = pms_rollout(
        algo.model, algo.policy, x0, 8, g, algo.chain.measurement, return_estimates=True
    )
    assert states.shape == est.shape == (9, 4, 4) and inputs.shape == (8, 4, 1)
    assert not torch.allclose(states[1:, :, 2:], est[1:, :, 2:])  # filtered, lagged, noisy
    inputs.sum().backward()
    assert algo.policy.weights.grad.abs().sum() > 0
    g = torch.Generator().manual_seed(0)
    s2, _, e2 = pms_rollout(
        algo.model,
        algo.policy,
        x0,
        8,
        g,
        algo.chain.measurement,
        sample=False,
        return_estimates=True,
    )
    np.testing.assert_allclose(e2[:, :, :2].detach(), s2[:, :, :2].detach())  # no noise


@pytest.mark.parametrize("dropout, sample", [(0.25, True), (0.0, False)])
def test_fused_chain_equals_separate_calls(pms_run, dropout, sample):
    # the fused time step with the policy on the estimate and the model on the particle state:
    # same states, inputs, estimates and policy gradients as calling policy and model apart
    algo, _ = pms_run
    assert FusedStep.build(algo.model, algo.policy, torch.float64) is not None
    out = []
    for fused in (True, False):
        g = torch.Generator().manual_seed(5)
        x0 = 0.05 * torch.randn(30, 4, generator=g, dtype=torch.float64)
        algo.policy.zero_grad()
        states, inputs, est = pms_rollout(
            algo.model,
            algo.policy,
            x0,
            10,
            g,
            algo.chain.measurement,
            dropout=dropout,
            sample=sample,
            return_estimates=True,
            fused=fused,
        )
        (states.square().sum() + 0.1 * inputs.square().sum()).backward()
        grads = [p.grad.clone() for p in algo.policy.parameters()]
        out.append([states.detach(), inputs.detach(), est.detach(), *grads])
    for a, b in zip(*out, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)


@pytest.mark.skipif(not rollout_kernel.available(), reason="numba cannot be imported")
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize(
    "order, measured, delay",
    [
        (1, ("p", "theta"), None),
        (3, ("p", "theta", "dp"), None),
        (2, ("p", "theta"), {"p": 3, "theta": 1}),
        (1, ("p", "theta", "dp"), {"theta": 2}),
    ],
)
@pytest.mark.parametrize("dropout, sample", [(0.25, True), (0.0, False)])
def test_compiled_kernel_runs_the_chain_like_the_torch_path(
    request, pms_run, dtype, order, measured, delay, dropout, sample
):
    # the compiled rollout with the estimator in its loop: the torch path's states, inputs,
    # estimates and gradients (policy and initial states, through the filter's memory), for a
    # first- and a third-order filter, the second with a measured velocity beside an estimated
    # one, and with measurements that arrive late (delay_steps)
    algo, _ = pms_run if dtype == torch.float64 else request.getfixturevalue("pms_run32")
    meas = MeasurementModel.build(
        algo.spec, 1 / 30, measured, 3e-3, velocity_filter_order=order, velocity_cutoff_hz=7.5,
        delay_steps=delay,
    )  # fmt: skip
    model, policy = algo.model, algo.policy
    out = {}
    for kernel in ("torch", "auto"):
        g = torch.Generator().manual_seed(5)
        x0 = (0.05 * torch.randn(30, 4, generator=g, dtype=dtype)).requires_grad_()
        policy.zero_grad()
        states, inputs, est = pms_rollout(
            model, policy, x0, 12, g, meas, dropout=dropout, sample=sample,
            return_estimates=True, kernel=kernel,
        )  # fmt: skip
        compiled = states.grad_fn.name().startswith("_KernelFn")
        assert compiled == (kernel == "auto")
        w = torch.linspace(0.5, 1.5, 4, dtype=dtype)
        (torch.sin(states * w).sum() + 0.1 * inputs.square().sum()).backward()
        grads = [p.grad.clone() for p in policy.parameters()]
        out[kernel] = [states.detach(), inputs.detach(), est, x0.grad.clone(), *grads]
    # float32: the finite difference of noisy positions amplifies rounding (4e-4 seen)
    tol = 1e-9 if dtype == torch.float64 else 2e-3
    for a, b in zip(out["torch"], out["auto"], strict=True):
        scale = float(a.detach().abs().max())
        assert float((a - b).detach().abs().max()) <= tol * max(scale, 1e-30)
    assert float(out["auto"][3].abs().max()) > 0  # the initial states' gradient is not empty


def test_plain_mcpilco_on_the_position_only_system(tmp_path):
    torch.set_num_threads(1)
    algo, run = run_tiny(tmp_path / "plain", tiny("cartpole-pms-plain"))
    assert type(algo).__name__ == "MCPILCO" and isinstance(algo.system, MeasuredSystem)
    rows = run.metrics()
    assert rows[1]["transitions"] == 30  # the online estimates, unfiltered
    d = run.read_npz("trial_001/data.npz")
    est = algo.system.measurement.estimator().run(d["states"][:, :2])
    np.testing.assert_allclose(d["states"], est, atol=1e-12)


def test_eval_runs_the_policy_behind_the_estimator(pms_run):
    from mcpilco.evaluate import evaluate_run

    _, run = pms_run
    res = evaluate_run(run.path, episodes=2, seed=0)
    assert res["episodes"] == 2 and len(res["costs"]) == 2
    assert all(np.isfinite(res["costs"]))


# MC-PILCO4PMS checks the trial data like MC-PILCO.
@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda d: d["states"].__setitem__((4, 1), np.nan), r"states\[4, 1\] is nan"),
        (lambda d: d.update(inputs=d["inputs"][:, :0]), r"inputs has shape \(10, 0\)"),
        (lambda d: d.update(inputs=d["inputs"][:-3]), r"11 states need 10 inputs"),
    ],
)
def test_pms_trajectories_check_trial_data(tmp_path, edit, match):
    cfg = tiny_config("cartpole-pms", success="none", optim={"solved_stop": 0.0})
    run = RunDir.create(tmp_path / "run", config.to_toml(cfg))
    algo = make_algorithm(cfg, run)
    algo._explore(0)
    rel = "trial_000/data.npz"
    d = {k: np.array(v) for k, v in run.read_npz(rel).items()}
    edit(d)
    run.write_npz(rel, **d)
    with pytest.raises(ValueError, match=match) as e:
        algo.trajectories(1)
    assert str(run.path / rel) in str(e.value)
