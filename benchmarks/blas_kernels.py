"""What OpenBLAS's choice of kernels costs the compiled rollout: GFLOP/s of the matrix product
it spends most of its time in (numba's ``np.dot``, which calls scipy's OpenBLAS) at the shapes
of the cart-pole step (400 particles times ``[K_se, phi]``, N + 28 columns, times ``[W1; W2]``,
N + 36 columns), and the seconds of one optimisation step (``policy_step.py``'s), under the
environment as it is and with ``OPENBLAS_CORETYPE`` and ``OPENBLAS_L2_SIZE`` unset (OpenBLAS's
own choice for the CPU), in alternated processes:

    python benchmarks/blas_kernels.py --alternate 6 --out benchmarks/results/blas_kernels.json

Which kernels OpenBLAS runs is fixed when it loads; every process records them
(``openblas_core``). ``--child`` is one such process (it prints one JSON line).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numba
import numpy as np

from common import commit, machine, write_results

POINTS = (60, 180, 300)
STEPS = ("60:float32", "180:float32", "60:float64")


@numba.njit(cache=False)
def _products(a, b, c, reps):  # pragma: no cover - compiled
    for _ in range(reps):
        np.dot(a, b, c)


def rate(m: int, k: int, n: int, dtype, reps: int = 100, rounds: int = 7) -> float:
    """Median GFLOP/s of ``[m, k] @ [k, n]`` over ``rounds`` of ``reps`` products."""
    rng = np.random.default_rng(0)
    a, b = rng.random((m, k)).astype(dtype), rng.random((k, n)).astype(dtype)
    c = np.empty((m, n), dtype)
    _products(a, b, c, 1)
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        _products(a, b, c, reps)
        times.append((time.perf_counter() - t0) / reps)
    return 2 * m * k * n / float(np.median(times)) / 1e9


def child() -> dict:
    """One process's GEMM rates and step seconds (median of 10 steps after 2)."""
    import torch

    from common import model_setup
    from mcpilco import rollout_kernel
    from policy_step import stepper

    torch.set_num_threads(1)
    rollout_kernel._set_blas_threads(1)
    out = {"openblas_core": rollout_kernel.blas_core(), "gflops": {}, "step_s": {}}
    for dt in (np.float32, np.float64):
        for n in POINTS:
            out["gflops"][f"{n}:{np.dtype(dt).name}"] = rate(400, n + 28, n + 36, dt)
    with tempfile.TemporaryDirectory() as tmp:
        for case in STEPS:
            n, dname = case.split(":")
            step = stepper(model_setup(int(n), getattr(torch, dname), f"{tmp}/run{case}"), 400)
            for _ in range(2):
                step()
            out["step_s"][case] = float(np.median([step() for _ in range(10)]))
    return out


def alternate(k: int) -> dict:
    """``k`` processes under each environment, alternated; medians and ratios per field."""
    envs = {"as set": dict(os.environ)}
    envs["unset"] = {e: v for e, v in os.environ.items() if not e.startswith("OPENBLAS_")}
    runs = {name: [] for name in envs}
    for r in range(k):
        for name in envs if r % 2 == 0 else list(envs)[::-1]:
            cmd = [sys.executable, __file__, "--child"]
            line = subprocess.run(cmd, env=envs[name], capture_output=True, text=True, check=True)
            runs[name].append(json.loads(line.stdout.strip().splitlines()[-1]))
            print(name, runs[name][-1]["openblas_core"], runs[name][-1]["step_s"], flush=True)
    summary = {}
    for name, rs in runs.items():
        summary[name] = {
            "OPENBLAS_CORETYPE": envs[name].get("OPENBLAS_CORETYPE"),
            "openblas_core": sorted({x["openblas_core"] for x in rs}),
            "gflops": {c: float(np.median([x["gflops"][c] for x in rs])) for c in rs[0]["gflops"]},
            "step_s": {c: float(np.median([x["step_s"][c] for x in rs])) for c in STEPS},
        }
    summary["step_ratio_as_set_over_unset"] = {
        c: float(np.median([a["step_s"][c] / b["step_s"][c] for a, b in zip(*runs.values())]))
        for c in STEPS
    }
    return {"processes_each": k, "summary": summary, "runs": runs}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--child", action="store_true", help="one measuring process (JSON line)")
    ap.add_argument("--alternate", type=int, default=6, help="processes per environment")
    ap.add_argument("--out", default="benchmarks/results/blas_kernels.json")
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child()))
        return
    out = {"benchmark": "blas_kernels", "machine": machine(), "commit": commit(), "threads": 1}
    out.update(alternate(args.alternate))
    write_results(Path(args.out), out)


if __name__ == "__main__":
    main()
