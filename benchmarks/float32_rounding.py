"""How far float32 rollouts stray from float64 on a run's saved models.

    python benchmarks/float32_rounding.py RUN_DIR [RUN_DIR ...] [--trials 1 3] [--particles 50]

For each learning trial of each run (a float64 run's ``trial_K/model.pt`` and ``policy.pt``) it
loads the model twice, in float64 and in float32, and reports the model's
:attr:`mcpilco.models.dynamics.DynamicsModel.rounding` (per output, the 90th percentile over
the kept points of the difference of the GP means, in units of the output's noise std) and the
deviation of the float32 rollout of the predictive mean path (no sampling noise, no dropout,
the trial's policy, the same initial states, the torch path) from the float64 one: median and
largest absolute difference per state component after 1, 10 and the horizon's steps.
Results go to ``benchmarks/results/float32_rounding.json`` (one entry per run and trial,
replaced when run again).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common import commit, copy_run_file, machine, write_labelled
from mcpilco import config
from mcpilco.algorithms import make_algorithm
from mcpilco.rollout import rollout
from mcpilco.runs import CONFIG, RunDir, model_file, policy_file

OUT = Path(__file__).resolve().parent / "results" / "float32_rounding.json"


def mean_path(run_path: Path, trial: int, dtype: str, particles: int) -> tuple[np.ndarray, Any]:
    """The mean-path rollout ``[T+1, M, dx]`` of trial ``trial``'s policy on its model, and the
    model, with the run's config in ``dtype``."""
    cfg = config.load(run_path / CONFIG, {"dtype": dtype})
    src = RunDir.open(run_path)
    run = RunDir.create(Path(tempfile.mkdtemp()) / "r", config.to_toml(cfg))
    algo = make_algorithm(cfg, run)
    for rel in (model_file(trial), policy_file(trial)):
        copy_run_file(src, run, rel)
    algo.load_model(trial)
    algo.load_policy(trial)
    algo.policy.eval()
    g = torch.Generator().manual_seed(0)
    x0 = algo.initial.sample(particles, g, dtype=torch.float64).to(algo.dtype)
    with torch.no_grad():
        states, _ = rollout(
            algo.model, algo.policy, x0, cfg.episode_steps, g, sample=False, kernel="torch"
        )
    return states.double().numpy(), algo.model


def case(run_path: Path, trial: int, particles: int) -> dict[str, Any]:
    exact, _ = mean_path(run_path, trial, "float64", particles)
    low, model = mean_path(run_path, trial, "float32", particles)
    dev = np.abs(low - exact)
    after = sorted({1, 10, dev.shape[0] - 1})
    return {
        "run": str(run_path),
        "trial": trial,
        "kept_points": model.num_points,
        "rounding": [round(r, 5) for r in model.rounding],
        "median_deviation": {t: np.median(dev[t], axis=0).round(6).tolist() for t in after},
        "max_deviation": {t: dev[t].max(axis=0).round(6).tolist() for t in after},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--trials", nargs="*", type=int, help="default: every learning trial")
    ap.add_argument("--particles", type=int, default=50)
    args = ap.parse_args()
    torch.set_num_threads(1)
    for run_path in args.runs:
        rows = RunDir.open(run_path).metrics()
        trials = args.trials or sorted({r["trial"] for r in rows if r["phase"] == "policy"})
        for k in trials:
            entry = case(run_path, k, args.particles)
            entry.update(label=f"{run_path} trial {k}", machine=machine(), commit=commit())
            print(entry)
            write_labelled(OUT, entry)


if __name__ == "__main__":
    main()
