"""Physics feature maps, the semi-parametric kernel choice, the new presets and C-header export."""

from __future__ import annotations

import shutil
import subprocess
import tomllib

import numpy as np
import pytest
import torch

from mcpilco import config
from mcpilco.cli import main
from mcpilco.deploy import load_policy
from mcpilco.gp.features import FEATURE_MAPS, feature_vjp, make_feature_map, model_feature_map
from mcpilco.gp.kernels import LinearFeatureKernel, SumKernel
from mcpilco.models.dynamics import SpeedIntegrationModel, make_kernel_factory
from mcpilco.spec import StateSpec
from mcpilco.systems import CARTPOLE_SPEC, FURUTA_SPEC, FurutaParams, furuta_dynamics
from mcpilco.systems.cartpole import CartPoleParams, cartpole_dynamics

TINY = {
    "trials": 1,
    "model": {"fit_iterations": 20},
    "policy": {"num_basis": 8},
    "optim": {"particles": 8, "max_steps_first": 6, "min_steps": 3, "particles_saved": 2},
}


def _gp_inputs(spec: StateSpec, x: np.ndarray, u: np.ndarray) -> torch.Tensor:
    xt = torch.as_tensor(x, dtype=torch.float64)
    return torch.cat([spec.features(xt), torch.as_tensor(u, dtype=torch.float64)], dim=-1)


def _furuta_samples(n: int, seed: int):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 4)) * np.array([2.0, 3.0, 8.0, 15.0])
    u = rng.uniform(-5, 5, size=(n, 1))
    return x, u


def test_full_furuta_features_span_the_exact_accelerations():
    """det(M) * acceleration is an exact linear combination of (1 + s^2) * features."""
    p = FurutaParams()
    x, u = _furuta_samples(300, 0)
    acc = furuta_dynamics(x, u, p)[:, 2:]
    s, c = np.sin(x[:, 1]), np.cos(x[:, 1])
    m11 = p.j_arm + p.m_pend * p.l_arm**2 + p.j_pend * s**2
    m12 = p.m_pend * p.l_arm * p.l_com * c
    det = m11 * p.j_pend - m12**2
    fm = make_feature_map("furuta-full", FURUTA_SPEC, 1)
    phi = fm(_gp_inputs(FURUTA_SPEC, x, u)).numpy() * (1.0 + s**2)[:, None]
    assert phi.shape == (300, 17) and fm.num_features == 17 == len(fm.feature_names)
    for k in range(2):
        y = det * acc[:, k]
        coef, *_ = np.linalg.lstsq(phi, y, rcond=None)
        assert np.max(np.abs(phi @ coef - y)) < 1e-9 * np.max(np.abs(y))
    # the reduced map misses the velocity-quadratic terms: it cannot be exact
    small = make_feature_map("furuta", FURUTA_SPEC, 1)
    phi = small(_gp_inputs(FURUTA_SPEC, x, u)).numpy() * (1.0 + s**2)[:, None]
    assert small.num_features == 10
    coef, *_ = np.linalg.lstsq(phi, det * acc[:, 1], rcond=None)
    assert np.max(np.abs(phi @ coef - det * acc[:, 1])) > 1e-3 * np.max(np.abs(det * acc[:, 1]))
    # ... but it is exact when both velocities are zero (input, gravity)
    x[:, 2:] = 0.0
    acc = furuta_dynamics(x, u, p)[:, 2:]
    s = np.sin(x[:, 1])
    c = np.cos(x[:, 1])
    det = (p.j_arm + p.m_pend * p.l_arm**2 + p.j_pend * s**2) * p.j_pend - (
        p.m_pend * p.l_arm * p.l_com * c
    ) ** 2
    phi = small(_gp_inputs(FURUTA_SPEC, x, u)).numpy() * (1.0 + s**2)[:, None]
    for k in range(2):
        coef, *_ = np.linalg.lstsq(phi, det * acc[:, k], rcond=None)
        assert np.max(np.abs(phi @ coef - det * acc[:, k])) < 1e-9 * np.max(np.abs(det * acc[:, k]))


