import numpy as np
import pytest
import torch

from conftest import pendulum_data
from mcpilco.config import ModelConfig
from mcpilco.gp.sod import select_subset
from mcpilco.models import DeltaStateModel, SpeedIntegrationModel, dynamics, make_kernel_factory
from mcpilco.spec import StateSpec

CARTPOLE = StateSpec(
    ("p", "theta", "dp", "dtheta"), angles=(1,), positions=(0, 1), velocities=(2, 3)
)


def _model(cls, spec, iterations=200, kernel="se", sod=False, dtype=torch.float64):
    return cls(
        spec,
        1,
        0.05,
        make_kernel_factory(kernel),
        ModelConfig(fit_iterations=iterations, fit_lr=0.05, sod=sod),
        dtype=dtype,
    )


def test_speed_integration_step_by_hand():
    m = _model(SpeedIntegrationModel, CARTPOLE)
    x = torch.tensor([[0.1, 2.0, -0.3, 1.5]], dtype=torch.float64)
    d = torch.tensor([[0.2, -0.4]], dtype=torch.float64)
    dt = 0.05
    expected = [
        0.1 + dt * -0.3 + dt / 2 * 0.2,
        2.0 + dt * 1.5 + dt / 2 * -0.4,
        -0.3 + 0.2,
        1.5 - 0.4,
    ]
    torch.testing.assert_close(m.integrate(x, d)[0], torch.tensor(expected, dtype=torch.float64))


def test_speed_integration_with_unordered_state():
    spec = StateSpec(("dq", "q"), positions=(1,), velocities=(0,))
    m = _model(SpeedIntegrationModel, spec)
    x = torch.tensor([[2.0, 1.0]], dtype=torch.float64)
    out = m.integrate(x, torch.tensor([[0.5]], dtype=torch.float64))
    torch.testing.assert_close(
        out[0], torch.tensor([2.5, 1.0 + 0.05 * 2 + 0.025 * 0.5], dtype=torch.float64)
    )


def test_targets_of_both_models():
    states = torch.tensor([[0, 0, 1, 2], [1, 1, 3, 5.0]], dtype=torch.float64)
    speed = _model(SpeedIntegrationModel, CARTPOLE)
    delta = _model(DeltaStateModel, CARTPOLE)
    torch.testing.assert_close(
        speed.targets(states), torch.tensor([[2.0, 3.0]], dtype=torch.float64)
    )
    torch.testing.assert_close(
        delta.targets(states), torch.tensor([[1.0, 1, 2, 3]], dtype=torch.float64)
    )
    assert speed.gp_input_dim == 6 and delta.num_outputs == 4


def test_speed_model_needs_mechanical_state():
    with pytest.raises(ValueError, match="positions and their velocities"):
        _model(SpeedIntegrationModel, StateSpec(("a", "b")))


@pytest.fixture(scope="module")
def fitted():
    system, trajs = pendulum_data(5, seed=1)
    m = _model(SpeedIntegrationModel, system.spec, iterations=300, kernel="se+poly", sod=True)
    data = [(t.states, t.inputs) for t in trajs]
    # 200 transitions for fitting.
    data = [*data[:3], (data[3][0][:21], data[3][1][:20])]
    m.fit(data)
    return m, trajs[4]


def test_one_step_rmse_on_held_out_pendulum(fitted):
    model, held = fitted
    x = torch.as_tensor(held.states[:-1])
    u = torch.as_tensor(held.inputs)
    with torch.no_grad():
        pred = model.step(x, u, None).numpy()
    err = pred - held.states[1:]
    rmse = np.sqrt((err**2).mean(axis=0))
    # Measurement noise is 0.01 on every state, so errors near 0.01-0.03 are the floor.
    assert rmse[0] < 0.03, rmse
    assert rmse[1] < 0.08, rmse
    # Far better than assuming constant velocity.
    naive = held.states[:-1].copy()
    naive[:, 0] += 0.05 * naive[:, 1]
    naive_rmse = np.sqrt(((naive - held.states[1:]) ** 2).mean(axis=0))
    assert rmse[1] < 0.3 * naive_rmse[1]


def test_reparameterised_sample_gradient(fitted):
    model, _ = fitted
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(5, 2, generator=gen, dtype=torch.float64, requires_grad=True)
    u = torch.randn(5, 1, generator=gen, dtype=torch.float64, requires_grad=True)
    eps = torch.randn(5, 1, generator=gen, dtype=torch.float64)
    # eps 1e-4: the fitted GP is ill-conditioned, so smaller steps drown in round-off.
    assert torch.autograd.gradcheck(
        lambda a, b: model.step(a, b, eps), (x, u), eps=1e-4, atol=1e-5, rtol=1e-3
    )


def test_sample_is_mean_plus_std_times_noise(fitted):
    model, _ = fitted
    x = torch.zeros(3, 2, dtype=torch.float64)
    u = torch.tensor([[1.0], [0.0], [-1.0]], dtype=torch.float64)
    eps = torch.tensor([[1.0], [-2.0], [0.5]], dtype=torch.float64)
    mean, var = model.predict(x, u)
    expected = model.integrate(x, mean + var.sqrt() * eps)
    torch.testing.assert_close(model.step(x, u, eps), expected)


