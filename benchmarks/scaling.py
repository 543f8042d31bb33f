"""Time per policy-optimisation step against particles M and kept points N.

    python benchmarks/scaling.py [--repeats 5]

Grid: M in {100, 200, 400, 800, 1600, 3200} at N = 60, and N in {30, 60, 150, 300, 600} at
M = 400 (reference cart-pole otherwise: T = 60, 200 basis functions, dropout 0.25, float64, one
thread), all points stepped round robin. Fits log(time) = a + b log(size) on each sweep and
reports the growth exponent b.
Writes benchmarks/results/scaling.json and scaling.png.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import torch

from common import commit, machine, model_setup
from policy_step import round_robin, stepper

HERE = Path(__file__).resolve().parent


def measure(configs: list[tuple[int, int]], repeats: int) -> list[float]:
    """Median seconds per step for each ``(N, M)``, the configurations stepped round robin (so
    that the wandering speed of a shared machine affects every point alike)."""
    with tempfile.TemporaryDirectory() as tmp:
        steps = []
        for i, (n, m) in enumerate(configs):
            algo = model_setup(n, torch.float64, f"{tmp}/run{i}", fit_iterations=50)
            algo.cfg.optim.particles = m
            steps.append(stepper(algo))
        times = round_robin(steps, repeats, warmup=1)
    return [float(np.median(t)) for t in times]


def exponent(sizes: list[int], times: list[float]) -> float:
    return float(np.polyfit(np.log(sizes), np.log(times), 1)[0])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--particles", type=int, nargs="*", default=[100, 200, 400, 800, 1600, 3200])
    ap.add_argument("--points", type=int, nargs="*", default=[30, 60, 150, 300, 600])
    ap.add_argument("--plot-only", action="store_true", help="redraw the PNG from the JSON")
    args = ap.parse_args()
    if args.plot_only:
        res = json.loads((HERE / "results" / "scaling.json").read_text())
        plot(res, HERE / "results" / "scaling.png")
        return
    torch.set_num_threads(1)
    configs = [(60, m) for m in args.particles] + [(n, 400) for n in args.points]
    times = measure(configs, args.repeats)
    by_m, by_n = times[: len(args.particles)], times[len(args.particles) :]
    for m, t in zip(args.particles, by_m):
        print(f"M={m:5d} N=60: {t:.4f} s/step", flush=True)
    for n, t in zip(args.points, by_n):
        print(f"M=400 N={n:4d}: {t:.4f} s/step", flush=True)
    # Exponents over the upper half of each range, where per-call overhead matters least.
    res = {
        "benchmark": "scaling",
        "machine": machine(),
        "commit": commit(),
        "threads": 1,
        "dtype": "float64",
        "T": 60,
        "vs_particles": {"N": 60, "M": args.particles, "median_s": by_m},
        "vs_points": {"M": 400, "N": args.points, "median_s": by_n},
        "exponent_particles": exponent(args.particles, by_m),
        "exponent_points": exponent(args.points, by_n),
        "exponent_particles_upper": exponent(args.particles[-3:], by_m[-3:]),
        "exponent_points_upper": exponent(args.points[-3:], by_n[-3:]),
    }
    print(json.dumps({k: v for k, v in res.items() if k.startswith("exponent")}))
    out = HERE / "results"
    (out / "scaling.json").write_text(json.dumps(res, indent=1) + "\n")

    plot(res, out / "scaling.png")


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    panels = [
        (
            res["vs_particles"]["M"],
            res["vs_particles"]["median_s"],
            "particles M (N = 60)",
            "particles",
            "C0",
        ),
        (
            res["vs_points"]["N"],
            res["vs_points"]["median_s"],
            "kept points N (M = 400)",
            "points",
            "C1",
        ),
    ]
    for ax, (x, y, label, key, color) in zip(axes, panels):
        ax.loglog(x, y, "o-", color=color)
        ax.set_xticks(x)
        ax.xaxis.set_major_formatter(ScalarFormatter())
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel(label)
        ax.set_ylabel("s per optimisation step")
        ax.set_title(
            f"exponent {res['exponent_' + key]:.2f} "
            f"(upper half {res['exponent_' + key + '_upper']:.2f})",
            fontsize=10,
        )
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


if __name__ == "__main__":
    main()
