"""Regression tests of the review fixes: eval without a success criterion, PMS trial-data checks,
atomic policy exports, the C header in the serve outbox, ``MeasuredSystem.noise_std``, the
ball-plate criterion following the configured plate, and the tracking-policy export."""

from __future__ import annotations

import json
import os
import shutil
import subprocess

import numpy as np
import pytest
import torch

from mcpilco import config, faults
from mcpilco.algorithms import MCPILCO, make_algorithm
from mcpilco.cli import main
from mcpilco.deploy import DeployedPolicy, load_policy, save_policy
from mcpilco.deploy_c import c_header
from mcpilco.measurement import MeasuredSystem, MeasurementModel
from mcpilco.policies import RBFPolicy
from mcpilco.runs import RunDir, WriteError
from mcpilco.systems import CARTPOLE_SPEC, BallPlateParams, CartPole, success_fn

TINY = {
    "trials": 1,
    "episode_steps": 10,
    "model": {"fit_iterations": 5, "fit_lr": 0.05},
    "policy": {"num_basis": 4},
    "optim": {
        "particles": 4,
        "max_steps_first": 3,
        "max_steps": 3,
        "min_steps": 2,
        "n_s": 2,
        "particles_saved": 2,
    },
}


def tiny(preset: str, **over):
    return config.load(preset, config.merge(TINY, over))


def _policy(seed: int = 0) -> RBFPolicy:
    g = torch.Generator().manual_seed(seed)
    return RBFPolicy(CARTPOLE_SPEC, 1, u_max=10.0, num_basis=5, generator=g)


# -- 1. eval without a success criterion ----------------------------------------------------------
def test_eval_without_success_criterion_reports_none(tmp_path, capsys):
    cfg = tiny("pendulum", success="none")
    run = RunDir.create(tmp_path / "run", config.to_toml(cfg))
    MCPILCO(cfg, run).run()
    assert main(["eval", str(run.path), "--episodes", "2", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["success_rate"] is None and res["episodes"] == 2
    assert main(["eval", str(run.path), "--episodes", "1"]) == 0
    text = capsys.readouterr().out
    assert "no success criterion defined" in text and "success rate" not in text


# -- 2. MC-PILCO4PMS checks the trial data like MC-PILCO ------------------------------------------
@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda d: d["states"].__setitem__((4, 1), np.nan), r"states\[4, 1\] is nan"),
        (lambda d: d.update(inputs=d["inputs"][:, :0]), r"inputs has shape \(10, 0\)"),
        (lambda d: d.update(inputs=d["inputs"][:-3]), r"11 states need 10 inputs"),
    ],
)
def test_pms_trajectories_check_trial_data(tmp_path, edit, match):
    cfg = tiny("cartpole-pms", success="none")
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


# -- 3. atomic export files -----------------------------------------------------------------------
@pytest.mark.parametrize("form", ["npz", "json", "h"])
def test_export_writes_are_atomic(tmp_path, form):
    """An export that fails half-way keeps the previous file and leaves no temporary; a stale
    ``PATH.tmp`` of another writer is not touched; the data are fsynced."""
    exported = _policy(0).export()
    path = tmp_path / f"policy.{form}"

    def write(exp):
        if form == "npz":
            save_policy(path, exp)
        elif form == "json":
            DeployedPolicy(exp).to_json(path)
        else:
            DeployedPolicy(exp).to_c_header(path)

    write(exported)
    before = path.read_bytes()
    stale = {tmp_path / f"policy.{form}.tmp", tmp_path / f"policy.{form}.tmp.npz"}
    for p in stale:
        p.write_bytes(b"another writer")
    faults.configure("enospc:1")
    try:
        with pytest.raises(WriteError, match="nothing was written half"):
            write(_policy(1).export())
    finally:
        faults.configure(None)
    assert path.read_bytes() == before
    assert sorted(tmp_path.iterdir()) == sorted({path, *stale})
    assert all(p.read_bytes() == b"another writer" for p in stale)

    synced = []
    real_fsync = os.fsync
    try:
        os.fsync = lambda fd: (synced.append(fd), real_fsync(fd))[1]
        write(_policy(1).export())
    finally:
        os.fsync = real_fsync
    assert synced and path.read_bytes() != before
    if form != "h":
        np.testing.assert_allclose(load_policy(path).weights, _policy(1).export()["weights"])


