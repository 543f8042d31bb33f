"""Tests of the numpy-only deployment loader."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from mcpilco.deploy import DeployedPolicy, load_policy, save_policy
from mcpilco.policies import RBFPolicy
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
