"""The exported policy never returns a NaN command: the numpy evaluator refuses non-finite and
non-real states (ValueError), the C header returns POLICY_BAD_STATE with u = 0; huge finite
states give finite commands in both."""

import subprocess

import numpy as np
import pytest
import torch

from conftest import compile_c, needs_cc
from mcpilco.deploy import DeployedPolicy
from mcpilco.deploy_c import c_header
from mcpilco.policies import RBFPolicy
from mcpilco.systems import CARTPOLE_SPEC

BAD_STATES = [
    ([np.nan, 0.0, 0.0, 0.0], r"state\[0\]: nan is not a finite number"),
    ([0.0, 0.0, np.inf, 0.0], r"state\[2\]: inf is not a finite number"),
    ([0.0, -np.inf, 0.0, 0.0], r"state\[1\]: -inf"),
    ([[0.0] * 4, [0.0, 0.0, 0.0, np.nan]], r"state\[1, 3\]: nan"),
    (np.array([1 + 2j, 0, 0, 0]), "complex numbers are not a state"),
    (["a", "b", "c", "d"], "expected real numbers"),
    (np.array([None, 1.0, 2.0, 3.0], dtype=object), "expected real numbers"),
    (3.0, "scalar"),
    ([0.0, 0.0, 0.0], "width 3"),
]
HUGE = [1e200, -1e300, 1.7e308, 1e154]


@pytest.fixture(scope="module")
def policy():
    g = torch.Generator().manual_seed(3)
    p = RBFPolicy(CARTPOLE_SPEC, 1, 10.0, num_basis=20, generator=g, weight_range=2.0)
    return DeployedPolicy(p.export())


@pytest.mark.parametrize(("x", "match"), BAD_STATES)
def test_numpy_evaluator_refuses_bad_states(policy, x, match):
    with pytest.raises(ValueError, match=match):
        policy(x)


@pytest.mark.parametrize("v", HUGE)
def test_numpy_evaluator_is_finite_for_huge_finite_states(policy, v):
    for i in range(4):
        x = np.zeros(4)
        x[i] = v
        u = policy(x)
        assert np.isfinite(u).all() and (np.abs(u) <= 10.0).all()
    u = policy(np.full((3, 4), v))
    assert np.isfinite(u).all()


def test_numpy_evaluator_unchanged_for_ordinary_states(policy):
    x = np.random.default_rng(0).standard_normal((50, 4))
    u = policy(x)
    assert u.shape == (50, 1) and np.isfinite(u).all() and np.abs(u).max() > 1e-6


MAIN = r"""
#include <stdio.h>
#include <stdlib.h>
#include "policy.h"

int main(int argc, char **argv)
{
    double x[POLICY_STATE_DIM], u[POLICY_INPUT_DIM];
    int i, rc;
    (void)argc;
    for (i = 0; i < POLICY_STATE_DIM; ++i) {
        x[i] = strtod(argv[1 + i], NULL);
    }
    rc = policy_eval(x, u);
    printf("%d %.17g\n", rc, u[0]);
    return 0;
}
"""


@needs_cc
def test_c_header_returns_bad_state_and_a_safe_action(policy, tmp_path):
    exe = compile_c(tmp_path, c_header(policy), MAIN)
    header = (tmp_path / "policy.h").read_text()
    assert "#define POLICY_BAD_STATE 1" in header and "#define POLICY_OK 0" in header

    def run(*x):
        out = subprocess.run([str(exe), *map(str, x)], capture_output=True, text=True, check=True)
        rc, u = out.stdout.split()
        return int(rc), float(u)

    for bad in (("nan", 0, 0, 0), (0, "inf", 0, 0), (0, 0, "-inf", 0), (0, 0, 0, "nan")):
        assert run(*bad) == (1, 0.0)
    for v in HUGE:
        for i in range(4):
            x = [0.0] * 4
            x[i] = v
            rc, u = run(*[repr(a) for a in x])
            assert rc == 0 and np.isfinite(u) and abs(u) <= 10.0
    rc, u = run(0.1, -0.2, 0.3, 0.4)
    assert rc == 0
    np.testing.assert_allclose(u, policy(np.array([0.1, -0.2, 0.3, 0.4]))[0], rtol=1e-12)
