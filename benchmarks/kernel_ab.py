"""One policy-optimisation step with this checkout's compiled rollout kernel against another
checkout's, alternated step by step in one process (same machine load, same BLAS, same model).

    python benchmarks/kernel_ab.py --against /path/to/other/checkout --cases 60:float32 180:float32
    git worktree add --detach /tmp/before HEAD~3   # an older commit to compare with

The other checkout's ``mcpilco/rollout_kernel.py`` is loaded as a module of its own and its
autograd function (``_KernelFn``) swapped in for every other step; everything else (model,
policy, cost, Adam) is this checkout's, so the two kernels must take the same
:class:`~mcpilco.rollout_kernel.RolloutKernel` (true since the measurement chain entered the
kernel). The reference cart-pole step of ``policy_step.py``: 400 particles, T = 60, the model
keeping exactly N points per GP. Writes the medians per case to ``--out`` (JSON).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from common import commit, machine, model_setup, write_results
from mcpilco import rollout_kernel
from policy_step import stepper


def load_other(checkout: Path):
    """The other checkout's rollout_kernel module (under a name of its own)."""
    path = checkout / "src" / "mcpilco" / "rollout_kernel.py"
    if not path.is_file():
        raise SystemExit(f"--against: no {path}")
    spec = importlib.util.spec_from_file_location("rollout_kernel_other", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def measure(n: int, dtype: torch.dtype, fns: dict, steps: int, tmp: str) -> dict:
    """Median seconds per step of each kernel in ``fns`` (label: autograd function), the
    labels alternated and their order reversed every round; two warm-up rounds."""
    algo = model_setup(n, dtype, f"{tmp}/run{n}-{dtype}")
    step = {k: stepper(algo, 400, "numba") for k in fns}
    times = {k: [] for k in fns}
    labels = list(fns)
    for r in range(steps + 2):
        for k in labels if r % 2 == 0 else labels[::-1]:
            rollout_kernel._KernelFn = fns[k]
            t = step[k]()
            if r >= 2:
                times[k].append(t)
    return {k: float(np.median(v)) for k, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--against", type=Path, required=True, help="the other checkout (its root)")
    ap.add_argument("--cases", nargs="+", default=["60:float32", "180:float32", "60:float64"])
    ap.add_argument("--steps", type=int, default=12, help="timed steps per kernel and case")
    ap.add_argument("--out", default="benchmarks/results/kernel_ab.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    this = rollout_kernel._KernelFn
    other = load_other(args.against)._KernelFn
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for case in args.cases:
            n, dname = case.split(":")
            fns = {"other": other, "this": this}
            med = measure(int(n), getattr(torch, dname), fns, args.steps, tmp)
            rollout_kernel._KernelFn = this
            ratio = med["other"] / med["this"]
            rows.append(
                {"N": int(n), "dtype": dname, "this_s": med["this"], "other_s": med["other"],
                 "speedup": ratio}
            )  # fmt: skip
            print(f"N = {n} {dname}: this {med['this']:.4f} s, other {med['other']:.4f} s, "
                  f"{ratio:.2f}x", flush=True)  # fmt: skip
    out = {
        "benchmark": "kernel_ab",
        "machine": machine(),
        "commit": commit(),
        "against": str(args.against),
        "against_commit": os.popen(f"git -C {args.against} rev-parse --short HEAD").read().strip(),
        "openblas_core": rollout_kernel.blas_core(),
        "threads": 1,
        "particles": 400,
        "steps_per_kernel": args.steps,
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "results": rows,
    }
    write_results(Path(args.out), out)


if __name__ == "__main__":
    main()
