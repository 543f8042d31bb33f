"""Seconds per policy-optimisation step (rollout forward + backward + Adam) on the reference
cart-pole configuration: M = 400 particles, T = 60 steps, 200 basis functions, dropout 0.25.

    python benchmarks/policy_step.py [--quick] [--profile] [--out FILE]

For each N (kept points per GP) and dtype it reports the median step time, the FLOPs the
step needs (dominant matmuls, counted below) and the time those FLOPs take at the GEMM rate
measured in the same run (``gemm_bound_s``). Results go to benchmarks/results/policy_step.json.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from common import cartpole_setup, commit, gemm_rate, machine
from mcpilco.optimize import expected_cost
from mcpilco.rollout import rollout


def step_flops(m: int, n: int, t: int, d: int, b: int, nb: int, f: int, poly_degree: int) -> float:
    """FLOPs of one optimisation step, counting matmuls only (elementwise work is ignored).

    Per time step and GP: SE cross-kernel 2MND, polynomial factors poly_degree * 2MND, mean
    2MN, variance K @ Kinv 2MN^2. Policy: basis 2 M nb (F+2), output 2 M nb. Backward: the
    variance reuses K @ Kinv (elementwise), every other matmul costs twice its forward.
    """
    gp_fwd = b * (2 * m * n * d * (1 + poly_degree) + 2 * m * n)
    var = b * 2 * m * n * n
    pol = 2 * m * nb * (f + 2) + 2 * m * nb
    return t * (3 * (gp_fwd + pol) + var)


def time_step(algo, repeats: int, warmup: int = 2) -> list[float]:
    cfg = algo.cfg
    policy = algo.policy
    policy.train()
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.optim.lr)
    g = torch.Generator().manual_seed(0)
    times = []
    for i in range(warmup + repeats):
        t0 = time.perf_counter()
        x0 = algo.initial.sample(cfg.optim.particles, g, dtype=algo.dtype)
        states, _ = rollout(algo.model, policy, x0, cfg.episode_steps, g, dropout=cfg.optim.dropout)
        J = expected_cost(states, algo.cost_fn)
        opt.zero_grad()
        J.backward()
        opt.step()
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    return times


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="few repeats, N = 60 only")
    ap.add_argument("--profile", action="store_true", help="print torch profiler tables")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "policy_step.json"))
    ap.add_argument("--points", type=int, nargs="*", default=[60, 150, 300])
    ap.add_argument("--dtypes", nargs="*", default=["float64", "float32"])
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args()
    torch.set_num_threads(1)
    points = [60] if args.quick else args.points
    repeats = 3 if args.quick else args.repeats
    results = []
    rates = {}
    for dname in args.dtypes:
        dtype = getattr(torch, dname)
        rates[dname] = gemm_rate(dtype)
        for n in points:
            with tempfile.TemporaryDirectory() as tmp:
                algo = cartpole_setup(n, dtype, tmp + "/run")
                times = time_step(algo, repeats)
                if args.profile:
                    from torch.profiler import ProfilerActivity, profile

                    with profile(activities=[ProfilerActivity.CPU]) as prof:
                        time_step(algo, 1, warmup=0)
                    print(f"--- N={n} {dname}")
                    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=18))
            cfg = algo.cfg
            flops = step_flops(
                cfg.optim.particles,
                n,
                cfg.episode_steps,
                algo.model.gp_input_dim,
                algo.model.num_outputs,
                cfg.policy.num_basis,
                algo.spec.feature_dim,
                cfg.model.poly_degree,
            )
            row = {
                "N": n,
                "M": cfg.optim.particles,
                "T": cfg.episode_steps,
                "dtype": dname,
                "threads": torch.get_num_threads(),
                "median_s": float(np.median(times)),
                "min_s": float(np.min(times)),
                "repeats": repeats,
                "flops": flops,
                "gemm_gflops": rates[dname] / 1e9,
                "gemm_bound_s": flops / rates[dname],
            }
            row["ratio_to_gemm_bound"] = row["median_s"] / row["gemm_bound_s"]
            results.append(row)
            print(
                f"N={n:4d} {dname}: median {row['median_s']:.4f} s/step, GEMM bound "
                f"{row['gemm_bound_s']:.4f} s ({row['ratio_to_gemm_bound']:.1f}x)",
                flush=True,
            )
    out = {
        "benchmark": "policy_step",
        "machine": machine(),
        "commit": commit(),
        "device": "cpu",
        "gemm": {k: v / 1e9 for k, v in rates.items()},
        "results": results,
    }
    if not args.quick:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
