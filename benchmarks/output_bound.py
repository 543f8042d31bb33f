"""How far the saved particles of finished benchmark runs went beyond their model's data.

For every trial of every run under ``results/runs`` that saved particles (``particles.npz``)
and a speed-integration or delta-state model (``model.pt``), the GP outputs of the particle
rollout are recovered from the states (velocity changes, or state changes) and compared with
the range ``[lo, hi]`` of the model's training targets: the excess is
``max(d - hi, lo - d) / (hi - lo)`` over particles, steps and outputs, in widths of the data's
range. ``model.output_bound`` (default 10) clips the sampled outputs at that many widths; this
shows how far healthy rollouts actually go. Reads run directories only; writes
``results/output_bound.md``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from common import commit
from mcpilco import config
from mcpilco.algorithms import make_algorithm
from mcpilco.runs import CONFIG, MODEL, PARTICLES, TRIAL_PREFIX, RunDir

HERE = Path(__file__).resolve().parent


def excess(run_path: Path) -> list[float]:
    """Per trial of one run: the largest excess of its saved particles' GP outputs."""
    run = RunDir.open(run_path)
    model = make_algorithm(config.load(run.config_path), run).model
    out = []
    for td in sorted(run_path.glob(f"{TRIAL_PREFIX}*")):
        if not (td / MODEL).is_file() or not (td / PARTICLES).is_file():
            continue
        y = torch.load(td / MODEL, weights_only=False)["Y"].numpy()
        lo, hi = y.min(0), y.max(0)
        s = np.load(td / PARTICLES)["states"]  # [T+1, M, dx]
        if model.kind == "speed":
            d = s[1:, :, model._dq] - s[:-1, :, model._dq]
        else:
            d = s[1:] - s[:-1]
        out.append(float(np.maximum((d - hi) / (hi - lo), (lo - d) / (hi - lo)).max()))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path, default=HERE / "results" / "runs")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "output_bound.md")
    args = ap.parse_args()
    torch.set_num_threads(1)
    per_sweep: dict[str, list[float]] = {}
    for cfg_path in sorted(args.runs.glob(f"**/{CONFIG}")):
        run_path = cfg_path.parent
        if not any(run_path.glob(f"{TRIAL_PREFIX}*/{PARTICLES}")):
            continue
        try:
            values = excess(run_path)
        except (ValueError, KeyError) as e:  # not a GP-model run (e.g. gym presets)
            print(f"skipped {run_path}: {e}")
            continue
        seeded = run_path.name.startswith("seed_")
        label = (run_path.parent if seeded else run_path).relative_to(args.runs).as_posix()
        per_sweep.setdefault(label, []).extend(values)
    every = [v for vs in per_sweep.values() for v in vs]
    lines = [
        "# How far saved particles go beyond the model's data",
        "",
        f"`python benchmarks/output_bound.py` at commit {commit()}: for each trial, the largest",
        "excess of the saved particles' GP outputs over the range of the model's training",
        "targets, in widths of that range (0: inside the data; `model.output_bound` clips at 10).",
        "",
        "| sweep | trials | median | 99 % | max |",
        "|---|---|---|---|---|",
    ]
    for label, vs in sorted(per_sweep.items()):
        q = np.quantile(vs, [0.5, 0.99, 1.0])
        lines.append(f"| {label} | {len(vs)} | {q[0]:.3f} | {q[1]:.3f} | {q[2]:.3f} |")
    q = np.quantile(every, [0.5, 0.99, 1.0])
    lines.append(f"| all | {len(every)} | {q[0]:.3f} | {q[1]:.3f} | {q[2]:.3f} |")
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
