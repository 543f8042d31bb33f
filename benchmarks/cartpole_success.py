"""Success rate of a preset over many seeds (default: the reference cart-pole).

    python benchmarks/cartpole_success.py --seeds 10 --workers 2 [--preset cartpole]

Each seed runs in its own process (one torch thread each) into its own run directory under
``--runs`` (default ``benchmarks/results/runs/PRESET/seed_SSS``); an existing run directory is
resumed, so an interrupted benchmark continues where it stopped. After every finished seed the
results file (default ``benchmarks/results/PRESET_success.json``) is rewritten atomically with all
finished seeds: per seed the success flag and real cumulative cost of every trial (trial 0 is the
exploration), the wall time and the time of each phase.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np

from common import commit, machine
from mcpilco import config
from mcpilco.algorithms.mcpilco import MCPILCO
from mcpilco.runs import RunDir, atomic_write_bytes

HERE = Path(__file__).resolve().parent


def run_seed(args: tuple[str, int, str, dict]) -> dict:
    preset, seed, runs, overrides = args
    import torch

    torch.set_num_threads(1)
    path = Path(runs) / f"seed_{seed:03d}"
    t0 = time.perf_counter()
    if (path / "config.toml").exists():
        run = RunDir.open(path)
        cfg = config.load(path / "config.toml")
    else:
        cfg = config.load(preset, {**overrides, "seed": seed})
        run = RunDir.create(path, config.to_toml(cfg))
    metrics = MCPILCO(cfg, run).run()
    real = [m for m in metrics if m["phase"] in ("explore", "execute")]
    phases: dict[str, list[float]] = {}
    for m in metrics:
        phases.setdefault(m["phase"], []).append(m["seconds"])
    return {
        "seed": seed,
        "success": [bool(m["success"]) for m in real],
        "cost": [m["cost"] for m in real],
        # Sum of the phase times as recorded (a resumed seed counts only finished phases).
        "seconds": float(sum(m["seconds"] for m in metrics)),
        "wall_seconds_this_call": time.perf_counter() - t0,
        "phase_seconds": phases,
        "policy_steps": [m["steps"] for m in metrics if m["phase"] == "policy"],
        "kept_points": [m["kept_points"] for m in metrics if m["phase"] == "model"],
    }


def summarise(preset: str, done: list[dict]) -> dict:
    done = sorted(done, key=lambda r: r["seed"])
    succ = np.array([r["success"] for r in done]) if done else np.zeros((0, 0))
    solved_by = succ.cumsum(axis=1) > 0 if succ.size else succ
    return {
        "preset": preset,
        "commit": commit(),
        "machine": machine(),
        "threads_per_seed": 1,
        "seeds": [r["seed"] for r in done],
        "success": [r["success"] for r in done],
        "cost": [r["cost"] for r in done],
        "seconds": [r["seconds"] for r in done],
        "phase_seconds": [r["phase_seconds"] for r in done],
        "policy_steps": [r["policy_steps"] for r in done],
        "kept_points": [r["kept_points"] for r in done],
        "success_rate_per_trial": succ.mean(axis=0).tolist() if succ.size else [],
        "solved_by_trial_rate": solved_by.mean(axis=0).tolist() if succ.size else [],
        "median_cost_per_trial": np.median(np.array([r["cost"] for r in done]), axis=0).tolist()
        if done
        else [],
        "median_seconds": float(np.median([r["seconds"] for r in done])) if done else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="cartpole")
    ap.add_argument("--seeds", type=int, default=10, help="seeds 0 .. N-1")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--runs", default=None)
    ap.add_argument("--out", default=None)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    args = ap.parse_args()
    runs = Path(args.runs or HERE / "results" / "runs" / args.preset)
    out = Path(args.out or HERE / "results" / f"{args.preset.replace('-', '_')}_success.json")
    from mcpilco.cli import _overrides

    overrides = _overrides(argparse.Namespace(set=args.set))
    runs.mkdir(parents=True, exist_ok=True)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    previous = json.loads(out.read_text()) if out.exists() else None
    done: list[dict] = []
    if previous and previous.get("preset") == args.preset:
        keys = (
            "seed",
            "success",
            "cost",
            "seconds",
            "phase_seconds",
            "policy_steps",
            "kept_points",
        )
        rows = zip(
            previous["seeds"],
            previous["success"],
            previous["cost"],
            previous["seconds"],
            previous["phase_seconds"],
            previous["policy_steps"],
            previous["kept_points"],
        )
        done = [dict(zip(keys, r)) for r in rows]
    todo = [s for s in seeds if s not in {r["seed"] for r in done}]
    jobs = [(args.preset, s, str(runs), overrides) for s in todo]
    ctx = mp.get_context("fork")
    with ctx.Pool(args.workers, maxtasksperchild=1) as pool:
        for res in pool.imap_unordered(run_seed, jobs):
            done.append(res)
            atomic_write_bytes(
                out, (json.dumps(summarise(args.preset, done), indent=1) + "\n").encode()
            )
            print(
                f"seed {res['seed']}: success per trial {res['success']}, {res['seconds']:.0f} s",
                flush=True,
            )
    s = summarise(args.preset, done)
    print("success rate per trial:", s["success_rate_per_trial"])


if __name__ == "__main__":
    main()
