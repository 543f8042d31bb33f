"""Where the optimisation steps of finished runs went, and what ``optim.floor_stop_tol`` would save.

    python benchmarks/schedule_stats.py [--tol 0.002 0.005 0.01] [RUNS_DIR ...]

Reads the ``trial_*/optim.jsonl`` traces of every run under the given directories (default: the
cart-pole sweeps under ``benchmarks/results/runs/``) made with the paper's schedule
(``floor_stop_tol = 0``), and reports, per schedule stage (learning
rate and dropout), the share of all steps and the fall of the predicted cost within the stage.

For each tolerance it then replays every trace through :class:`mcpilco.optimize.MonitoringSchedule`
with ``floor_stop_tol`` set. Until the new rule fires, the option changes nothing (same costs,
same stage changes), so the step at which it fires is exactly where that optimisation would have
stopped; the script reports the steps saved and how much higher the predicted cost was at that
point than at the recorded end (mean of the 50 steps before each). It says nothing about the
real cost or the success of the policies: that needs new runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
from pathlib import Path

from mcpilco import config
from mcpilco.optimize import MonitoringSchedule
from mcpilco.runs import read_jsonl

HERE = Path(__file__).resolve().parent


def traces(dirs: list[Path]) -> list[tuple[Path, config.OptimConfig, list[dict]]]:
    out = []
    for d in dirs:
        for run in sorted(p.parent for p in d.glob("**/config.toml")):
            if not (run / "metrics.jsonl").exists():
                continue
            optim = config.load(run / "config.toml").optim
            if optim.floor_stop_tol > 0:  # already stopped by the rule: nothing to replay
                continue
            for f in sorted(run.glob("trial_*/optim.jsonl")):
                rows = read_jsonl(f)
                if rows and "lr" in rows[0]:
                    out.append((f, optim, rows))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dirs", nargs="*", type=Path)
    ap.add_argument("--tol", type=float, nargs="+", default=[0.002, 0.005, 0.01])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    dirs = args.dirs or sorted((HERE / "results" / "runs").glob("cartpole*"))
    found = traces(dirs)
    if not found:
        raise SystemExit(f"no optimisation traces under {', '.join(map(str, dirs))}")
    total = sum(len(rows) for _, _, rows in found)
    stages: dict[tuple[float, float], dict[str, list[float]]] = {}
    for _, _, rows in found:
        by: dict[tuple[float, float], list[float]] = {}
        for r in rows:
            by.setdefault((r["lr"], r["dropout"]), []).append(r["cost"])
        for k, c in by.items():
            st = stages.setdefault(k, {"steps": [], "fall": []})
            st["steps"].append(len(c))
            head, tail = statistics.mean(c[:20]), statistics.mean(c[-50:])
            st["fall"].append((head - tail) / head)
    report: dict = {"optimisations": len(found), "steps": total, "stages": [], "replay": []}
    for (lr, p), st in sorted(stages.items(), reverse=True):
        report["stages"].append(
            {
                "lr": lr,
                "dropout": p,
                "share_of_steps": sum(st["steps"]) / total,
                "median_relative_fall": statistics.median(st["fall"]),
                "max_relative_fall": max(st["fall"]),
            }
        )
    for tol in args.tol:
        saved, worse = 0, []
        for _, optim, rows in found:
            sched = MonitoringSchedule(dataclasses.replace(optim, floor_stop_tol=tol))
            cost = [r["cost"] for r in rows]
            stop = next((i + 1 for i, c in enumerate(cost) if sched.update(c)), len(cost))
            saved += len(cost) - stop
            end = statistics.mean(cost[-50:])
            worse.append((statistics.mean(cost[max(0, stop - 50) : stop]) - end) / end)
        report["replay"].append(
            {
                "floor_stop_tol": tol,
                "steps_saved": saved,
                "share_saved": saved / total,
                "median_relative_cost_increase": statistics.median(worse),
                "max_relative_cost_increase": max(worse),
            }
        )
    if args.json:
        print(json.dumps(report, indent=1))
        return
    print(f"{len(found)} optimisations, {total} steps")
    for s in report["stages"]:
        print(
            f"  lr {s['lr']:.4g}, dropout {s['dropout']:.3g}: {100 * s['share_of_steps']:.0f} % "
            f"of steps, predicted cost falls by {100 * s['median_relative_fall']:.1f} % "
            f"(median), {100 * s['max_relative_fall']:.1f} % (max) within the stage"
        )
    for r in report["replay"]:
        print(
            f"  floor_stop_tol {r['floor_stop_tol']:g}: {100 * r['share_saved']:.0f} % of steps "
            f"saved; predicted cost at the stop higher by "
            f"{100 * r['median_relative_cost_increase']:.2f} % (median), "
            f"{100 * r['max_relative_cost_increase']:.1f} % (max)"
        )


if __name__ == "__main__":
    main()
