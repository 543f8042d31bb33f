"""Seconds per policy-optimisation step with the fused paths against the generic path, for any
preset (one process, round robin, one torch thread).

    python benchmarks/fused_vs_generic.py --preset furuta-semiparametric --points 60 300

For each N the preset's model is fitted on N random-input transitions of its system (subset of
data off, 100 fit iterations) and the same optimisation step (rollout forward + backward + Adam,
the preset's particles, horizon, policy and dropout) is timed with ``Posterior.fused`` on (the
fused GP node and, where the policy is an RBF policy, the fused rollout time step) and off (the
kernel modules and separate policy and model calls). Results go to
``benchmarks/results/fused_vs_generic_<preset>.json``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import torch

from common import commit, machine
from mcpilco import config
from mcpilco.algorithms import MCPILCO
from mcpilco.policies.exploration import RandomPolicy
from mcpilco.runs import RunDir, atomic_write_bytes
from mcpilco.systems import run_episode
from policy_step import round_robin, stepper


def setup(preset: str, n_points: int, tmp: str, seed: int = 0) -> MCPILCO:
    """An MCPILCO object on ``preset`` whose model keeps ``n_points`` points per GP."""
    cfg = config.load(preset, {"model": {"sod": False, "fit_iterations": 100}})
    if n_points % cfg.episode_steps:
        raise ValueError(f"--points: {n_points} is not a multiple of {cfg.episode_steps} steps")
    algo = MCPILCO(cfg, RunDir.create(tmp, config.to_toml(cfg)))
    rng = np.random.default_rng(seed)
    policy = RandomPolicy(algo.system.u_max, rng)
    trajs = [
        run_episode(algo.system, policy, cfg.episode_steps, rng)
        for _ in range(n_points // cfg.episode_steps)
    ]
    algo.model.fit([(t.states, t.inputs) for t in trajs])
    return algo


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="furuta-semiparametric")
    ap.add_argument("--points", type=int, nargs="*", default=[60, 300])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    steps, keys = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.points:
            algo = setup(args.preset, n, f"{tmp}/run{n}")
            post = algo.model.posterior
            if post._fused is None:
                raise SystemExit(f"{args.preset}: its kernel has no fused path to compare")
            for fused in (True, False):
                run = stepper(algo)

                def step(run=run, post=post, fused=fused) -> float:
                    post.fused = fused
                    return run()

                steps.append(step)
                keys.append((n, fused, algo.cfg.optim.particles))
        times = round_robin(steps, args.repeats, 1)
    rows = []
    for (n, fused, m), t in zip(keys, times):
        rows.append({"N": n, "M": m, "fused": fused, "median_s": float(np.median(t))})
        print(f"N={n:4d} {'fused' if fused else 'generic'}: {rows[-1]['median_s']:.4f} s/step")
    for a, b in zip(rows[::2], rows[1::2]):
        print(f"N={a['N']:4d}: generic / fused = {b['median_s'] / a['median_s']:.2f}")
    out = {
        "benchmark": "fused_vs_generic",
        "preset": args.preset,
        "machine": machine(),
        "threads": 1,
        "dtype": config.load(args.preset).dtype,
        "commit": commit(),
        "repeats": args.repeats,
        "results": rows,
    }
    here = Path(__file__).resolve().parent
    path = Path(args.out or here / "results" / f"fused_vs_generic_{args.preset}.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, (json.dumps(out, indent=1) + "\n").encode())


if __name__ == "__main__":
    main()
