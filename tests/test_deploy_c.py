"""The C header export: compiled with the system C compiler, checked against torch and numpy."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest
import torch

from conftest import compile_c, needs_cc
from mcpilco.deploy import DeployedPolicy, load_policy, save_policy
from mcpilco.deploy_c import c_header
from mcpilco.policies import RBFPolicy
from mcpilco.systems import BALL_PLATE_SPEC, CARTPOLE_SPEC, FURUTA_SPEC

MAIN = r"""
#include <stdio.h>
#include "policy.h"

int main(int argc, char **argv)
{
    FILE *in = fopen(argv[1], "r");
    REAL x[PREFIX_STATE_DIM], u[PREFIX_INPUT_DIM];
    double v;
    int i;
    (void)argc;
    for (;;) {
        for (i = 0; i < PREFIX_STATE_DIM; ++i) {
            if (fscanf(in, "%lf", &v) != 1) {
                fclose(in);
                return 0;
            }
            x[i] = (REAL)v;
        }
        prefix_eval(x, u);
        for (i = 0; i < PREFIX_INPUT_DIM; ++i) {
            printf("%.17g ", (double)u[i]);
        }
        printf("\n");
    }
}
"""


def _policy(spec, du, u_max, seed):
    """A policy with trained-looking (non-initial) lengthscales, centres and weights."""
    g = torch.Generator().manual_seed(seed)
    policy = RBFPolicy(spec, du, u_max, num_basis=40, generator=g, weight_range=2.0)
    with torch.no_grad():
        policy.log_lengthscales.add_(torch.rand(spec.feature_dim, generator=g, dtype=torch.float64))
    return policy


def _compile_and_run(tmp_path, header: str, prefix: str, real: str, x: np.ndarray) -> np.ndarray:
    main = MAIN.replace("PREFIX_", prefix.upper() + "_").replace("prefix_", prefix + "_")
    exe = compile_c(tmp_path, header, f"#define REAL {real}\n" + main)
    np.savetxt(tmp_path / "x.txt", x, fmt="%.17g")
    out = subprocess.run(
        [str(exe), str(tmp_path / "x.txt")], capture_output=True, text=True, check=True
    )
    return np.loadtxt(out.stdout.splitlines(), ndmin=2)


CASES = {
    "cartpole": (CARTPOLE_SPEC, 1, 10.0, [1.0, 4.0, 2.0, 8.0]),
    "furuta": (FURUTA_SPEC, 1, 5.0, [2.0, 4.0, 10.0, 20.0]),
    "ball-plate": (BALL_PLATE_SPEC, 2, [1.5, 0.7], [0.1, 0.1, 0.2, 0.2, 0.3, 0.3, 1.0, 1.0]),
}


@needs_cc
@pytest.mark.parametrize("case", list(CASES))
def test_compiled_header_matches_torch_and_numpy(tmp_path, case):
    spec, du, u_max, scale = CASES[case]
    policy = _policy(spec, du, u_max, seed=len(case))
    save_policy(tmp_path / "policy.npz", policy.export())
    deployed = load_policy(tmp_path / "policy.npz")
    deployed.to_c_header(tmp_path / "exported.h")
    header = (tmp_path / "exported.h").read_text()
    x = np.random.default_rng(0).normal(size=(200, spec.dim)) * scale
    u_c = _compile_and_run(tmp_path, header, "policy", "double", x)
    assert u_c.shape == (200, du)
    u_torch, u_np = policy.act(x), deployed(x)
    np.testing.assert_allclose(u_c, u_torch, rtol=0, atol=1e-12)
    np.testing.assert_allclose(u_c, u_np, rtol=0, atol=1e-12)
    # the inputs span the range: the test does not compare saturated constants
    assert np.ptp(u_c, axis=0).min() > 0.2 * np.min(u_max)


@needs_cc
def test_float_header_and_prefix(tmp_path):
    policy = _policy(FURUTA_SPEC, 1, 5.0, seed=7)
    deployed = DeployedPolicy(policy.export())
    header = c_header(deployed, prefix="swingup", real="float")
    assert "static const float swingup_centres[40][6]" in header
    assert "sinf(x[0])" in header and "cosf(x[1])" in header and "expf(" in header
    assert "double" not in header.split("*/", 1)[1]  # no double arithmetic after the comment
    x = np.random.default_rng(1).normal(size=(100, 4)) * [2.0, 4.0, 10.0, 20.0]
    u_c = _compile_and_run(tmp_path, header, "swingup", "float", x)
    np.testing.assert_allclose(u_c, deployed(x), rtol=0, atol=5e-5 * 5.0)


def test_header_layout_and_errors():
    policy = _policy(CARTPOLE_SPEC, 1, 10.0, seed=0)
    deployed = DeployedPolicy(policy.export())
    header = c_header(deployed)
    assert "#define POLICY_STATE_DIM 4" in header and "#define POLICY_NUM_BASIS 40" in header
    assert "static const double policy_lengthscales[5]" in header
    # features: p, dp, dtheta, then sin and cos of theta (the layout of StateSpec.features)
    for line in ("f[0] = x[0];", "f[1] = x[2];", "f[2] = x[3];", "f[3] = sin(x[1]);",
                 "f[4] = cos(x[1]);"):  # fmt: skip
        assert line in header
    # every double literal round-trips exactly
    c0 = deployed.centres[0]
    row = header.split("policy_centres[40][5] = {\n")[1].split("\n")[0]
    vals = np.array([float(v) for v in row.strip(" {},").split(",")])
    assert np.array_equal(vals, c0)
    with pytest.raises(ValueError, match="not a C identifier"):
        c_header(deployed, prefix="2bad")
    with pytest.raises(ValueError, match="real 'half'"):
        c_header(deployed, real="half")
    deployed.weights[3, 0] = np.nan
    with pytest.raises(ValueError, match=r"policy_weights\[3\]\[0\] is not finite"):
        c_header(deployed)
