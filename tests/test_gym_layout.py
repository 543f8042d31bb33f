"""Gymnasium environments from a config file alone: declared observation layouts, costs and
success criteria by state name, user code by reference, the gym presets."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from mcpilco import config
from mcpilco.cli import main
from mcpilco.config import ConfigError
from mcpilco.costs import cost_from_config, make_cost
from mcpilco.runs import data_file
from mcpilco.spec import StateSpec
from mcpilco.systems import state_success, success_fn
from mcpilco.systems.gym import ObservationLayout

PENDULUM_SPEC = StateSpec(("theta", "dtheta"), angles=(0,), positions=(0,), velocities=(1,))

TINY = {
    "trials": 1,
    "episode_steps": 10,
    "model": {"fit_iterations": 8},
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
TINY_SET = [
    "--set",
    "trials=1",
    "--set",
    "model.fit_iterations=8",
    "--set",
    "policy.num_basis=4",
    "--set",
    "optim.particles=4",
    "--set",
    "optim.max_steps_first=5",
    "--set",
    "optim.min_steps=2",
    "--set",
    "optim.n_s=2",
    "--set",
    "optim.particles_saved=2",
]


# -- the layout, without an environment -------------------------------------------------------
def test_layout_pairs_become_unwrapped_angles():
    lay = ObservationLayout.parse(
        ["cos(q1)", "cos(q2)", "sin(q1)", "sin(q2)", "tx", "dq1", "dq2"],
        velocities={"q1": "dq1", "q2": "dq2"},
    )
    assert lay.spec.names == ("q1", "q2", "tx", "dq1", "dq2")
    assert lay.spec.angles == (0, 1) and lay.spec.velocities == (3, 4)
    x = np.array([3.0, -0.5, 0.2, 1.0, 2.0])
    obs = lay.to_observation(x)
    np.testing.assert_allclose(lay.to_state(obs), x)
    # past pi the angle goes on (branch nearest the previous state), not back to -pi
    x2 = x.copy()
    x2[0] = 3.3
    assert lay.to_state(lay.to_observation(x2), previous=x)[0] == pytest.approx(3.3)
    assert lay.to_state(lay.to_observation(x2))[0] == pytest.approx(3.3 - 2 * math.pi)


@pytest.mark.parametrize(
    "obs, velocities, match",
    [
        (["cos(a)", "da"], {}, r"cos\(a\) needs sin\(a\)"),
        (["a", "a"], {}, r"observation\[1\]: name 'a' appears twice"),
        (["cos(a)", "sin(a)", "da"], {"a": "db"}, r"velocities.a: velocity 'db' is not a name"),
        (["cos(a)", "sin(a)", "b"], {"b": "a"}, r"velocities.b: 'a' is an angle"),
    ],
)
def test_layout_errors_name_the_entry(obs, velocities, match):
    with pytest.raises(ValueError, match=match):
        ObservationLayout.parse(obs, velocities=velocities)


def test_ignored_observation_components_are_not_in_the_state():
    obs = ["cos(q)", "sin(q)", "dq", "e"]
    lay = ObservationLayout.parse(obs, velocities={"q": "dq"}, ignore=["e"])
    assert lay.spec.names == ("q", "dq") and lay.spec.velocities == (1,)
    x = lay.to_state(np.array([0.0, 1.0, 0.5, 7.0]))
    assert x.tolist() == pytest.approx([math.pi / 2, 0.5])
    back = lay.to_observation(x)  # the state does not determine an ignored component
    assert back[:3] == pytest.approx([0.0, 1.0, 0.5]) and np.isnan(back[3])
    for ignore, match in [
        (["q"], r"ignore\[0\]: 'q' is not a plain name"),  # a cos/sin pair
        (["f"], r"ignore\[0\]: 'f' is not a plain name"),
        (["dq"], r"ignore\[0\]: 'dq' is an angle or velocity"),
    ]:
        with pytest.raises(ValueError, match=match):
            ObservationLayout.parse(obs, velocities={"q": "dq"}, ignore=ignore)
    with pytest.raises(ConfigError, match=r"^system.layout: angles, velocities and ignore need"):
        config.from_dict(_gym({"system": {"layout": {"ignore": ["e"]}}}))


def _gym(extra: dict) -> dict:
    base = {
        "system": {"name": "gym", "dt": 0.05, "u_max": 2.0, "params": {"env_id": "Pendulum-v1"}},
        "cost": {"name": "state", "params": {"widths": {"theta": 1.0}}},
        "success": "none",
    }
    return config.merge(base, extra)


def test_config_refusals_name_the_field():
    with pytest.raises(ConfigError, match=r"^system.layout: only system 'gym'"):
        config.from_dict({"system": {"layout": {"observation": ["a", "b"]}}})
    with pytest.raises(ConfigError, match=r"^system.layout.observation: sin\(t\) needs cos\(t\)"):
        config.from_dict(_gym({"system": {"layout": {"observation": ["sin(t)", "dt"]}}}))
    with pytest.raises(ConfigError, match=r"^system.layout.set_state: 'teleport' is not allowed"):
        config.from_dict(_gym({"system": {"layout": {"set_state": "teleport"}}}))
    # the cart-pole defaults are not applied silently to an environment's observation
    data = _gym({})
    del data["cost"]
    with pytest.raises(ConfigError, match=r"^cost.name: system 'gym' needs a declared cost"):
        config.from_dict(data)
    data = _gym({})
    del data["success"]
    with pytest.raises(ConfigError, match=r"^success: system 'gym' needs a declared success"):
        config.from_dict(data)


# -- cost and success by state name ----------------------------------------------------------
def test_state_cost_has_a_gradient_opposite_the_target():
    cost = make_cost(
        "state", target={"theta": 0.0}, widths={"theta": 2.0, "dtheta": 8.0}, spec=PENDULUM_SPEC
    )
    x = torch.tensor([[math.pi - 0.01, 0.0], [2 * math.pi, 0.0], [0.0, 4.0]], requires_grad=True)
    c = cost(x)
    assert c[1].item() == pytest.approx(0.0, abs=1e-12)  # a whole turn reaches the target
    assert c[2].item() == pytest.approx(1 - math.exp(-0.25))
    (g,) = torch.autograd.grad(c[0], x)
    assert g[0, 0].item() > 0.1  # descent turns theta down towards the target
    # on cos/sin the same saturating cost has (almost) no gradient there
    cs = lambda t: 1 - torch.exp(-((torch.cos(t) - 1) ** 2 + torch.sin(t) ** 2) / 4.0)  # noqa: E731
    t = torch.tensor(math.pi - 0.01, requires_grad=True)
    (gc,) = torch.autograd.grad(cs(t), t)
    assert abs(gc.item()) < 0.1 * abs(g[0, 0].item())
    raw = make_cost("state", widths={"theta": 2.0}, angle_distance="raw", spec=PENDULUM_SPEC)
    assert raw(torch.tensor([2 * math.pi, 0.0])).item() > 0.99


def test_state_cost_and_success_refuse_unknown_names():
    with pytest.raises(ValueError, match=r"cost.params.widths.phi: not a state component"):
        cost_from_config("state", {"widths": {"phi": 1.0}}, PENDULUM_SPEC)
    with pytest.raises(ValueError, match=r"cost.params.widths.theta: must be > 0"):
        cost_from_config("state", {"widths": {"theta": 0.0}}, PENDULUM_SPEC)
    with pytest.raises(ValueError, match=r"success_params.tolerances.phi: not a state"):
        success_fn("state", None, {"tolerances": {"phi": 0.1}}, PENDULUM_SPEC)
    with pytest.raises(ValueError, match=r"success_params: .*unexpected keyword.*windw"):
        success_fn("state", None, {"tolerances": {"theta": 0.1}, "windw": 1}, PENDULUM_SPEC)


def test_state_success_window_and_angles():
    x = np.zeros((41, 2))
    x[:, 0] = np.linspace(math.pi, 2 * math.pi, 41)  # ends a whole turn on, at the target
    kw = {"target": {"theta": 0.0}, "tolerances": {"theta": 0.2}, "spec": PENDULUM_SPEC}
    assert state_success(x, 0.05, window=0.0, **kw)
    assert not state_success(x, 0.05, window=1.0, **kw)  # 0.025*20 = 0.5 rad off 1 s before
    x[:, 1] = 1.0
    assert not state_success(x, 0.05, window=0.0, **{**kw, "tolerances": {"dtheta": 0.5}})
    with pytest.raises(ValueError, match="need 61"):
        state_success(x, 0.05, window=3.0, **kw)


ARM_SPEC = StateSpec(("q1", "q2", "tx", "ty", "dq1", "dq2"), angles=(0, 1))
ARM = {"joints": ["q1", "q2"], "lengths": [0.1, 0.11], "target": ["tx", "ty"]}


def test_planar_tip_cost_and_success():
    cost = make_cost("planar-tip", **ARM, width=0.1, spec=ARM_SPEC)
    x = torch.tensor([[0.0, math.pi / 2, 0.1, 0.11, 0, 0], [0.0, 0.0, 0.0, 0.0, 0, 0]])
    c = cost(x.double())
    assert c[0].item() == pytest.approx(0.0, abs=1e-12)  # tip at (0.1, 0.11)
    assert c[1].item() == pytest.approx(1 - math.exp(-(0.21**2) / 0.01))  # tip at (0.21, 0)
    fixed = make_cost("planar-tip", **{**ARM, "target": [0.21, 0.0]}, spec=ARM_SPEC)
    assert fixed(x.double())[1].item() == pytest.approx(0.0, abs=1e-12)
    on = np.tile([0.0, math.pi / 2, 0.1, 0.11, 0.0, 0.0], (15, 1))  # the window: 11
    ok = success_fn("planar-tip", None, {**ARM, "tolerance": 0.02, "window": 0.2}, ARM_SPEC)
    assert ok(on, 0.02)
    on[0, 1] += 0.3  # off the target before the window: still a success
    assert ok(on, 0.02)
    on[-1, 1] += 0.3
    assert not ok(on, 0.02)
    for params, match in [
        ({**ARM, "lengths": [0.1]}, r"^cost.params.lengths: expected 2 link lengths"),
        ({**ARM, "joints": ["q3"]}, r"^cost.params.joints\[0\]: 'q3' is not a state component"),
        ({**ARM, "target": ["tx"]}, r"^cost.params.target: expected \[x, y\]"),
        ({**ARM, "width": 0}, r"^cost.params.width: expected a number > 0"),
    ]:
        with pytest.raises(ValueError, match=match):
            cost_from_config("planar-tip", params, ARM_SPEC)
    with pytest.raises(ValueError, match=r"^success_params.tolerance: must be > 0"):
        success_fn("planar-tip", None, {**ARM, "tolerance": 0.0}, ARM_SPEC)
    with pytest.raises(ValueError, match=r"^success_params.joints: expected a list"):
        success_fn("planar-tip", None, {}, ARM_SPEC)


def test_planar_tip_is_the_reacher_fingertip():
    gym = pytest.importorskip("gymnasium")
    pytest.importorskip("mujoco")
    from mcpilco.kinematics import PlanarArm

    lay = ObservationLayout.parse(config.load("gym-reacher").system.layout.observation)
    arm = PlanarArm.parse(lay.spec, ["q1", "q2"], [0.1, 0.11], ["tx", "ty"])
    env = gym.make("Reacher-v5")
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(20):
        obs, *_ = env.step(rng.uniform(-1, 1, 2))
        x = torch.from_numpy(lay.to_state(obs))
        offset = (arm.tip(x) - arm.target(x)).numpy()
        assert offset == pytest.approx(obs[8:10], abs=1e-5)  # the observed fingertip - target


def test_declared_input_term_enters_the_real_cost(tmp_path, capsys):
    toml = tmp_path / "pend.toml"
    toml.write_text(
        'extends = "pendulum"\n[cost]\nname = "state"\n'
        "params = { target = { theta = 3.141592653589793 }, widths = { theta = 2.0 }, "
        'input_weight = 0.5, input_widths = 1.5, input_penalty = "quadratic" }\n'
    )
    run = tmp_path / "run"
    assert main(["run", "--config", str(toml), "--out", str(run), "-q", *TINY_SET]) == 0
    cfg = config.load(run / "config.toml")
    assert cfg.cost.params["input_weight"] == 0.5
    rows = [r for r in (run / "metrics.jsonl").read_text().splitlines() if '"cost"' in r]
    real = {(m["trial"], m["phase"]): m["cost"] for m in map(json.loads, rows)}
    for k, phase in ((0, "explore"), (1, "execute")):
        d = np.load(run / data_file(k))
        a = np.angle(np.exp(1j * (d["true_states"][:, 0] - math.pi)))  # on the circle
        want = (1 - np.exp(-((a / 2.0) ** 2))).sum() + 0.5 * ((d["inputs"] / 1.5) ** 2).sum()
        assert real[(k, phase)] == pytest.approx(want, rel=1e-9)
    # the widths must match the input size; refused before a run directory is made
    bad = tmp_path / "bad"
    toml.write_text(toml.read_text().replace("input_widths = 1.5", "input_widths = [1.0, 2.0]"))
    capsys.readouterr()
    assert main(["run", "--config", str(toml), "--out", str(bad), "-q", *TINY_SET]) != 0
    assert "cost.params.input_widths: 2 widths for 1 input" in capsys.readouterr().err
    assert not bad.exists()


# -- user code by reference -------------------------------------------------------------------
MODULE = '''
import torch

def swing_up(x, l_theta=2.0, spec=None):
    """Angle-space swing-up of the pendulum (raw angle, target pi) with a velocity term."""
    a = (x[..., 0].abs() - torch.pi) / l_theta
    return -torch.expm1(-(a * a) - (x[..., 1] / 10.0) ** 2)

def upright(true_states, dt):
    return bool(abs(abs(true_states[-1, 0]) - 3.14159) < 0.1)

class Linear(torch.nn.Module):
    """u = u_max tanh(W x / u_max): a linear state feedback, squashed."""

    def __init__(self, dx, du, u_max, generator, dtype, gain):
        super().__init__()
        self.register_buffer("u_max", torch.as_tensor(u_max, dtype=dtype))
        self.weight = torch.nn.Parameter(torch.zeros(du, dx, dtype=dtype))
        self.gain = gain
        self.reinitialize(generator)

    def reinitialize(self, generator):
        with torch.no_grad():
            w = torch.randn(self.weight.shape, generator=generator, dtype=torch.float64)
            self.weight.copy_(self.gain * w)

    def forward(self, x):
        return self.u_max * torch.tanh(x @ self.weight.T / self.u_max)

def make_policy(spec, input_dim, u_max, generator, dtype, gain=0.5):
    return Linear(spec.dim, input_dim, u_max, generator, dtype, gain)

def not_a_module(spec, input_dim, u_max, generator, dtype):
    return lambda x: x
'''


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    pkg = tmp_path / "code"
    pkg.mkdir()
    (pkg / "mycosts52.py").write_text(textwrap.dedent(MODULE))
    monkeypatch.syspath_prepend(str(pkg))
    yield pkg
    sys.modules.pop("mycosts52", None)


def test_reference_refused_when_not_importable():
    with pytest.raises(ConfigError, match=r"^cost.name: cannot import module 'nosuch52.costs'"):
        config.from_dict({"cost": {"name": "nosuch52.costs:f"}})
    with pytest.raises(ConfigError, match=r"^cost.name: module 'math' has no attribute 'nope'"):
        config.from_dict({"cost": {"name": "math:nope"}})
    with pytest.raises(ConfigError, match=r"^success: 'a:b:c' is not a reference"):
        config.from_dict({"success": "a:b:c"})
    with pytest.raises(ConfigError, match=r"^cost.name: 'mine' is not allowed.*'module:attribute'"):
        config.from_dict({"cost": {"name": "mine"}})


def test_policy_reference_refusals_name_the_field(user_module):
    with pytest.raises(ConfigError, match=r"^policy.name: cannot import module 'nosuch52'"):
        config.from_dict({"policy": {"name": "nosuch52:make"}})
    with pytest.raises(ConfigError, match=r"^policy.name: 'mlp' is not allowed.*'module:attr"):
        config.from_dict({"policy": {"name": "mlp"}})
    with pytest.raises(ConfigError, match=r"^policy.params: the built-in 'rbf' policy takes no"):
        config.from_dict({"policy": {"params": {"gain": 1.0}}})
    with pytest.raises(ConfigError, match=r"^policy.name: a policy by reference .* 'pilco'"):
        config.from_dict(
            {"algorithm": "pilco", "model": {"kind": "delta", "kernel": "se"},
             "policy": {"name": "mycosts52:make_policy"}}
        )  # fmt: skip
    from mcpilco.layout import prepare

    cfg = config.load("pendulum")
    for policy, match in (
        ({"name": "mycosts52:make_policy", "params": {"gian": 1.0}}, r"^policy.params: policy "
         r"'mycosts52:make_policy' refuses its arguments: .*gian"),
        ({"name": "mycosts52:not_a_module"}, r"^policy.name: 'mycosts52:not_a_module' returned "
         r"function, not a torch.nn.Module"),
        ({"name": "mycosts52:upright"}, r"^policy.params: policy 'mycosts52:upright' refuses"),
    ):  # fmt: skip
        bad = config.from_dict(config.merge(cfg.to_dict(), {"policy": policy}))
        with pytest.raises(ConfigError, match=match):
            prepare(bad)
    assert prepare(cfg).policy.name == "rbf"


def test_referenced_cost_and_policy_run_resumes_evaluates_and_sweeps(tmp_path, user_module):
    toml = tmp_path / "pend.toml"
    toml.write_text(
        'extends = "pendulum"\nsuccess = "mycosts52:upright"\n'
        '[cost]\nname = "mycosts52:swing_up"\nparams = { l_theta = 3.0 }\n'
        '[policy]\nname = "mycosts52:make_policy"\nparams = { gain = 0.2 }\n'
    )
    run = tmp_path / "run"
    assert main(["run", "--config", str(toml), "--out", str(run), "-q", *TINY_SET]) == 0
    text = (run / "config.toml").read_text()
    assert 'name = "mycosts52:swing_up"' in text and 'success = "mycosts52:upright"' in text
    assert 'name = "mycosts52:make_policy"' in text
    state = torch.load(run / "trial_001" / "policy.pt")
    assert set(state) == {"u_max", "weight"}  # the user's policy was optimised and saved
    assert main(["resume", str(run), "--trials", "2", "-q"]) == 0
    assert main(["eval", str(run), "--episodes", "1"]) == 0
    assert main(["export", str(run), "--out", str(tmp_path / "exp")]) != 0  # no export()
    out = tmp_path / "sweep"
    sweep = ["sweep", "--config", str(toml), "--seeds", "1", "--out", str(out), "-q"]
    assert main([*sweep, *TINY_SET]) == 0
    assert main(["report", str(out), "--out", str(tmp_path / "rep")]) == 0
    # a fresh process finds the code by the recorded reference (PYTHONPATH), registers nothing
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(user_module), *sys.path])}
    res = subprocess.run(
        [sys.executable, "-m", "mcpilco.cli", "eval", str(run), "--episodes", "1", "--json"],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    assert '"success_rate"' in res.stdout


# -- the presets, with the environments --------------------------------------------------------
GYM_PRESETS = {  # preset: the fewest steps its success window allows
    "gym-pendulum": 20,
    "gym-mountain-car": 10,
    "gym-inverted-pendulum": 50,
    "gym-reacher": 10,
}


@pytest.mark.parametrize("preset", GYM_PRESETS)
def test_gym_preset_validates_and_runs_one_short_trial(preset, tmp_path):
    pytest.importorskip("gymnasium")
    if preset in ("gym-inverted-pendulum", "gym-reacher"):
        pytest.importorskip("mujoco")
    run = tmp_path / "r"
    steps = f"episode_steps={GYM_PRESETS[preset]}"
    assert main(["run", preset, "--out", str(run), "-q", *TINY_SET, "--set", steps]) == 0
    cfg = config.load(run / "config.toml")
    assert cfg.system.name == "gym" and cfg.success in ("state", "planar-tip")
    assert len(cfg.initial.mean) == len(cfg.initial.std) > 0  # declared or estimated
    rows = [r for r in (run / "metrics.jsonl").read_text().splitlines() if '"execute"' in r]
    assert len(rows) == 1 and ('"success": false' in rows[0] or '"success": true' in rows[0])


def test_prepare_records_what_the_run_uses(tmp_path):
    pytest.importorskip("gymnasium")
    pytest.importorskip("mujoco")
    from mcpilco.layout import prepare

    cfg = prepare(config.load("gym-inverted-pendulum", {"system": {"u_max": 10.0}}))
    assert cfg.system.u_max == 3.0  # the action bound actually applied, not the ignored 10
    # MountainCar: no [initial]; the start distribution estimated from reset() samples
    mc = prepare(config.load("gym-mountain-car"))
    assert -0.55 < mc.initial.mean[0] < -0.45 and 0.04 < mc.initial.std[0] < 0.08
    assert mc.initial.std[1] == 1e-6  # at rest at every reset
    assert prepare(mc).initial == mc.initial  # idempotent: a resumed run rebuilds the same
    # the environment's start, whatever the run's seed: a sweep's seed 3 is `run --set seed=3`
    assert prepare(config.load("gym-mountain-car", {"seed": 3})).initial == mc.initial


def test_unsettable_environment_refused_before_the_run_directory(tmp_path):
    pytest.importorskip("gymnasium")
    pytest.importorskip("mujoco")
    toml = tmp_path / "reacher.toml"
    toml.write_text('extends = "gym-reacher"\n[system.layout]\nset_state = "auto"\n')
    run = tmp_path / "r"
    assert main(["run", "--config", str(toml), "--out", str(run), "-q"]) == 2
    assert not run.exists()
    toml.write_text('extends = "gym-reacher"\n[model]\nkind = "speed"\n')
    with pytest.raises(ConfigError, match=r"^model.kind: 'speed' .*\['tx', 'ty'\] of"):
        from mcpilco.layout import prepare

        prepare(config.load(toml))
    toml.write_text(
        'success = "none"\n[system]\nname = "gym"\ndt = 0.02\nparams = { env_id = "Reacher-v5" }\n'
        '[system.layout]\nobservation = ["a", "b"]\nset_state = "reset"\n'
        '[cost]\nname = "state"\nparams = { widths = { a = 1.0 } }\n[model]\nkind = "delta"\n'
    )
    with pytest.raises(ConfigError, match=r"observation has 2 entries .* expected 10"):
        prepare(config.load(toml))


def test_pendulum_layout_matches_a_direct_rollout_and_unwraps():
    gym = pytest.importorskip("gymnasium")
    from mcpilco.systems import run_episode, system_from_config

    cfg = config.load("gym-pendulum")
    system = system_from_config(dataclasses_replace_noise(cfg.system))
    x0 = np.array([math.pi - 0.3, 6.0])  # over the bottom... and past pi: unwrapped
    us = np.random.default_rng(1).uniform(-2, 2, size=(15, 1))
    traj = run_episode(system, lambda x, t: us[t], 15, np.random.default_rng(0), x0=x0)
    env = gym.make("Pendulum-v1")
    env.reset(seed=0)
    env.unwrapped.state = x0.copy()
    for t in range(15):
        obs = env.step(us[t].astype(np.float32))[0]
        th = traj.true_states[t + 1]
        np.testing.assert_allclose([np.cos(th[0]), np.sin(th[0]), th[1]], obs, atol=1e-6)
    assert traj.true_states[:, 0].max() > math.pi  # continuous through pi
    assert np.all(np.abs(np.diff(traj.true_states[:, 0])) < 1.0)


def dataclasses_replace_noise(sc):
    import dataclasses

    return dataclasses.replace(sc, noise_std=0.0)


def test_prepare_changes_nothing_for_the_other_presets():
    from mcpilco.layout import prepare

    try:
        import mujoco  # noqa: F401

        simulated = ()
    except ImportError:
        simulated = ("mujoco_cartpole", "ur5")
    for name in config.preset_names():
        cfg = config.load(name)
        if not name.startswith("gym-") and cfg.system.name not in simulated:
            assert prepare(cfg) == cfg, name


def test_state_setting_modes_refused_where_they_cannot_work():
    pytest.importorskip("gymnasium")
    pytest.importorskip("mujoco")
    from mcpilco.systems import build_system

    pend = {"observation": ["cos(t)", "sin(t)", "dt"], "velocities": {"t": "dt"}}
    with pytest.raises(ValueError, match=r"'qpos_qvel' needs a MuJoCo .* not a MuJoCo environment"):
        build_system(
            "gym", 0.05, 2.0, 0.0, {"env_id": "Pendulum-v1"}, {**pend, "set_state": "qpos_qvel"}
        )
    ip = {"observation": ["p", "t", "dp", "dt"], "set_state": "attribute"}
    with pytest.raises(ValueError, match=r"'attribute' needs env.unwrapped.state of shape \(4,\)"):
        build_system("gym", 0.04, 3.0, 0.0, {"env_id": "InvertedPendulum-v5"}, ip)
    # reset-only: the episode starts where reset() puts it, whatever x0 says
    s = build_system(
        "gym", 0.05, 2.0, 0.0, {"env_id": "Pendulum-v1"}, {**pend, "set_state": "reset"}
    )
    x = s.reset(np.array([3.0, 0.0]), np.random.default_rng(0))
    assert not np.allclose(x, [3.0, 0.0]) and -math.pi < x[0] <= math.pi
