"""Why a cart-pole trial fails: the model, the optimiser, or a narrow miss (issue 53).

    python benchmarks/failure_modes.py SWEEP_DIR [SWEEP_DIR ...] [--json FILE] [--md FILE]

For every learning trial of every run of the sweeps that failed on the system it reads the
trial's saved particles (``trial_KKK/particles.npz``: the trial's policy rolled out on its
model without dropout, the same particles the reports draw) and the executed trajectory
(``trial_KKK/data.npz``) and puts the failure in one of three classes:

- **narrow miss**: the real trajectory stays within twice the success tolerances (angle 0.1 rad
  from upright, cart 0.1 m from the centre) over the whole final second: the policy all but
  works, the success window is missed by a small margin;
- **model wrong**: not a narrow miss, and at least half of the saved particles meet the success
  criterion: the model predicts success where the system does not go;
- **optimiser**: not a narrow miss, and fewer than half of the particles meet it: the model
  itself predicts failure, so the policy optimisation ended in a policy that does not solve
  the task even on the model.

An optimiser failure is then split by an oracle: the run's last policy, which succeeded on the
system, is rolled out on the failed trial's model (50 particles from the trial's seed, no
dropout). If at least half of those particles succeed (**optimiser: a solution existed**), the
model already held a policy that swings up and the optimisation did not find it; otherwise
(**optimiser: model not ready**) the model, fitted to the data so far, does not predict a
swing-up even for the policy that works, so more or other data are what is missing.

It also reports the predicted cost (mean cumulative cost of the saved particles) beside the
real cost. Runs made since this script was added carry ``predicted_cost`` and
``predicted_success`` in their policy metrics line; the margin needs the trajectory, so this
reads run folders (the first wave's come back with ``git archive f78401c
benchmarks/results/runs/NAME | tar -x``).
"""

from __future__ import annotations

import argparse
import tempfile
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common import commit, copy_run_file, final_second, predicted_success, write_results
from mcpilco import config
from mcpilco.algorithms import make_algorithm
from mcpilco.costs import cost_from_config
from mcpilco.runs import RunDir, data_file, particles_file, trial_file
from mcpilco.systems import success_fn, system_from_config

NARROW = 2.0  # a narrow miss stays within this multiple of the tolerances
ANGLE_TOL = POS_TOL = 0.1  # the cartpole criterion's defaults (systems/cartpole.py)
CLASSES = ("narrow miss", "model wrong", "optimiser")
ORACLE = ("solution existed", "model not ready")


def predicted_cart(parts: np.ndarray, dt: float) -> dict[str, float]:
    """Where the saved particles ``[T+1, M, dx]`` put the cart over the final second: the mean
    and the spread (std over particles) of each particle's mean position, and the fraction of
    particles within the cart tolerance all through it."""
    tail = parts[-(round(1.0 / dt) + 1) :, :, 0]
    mean = tail.mean(0)
    return {
        "predicted_cart_mean": float(mean.mean()),
        "predicted_cart_spread": float(mean.std()),
        "predicted_cart_within": float((np.abs(tail).max(0) <= POS_TOL).mean()),
    }


def margin(true_states: np.ndarray, dt: float, last_seconds: float = 1.0) -> float:
    """Largest violation over the final window in units of the tolerances (<= 1: success)."""
    ang, pos = final_second(true_states, dt, last_seconds)
    return max(ang / ANGLE_TOL, pos / POS_TOL)


def classify(margin_: float, predicted_success: float) -> str:
    if margin_ <= NARROW:
        return "narrow miss"
    return "model wrong" if predicted_success >= 0.5 else "optimiser"


def oracle_success(run_path: Path, trial: int, policy_trial: int, scratch: Path) -> float:
    """Fraction of 50 particles on ``trial``'s model that the policy of ``policy_trial``
    brings to success (no dropout)."""
    cfg = config.load(run_path / "config.toml")
    src = RunDir.open(run_path)
    run = RunDir.create(scratch / f"{run_path.name}_{trial}", config.to_toml(cfg))
    algo = make_algorithm(cfg, run)
    for k, name in ((trial, "model.pt"), (policy_trial, "policy.pt")):
        copy_run_file(src, run, trial_file(k, name))
    algo.load_model(trial)
    algo.load_policy(policy_trial)
    return predicted_success(algo, trial, 50)


def run_trials(run_path: Path, scratch: Path) -> list[dict[str, Any]]:
    """One row per learning trial of a finished run folder."""
    cfg = config.load(run_path / "config.toml")
    if cfg.system.name != "cartpole":
        raise SystemExit(f"{run_path}: failure_modes reads cart-pole runs, not {cfg.system.name}")
    spec = system_from_config(cfg.system).spec
    cost_fn = cost_from_config(cfg.cost.name, cfg.cost.params, spec)
    crit = success_fn(cfg.success, None, cfg.success_params, spec)
    run = RunDir.open(run_path)
    rows = {(r["trial"], r["phase"]): r for r in run.metrics()}
    out = []
    for k in range(cfg.exploration_trials, cfg.exploration_trials + cfg.trials):
        if (k, "execute") not in rows:
            break
        parts = run.read_npz(particles_file(k))["states"].astype(np.float64)
        true = run.read_npz(data_file(k))["true_states"]
        with torch.no_grad():
            pred_cost = float(cost_fn(torch.as_tensor(parts)).mean(1).sum())
        frac = sum(bool(crit(parts[:, i], cfg.system.dt)) for i in range(parts.shape[1]))
        ex = rows[(k, "execute")]
        m = margin(true, cfg.system.dt)
        ang, pos = final_second(true, cfg.system.dt)
        row = {
            "seed": cfg.seed,
            "trial": k - cfg.exploration_trials + 1,
            "success": bool(ex["success"]),
            "real_cost": float(ex["cost"]),
            "predicted_cost": pred_cost,
            "predicted_success": frac / parts.shape[1],
            "margin": m,
            "final_angle": ang,
            "final_cart": pos,
            **predicted_cart(parts, cfg.system.dt),
        }
        if not row["success"]:
            row["class"] = classify(m, row["predicted_success"])
        out.append(row)
    last = max((r for r in out if r["success"]), key=lambda r: r["trial"], default=None)
    for r in out:
        if r.get("class") == "optimiser" and last is not None and last["trial"] > r["trial"]:
            off = cfg.exploration_trials - 1
            frac = oracle_success(run_path, r["trial"] + off, last["trial"] + off, scratch)
            r["oracle_success"] = frac
            r["oracle"] = ORACLE[0] if frac >= 0.5 else ORACLE[1]
    return out


