"""Paired screen of a policy-optimisation change: replay the first successful trial of each seed.

    python benchmarks/phase_replay.py --label solved_stop=0.9 --set optim.solved_stop=0.9 \\
        [--seeds 0 1 2] [--budget-s 1500] [SWEEP_DIR]

For every seed of a finished sweep (default ``benchmarks/results/runs/cartpole``) it takes the
first learning trial that succeeded, loads the model fitted for it (``trial_K/model.pt``) and
the policy its optimisation started from (``trial_{K-1:03d}/policy.pt``, or the run's initial
policy for the first learning trial), and re-runs that trial's policy optimisation with the
run's config changed by ``--set`` (the same generator seeds as the run). The resulting policy
is then executed on the simulated system with the recorded episode seed, so the replayed and
the recorded policy face the same initial state and the same noise (``--trial K`` replays
trial K of each seed instead, ``--refit`` on a model fitted anew to the run's data). Per case
it reports the steps replayed and recorded, the real cost and success of both, the largest
cart offset and pole angle of both over the final second, the stop reason and (for
``optim.solved_stop``) the predicted success fraction at every check.

What it reads of the sweep: ``config.toml``, ``metrics.jsonl``, ``model.pt`` and ``policy.pt``
(the optimisation traces ``optim.jsonl`` are not needed). It writes scratch run directories
under a temporary folder only and records the results in ``benchmarks/results/phase_replay.json``
(list ``results``, one entry per ``--label``; rewritten after every case so that a stopped
screen keeps what it did, and running the same label and ``--set`` again on other seeds adds
their cases). Steps, not seconds, are the
figure to compare on a shared machine.

    python benchmarks/phase_replay.py --screen-saved [--threshold 0.9] [SWEEP_DIR]

reads instead, for every learning trial of every run, the particles saved at the end of its
policy optimisation (``trial_K/particles.npz``: ``optim.particles_saved`` model rollouts of the
final policy without dropout, the kind of rollout ``optim.solved_stop`` checks) and counts in
how many trials that failed on the system at least ``--threshold`` of them were predicted to
succeed (where the stop could have cut an optimisation that was still needed), and in how many
successful ones (where it can stop early). Seconds, no running; written to the same file under
the key ``saved_particles_screen``.

    python benchmarks/phase_replay.py --project [--stop-steps 200] [SWEEP_DIR]

projects what ``optim.solved_stop`` would make of each run, from its metrics alone: every policy
phase from the first successful trial on that did not run to its step limit takes
``--stop-steps`` steps (the first check) at its recorded seconds per step, every other phase as
recorded (the trials before the first success are not cut, see ``--screen-saved``; the data of
later trials are assumed unchanged). Median and quartiles of steps, run time and time to the
first success, written under the key ``projection``. A projection, not a measurement.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common import (
    commit,
    copy_run_file,
    final_second,
    machine,
    read_results,
    write_labelled,
    write_results,
)
from mcpilco import config
from mcpilco.algorithms import make_algorithm
from mcpilco.cli import _overrides
from mcpilco.runs import CONFIG, RunDir, data_file, model_file, particles_file, policy_file

HERE = Path(__file__).resolve().parent
OUT = HERE / "results/phase_replay.json"


def first_success(rows: list[dict[str, Any]]) -> int | None:
    """The first trial whose execution succeeded, or None."""
    done = sorted(r["trial"] for r in rows if r["phase"] == "execute" and r.get("success"))
    return done[0] if done else None


def row(rows: list[dict[str, Any]], trial: int, phase: str) -> dict[str, Any]:
    return next(r for r in rows if r["trial"] == trial and r["phase"] == phase)


def replay(
    run_path: Path,
    overrides: dict[str, Any],
    scratch: Path,
    trial: int | None = None,
    refit: bool = False,
) -> dict[str, Any] | None:
    """Re-run the policy phase of ``trial`` (default: the first successful trial) of one run
    with ``overrides``, on the model the run saved or (``refit``) on one fitted now to the same
    data (warm-started from the run's previous model, as the loop fits it)."""
    src = RunDir.open(run_path)
    rows = src.metrics()
    k = first_success(rows) if trial is None else trial
    if k is None:
        return None
    cfg = config.load(run_path / CONFIG, overrides)
    run = RunDir.create(scratch / run_path.name, config.to_toml(cfg))
    algo = make_algorithm(cfg, run)
    torch.set_num_threads(cfg.threads)
    if k > cfg.exploration_trials:
        rel = policy_file(k - 1)
        copy_run_file(src, run, rel)
    if refit:
        for j in range(k):
            copy_run_file(src, run, data_file(j))
        if (src.path / model_file(k - 1)).exists():
            copy_run_file(src, run, model_file(k - 1))
        algo._fit_model(k)
    else:
        copy_run_file(src, run, model_file(k))
        algo.load_model(k)
    t0 = time.perf_counter()
    algo._optimise(k)
    seconds = time.perf_counter() - t0
    algo._execute(k)
    new = run.metrics()
    pol, ex = row(new, k, "policy"), row(new, k, "execute")
    old_pol, old_ex = row(rows, k, "policy"), row(rows, k, "execute")
    return {
        "seed": cfg.seed,
        "trial": k,
        "kept_points": row(rows, k, "model").get("kept_points"),
        "steps_recorded": old_pol["steps"],
        "steps_replayed": pol["steps"],
        "stop_reason_recorded": old_pol.get("stop_reason"),
        "stop_reason_replayed": pol["stop_reason"],
        "success_recorded": old_ex["success"],
        "success_replayed": ex["success"],
        "cost_recorded": old_ex["cost"],
        "cost_replayed": ex["cost"],
        "predicted_cost_replayed": pol["cost"],
        "seconds_replayed": seconds,
        "s_per_step_replayed": seconds / max(pol["steps"], 1),
        "solved_checks": pol.get("solved_checks"),
        "final_second_recorded": executed_final_second(src, k, cfg.system.dt),
        "final_second_replayed": executed_final_second(run, k, cfg.system.dt),
    }


def executed_final_second(run: RunDir, trial: int, dt: float) -> dict[str, float] | None:
    """Largest cart offset and pole angle from upright over the executed trial's last second
    (cart-pole layout ``[p, theta, ...]``; the true states where the run stores them)."""
    d = run.read_npz(data_file(trial))
    x = d["true_states"] if "true_states" in d else d["states"]
    if x.shape[1] < 2:
        return None
    angle, cart = final_second(x, dt)
    return {"max_abs_p": cart, "max_angle": angle}


def summary(cases: list[dict[str, Any]]) -> dict[str, Any]:
    if not cases:
        return {"cases": 0}
    ratios = [c["steps_replayed"] / c["steps_recorded"] for c in cases]
    return {
        "cases": len(cases),
        "success_kept": sum(c["success_recorded"] and c["success_replayed"] for c in cases),
        "success_lost": sum(c["success_recorded"] and not c["success_replayed"] for c in cases),
        "success_gained": sum(c["success_replayed"] and not c["success_recorded"] for c in cases),
        "steps_recorded": sum(c["steps_recorded"] for c in cases),
        "steps_replayed": sum(c["steps_replayed"] for c in cases),
        "median_step_ratio": statistics.median(ratios),
        "median_s_per_step": statistics.median(c["s_per_step_replayed"] for c in cases),
    }


def screen_saved(sweep: Path, threshold: float) -> dict[str, Any]:
    """Predicted success fraction of each learning trial's saved particles against its real
    outcome (see the module docstring)."""
    from mcpilco.systems import success_fn

    trials = []
    for run_path in sorted(p.parent for p in sweep.glob(f"seed_*/{CONFIG}")):
        cfg = config.load(run_path / CONFIG)
        crit = success_fn(cfg.success)
        if crit is None:
            continue
        src = RunDir.open(run_path)
        real = {r["trial"]: r.get("success") for r in src.metrics() if r["phase"] == "execute"}
        for k in sorted(real):
            rel = particles_file(k)
            if k < cfg.exploration_trials or not (run_path / rel).is_file():
                continue
            states = src.read_npz(rel)["states"]
            n = states.shape[1]
            frac = sum(bool(crit(states[:, i], cfg.system.dt)) for i in range(n)) / n
            trials.append({"seed": cfg.seed, "trial": k, "success": real[k], "fraction": frac})
    failed = [t for t in trials if not t["success"]]
    solved = [t for t in trials if t["success"]]
    return {
        "sweep": str(sweep.relative_to(HERE) if sweep.is_relative_to(HERE) else sweep),
        "threshold": threshold,
        "failed_trials": len(failed),
        "failed_at_or_above": sum(t["fraction"] >= threshold for t in failed),
        "failed_max_fraction": max((t["fraction"] for t in failed), default=None),
        "successful_trials": len(solved),
        "successful_at_or_above": sum(t["fraction"] >= threshold for t in solved),
        "trials": trials,
    }


def screen_kept(sweep: Path, margin: float, scratch: Path) -> dict[str, Any]:
    """Which runs ``optim.keep_best_check = margin`` changes, from their records (see the module
    docstring, ``--screen-kept``)."""
    from mcpilco.algorithms.mcpilco import phase_seed, torch_generator
    from mcpilco.optimize import predicted_success

    runs = []
    for run_path in sorted(p.parent for p in sweep.glob(f"seed_*/{CONFIG}")):
        cfg = config.load(run_path / CONFIG)
        src = RunDir.open(run_path)
        run = RunDir.create(scratch / run_path.name, config.to_toml(cfg))
        algo = make_algorithm(cfg, run)
        first, seen = None, []
        for pol in (r for r in src.metrics() if r["phase"] == "policy"):
            k, checks = pol["trial"], pol.get("solved_checks") or []
            if pol["stop_reason"] == "solved" or not checks:
                continue
            for rel in (model_file(k), policy_file(k)):
                copy_run_file(src, run, rel)
            algo.load_model(k)
            algo.load_policy(k)
            g = torch_generator(phase_seed(cfg.seed, k, "policy"), algo.device)
            seed = int(torch.randint(0, 2**62, (1,), generator=g, device=algo.device))
            last = predicted_success(
                algo.model, algo.policy, algo.initial, cfg.episode_steps,
                cfg.optim.particles_saved, seed, algo.particle_rollout, algo.particle_success(),
            )  # fmt: skip
            best = max(checks, key=lambda c: c[1])
            seen.append([k, best[1], last])
            if best[1] - last >= margin - 1e-9:
                first = {"trial": k, "best_check": best[:2], "last": last}
                break
        runs.append({"seed": cfg.seed, "first_kept": first, "trial_best_last": seen})
    return {
        "sweep": str(sweep.relative_to(HERE) if sweep.is_relative_to(HERE) else sweep),
        "margin": margin,
        "runs": len(runs),
        "changed": sorted(r["seed"] for r in runs if r["first_kept"]),
        "per_run": runs,
    }


def project(sweep: Path, stop_steps: int) -> dict[str, Any]:
    """See the module docstring (``--project``)."""
    per_run = []
    for run_path in sorted(p.parent for p in sweep.glob(f"seed_*/{CONFIG}")):
        cfg = config.load(run_path / CONFIG)
        rows = RunDir.open(run_path).metrics()
        k = first_success(rows)
        if k is None:
            continue
        steps, secs, first = 0, 0.0, None
        old_steps, old_secs = 0, 0.0
        for r in rows:
            sec = float(r["seconds"])
            old_secs += sec
            if r["phase"] == "policy":
                first_trial = r["trial"] == cfg.exploration_trials
                limit = cfg.optim.max_steps_first if first_trial else cfg.optim.max_steps
                old_steps += r["steps"]
                if r["trial"] >= k and r["steps"] < limit:
                    sec = stop_steps * sec / r["steps"]
                    steps += min(stop_steps, r["steps"])
                else:
                    steps += r["steps"]
            secs += sec
            if r["trial"] == k and r["phase"] == "execute":
                first = (secs, old_secs)
        per_run.append({"seed": cfg.seed, "steps": (steps, old_steps), "run_s": (secs, old_secs),
                        "first_success_s": first})  # fmt: skip
    out: dict[str, Any] = {"stop_steps": stop_steps, "runs": len(per_run)}
    for key in ("steps", "run_s", "first_success_s"):
        for i, name in ((0, "projected"), (1, "recorded")):
            v = [r[key][i] for r in per_run]
            out[f"{key}_{name}_quartiles"] = [float(x) for x in np.percentile(v, [25, 50, 75])]
    return out


def save(entry: dict[str, Any], out: Path = OUT) -> None:
    """Record ``entry`` in ``out``; the cases of an earlier entry with the same label and
    ``--set`` are kept for the seeds this one has not replayed (a screen continued later)."""
    data = read_results(out)
    old = next((r for r in data["results"] if r["label"] == entry["label"]), None)
    if old is not None and old.get("set") == entry["set"]:
        seeds = {c["seed"] for c in entry["cases"]}
        cases = [c for c in old["cases"] if c["seed"] not in seeds] + entry["cases"]
        entry = {**entry, "cases": sorted(cases, key=lambda c: c["seed"])}
        entry["summary"] = summary(entry["cases"])
    write_labelled(out, entry)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep", nargs="?", default=str(HERE / "results/runs/cartpole"))
    ap.add_argument("--label")
    ap.add_argument("--screen-saved", action="store_true", help="the saved-particle screen")
    ap.add_argument("--threshold", type=float, default=0.9)
    ap.add_argument("--project", action="store_true", help="project the steps and times")
    ap.add_argument("--screen-kept", type=float, metavar="MARGIN", help="keep_best_check screen")
    ap.add_argument("--stop-steps", type=int, default=200)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    ap.add_argument("--seeds", type=int, nargs="*", help="default: every seed of the sweep")
    ap.add_argument("--trial", type=int, help="replay this trial (default: the first success)")
    ap.add_argument("--refit", action="store_true", help="fit the trial's model anew")
    ap.add_argument(
        "--budget-s", type=float, default=None, help="start no new case after this many seconds"
    )
    ap.add_argument("--json", default=str(OUT), help="results file (default: %(default)s)")
    args = ap.parse_args()
    sweep = Path(args.sweep)
    if args.screen_saved:
        res = screen_saved(sweep, args.threshold)
        data = read_results(Path(args.json))
        write_results(Path(args.json), {**data, "saved_particles_screen": res})
        print(json.dumps({k: v for k, v in res.items() if k != "trials"}, indent=1))
        return
    if args.screen_kept is not None:
        with tempfile.TemporaryDirectory(prefix="phase_replay_") as scratch:
            res = screen_kept(sweep, args.screen_kept, Path(scratch))
        data = read_results(Path(args.json))
        write_results(Path(args.json), {**data, "kept_check_screen": res})
        print(json.dumps({k: v for k, v in res.items() if k != "per_run"}, indent=1))
        return
    if args.project:
        res = project(sweep, args.stop_steps)
        data = read_results(Path(args.json))
        write_results(Path(args.json), {**data, "projection": res})
        print(json.dumps(res, indent=1))
        return
    if not args.label:
        raise SystemExit("--label: name the screen (e.g. solved_stop=0.9)")
    runs = sorted(p.parent for p in sweep.glob(f"seed_*/{CONFIG}"))
    if args.seeds is not None:
        runs = [r for r in runs if int(r.name.split("_")[1]) in args.seeds]
    overrides = _overrides(argparse.Namespace(set=args.set))
    entry: dict[str, Any] = {
        "label": args.label,
        "set": args.set,
        "refit": args.refit,
        "sweep": str(sweep.relative_to(HERE) if sweep.is_relative_to(HERE) else sweep),
        "machine": machine(),
        "commit": commit(),
        "threads": "from the run's config",
        "cases": [],
    }
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="phase_replay_") as scratch:
        for r in runs:
            if args.budget_s is not None and time.perf_counter() - start > args.budget_s:
                print(f"budget of {args.budget_s:.0f} s spent: stopping before {r.name}")
                break
            case = replay(r, overrides, Path(scratch), args.trial, args.refit)
            if case is None:
                print(f"{r.name}: no successful trial, skipped")
                continue
            entry["cases"].append(case)
            entry["summary"] = summary(entry["cases"])
            save(entry, Path(args.json))
            print(
                f"{r.name} trial {case['trial']}: {case['steps_replayed']} steps "
                f"({case['stop_reason_replayed']}) against {case['steps_recorded']}; success "
                f"{case['success_recorded']} -> {case['success_replayed']}, real cost "
                f"{case['cost_recorded']:.3f} -> {case['cost_replayed']:.3f}, "
                f"{case['s_per_step_replayed']:.3f} s/step",
                flush=True,
            )
    print(json.dumps(entry.get("summary", {}), indent=1))


if __name__ == "__main__":
    main()
