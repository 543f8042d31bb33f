"""Gymnasium InvertedPendulum-v5 learned by MC-PILCO through the Gymnasium adapter.

    python benchmarks/gym_inverted_pendulum.py [--seeds 3] [--runs DIR] [--out FILE] [--quick]

Runs the ``gym-inverted-pendulum`` preset for each seed (one run directory per seed under
``--runs``, default ``benchmarks/results/runs/gym-inverted-pendulum``; interrupted runs resume)
and writes ``benchmarks/results/gym_inverted_pendulum.json``: per seed and trial (0 = random
exploration) the real cumulative cost, the largest pole angle |theta| (rad) and whether the
pole stayed within the environment's own termination bound (|theta| <= 0.2 rad) for the whole
episode, plus phase times. ``--quick`` shrinks everything to check the script works.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from common import commit, machine
from mcpilco import config
from mcpilco.algorithms import make_algorithm
from mcpilco.runs import RunDir, atomic_write_bytes, data_file

HERE = Path(__file__).resolve().parent

QUICK = {
    "trials": 1,
    "episode_steps": 20,
    "success_params": {"window": 0.8},  # the preset's 2 s window needs 50 steps
    "model": {"fit_iterations": 50},
    "policy": {"num_basis": 10},
    "optim": {
        "particles": 10,
        "max_steps_first": 30,
        "min_steps": 10,
        "n_s": 10,
        "particles_saved": 5,
    },
}


def run_seed(seed: int, runs: Path, quick: bool) -> dict:
    cfg = config.load("gym-inverted-pendulum", {"seed": seed, **(QUICK if quick else {})})
    path = runs / f"seed_{seed:03d}{'_quick' if quick else ''}"
    run = RunDir.open(path) if path.exists() else RunDir.create(path, config.to_toml(cfg))
    t0 = time.perf_counter()
    metrics = make_algorithm(cfg, run).run()
    trials = []
    for k in range(cfg.exploration_trials + cfg.trials):
        x = run.read_npz(data_file(k))["true_states"]
        cost = next(
            m["cost"] for m in metrics if m["trial"] == k and m["phase"] in ("explore", "execute")
        )
        top = float(np.abs(x[:, 1]).max())
        trials.append({"trial": k, "cost": round(cost, 4), "max_abs_theta": round(top, 4),
                       "balanced": top <= 0.2})  # fmt: skip
    return {
        "seed": seed,
        "seconds": round(time.perf_counter() - t0, 1),
        "phase_seconds": [
            {"trial": m["trial"], "phase": m["phase"], "seconds": round(m["seconds"], 2)}
            for m in metrics
        ],
        "trials": trials,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument(
        "--runs", type=Path, default=HERE / "results" / "runs" / "gym-inverted-pendulum"
    )
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--quick", action="store_true", help="tiny setting to check the script")
    args = ap.parse_args()
    torch.set_num_threads(1)
    seeds = [run_seed(s, args.runs, args.quick) for s in range(args.seeds)]
    result = {"preset": "gym-inverted-pendulum", "quick": args.quick, "commit": commit(),
              "machine": machine(), "seeds": seeds}  # fmt: skip
    name = "gym_inverted_pendulum_quick.json" if args.quick else "gym_inverted_pendulum.json"
    out = args.out or HERE / "results" / name
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, (json.dumps(result, indent=1) + "\n").encode())
    for s in seeds:
        row = "  ".join(
            f"t{t['trial']}: cost {t['cost']:.2f} {'up' if t['balanced'] else 'fell'}"
            for t in s["trials"]
        )
        print(f"seed {s['seed']}: {row}")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