# -- 4. serve writes the C header through the export code path ------------------------------------
def test_serve_outbox_has_the_c_header(tmp_path):
    from mcpilco.serve import make_served

    cfg = tiny("cartpole-pms", success="none")
    run = RunDir.create(tmp_path / "run", config.to_toml(cfg))
    algo = make_served(cfg, run, poll_s=0.01, timeout_s=0.0)
    algo.outbox.mkdir()
    with pytest.raises(TimeoutError):
        algo._execute(1)  # writes the policy and the request, then gives up waiting
    req = json.loads((algo.outbox / "trial_001.json").read_text())
    assert req.get("policy_header") == "outbox/policy_001.h"
    header = (run.path / req["policy_header"]).read_text()
    assert header == c_header(DeployedPolicy(algo.policy.export()))
    export = tmp_path / "export"
    export.mkdir()
    names = [p.name for p in write_exports_to(export, algo.policy.export())]
    assert names == ["policy.npz", "policy.json", "policy.h"]
    assert (export / "policy.h").read_text() == header
    got = load_policy(run.path / req["policy"])(np.array([0.1, 3.0, -0.2, 0.5]))
    np.testing.assert_allclose(got, algo.policy.act(np.array([0.1, 3.0, -0.2, 0.5])), 1e-12)


# -- 5. MeasuredSystem.noise_std is the measurement noise -----------------------------------------
def test_measured_system_noise_std_is_the_applied_noise():
    plant = CartPole(noise_std=0.01)
    model = MeasurementModel.build(plant.spec, plant.dt, ["p", "theta"], position_noise_std=0.003)
    system = MeasuredSystem(plant, model)
    np.testing.assert_array_equal(system.noise_std, [0.003, 0.003, 0.0, 0.0])
    np.testing.assert_array_equal(plant.noise_std, [0.01] * 4)  # the plant is unchanged
    rng = np.random.default_rng(0)
    x0 = np.array([0.2, 1.0, 0.0, 0.0])
    err = np.stack([system.reset(x0, rng) - x0 for _ in range(4000)])
    np.testing.assert_allclose(err.std(axis=0)[:2], system.noise_std[:2], rtol=0.05)
    np.testing.assert_array_equal(err[:, 2:], 0.0)  # estimated velocities: zero at the start
    # Every component measured: positions get position_noise_std, the others the plant's.
    full = MeasuredSystem(
        plant, MeasurementModel.build(plant.spec, plant.dt, list(plant.spec.names), 0.003, 0.02)
    )
    np.testing.assert_array_equal(full.noise_std, [0.003, 0.003, 0.02, 0.02])


# -- 6. ball-plate success follows system.params.half_width ---------------------------------------
def _excursion(peak: float, steps: int = 60, dt: float = 0.05) -> np.ndarray:
    """Ball from (peak, 0) to the centre in the first half, then at rest at the centre."""
    x = np.zeros((steps + 1, 8))
    n = steps // 2
    x[: n + 1, 0] = np.linspace(peak, 0.0, n + 1)
    return x


def test_ball_plate_success_follows_configured_half_width(tmp_path):
    traj = _excursion(0.12)
    assert success_fn("ball-plate")(traj, 0.05)
    assert success_fn("ball-plate", BallPlateParams())(traj, 0.05)
    assert not success_fn("ball-plate", BallPlateParams(half_width=0.1))(traj, 0.05)
    # A criterion with no keyword named like a system parameter is returned unchanged.
    assert success_fn("pendulum", BallPlateParams(half_width=0.1)) is success_fn("pendulum")

    ok_default = tiny("ball-plate", episode_steps=60)
    narrow = tiny("ball-plate", episode_steps=60, system={"params": {"half_width": 0.1}})
    for cfg, want in ((ok_default, True), (narrow, False)):
        algo = MCPILCO(cfg, RunDir.create(tmp_path / str(want), config.to_toml(cfg)))
        assert algo.score(traj)[1] is want


# -- 7. tracking policies export faithfully -------------------------------------------------------
CC = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")

