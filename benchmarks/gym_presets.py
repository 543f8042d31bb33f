"""The table of docs/gym_mujoco.md: Gymnasium environments learned from a config file alone.

    python benchmarks/gym_presets.py [--seeds 5 | --seed-list S ...] [--presets gym-pendulum ...]
                                     [--runs DIR] [--workers N] [--out FILE] [--quick]

Sweeps each preset (``gym-pendulum``, ``gym-mountain-car``, ``gym-inverted-pendulum``,
``gym-reacher``) over the seeds, one sweep directory per preset under ``--runs`` (default
``/tmp/gym_presets``; interrupted sweeps resume), and writes ``--out`` (default
``benchmarks/results/gym_presets.json``; the rows of presets not run are kept): per preset
the seeds, the success rate of the last
trial over them, the first successful trial of each seed (None: never) and each seed's wall time,
plus a markdown table on stdout in the layout of the docs table. ``--quick`` shrinks every
setting to check the script works (its numbers mean nothing). ``--seed-list`` runs the seeds
given instead of ``0 .. N-1``: a sweep directory keeps every seed asked for, so calls with one
more seed each take a sweep further one run at a time (the finished seeds are skipped).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from common import commit, machine
from mcpilco.experiments import sweep
from mcpilco.runs import atomic_write_bytes

HERE = Path(__file__).resolve().parent
PRESETS = ["gym-pendulum", "gym-mountain-car", "gym-inverted-pendulum", "gym-reacher"]
QUICK_STEPS = {"gym-pendulum": 20, "gym-mountain-car": 10, "gym-inverted-pendulum": 50}
QUICK = {
    "trials": 1,
    "episode_steps": 10,
    "model": {"fit_iterations": 8},
    "policy": {"num_basis": 4},
    "optim": {"particles": 4, "max_steps_first": 5, "min_steps": 2, "n_s": 2},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--seed-list", type=int, nargs="+", help="these seeds instead of --seeds")
    ap.add_argument("--presets", nargs="+", default=PRESETS, choices=PRESETS)
    ap.add_argument("--runs", type=Path, default=Path("/tmp/gym_presets"))
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "gym_presets.json")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    rows = []
    for preset in args.presets:
        over = None
        if args.quick:
            over = {**QUICK, "episode_steps": QUICK_STEPS.get(preset, 10)}
        seeds = args.seed_list or args.seeds
        res = sweep.sweep(preset, seeds, args.runs / preset, overrides=over, workers=args.workers)
        rows.append(
            {
                "preset": preset,
                "seeds": len(res),
                "seed_values": [r.seed for r in res],
                "success": [r.success for r in res],
                "cost": [[round(c, 2) for c in r.cost] for r in res],
                "finished": sum(r.status in ("done", "skipped") for r in res),
                "success_rate": float(np.mean([r.succeeded for r in res])),
                "first_success": [r.solved_by for r in res],
                "trials": max(len(r.cost) - 1 for r in res),
                "seconds": [r.seconds for r in res],
                "machine": machine(),
                "commit": commit(),
            }
        )
    if not args.quick:
        _write(args.out, rows)
    print("| preset | success rate | first successful trial per seed | trials | wall time |")
    print("|---|---|---|---|---|")
    for r in rows:
        first = ", ".join("-" if k is None else str(k) for k in r["first_success"])
        minutes = np.median(r["seconds"]) / 60
        print(
            f"| `{r['preset']}` | {r['success_rate']:.0%} of {r['seeds']} | {first} | "
            f"{r['trials']} | median {minutes:.1f} min per seed |"
        )


def _write(path: Path, rows: list[dict]) -> None:
    """Replace the rows of the presets just run in ``path``, keep the others (each row holds the
    machine and commit it was measured on)."""
    out = json.loads(path.read_text()) if path.exists() else {}
    ran = {r["preset"] for r in rows}
    fill = {k: out[k] for k in ("machine", "commit") if k in out}  # a file of one commit
    kept = [{**fill, **r} for r in out.get("presets", []) if r["preset"] not in ran]
    order = {p: i for i, p in enumerate(PRESETS)}
    out = {k: v for k, v in out.items() if k not in ("machine", "commit", "quick")}
    out["presets"] = sorted(kept + rows, key=lambda r: order.get(r["preset"], len(order)))
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, (json.dumps(out, indent=1) + "\n").encode())


if __name__ == "__main__":
    main()
