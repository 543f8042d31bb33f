"""Tests of the numpy-only deployment loader."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import tiny_config
from mcpilco import config, faults
from mcpilco.algorithms import make_algorithm
from mcpilco.cli import main
from mcpilco.deploy import DeployedPolicy, load_policy, save_policy, write_exports
from mcpilco.policies import RBFPolicy
from mcpilco.runs import RunDir, WriteError
from mcpilco.spec import StateSpec
from mcpilco.systems import CARTPOLE_SPEC

SRC = str(Path(__file__).resolve().parents[1] / "src")


def _trained_like_policy(spec=CARTPOLE_SPEC, du=1, u_max=10.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    policy = RBFPolicy(spec, du, u_max, num_basis=200, generator=g, weight_range=2.0)
    with torch.no_grad():  # move away from the init, like a trained policy
        policy.log_lengthscales.add_(torch.rand(spec.feature_dim, generator=g, dtype=torch.float64))
    return policy


@pytest.mark.parametrize("suffix", [".npz", ".json"])
def test_roundtrip_matches_act(tmp_path, suffix):
    policy = _trained_like_policy()
    path = tmp_path / f"policy{suffix}"
    if suffix == ".npz":
        save_policy(path, policy.export())
    else:
        DeployedPolicy(policy.export()).to_json(path)
    deployed = load_policy(path)
    x = np.random.default_rng(0).normal(size=(500, 4)) * [1.0, 4.0, 2.0, 8.0]
    np.testing.assert_allclose(deployed(x), policy.act(x), rtol=0, atol=1e-12)
    np.testing.assert_allclose(deployed(x[3]), policy.act(x[3]), rtol=0, atol=1e-12)
    assert deployed(x[3]).shape == (1,)
    assert deployed(x[3], 5).shape == (1,)  # plugs into run_episode as (x, t)
    assert deployed.metadata["feature_names"][-2:] == ["sin(theta)", "cos(theta)"]
    assert not any(p.name.endswith(".tmp") or ".tmp." in p.name for p in tmp_path.iterdir())


def test_multi_angle_multi_input(tmp_path):
    spec = StateSpec(names=("x", "a", "b", "dx", "da", "db"), angles=(1, 2),
                     positions=(0, 1, 2), velocities=(3, 4, 5))  # fmt: skip
    policy = _trained_like_policy(spec=spec, du=2, u_max=[1.0, 5.0], seed=3)
    save_policy(tmp_path / "p.npz", policy.export())
    deployed = load_policy(tmp_path / "p.npz")
    x = np.random.default_rng(1).normal(size=(100, 6)) * 3
    np.testing.assert_allclose(deployed(x), policy.act(x), rtol=0, atol=1e-12)


def test_npz_is_plain_arrays(tmp_path):
    save_policy(tmp_path / "p.npz", _trained_like_policy().export())
    with np.load(tmp_path / "p.npz", allow_pickle=False) as data:
        assert set(data.files) == {"metadata", "u_max", "centres", "lengthscales", "weights"}
        meta = json.loads(str(data["metadata"]))
    assert meta["kind"] == "rbf" and meta["spec"]["angles"] == [1]


def test_json_lists(tmp_path):
    DeployedPolicy(_trained_like_policy().export()).to_json(tmp_path / "p.json")
    d = json.loads((tmp_path / "p.json").read_text())
    assert isinstance(d["centres"], list) and len(d["centres"]) == 200
    assert len(d["centres"][0]) == 5 and isinstance(d["weights"][0][0], float)


def test_bad_inputs(tmp_path):
    e = _trained_like_policy().export()
    with pytest.raises(ValueError, match="kind"):
        DeployedPolicy({**e, "kind": "mlp"})
    with pytest.raises(ValueError, match="shapes"):
        DeployedPolicy({**e, "lengthscales": np.ones(4)})
    with pytest.raises(ValueError, match="width"):
        DeployedPolicy(e)(np.zeros(3))
    with pytest.raises(ValueError, match="missing"):
        save_policy(tmp_path / "x.npz", {"kind": "rbf"})
    assert not (tmp_path / "x.npz").exists()


def test_deploy_imports_without_torch(tmp_path):
    policy = _trained_like_policy()
    save_policy(tmp_path / "p.npz", policy.export())
    x = np.random.default_rng(2).normal(size=(10, 4))
    np.save(tmp_path / "x.npy", x)
    code = textwrap.dedent(
        f"""
        import sys
        sys.modules["torch"] = None
        import numpy as np
        import mcpilco.deploy as d
        assert "torch" not in [m for m, v in sys.modules.items() if v is not None]
        p = d.load_policy({str(tmp_path / "p.npz")!r})
        np.save({str(tmp_path / "u.npy")!r}, p(np.load({str(tmp_path / "x.npy")!r})))
        """
    )
    env = {**os.environ, "PYTHONPATH": SRC + os.pathsep + os.environ.get("PYTHONPATH", "")}
    result = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    np.testing.assert_allclose(np.load(tmp_path / "u.npy"), policy.act(x), rtol=0, atol=1e-12)


def _policy(seed: int = 0) -> RBFPolicy:
    g = torch.Generator().manual_seed(seed)
    return RBFPolicy(CARTPOLE_SPEC, 1, u_max=10.0, num_basis=5, generator=g)


# Atomic export files.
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


# Tracking policies export faithfully.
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
    from mcpilco.policies.tracking import TrackingPolicy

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
    files = write_exports(tmp_path, policy.export())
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


def test_cli_export_of_a_tracking_run(tmp_path, capsys):
    pytest.importorskip("mujoco")
    cfg = tiny_config("ur5-tracking", episode_steps=6)
    run = RunDir.create(tmp_path / "r", config.to_toml(cfg))
    algo = make_algorithm(cfg, run)
    algo.run()
    assert main(["export", str(run.path)]) == 0
    paths = capsys.readouterr().out.split()
    assert [os.path.basename(p) for p in paths] == ["policy.npz", "policy.json", "policy.h"]
    loaded = load_policy(paths[0])
    np.testing.assert_array_equal(loaded.reference, algo.task.reference)
    x = algo.task.reference[3] + 0.05
    np.testing.assert_allclose(loaded(x, 3), algo.policy.act(x, 3), rtol=0, atol=1e-12)
