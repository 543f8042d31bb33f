"""Would the solved check on the starting policy skip the trials after the first success? (issue 46)

    python benchmarks/solved_start_replay.py SWEEP_DIR [--json FILE]

With ``optim.solved_stop`` the policy phase stops at the first check, ``min_steps`` (200) Adam
steps in, where the model predicts success. In the trials after the first success on the
system the optimisation starts from a policy that just succeeded; this replays, on the saved
runs of a sweep (``seed_*/`` run folders), the check on that starting policy: trial ``k``'s
model with trial ``k - 1``'s policy, on the particles of the check that trial ran (the same
seed, drawn from the trial's policy generator as :func:`mcpilco.optimize.optimize_policy`
draws it). Where the fraction is at least ``solved_stop``, a check before the first step would
have kept the policy and saved the phase's steps.

It reports, per trial after the first success, the fraction predicted at the start, the
fraction at the phase's first check (recorded in its metrics) and the steps the phase took.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common import commit, copy_run_file, machine, write_results
from mcpilco import config
from mcpilco.algorithms import make_algorithm
from mcpilco.algorithms.mcpilco import phase_seed, torch_generator
from mcpilco.optimize import predicted_success
from mcpilco.runs import RunDir, trial_file


def replay_run(run_path: Path, scratch: Path) -> list[dict[str, Any]]:
    """One row per policy phase after the run's first success."""
    cfg = config.load(run_path / "config.toml")
    if cfg.optim.solved_stop <= 0:
        raise SystemExit(f"{run_path}: optim.solved_stop is off in this run")
    src = RunDir.open(run_path)
    rows = {(r["trial"], r["phase"]): r for r in src.metrics()}
    trials = range(cfg.exploration_trials, cfg.exploration_trials + cfg.trials)
    done = [k for k in trials if (k, "execute") in rows]
    first = next((k for k in done if rows[(k, "execute")]["success"]), None)
    if first is None:
        return []
    run = RunDir.create(scratch / run_path.name, config.to_toml(cfg))
    algo = make_algorithm(cfg, run)
    out = []
    for k in (k for k in done if k > first):
        for t, name in ((k, "model.pt"), (k - 1, "policy.pt")):
            copy_run_file(src, run, trial_file(t, name))
        algo.load_model(k)
        algo.load_policy(k - 1)
        g = torch_generator(phase_seed(cfg.seed, k, "policy"), algo.device)
        seed = int(torch.randint(0, 2**62, (1,), generator=g, device=algo.device))
        frac = predicted_success(
            algo.model, algo.policy, algo.initial, cfg.episode_steps,
            cfg.optim.particles_saved, seed, algo.particle_rollout, algo.particle_success(),
        )  # fmt: skip
        pol = rows[(k, "policy")]
        checks = pol.get("solved_checks") or []
        out.append({
            "seed": cfg.seed,
            "trial": k - cfg.exploration_trials + 1,
            "start_fraction": frac,
            "first_check": checks[0] if checks else None,
            "steps": pol["steps"],
            "stop_reason": pol["stop_reason"],
            "skipped": frac >= cfg.optim.solved_stop,
            "success": bool(rows[(k, "execute")]["success"]),
        })  # fmt: skip
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("sweep", type=Path, help="a sweep folder (seed_*/ run folders)")
    ap.add_argument(
        "--json", type=Path, default=Path(__file__).parent / "results" / "solved_start.json"
    )
    args = ap.parse_args()
    torch.set_num_threads(1)
    runs = sorted(p.parent for p in args.sweep.glob("seed_*/config.toml"))
    with tempfile.TemporaryDirectory(prefix="solved_start_") as scratch:
        rows = [r for run in runs for r in replay_run(run, Path(scratch))]
    skipped = [r for r in rows if r["skipped"]]
    summary = {
        "phases": len(rows),
        "skipped_at_start": len(skipped),
        "steps_saved": int(sum(r["steps"] for r in skipped)),
        "median_start_fraction": float(np.median([r["start_fraction"] for r in rows]))
        if rows
        else None,
        "skipped_but_failed_on_system": sum(not r["success"] for r in skipped),
    }
    write_results(
        args.json,
        {"commit": commit(), "machine": machine(), "sweep": args.sweep.name, **summary,
         "rows": rows},
    )  # fmt: skip
    print(summary)
    for r in rows:
        print(r)


if __name__ == "__main__":
    main()
