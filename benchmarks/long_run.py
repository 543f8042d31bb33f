"""Long run: 20 learning trials on the cart-pole, with kept points, memory and time per step.

    python benchmarks/long_run.py                 # the reference preset, 20 trials (hours)
    python benchmarks/long_run.py --quick         # a tiny setting that checks the script
    python benchmarks/long_run.py --plot-only     # redraw the figure from the results file

The subset of data (SoD) should keep the number of kept points, and with it the memory and the
time per optimisation step, bounded while the data grow by one trial (60 transitions) per trial.
Per trial the script records: transitions, kept points per GP, median and mean seconds per
optimisation step, optimisation steps, peak resident memory of the process so far and its
current resident memory, real cost and success. The run directory (default
``benchmarks/results/runs/long_run``) is an ordinary resumable run: run the same command again
after an interruption and it continues; the results file (default
``benchmarks/results/long_run.json``) is rewritten atomically after every trial. Trials finished
by an earlier process keep the step times measured then; the memory figures are per process
(``process`` counts the processes). At the end (and with ``--plot-only``) ``long_run.png`` beside
the results file shows kept points, seconds per step and per model fit, memory and real cost
against the trial.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import time
from pathlib import Path
from typing import Any

import torch

from common import commit, machine
from mcpilco import config
from mcpilco.algorithms import make_algorithm
from mcpilco.cli import _overrides
from mcpilco.runs import RunDir, atomic_write_bytes, is_run

HERE = Path(__file__).resolve().parent

QUICK = {
    "trials": 3,
    "episode_steps": 20,
    "success": "none",
    "model": {"fit_iterations": 20},
    "policy": {"num_basis": 10},
    "optim": {
        "particles": 10,
        "max_steps_first": 10,
        "max_steps": 10,
        "min_steps": 5,
        "n_s": 5,
        "particles_saved": 5,
    },
}


def rss_mb() -> tuple[float, float]:
    """(peak, current) resident memory of this process in MiB (Linux)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        import os

        current = pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError):
        current = float("nan")
    return peak, current


class Recorder:
    """Trial-loop observer: step times of each policy phase, memory at the end of each trial."""

    def __init__(self, out: Path, doc: dict[str, Any], process: int) -> None:
        self.out = out
        self.doc = doc
        self.process = process
        self.last: float | None = None
        self.steps: list[float] = []
        self.trials: dict[int, dict[str, Any]] = {r["trial"]: r for r in doc["trials"]}

    def __call__(self, kind: str, info: dict[str, Any]) -> None:
        if kind == "phase_start" and info["phase"] == "policy":
            self.steps, self.last = [], time.perf_counter()
        elif kind == "optim_step":
            now = time.perf_counter()
            self.steps.append(now - self.last)
            self.last = now
        elif kind == "phase_end":
            self._phase(info)

    def _phase(self, row: dict[str, Any]) -> None:
        rec = self.trials.setdefault(row["trial"], {"trial": row["trial"]})
        if row["phase"] == "model":
            rec.update(transitions=row["transitions"], kept_points=row["kept_points"])
            rec["model_seconds"] = row["seconds"]
        elif row["phase"] == "policy":
            rec.update(
                steps=row["steps"],
                policy_seconds=row["seconds"],
                median_step_s=statistics.median(self.steps) if self.steps else None,
                mean_step_s=statistics.fmean(self.steps) if self.steps else None,
            )
        elif row["phase"] in ("explore", "execute"):
            peak, current = rss_mb()
            rec.update(
                cost=row["cost"],
                success=row.get("success"),
                peak_rss_mb=round(peak, 1),
                rss_mb=round(current, 1),
                process=self.process,
            )
            self.write()

    def write(self) -> None:
        self.doc["trials"] = [self.trials[k] for k in sorted(self.trials)]
        self.doc["summary"] = summary(self.doc["trials"])
        text = json.dumps(self.doc, indent=1) + "\n"
        atomic_write_bytes(self.out, text.encode())


def summary(trials: list[dict[str, Any]]) -> dict[str, Any]:
    """Growth from the first to the last learning trial."""
    learn = [r for r in trials if r.get("median_step_s") is not None]
    if len(learn) < 2:
        return {}
    a, b = learn[0], learn[-1]
    return {
        "trials": [a["trial"], b["trial"]],
        "transitions": [a["transitions"], b["transitions"]],
        "kept_points": [a["kept_points"], b["kept_points"]],
        "max_kept_points": max(max(r["kept_points"]) for r in learn),
        "median_step_s": [a["median_step_s"], b["median_step_s"]],
        "step_time_ratio_last_first": b["median_step_s"] / a["median_step_s"],
        "peak_rss_mb": [a.get("peak_rss_mb"), b.get("peak_rss_mb")],
    }