def test_feature_map_reads_columns_by_name():
    """The same state with its components in another order gives the same features."""
    spec2 = StateSpec(names=("alpha", "theta", "dalpha", "dtheta"), angles=(0, 1),
                      positions=(0, 1), velocities=(2, 3))  # fmt: skip
    x, u = _furuta_samples(20, 1)
    x2 = x[:, [1, 0, 3, 2]]
    a = make_feature_map("furuta", FURUTA_SPEC, 1)(_gp_inputs(FURUTA_SPEC, x, u))
    b = make_feature_map("furuta", spec2, 1)(_gp_inputs(spec2, x2, u))
    torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match=r"needs the GP input\(s\) \['dalpha', 'sin\(alpha\)'"):
        make_feature_map("furuta", CARTPOLE_SPEC, 1)
    with pytest.raises(ValueError, match=r"'cartpole' needs the GP input\(s\) \['dp'\]"):
        make_feature_map("cartpole", FURUTA_SPEC, 1)
    with pytest.raises(ValueError, match="unknown feature map 'pendulum'"):
        make_feature_map("pendulum", CARTPOLE_SPEC, 1)
    assert set(FEATURE_MAPS) >= {"furuta", "furuta-full", "cartpole"}


def test_cartpole_features_span_the_accelerations_but_the_centripetal_terms():
    """det(M) * acceleration of the cart-pole is a linear combination of (1 + 0.6 s^2) *
    ``cartpole`` features exactly when the pole does not turn (dtheta = 0), not otherwise."""
    p = CartPoleParams()
    rng = np.random.default_rng(3)
    x = rng.normal(size=(300, 4)) * np.array([1.0, 3.0, 2.0, 0.0])
    u = rng.uniform(-10, 10, size=(300, 1))
    fm = make_feature_map("cartpole", CARTPOLE_SPEC, 1)
    assert fm.num_features == 8 == len(fm.feature_names) and fm.trig is not None

    def residual(x):
        s = np.sin(x[:, 1])
        det = 4 * p.m_cart + p.m_pole + 3 * p.m_pole * s**2
        phi = fm(_gp_inputs(CARTPOLE_SPEC, x, u)).numpy() * (1.0 + 0.6 * s**2)[:, None]
        y = det[:, None] * cartpole_dynamics(x, u, p)[:, 2:]
        coef, *_ = np.linalg.lstsq(phi, y, rcond=None)
        return np.max(np.abs(phi @ coef - y)) / np.max(np.abs(y))

    assert residual(x) < 1e-9
    x[:, 3] = rng.normal(size=300) * 5.0
    assert residual(x) > 1e-3


@pytest.mark.parametrize("name", list(FEATURE_MAPS))
def test_feature_vjp_equals_autograd(name):
    """The gradient the fused GP prediction takes through a feature map (hand-written for the
    maps of :class:`TrigForm`, autograd for the others) equals autograd's, at states with any
    angles."""
    spec = CARTPOLE_SPEC if name.startswith("cartpole") else FURUTA_SPEC
    fm = make_feature_map(name, spec, 1)
    g = torch.Generator().manual_seed(4)
    z = torch.randn(50, spec.feature_dim + 1, generator=g, dtype=torch.float64) * 3.0
    gphi = torch.randn(50, fm.num_features, generator=g, dtype=torch.float64)
    zl = z.clone().requires_grad_()
    (want,) = torch.autograd.grad(fm(zl), zl, gphi)
    torch.testing.assert_close(feature_vjp(fm, z, gphi), want, rtol=1e-12, atol=1e-12)
    assert (fm.vjp_fn is not None) == (fm.trig is not None) == (name != "furuta-full")


