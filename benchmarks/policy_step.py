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
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from common import commit, gemm_rate, machine, model_setup
from mcpilco.optimize import expected_cost
from mcpilco.rollout import rollout


def step_flops(m: int, n: int, t: int, d: int, b: int, nb: int, f: int, poly_degree: int) -> float:
    """FLOPs of one optimisation step, counting the matmuls of the fused GP node and the RBF
    policy (elementwise work is ignored).

    Per time step and GP (``mcpilco.gp.fused``, SE + MPK with ``S = C(D + p, p)`` monomials):
    SE exponents ``2MN(D+2)``, the one product ``[K_se, phi] [W1; W2]`` of width
    ``W = N + 1 + S + D + 1`` (``2M(N + S)W``), ``(K_se * A) [c, 1]`` (``2MN(D+1)``); its
    backward has no N-sized matmul. Policy: exponents ``2 M nb (F+2)``, output ``2 M nb``;
    backward ``2 M nb (F+1)`` and ``2 M nb (F+2)``.
    """
    s = math.comb(d + poly_degree, poly_degree) if poly_degree else 0
    w = n + 1 + s + d + 1
    gp = b * (2 * m * n * (d + 2) + 2 * m * (n + s) * w + 2 * m * n * (d + 1))
    pol = 2 * m * nb * (f + 2) + 2 * m * nb + 2 * m * nb * (f + 1) + 2 * m * nb * (f + 2)
    return t * (gp + pol)


def stepper(algo):
    """A function running one optimisation step on ``algo``'s rollout and returning seconds."""
    cfg = algo.cfg
    policy = algo.policy
    policy.train()
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.optim.lr)
    g = torch.Generator().manual_seed(0)

    def step() -> float:
        t0 = time.perf_counter()
        x0 = algo.initial.sample(cfg.optim.particles, g, dtype=algo.dtype)
        states, _ = rollout(algo.model, policy, x0, cfg.episode_steps, g, dropout=cfg.optim.dropout)
        J = expected_cost(states, algo.cost_fn)
        opt.zero_grad()
        J.backward()
        opt.step()
        return time.perf_counter() - t0

    return step


def round_robin(steps: list, repeats: int, warmup: int, between=None) -> list[list[float]]:
    """Seconds of ``repeats`` calls of every stepper, taken one call each per round after
    ``warmup`` rounds, so that the drifting speed of a shared machine affects all alike;
    ``between(round)`` runs after every round."""
    times: list[list[float]] = [[] for _ in steps]
    for r in range(warmup + repeats):
        for i, step in enumerate(steps):
            t = step()
            if r >= warmup:
                times[i].append(t)
        if between is not None:
            between(r)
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
        with tempfile.TemporaryDirectory() as tmp:
            algos = {n: model_setup(n, dtype, f"{tmp}/run{n}") for n in points}
            steps = {n: stepper(a) for n, a in algos.items()}
            # Round robin over N (the GEMM rate alone moved between 50 and 80 GFLOP/s float64
            # within minutes on this shared machine); the GEMM rate is measured between rounds
            # and its best figure is the bound.
            rates_seen = [gemm_rate(dtype)]

            def measure_rate(r: int, seen: list = rates_seen, dt: torch.dtype = dtype) -> None:
                if r % 4 == 3:
                    seen.append(gemm_rate(dt))

            times = dict(zip(points, round_robin(list(steps.values()), repeats, 2, measure_rate)))
            rates[dname] = rate = max(*rates_seen, gemm_rate(dtype))
            if args.profile:
                from torch.profiler import ProfilerActivity, profile

                for n in points:
                    with profile(activities=[ProfilerActivity.CPU]) as prof:
                        steps[n]()
                    print(f"--- N={n} {dname}")
                    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=18))
        for n in points:
            cfg, algo = algos[n].cfg, algos[n]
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
                "median_s": float(np.median(times[n])),
                "min_s": float(np.min(times[n])),
                "repeats": repeats,
                "flops": flops,
                "gemm_gflops": rate / 1e9,
                "gemm_bound_s": flops / rate,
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
