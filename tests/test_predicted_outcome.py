"""What the model predicts for each trial's policy, recorded beside what the system did."""

import numpy as np
import torch

from conftest import TINY
from mcpilco import config
from mcpilco.algorithms import MCPILCO
from mcpilco.costs import cost_from_config
from mcpilco.runs import RunDir, particles_file
from mcpilco.systems import success_fn, system_from_config


def _policy_rows(cfg, path):
    MCPILCO(cfg, RunDir.create(path, config.to_toml(cfg))).run()
    run = RunDir.open(path)
    rows = [r for r in run.metrics() if r["phase"] == "policy"]
    assert [r["trial"] for r in rows] == [1, 2]
    return run, rows


def test_policy_rows_carry_the_saved_particles_prediction(tmp_path):
    overrides = {
        **TINY,
        "success": "state",
        # within 0.05 rad of hanging down over the last 0.1 s: some particles are, some not
        "success_params": {"target": {"theta": 0.0}, "tolerances": {"theta": 0.05}, "window": 0.1},
        "optim": {**TINY["optim"], "particles_saved": 16},
    }
    cfg = config.load("pendulum", overrides)
    spec = system_from_config(cfg.system).spec
    cost_fn = cost_from_config(cfg.cost.name, cfg.cost.params, spec)
    crit = success_fn(cfg.success, None, cfg.success_params, spec)
    run, rows = _policy_rows(cfg, tmp_path / "run")
    for r in rows:
        x = run.read_npz(particles_file(r["trial"]))["states"].astype(np.float64)
        # the particles are stored as float32; the row was computed before that
        assert np.isclose(r["predicted_cost"], float(cost_fn(torch.as_tensor(x)).mean(1).sum()))
        frac = np.mean([crit(x[:, i], cfg.system.dt) for i in range(x.shape[1])])
        assert r["predicted_success"] == frac
    assert {r["predicted_success"] for r in rows} - {0.0, 1.0}, "a trivial criterion"


def test_without_a_criterion_only_the_cost_is_predicted(tiny_run):
    rows = [r for r in RunDir.open(tiny_run).metrics() if r["phase"] == "policy"]
    assert rows and all(np.isfinite(r["predicted_cost"]) for r in rows)
    assert not any("predicted_success" in r for r in rows)
