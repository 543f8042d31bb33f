import dataclasses

import pytest

from mcpilco import config
from mcpilco.config import ConfigError


def test_presets_load():
    for name in ("cartpole", "cartpole-se", "pendulum"):
        cfg = config.load(name)
        assert cfg.name == name
    assert config.load("cartpole-se").model.kernel == "se"
    assert config.load("cartpole-se").optim.particles == 400  # inherited from cartpole-paper


def test_reference_defaults():
    cfg = config.load("cartpole-paper")
    assert cfg.model.kind == "speed" and cfg.model.kernel == "se+poly"
    assert cfg.model.sod_threshold == 0.5
    assert cfg.optim.particles == 400 and cfg.trials == 5 and cfg.episode_steps == 60
    assert cfg.optim.alpha_s == 0.99 and cfg.optim.sigma_s == 0.08 and cfg.optim.n_s == 200
    assert cfg.optim.solved_stop == 0
    assert cfg.dtype == "float64"
    # the paper's settings, the semi-parametric model, the solved stop, float32 rollouts
    default = config.load("cartpole")
    assert default.optim.solved_stop == 0.98 and default.optim.particles == 400
    assert default.dtype == "float32"
    assert (default.model.kernel, default.model.features) == ("se+features", "cartpole")
    paper_model = dataclasses.replace(default.model, kernel="se+poly", features="none")
    assert paper_model == cfg.model and default.system == cfg.system
    # ... and the cost's goal term (the paper's cost with it off)
    goal = {"goal_weight": 1.0, "goal_theta": 0.2, "goal_p": 0.2}
    assert default.cost.params == {**cfg.cost.params, **goal}


def test_toml_round_trip(tmp_path):
    cfg = config.load("cartpole", {"seed": 7, "optim": {"lr": 0.02}})
    p = tmp_path / "c.toml"
    p.write_text(config.to_toml(cfg))
    assert config.load(p) == cfg


def test_unknown_preset_lists_allowed():
    with pytest.raises(ConfigError, match=r"unknown preset 'nope'.*cartpole"):
        config.load("nope")


@pytest.mark.parametrize(
    ("override", "pattern"),
    [
        ({"optim": {"particle": 3}}, r"optim\.particle: unknown field.*particles"),
        ({"bogus": 1}, r"bogus: unknown field in the top level"),
        ({"optim": {"particles": "many"}}, r"optim\.particles: expected an integer"),
        ({"optim": {"particles": 0}}, r"optim\.particles: 0 is out of range"),
        ({"optim": {"lr": -1.0}}, r"optim\.lr: -1\.0 is out of range"),
        ({"model": {"kernel": "matern"}}, r"model\.kernel: 'matern' is not allowed.*se\+poly"),
        ({"dtype": "float16"}, r"dtype: 'float16' is not allowed"),
        ({"model": {"sod": 1}}, r"model\.sod: expected true or false"),
        ({"model": {"sod": False, "sod_fit": True}}, r"model\.sod_fit: .*needs model\.sod"),
        ({"model": "x"}, r"model: expected a table"),
        ({"optim": {"lr": float("nan")}}, r"optim\.lr: expected a finite number"),
        ({"optim": {"lr_min": 0.5}}, r"optim\.lr_min"),
    ],
)
def test_bad_fields_named(override, pattern):
    with pytest.raises(ConfigError, match=pattern):
        config.load("cartpole", override)


def test_bad_toml_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("this is = = not toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        config.load(p)


def test_every_preset_loads_and_is_documented():
    readme = (config.PRESET_DIR / "README.md").read_text()
    names = config.preset_names()
    assert {"cartpole", "cartpole-se", "pendulum", "cartpole-delta", "cartpole-two-starts"} <= set(
        names
    )
    for name in names:
        cfg = config.load(name)
        assert cfg.name == name
        assert f"`{name}`" in readme, name
    assert config.load("cartpole-two-starts").initial.kind == "mixture"
    assert config.load("cartpole-delta").model.kind == "delta"


def test_params_merge_while_the_part_keeps_its_name():
    mc = config.load("gym-mountain-car", {"system": {"params": {"action_repeat": 2}}})
    assert mc.system.params["env_id"] == "MountainCarContinuous-v0"  # kept
    assert mc.system.params["action_repeat"] == 2
    cp = config.load("cartpole", {"cost": {"params": {"l_theta": 2.0}}})
    assert cp.cost.params == {**config.load("cartpole").cost.params, "l_theta": 2.0}
    other = {"name": "saturating", "params": {"target": [0.0] * 4, "lengthscales": [1.0] * 4}}
    assert config.load("cartpole", {"cost": other}).cost.params == other["params"]  # replaced