def test_save_load_round_trip(fitted):
    model, held = fitted
    clone = _model(SpeedIntegrationModel, model.spec, kernel="se+poly", sod=True)
    clone.load_state_dict(model.state_dict())
    x = torch.as_tensor(held.states[:-1])
    u = torch.as_tensor(held.inputs)
    for a, b in zip(model.predict(x, u), clone.predict(x, u)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert clone.num_points == model.num_points


def test_sod_fit_fits_later_models_on_the_kept_points_only():
    system, trajs = pendulum_data(8, seed=2)
    data = [(t.states, t.inputs) for t in trajs[:7]]
    held = trajs[7]

    def model(sod_fit):
        cfg = ModelConfig(fit_iterations=150, fit_lr=0.05, sod=True, sod_fit=sod_fit)
        return SpeedIntegrationModel(system.spec, 1, system.dt, make_kernel_factory("se"), cfg)

    models = {flag: model(flag) for flag in (False, True)}
    for m in models.values():
        m.fit(data[:2])  # first fit: no previous hyper-parameters, so on all 120 transitions
        assert m.fit_points == 120
    torch.testing.assert_close(
        models[True].gp.kernel.lengthscale, models[False].gp.kernel.lengthscale, rtol=0, atol=0
    )
    for m in models.values():
        m.fit(data)  # warm start on 420 transitions
    sub = models[True]
    assert models[False].fit_points == 420
    kept = select_subset(sub.gp, threshold=0.5)  # under the new hyper-parameters
    assert max(sub.num_points) <= sub.fit_points < 420, (sub.fit_points, sub.num_points)
    assert sub.num_points == [len(k) for k in kept]
    # same start, same data: the hyper-parameters differ only because the fit used fewer points
    assert not torch.allclose(sub.gp.kernel.lengthscale, models[False].gp.kernel.lengthscale)
    x, u = torch.as_tensor(held.states[:-1]), torch.as_tensor(held.inputs)
    with torch.no_grad():
        rmse = {
            k: np.sqrt(((m.step(x, u, None).numpy() - held.states[1:]) ** 2).mean(0))
            for k, m in models.items()
        }
    # fitting on the kept points predicts as well as fitting on every transition
    assert (rmse[True] < 1.2 * rmse[False] + 0.002).all(), rmse


def test_float32_rollouts_use_the_float64_fit():
    system, trajs = pendulum_data(2)
    data = [(t.states, t.inputs) for t in trajs]
    m64 = _model(SpeedIntegrationModel, system.spec, iterations=50, sod=True)
    m32 = _model(SpeedIntegrationModel, system.spec, iterations=50, sod=True, dtype=torch.float32)
    m64.fit(data)
    m32.fit(data)
    assert m32.num_points == m64.num_points  # same float64 fit and subset
    x = torch.as_tensor(trajs[0].states[:-1])
    u = torch.as_tensor(trajs[0].inputs)
    mean64, var64 = m64.predict(x, u)
    mean32, var32 = m32.predict(x.float(), u.float())
    assert mean32.dtype == torch.float32 and (var32 > 0).all()
    # The mean is a sum of k(x, x_i) alpha_i with cancellation: float32 rounding errs by a few
    # tens of eps32 times sum |k alpha_i| (about 22 here, 1e-4 of an output range of 0.3).
    # Allow 200; a float32 fit, a different subset or a stale cache would miss by far more.
    post = m64.posterior
    terms = post._cross(m64.gp_inputs(x, u)).abs() @ post.alpha.abs().unsqueeze(-1)
    bound = 200 * torch.finfo(torch.float32).eps * terms.squeeze(-1).T * post.y_std
    err = (mean32.double() - mean64).abs()
    assert (err <= bound).all(), (err / bound).max()
    torch.testing.assert_close(var32.double(), var64, rtol=1e-2, atol=1e-6)
    # The rounding of the means at the kept points, in units of each output's noise std.
    assert m64.rounding is None and len(m32.rounding) == 1  # one velocity
    xk = post.train_x[0, : post.num_points[0]]
    hi, _ = post.predict(xk)
    lo, _ = m32.posterior.predict(xk.float())
    noise = post.noise_var.sqrt() * post.y_std
    err = (lo.double() - hi).abs() / noise
    assert m32.rounding == pytest.approx(torch.quantile(err, 0.9, dim=0).tolist())
    assert 0 < max(m32.rounding) < dynamics.ROUNDING_WARN  # the pendulum's is far below


def test_a_float32_model_whose_rounding_is_large_warns(monkeypatch, caplog):
    system, trajs = pendulum_data(1)
    m32 = _model(SpeedIntegrationModel, system.spec, iterations=20, dtype=torch.float32)
    monkeypatch.setattr(dynamics, "ROUNDING_WARN", 0.0)
    with caplog.at_level("WARNING", logger="mcpilco.models.dynamics"):
        m32.fit([(trajs[0].states, trajs[0].inputs)])
    assert "float32 rollouts: the rounding of the GP means reaches" in caplog.text
    assert 'dtype = "float64" avoids it' in caplog.text


def test_bad_data_named():
    system, trajs = pendulum_data(1)
    m = _model(SpeedIntegrationModel, system.spec)
    s = trajs[0].states.copy()
    s[7, 1] = np.nan
    with pytest.raises(ValueError, match=r"trajectory 0: states .* at time step 7, column 1"):
        m.fit([(s, trajs[0].inputs)])
    with pytest.raises(ValueError, match=r"trajectory 0: .*61 states need 60 inputs, got 59"):
        m.fit([(trajs[0].states, trajs[0].inputs[:-1])])
    with pytest.raises(ValueError, match=r"inputs has shape \(60, 2\), expected \(T, 1\)"):
        m.fit([(trajs[0].states, np.zeros((60, 2)))])
    with pytest.raises(ValueError, match="no data"):
        m.fit([])


def test_query_of_wrong_width(fitted):
    model, _ = fitted
    with pytest.raises(ValueError, match="x: width 3, expected 2"):
        model.predict(
            torch.zeros(2, 3, dtype=torch.float64), torch.zeros(2, 1, dtype=torch.float64)
        )
