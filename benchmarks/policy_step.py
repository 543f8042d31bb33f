"""Seconds per policy-optimisation step (rollout forward + backward + Adam) on the reference
cart-pole configuration: M = 400 particles, T = 60 steps, 200 basis functions, dropout 0.25.

    python benchmarks/policy_step.py [--quick] [--profile] [--out FILE]
    python benchmarks/policy_step.py --processes 1 2 --slices 2 4 8 --dtypes float64
    python benchmarks/policy_step.py --kernels torch numba --points 60 300 --particles 400 100


For each N (kept points per GP) and dtype it reports the median step time, the FLOPs the
step needs (dominant matmuls, counted below) and the time those FLOPs take at the GEMM rate
measured in the same run (``gemm_bound_s``). Results go to benchmarks/results/policy_step.json.

With ``--processes`` it times the step split over that many processes (``processes`` in the
config, :mod:`mcpilco.parallel`) and, with ``--slices K``, one process on M/K particles (the
work of one of K processes), all interleaved round by round; the K-core estimate is that time
plus the splitting overhead seen at 2 processes. Results go to
benchmarks/results/policy_step_processes.json.

With ``--kernels`` it times the step with each rollout kernel (``optim.kernel``: the torch
path of fused steps against the compiled whole-rollout kernel of :mod:`mcpilco.rollout_kernel`),
interleaved round by round in one process, for every N, dtype and number of particles
(``--particles``), with the wall and CPU seconds of each step, the GEMM bound and the numba
compile (or cache load) time of the first call. Results go to
benchmarks/results/policy_step_kernel.json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import torch

from common import commit, gemm_rate, machine, model_setup
from mcpilco.optimize import expected_cost
from mcpilco.parallel import ParticlePool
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


def stepper(algo, particles: int | None = None, kernel: str = "auto"):
    """A function running one optimisation step on ``algo``'s rollout and returning seconds
    (on ``particles`` particles, default the config's, with rollout kernel ``kernel``)."""
    cfg = algo.cfg
    policy = algo.policy
    policy.train()
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.optim.lr)
    g = torch.Generator().manual_seed(0)
    m = particles or cfg.optim.particles

    def step() -> float:
        t0 = time.perf_counter()
        x0 = algo.initial.sample(m, g, dtype=algo.dtype)
        states, _ = rollout(
            algo.model, policy, x0, cfg.episode_steps, g, dropout=cfg.optim.dropout, kernel=kernel
        )
        J = expected_cost(states, algo.cost_fn)
        opt.zero_grad()
        J.backward()
        opt.step()
        return time.perf_counter() - t0

    return step


def pool_stepper(algo, pool: ParticlePool):
    """:func:`stepper` with the step's particles split over ``pool``'s processes."""
    policy = algo.policy
    policy.train()
    opt = torch.optim.Adam(policy.parameters(), lr=algo.cfg.optim.lr)
    g = torch.Generator().manual_seed(0)

    def step() -> float:
        t0, c0 = time.perf_counter(), time.process_time()
        J = pool.cost(g, algo.cfg.optim.dropout)
        opt.zero_grad()
        J.backward()
        opt.step()
        step.cpu.append(time.process_time() - c0)
        step.worker_cpu.append(float(pool.cpu_s[1:].max()) if pool.processes > 1 else 0.0)
        return time.perf_counter() - t0

    step.cpu, step.worker_cpu = [], []
    return step


def cpu_timed(step):
    """``step`` also recording the CPU seconds of this process per call (``.cpu``)."""

    def timed() -> float:
        c0 = time.process_time()
        t = step()
        timed.cpu.append(time.process_time() - c0)
        return t

    timed.cpu = []
    return timed