def test_semiparametric_kernel_and_model_fit():
    fm = make_feature_map("furuta", FURUTA_SPEC, 1)
    factory = make_kernel_factory("se+features", features=fm)
    x, u = _furuta_samples(60, 2)
    X = _gp_inputs(FURUTA_SPEC, x, u)
    k = factory(7, 2, X)
    assert isinstance(k, SumKernel) and isinstance(k.kernels[1], LinearFeatureKernel)
    w = k.kernels[1].weight.detach()
    assert w.shape == (2, 10) and bool((w >= 1e-5).all())
    with pytest.raises(ValueError, match="feature map is needed exactly for 'se\\+features'"):
        make_kernel_factory("se+features")
    with pytest.raises(ValueError, match="feature map is needed exactly"):
        make_kernel_factory("se", features=fm)
    # a model fitted on simulated data predicts the velocity change; save/load gives the same
    from mcpilco.policies.exploration import RandomPolicy
    from mcpilco.systems import Furuta, run_episode

    rng = np.random.default_rng(0)
    system = Furuta()
    trajs = [run_episode(system, RandomPolicy(system.u_max, rng), 40, rng) for _ in range(2)]
    cfg = config.ModelConfig(kernel="se+features", features="furuta", fit_iterations=60)
    model = SpeedIntegrationModel(FURUTA_SPEC, 1, system.dt, factory, cfg)
    model.fit([(t.states, t.inputs) for t in trajs])
    xt = torch.as_tensor(trajs[0].states[:-1])
    ut = torch.as_tensor(trajs[0].inputs)
    mean, var = model.predict(xt, ut)
    target = torch.as_tensor(trajs[0].states[1:, 2:] - trajs[0].states[:-1, 2:])
    resid = (mean - target).abs().mean(0)
    assert bool((resid < 0.3 * target.abs().mean(0)).all()) and bool((var > 0).all())
    again = SpeedIntegrationModel(FURUTA_SPEC, 1, system.dt, factory, cfg)
    again.load_state_dict(model.state_dict())
    torch.testing.assert_close(again.predict(xt, ut)[0], mean)


def test_config_validation_of_features():
    cfg = config.load("furuta-semiparametric")
    assert cfg.model.kernel == "se+features" and cfg.model.features == "furuta"
    assert model_feature_map("se", "none", FURUTA_SPEC, 1) is None
    with pytest.raises(config.ConfigError, match=r"model\.features: 'none' with model\.kernel"):
        config.load("furuta", {"model": {"kernel": "se+features"}})
    with pytest.raises(
        config.ConfigError, match=r"model\.features: 'furuta' with model\.kernel 'se'"
    ):
        config.load("furuta", {"model": {"features": "furuta"}})
    with pytest.raises(config.ConfigError, match=r"model\.features: 'nope' is not allowed"):
        config.load("furuta", {"model": {"kernel": "se+features", "features": "nope"}})
    # inf lengthscales of the saturating cost survive the resolved-config round trip
    text = config.to_toml(config.load("ball-plate"))
    assert config.from_dict(tomllib.loads(text)) == config.load("ball-plate")


@pytest.mark.parametrize("preset", ["furuta", "furuta-semiparametric", "ball-plate"])
def test_presets_run_a_tiny_trial(tmp_path, preset):
    out = tmp_path / "run"
    steps = {"ball-plate": 25}.get(preset, 45)  # at least the 1 s success window
    overrides = ["--set", f"episode_steps={steps}", "--set", "trials=1"]
    for key, val in (("model.fit_iterations", 20), ("policy.num_basis", 8),
                     ("optim.particles", 8), ("optim.max_steps_first", 6),
                     ("optim.min_steps", 3), ("optim.particles_saved", 2)):  # fmt: skip
        overrides += ["--set", f"{key}={val}"]
    assert main(["run", preset, "--out", str(out), "--quiet", *overrides]) == 0
    assert (out / "trial_001" / "policy.pt").exists()
    assert main(["export", str(out)]) == 0
    exported = out / "export"
    assert {p.name for p in exported.iterdir()} == {"policy.npz", "policy.json", "policy.h"}
    header = (exported / "policy.h").read_text()
    dim = config.load(preset).initial.mean.__len__()
    assert f"#define POLICY_STATE_DIM {dim}" in header
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler to compile the exported header")
    # compile the exported header and compare one input with the numpy loader
    policy = load_policy(exported / "policy.npz")
    x = np.linspace(-0.3, 0.4, dim)
    xs = ", ".join(repr(float(v)) for v in x)
    (tmp_path / "m.c").write_text(
        '#include <stdio.h>\n#include "policy.h"\nint main(void) {\n'
        f"    const double x[{dim}] = {{{xs}}};\n    double u[POLICY_INPUT_DIM];\n    int k;\n"
        "    policy_eval(x, u);\n"
        '    for (k = 0; k < POLICY_INPUT_DIM; ++k) printf("%.17g\\n", u[k]);\n    return 0;\n}\n'
    )
    exe = tmp_path / "m"
    subprocess.run([cc, "-std=c99", "-Wall", "-Werror", f"-I{exported}", "-o", str(exe),
                    str(tmp_path / "m.c"), "-lm"], check=True)  # fmt: skip
    u_c = np.array([float(v) for v in subprocess.check_output([str(exe)], text=True).split()])
    np.testing.assert_allclose(u_c, policy(x), rtol=0, atol=1e-12)
