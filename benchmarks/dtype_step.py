"""Seconds per policy optimisation step, float64 against float32, interleaved in one process.

    python benchmarks/dtype_step.py [--points 60 180] [--repeats 12]

Builds the reference cart-pole's MCPILCO object twice per N (``common.model_setup``: N kept
points per GP, 400 particles, T = 60, the default rollout kernel), once per dtype, and times one
optimisation step of each in turn (``policy_step.stepper``: sample, rollout, cost, backward,
Adam; ``policy_step.round_robin``), ``--repeats`` rounds after one warm-up, in CPU seconds of
this process (less sensitive to other jobs on a shared machine than wall time). Writes
``benchmarks/results/dtype_step.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import numpy as np
import torch

from common import commit, machine, model_setup
from policy_step import cpu_timed, round_robin, stepper

OUT = Path(__file__).resolve().parent / "results" / "dtype_step.json"
DTYPES = ("float64", "float32")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, nargs="*", default=[60, 180])
    ap.add_argument("--repeats", type=int, default=12)
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args()
    torch.set_num_threads(1)
    load_before = os.getloadavg()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.points:
            steps = [
                cpu_timed(stepper(model_setup(n, getattr(torch, d), f"{tmp}/{d}-{n}"), 400))
                for d in DTYPES
            ]
            round_robin(steps, args.repeats, warmup=1)  # the first call compiles the kernel
            med = {d: float(np.median(step.cpu[1:])) for d, step in zip(DTYPES, steps)}
            rows.append({"N": n, **{f"{d}_cpu_s": med[d] for d in DTYPES},
                         "ratio": med["float64"] / med["float32"]})  # fmt: skip
            print(f"N = {n}: " + ", ".join(f"{d} {med[d]:.4f} s" for d in DTYPES)
                  + f", float64 / float32 = {rows[-1]['ratio']:.2f}", flush=True)  # fmt: skip
    out = {
        "benchmark": "dtype_step",
        "machine": machine(),
        "commit": commit(),
        "repeats": args.repeats,
        "particles": 400,
        "load_average_1_5_15_min": [load_before, os.getloadavg()],
        "results": rows,
    }
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