def processes_main(args: argparse.Namespace) -> None:
    """Seconds per step on 1, 2, ... processes (``--processes``) and on one process with M/K
    particles (``--slices``: the compute of one of K processes, for the scaling estimate),
    interleaved round by round; float64 unless ``--dtypes`` says otherwise."""
    procs = args.processes or [1]
    ks = args.slices or []
    results = []
    load_before = os.getloadavg()
    for dname in args.dtypes:
        dtype = getattr(torch, dname)
        for n in args.points:
            with tempfile.TemporaryDirectory() as tmp, ExitStack() as stack:
                algo = model_setup(n, dtype, f"{tmp}/run{n}")
                m, cfg = algo.cfg.optim.particles, algo.cfg
                labels, steps = [], []
                for p in procs:
                    pool = ParticlePool(
                        p, algo.model, algo.policy, algo.initial, algo.cost_fn,
                        cfg.episode_steps, m,
                    )  # fmt: skip
                    stack.enter_context(pool)
                    labels.append(("processes", p))
                    steps.append(pool_stepper(algo, pool))
                for k in ks:
                    labels.append(("slice", k))
                    steps.append(cpu_timed(stepper(algo, -(-m // k))))
                times = round_robin(steps, args.repeats, 2)
            med = {lab: float(np.median(t)) for lab, t in zip(labels, times)}
            # CPU seconds (after the warm-up rounds): what a step costs each process whatever
            # else runs on the machine
            cpu = {lab: float(np.median(st.cpu[2:])) for lab, st in zip(labels, steps)}
            wcpu = {
                lab: float(np.median(st.worker_cpu[2:]))
                for lab, st in zip(labels, steps)
                if hasattr(st, "worker_cpu")
            }
            one = med.get(("processes", 1))
            for lab, t in zip(labels, times):
                row = {
                    "N": n,
                    "M": m,
                    "T": cfg.episode_steps,
                    "dtype": dname,
                    "threads": 1,
                    lab[0]: lab[1],
                    "particles_per_process": -(-m // lab[1]),
                    "median_s": med[lab],
                    "min_s": float(np.min(t)),
                    "repeats": args.repeats,
                }
                row["median_cpu_s"] = cpu[lab]
                if lab in wcpu and lab[1] > 1:
                    row["median_worker_cpu_s"] = wcpu[lab]
                if one is not None:
                    row["speedup"] = one / med[lab]
                results.append(row)
            # On idle cores: K processes take one process's share of the work (one process on
            # M/K particles) plus what the main process does beyond its share at 2 processes,
            # all in CPU seconds (unaffected by the other jobs of a shared machine)
            c1, c2 = cpu.get(("processes", 1)), cpu.get(("processes", 2))
            half = cpu.get(("slice", 2))
            if c1 is not None and c2 is not None and half is not None:
                overhead = c2 - half
                two = max(c2, wcpu[("processes", 2)])
                results.append(
                    {"N": n, "dtype": dname, "estimate_cores": 2, "estimated_s": two,
                     "estimated_speedup": c1 / two, "basis": "cpu seconds of the 2-process step"}
                )  # fmt: skip
                for k in ks:
                    if k <= 2:
                        continue
                    est = cpu[("slice", k)] + overhead
                    results.append(
                        {"N": n, "dtype": dname, "estimate_cores": k, "estimated_s": est,
                         "estimated_speedup": c1 / est, "overhead_cpu_s": overhead,
                         "basis": "cpu seconds of one process on M/K particles + overhead"}
                    )  # fmt: skip
            line = ", ".join(
                f"{a}={b}: {med[(a, b)]:.4f} s ({cpu[(a, b)]:.4f} cpu)" for a, b in labels
            )
            print(f"N={n:4d} {dname}: {line}", flush=True)
    out = {
        "benchmark": "policy_step --processes",
        "machine": machine(),
        "commit": commit(),
        "device": "cpu",
        "note": args.note,
        "load_average_1_5_15_min": {"before": load_before, "after": os.getloadavg()},
        "results": results,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    tmp_out = Path(args.out).with_suffix(".tmp")
    tmp_out.write_text(json.dumps(out, indent=1) + "\n")
    tmp_out.replace(args.out)


def kernels_main(args: argparse.Namespace) -> None:
    """Seconds per step with each rollout kernel (``--kernels``), interleaved round by round,
    for every dtype, N and particle count; the GEMM rate is measured between the rounds."""
    from mcpilco import rollout_kernel

    results, rates = [], {}
    load_before = os.getloadavg()
    first_call = {}
    for dname in args.dtypes:
        dtype = getattr(torch, dname)
        for n in args.points:
            with tempfile.TemporaryDirectory() as tmp:
                algo = model_setup(n, dtype, f"{tmp}/run{n}")
                cfg = algo.cfg
                if "numba" in args.kernels and dname not in first_call:
                    # the first call compiles (or loads from numba's cache) the kernel
                    t0 = time.perf_counter()
                    stepper(algo, 4, "numba")()
                    first_call[dname] = time.perf_counter() - t0
                labels = [(k, m) for m in args.particles for k in args.kernels]
                steps = [cpu_timed(stepper(algo, m, k)) for k, m in labels]
                seen = [gemm_rate(dtype)]

                def measure_rate(r: int, seen: list = seen, dt: torch.dtype = dtype) -> None:
                    if r % 4 == 3:
                        seen.append(gemm_rate(dt))

                times = round_robin(steps, args.repeats, 2, measure_rate)
                rate = max(*seen, gemm_rate(dtype))
                rates.setdefault(dname, []).append(rate / 1e9)
            med = {lab: float(np.median(t)) for lab, t in zip(labels, times)}
            cpu = {lab: float(np.median(st.cpu[2:])) for lab, st in zip(labels, steps)}
            for lab, t in zip(labels, times):
                k, m = lab
                flops = step_flops(
                    m, n, cfg.episode_steps, algo.model.gp_input_dim, algo.model.num_outputs,
                    cfg.policy.num_basis, algo.spec.feature_dim, cfg.model.poly_degree,
                )  # fmt: skip
                row = {
                    "kernel": k,
                    "N": n,
                    "M": m,
                    "T": cfg.episode_steps,
                    "dtype": dname,
                    "threads": torch.get_num_threads(),
                    "median_s": med[lab],
                    "min_s": float(np.min(t)),
                    "median_cpu_s": cpu[lab],
                    "repeats": args.repeats,
                    "gemm_gflops": rate / 1e9,
                    "gemm_bound_s": flops / rate,
                    "ratio_to_gemm_bound": cpu[lab] / (flops / rate),
                    "speedup_vs_torch": (
                        cpu[("torch", m)] / cpu[lab] if ("torch", m) in cpu else None
                    ),
                }
                results.append(row)
                print(
                    f"N={n:4d} M={m:4d} {dname} {k:6s}: median {med[lab]:.4f} s/step "
                    f"(cpu {cpu[lab]:.4f} s), GEMM bound {row['gemm_bound_s']:.4f} s",
                    flush=True,
                )
    out = {
        "benchmark": "policy_step --kernels",
        "machine": machine(),
        "commit": commit(),
        "device": "cpu",
        "threads": torch.get_num_threads(),
        "numba": getattr(rollout_kernel.numba, "__version__", None),
        "openblas_core": rollout_kernel.blas_core(),
        "torch": torch.__version__,
        "first_numba_call_s": first_call,
        "note": args.note,
        "load_average_1_5_15_min": {"before": load_before, "after": os.getloadavg()},
        "gemm_gflops": rates,
        "results": results,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")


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
    ap.add_argument(
        "--processes",
        type=int,
        nargs="*",
        help="time the step split over these numbers of processes instead (e.g. 1 2)",
    )
    ap.add_argument(
        "--slices",
        type=int,
        nargs="*",
        help="with --processes: also time one process on M/K particles for these K",
    )
    ap.add_argument("--note", default="", help="with --processes: a remark kept in the file")
    ap.add_argument(
        "--kernels",
        nargs="*",
        choices=["torch", "numba"],
        help="time the step with these rollout kernels instead (optim.kernel), interleaved",
    )
    ap.add_argument(
        "--particles", type=int, nargs="*", default=[400], help="with --kernels: values of M"
    )
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.kernels:
        if args.out.endswith("policy_step.json"):
            args.out = args.out.replace("policy_step.json", "policy_step_kernel.json")
        if args.quick:
            args.points, args.repeats = [60], 3
        kernels_main(args)
        return
    if args.processes or args.slices:
        if args.out.endswith("policy_step.json"):
            args.out = args.out.replace("policy_step.json", "policy_step_processes.json")
        processes_main(args)
        return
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