def figure(doc: dict[str, Any]) -> bytes:
    """Kept points per GP (and transitions), median seconds per optimisation step, seconds of
    the model fit, peak and current resident memory, and real cost, against the trial."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    learn = [r for r in doc["trials"] if r.get("kept_points")]
    ks = [r["trial"] for r in learn]
    fig, axes = plt.subplots(1, 5, figsize=(20, 3.6))
    ax = axes[0]
    ax.plot(ks, [r["transitions"] for r in learn], "k--", label="transitions")
    for j in range(len(learn[0]["kept_points"]) if learn else 0):
        ax.plot(ks, [r["kept_points"][j] for r in learn], marker="o", label=f"kept, GP {j}")
    ax.set_ylabel("points")
    ax = axes[1]
    steps = [r for r in learn if r.get("median_step_s")]
    ax.plot([r["trial"] for r in steps], [r["median_step_s"] for r in steps], marker="o")
    ax.set_ylabel("median s per optimisation step")
    ax.set_ylim(bottom=0)
    ax = axes[2]
    ax.plot(ks, [r.get("model_seconds") for r in learn], marker="o")
    ax.set_ylabel("model fit, s")
    ax.set_ylim(bottom=0)
    ax = axes[3]
    mem = [r for r in doc["trials"] if r.get("peak_rss_mb")]
    ax.plot([r["trial"] for r in mem], [r["peak_rss_mb"] for r in mem], marker="o", label="peak")
    ax.plot([r["trial"] for r in mem], [r["rss_mb"] for r in mem], marker="s", label="current")
    ax.set_ylabel("resident memory, MiB")
    ax.set_ylim(bottom=0)
    ax = axes[4]
    real = [r for r in doc["trials"] if r.get("cost") is not None]
    ax.plot([r["trial"] for r in real], [r["cost"] for r in real], marker="o")
    ax.set_ylabel("real cumulative cost")
    ax.set_ylim(bottom=0)
    for ax in axes:
        ax.set_xlabel("trial")
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend()
    last = len(doc["trials"]) - 1
    fig.suptitle(f"{doc.get('preset', '')}: trials 0-{last}, commit {doc.get('commit')}")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="cartpole")
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="tiny setting to check the script")
    p.add_argument("--runs", help="run directory (default benchmarks/results/runs/long_run)")
    p.add_argument("--out", help="results JSON (default benchmarks/results/long_run.json)")
    p.add_argument("--set", action="append", metavar="FIELD=VALUE", help="config override")
    p.add_argument("--plot-only", action="store_true", help="redraw the figure, run nothing")
    args = p.parse_args()
    torch.set_num_threads(1)
    tag = "long_run_quick" if args.quick else "long_run"
    runs = Path(args.runs) if args.runs else HERE / "results" / "runs" / tag
    out = Path(args.out) if args.out else HERE / "results" / f"{tag}.json"
    png = out.with_suffix(".png")
    if args.plot_only:
        atomic_write_bytes(png, figure(json.loads(out.read_text())))
        print(f"wrote {png}")
        return

    over = config.merge(QUICK, {}) if args.quick else {}
    if not args.quick:
        over["trials"] = args.trials
    over["seed"] = args.seed
    over = config.merge(over, _overrides(argparse.Namespace(set=args.set)))
    if is_run(runs):
        run = RunDir.open(runs)
        cfg = config.load(run.config_path)
    else:
        cfg = config.load(args.preset, over)
        run = RunDir.create(runs, config.to_toml(cfg))
    doc: dict[str, Any] = {"trials": []}
    if out.is_file():
        doc = json.loads(out.read_text())
    process = int(doc.get("processes", 0)) + 1
    doc.update(
        preset=args.preset,
        commit=commit(),
        machine=machine(),
        threads=1,
        run_dir=str(runs),
        processes=process,
        config={
            "trials": cfg.trials,
            "particles": cfg.optim.particles,
            "num_basis": cfg.policy.num_basis,
            "sod_threshold": cfg.model.sod_threshold,
            "episode_steps": cfg.episode_steps,
        },
    )
    rec = Recorder(out, doc, process)
    make_algorithm(cfg, run, rec).run()
    rec.write()
    for r in doc["trials"]:
        print(
            f"trial {r['trial']:2d}: kept {r.get('kept_points', '-')} of "
            f"{r.get('transitions', '-')}, median step {r.get('median_step_s') or 0:.4f} s, "
            f"peak RSS {r.get('peak_rss_mb')} MiB"
        )
    atomic_write_bytes(png, figure(doc))
    print(f"wrote {out} and {png}")


if __name__ == "__main__":
    main()