def summarise(trials: list[dict[str, Any]]) -> dict[str, Any]:
    failed = [t for t in trials if not t["success"]]
    ok = [t for t in trials if t["success"]]

    def med(rows: list[dict[str, Any]], key) -> float | None:
        return float(np.median([key(t) for t in rows])) if rows else None

    def tally(rows: list[dict[str, Any]]) -> dict[str, int]:
        c = Counter(t["class"] for t in rows)
        return {k: c.get(k, 0) for k in CLASSES}

    def oracle(rows: list[dict[str, Any]]) -> dict[str, int]:
        c = Counter(t["oracle"] for t in rows if "oracle" in t)
        return {k: c.get(k, 0) for k in ORACLE}

    by_trial = {
        str(k): {"failed": len(f), **tally(f), **oracle(f)}
        for k in sorted({t["trial"] for t in trials})
        if (f := [t for t in failed if t["trial"] == k])
    }
    return {
        "learning_trials": len(trials),
        "failed": len(failed),
        "classes": tally(failed),
        "optimiser_oracle": oracle(failed),
        "by_trial": by_trial,
        # the pole held within its tolerance over the final second, the cart outside its own
        "cart_off_centre": sum(
            t["final_angle"] <= ANGLE_TOL < t["final_cart"] for t in failed if "final_angle" in t
        ),
        "failed_median_predicted_success": med(failed, lambda t: t["predicted_success"]),
        "successful_median_predicted_success": med(ok, lambda t: t["predicted_success"]),
        "failed_median_cost_gap": med(failed, lambda t: t["real_cost"] - t["predicted_cost"]),
        "successful_median_cost_gap": med(ok, lambda t: t["real_cost"] - t["predicted_cost"]),
    }


def markdown(results: dict[str, Any]) -> str:
    lines = [
        "# Why cart-pole trials fail",
        "",
        f"Written by `python benchmarks/failure_modes.py` (commit {results['commit']}); classes "
        f"and thresholds in its docstring (narrow miss: within {NARROW:g}x the tolerances over "
        "the final second; model wrong: >= 50 % of the saved particles predicted success).",
        "",
        "| sweep | failed trials (of learning trials) | narrow miss | model wrong | optimiser "
        "| optimiser: solution existed / model not ready "
        "| trials 2 and 3: failed / narrow / model / optimiser | median predicted success, "
        "failed vs successful | median real - predicted cost, failed vs successful "
        "| pole held, cart off centre |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, s in results["sweeps"].items():
        c = s["classes"]
        t23 = [s["by_trial"].get(str(k), {}) for k in (2, 3)]
        f23 = "/".join(str(sum(t.get(key, 0) for t in t23)) for key in ("failed", *CLASSES))
        lines.append(
            f"| `{name}` | {s['failed']} ({s['learning_trials']}) | {c['narrow miss']} | "
            f"{c['model wrong']} | {c['optimiser']} | "
            f"{s['optimiser_oracle'][ORACLE[0]]} / {s['optimiser_oracle'][ORACLE[1]]} | {f23} | "
            f"{s['failed_median_predicted_success']:.2f} vs "
            f"{s['successful_median_predicted_success']:.2f} | "
            f"{s['failed_median_cost_gap']:+.2f} vs {s['successful_median_cost_gap']:+.2f} | "
            f"{s.get('cart_off_centre', '-')} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("sweeps", nargs="+", type=Path, help="sweep folders (seed_*/ run folders)")
    out = Path(__file__).parent / "results"
    ap.add_argument("--json", type=Path, default=out / "failure_modes.json")
    ap.add_argument("--md", type=Path, default=out / "failure_modes.md")
    args = ap.parse_args()
    results: dict[str, Any] = {"commit": commit(), "narrow": NARROW, "sweeps": {}, "trials": {}}
    for sweep in args.sweeps:
        runs = sorted(p.parent for p in sweep.glob("seed_*/config.toml"))
        if not runs:
            raise SystemExit(f"{sweep}: no run folders (seed_*/config.toml)")
        with tempfile.TemporaryDirectory(prefix="failure_modes_") as scratch:
            trials = [t for r in runs for t in run_trials(r, Path(scratch))]
        results["sweeps"][sweep.name] = summarise(trials)
        results["trials"][sweep.name] = trials
    write_results(args.json, results)
    args.md.write_text(markdown(results))
    print(markdown(results))


if __name__ == "__main__":
    main()