TRACKING_MAIN = r"""
#include <stdio.h>
#include "policy.h"

int main(int argc, char **argv)
{
    FILE *in = fopen(argv[1], "r");
    double x[POLICY_STATE_DIM], u[POLICY_INPUT_DIM], v;
    int i, t;
    (void)argc;
    while (fscanf(in, "%d", &t) == 1) {
        for (i = 0; i < POLICY_STATE_DIM; ++i) {
            if (fscanf(in, "%lf", &v) != 1) {
                return 1;
            }
            x[i] = v;
        }
        policy_eval(x, t, u);
        for (i = 0; i < POLICY_INPUT_DIM; ++i) {
            printf("%.17g ", u[i]);
        }
        printf("\n");
    }
    fclose(in);
    return 0;
}
"""


def _tracking_policy(tracked=None, seed=0):
    from mcpilco.tracking import TrackingPolicy

    g = torch.Generator().manual_seed(seed)
    ref = np.random.default_rng(seed).normal(size=(8, 4)) * [0.5, 2.0, 1.0, 1.0]
    policy = TrackingPolicy(CARTPOLE_SPEC, 1, 10.0, ref, tracked=tracked, num_basis=30, generator=g)
    with torch.no_grad():  # move away from the init, like a trained policy
        policy.rbf.weights.mul_(20.0)
    return policy


def _tracking_inputs(n=60, seed=1):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 4)) * [0.5, 2.0, 1.0, 1.0]
    x[::3, 1] += 2 * np.pi * rng.integers(-2, 3, size=len(x[::3]))  # errors that need wrapping
    return x, rng.integers(0, 12, size=n)  # steps beyond T = 7 use the last reference row


@pytest.mark.parametrize("tracked", [None, (1, 3)])
def test_tracking_policy_export_matches_torch(tmp_path, tracked):
    policy = _tracking_policy(tracked)
    x, steps = _tracking_inputs()
    want = np.stack([policy.act(xi, int(t)) for xi, t in zip(x, steps)])
    assert np.ptp(want) > 2.0  # not saturated constants
    files = write_exports_to(tmp_path, policy.export())
    for path in files[:2]:  # npz and json
        loaded = load_policy(path)
        assert loaded.tracking and loaded.state_dim == 4
        got = np.stack([loaded(xi, int(t)) for xi, t in zip(x, steps)])
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        batch = loaded(x[:5], 2)  # a batch of states at one step
        np.testing.assert_allclose(batch, policy.act(x[:5], 2), rtol=0, atol=1e-12)
        with pytest.raises(ValueError, match=r"policy\(x, t\) with the time step t"):
            loaded(x[0])
    if CC is not None:
        (tmp_path / "main.c").write_text(TRACKING_MAIN)
        exe = tmp_path / "track"
        flags = ["-std=c99", "-O2", "-Wall", "-Wextra", "-pedantic", "-Werror"]
        res = subprocess.run(
            [CC, *flags, "-I", str(tmp_path), "-o", str(exe), str(tmp_path / "main.c"), "-lm"],
            capture_output=True,
            text=True,
        )
        assert res.returncode == 0, res.stderr
        rows = np.column_stack([steps, x])
        np.savetxt(tmp_path / "x.txt", rows, fmt=["%d"] + ["%.17g"] * 4)
        out = subprocess.run([str(exe), str(tmp_path / "x.txt")], capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        u_c = np.loadtxt(out.stdout.splitlines(), ndmin=2)
        np.testing.assert_allclose(u_c, want, rtol=0, atol=1e-12)


def write_exports_to(folder, exported):
    from mcpilco.deploy import write_exports

    return write_exports(folder, exported)


def test_cli_export_of_a_tracking_run(tmp_path, capsys):
    pytest.importorskip("mujoco")
    over = {
        "trials": 1,
        "episode_steps": 6,
        "model": {"fit_iterations": 3},
        "policy": {"num_basis": 4},
        "optim": {"particles": 3, "max_steps_first": 2, "min_steps": 1, "n_s": 1,
                  "particles_saved": 2},
    }  # fmt: skip
    cfg = config.load("ur5-tracking", over)
    run = RunDir.create(tmp_path / "r", config.to_toml(cfg))
    algo = make_algorithm(cfg, run)
    algo.run()
    assert main(["export", str(run.path)]) == 0
    paths = capsys.readouterr().out.split()
    assert [os.path.basename(p) for p in paths] == ["policy.npz", "policy.json", "policy.h"]
    loaded = load_policy(paths[0])
    np.testing.assert_array_equal(loaded.reference, algo.reference)
    x = algo.reference[3] + 0.05
    np.testing.assert_allclose(loaded(x, 3), algo.policy.act(x, 3), rtol=0, atol=1e-12)
