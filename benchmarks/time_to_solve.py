"""Time to a solved task: wall time to the first successful trial and of the full run, per seed.

    # run 20 seeds of a preset (one process per seed, two at a time), then summarise them
    python benchmarks/time_to_solve.py --label solved_stop=0.9 --preset cartpole \\
        --seeds 20 --workers 2 --out /tmp/tts-solved --set optim.solved_stop=0.9
    # summarise a finished sweep (its folder or its study record)
    python benchmarks/time_to_solve.py --label paper \\
        --collect benchmarks/results/records/cartpole.jsonl
    # a study run in parts: every part's folder or record, their runs together
    python benchmarks/time_to_solve.py --label both --collect runs/a --collect records/b.jsonl

Run mode calls ``mcpilco sweep`` (which resumes a sweep directory that exists) and then collects it.
Collect mode reads only: every run's metrics, from its ``metrics.jsonl`` or a study record
(``optim.jsonl`` traces are not needed). Times are the sums of the recorded phase seconds, i.e.
computing time: the pauses of a run that was stopped and resumed do not count, and the part of an
interrupted policy phase done before its checkpoint does. Per seed: seconds of the full run and up
to the end of the first successful trial's execution, the trial it was solved by, steps and seconds
per step of each trial. Over the seeds: median and quartiles (a seed never solved counts as solved
after infinite time, so the median is given while more than half of the seeds were solved), the
fraction solved by each learning trial with a 95 % Wilson interval, median steps of a run and per
trial, peak resident memory of the seed processes when this script ran them (the largest one, from
``getrusage``), the hosts the phases ran on and the commit. ``--pair-with LABEL`` adds the paired
comparison with an entry of the results file (repeated: with several entries, their seeds
together): per seed both ran, whether the first successful trial came earlier, later or the same
(a seed never solved counts as solved after the last trial), and a two-sided sign test on the
seeds that differ.

Writes (or updates, keyed by ``--label``) ``benchmarks/results/time_to_solve.json``: a list
``results`` of entries holding ``label, seeds, median_run_s, run_s_quartiles,
median_first_success_s, first_success_s_quartiles, median_interaction_to_success_s (seconds of
system interaction, exploration included, up to the end of the first successful trial),
interaction_to_success_s_quartiles, solved_by_trial, solved_by_trial_ci95,
median_steps, steps_per_trial, s_per_step_per_trial, peak_rss_mb, machine, commit, per_seed``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import tomllib
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from common import commit, machine, read_results, write_labelled
from mcpilco import config
from mcpilco.experiments.record import RunRecord, Sweep, load_sweep

HERE = Path(__file__).resolve().parent
OUT = HERE / "results/time_to_solve.json"


def wilson(k: int, n: int, z: float = 1.96) -> list[float]:
    """95 % Wilson score interval of a binomial proportion ``k / n``."""
    if n == 0:
        return [0.0, 1.0]
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return [max(0.0, mid - half), min(1.0, mid + half)]


def run_settings(sweep: Sweep, run: RunRecord) -> dict[str, Any]:
    """The run's config as its file says (a record: its sweep's first run's config), with the
    defaults of the fields it leaves out."""
    raw = sweep.config
    if raw is None:
        raw = tomllib.loads((run.path / "config.toml").read_text())
    defaults = config.ExperimentConfig()
    keys = ("name", "seed", "exploration_trials", "trials", "episode_steps")
    out = {k: raw.get(k, getattr(defaults, k)) for k in keys}
    out["seed"] = run.seed if run.seed is not None else out["seed"]
    out["dt"] = raw.get("system", {}).get("dt", defaults.system.dt)
    return out


def seed_figures(sweep: Sweep, run: RunRecord) -> dict[str, Any]:
    """What one run's metrics say about its time to success."""
    cfg = run_settings(sweep, run)
    rows = run.rows
    explore, n = int(cfg["exploration_trials"]), int(cfg["trials"])
    learning = range(explore, explore + n)
    elapsed, first_s, solved_by = 0.0, None, None
    trials: dict[int, dict[str, Any]] = {}
    for r in rows:  # in the order the phases finished
        elapsed += float(r["seconds"])
        t = trials.setdefault(int(r["trial"]), {"seconds": 0.0})
        t["seconds"] += float(r["seconds"])
        if r["phase"] == "policy":
            t["steps"] = int(r["steps"])
            t["s_per_step"] = float(r["seconds"]) / max(int(r["steps"]), 1)
            t["stop_reason"] = r.get("stop_reason")
        if r["phase"] == "execute":
            t["success"] = bool(r.get("success"))
            if r.get("success") and first_s is None and int(r["trial"]) in learning:
                first_s, solved_by = elapsed, int(r["trial"]) - explore + 1
    finished = all((k in trials and "success" in trials[k]) for k in learning)
    return {
        "seed": cfg["seed"],
        "finished": finished,
        "run_s": elapsed if finished else None,
        "first_success_s": first_s,
        "solved_by": solved_by,  # learning trial 1 .. trials, None: not solved
        # seconds of interaction with the system up to the end of the first successful trial
        "interaction_s": None
        if solved_by is None
        else (explore + solved_by) * int(cfg["episode_steps"]) * float(cfg["dt"]),
        "steps": sum(trials[k].get("steps", 0) for k in learning if k in trials),
        "trials": [trials.get(k) for k in learning],
        "hosts": sorted({r["host"] for r in rows if "host" in r and r["phase"] != "explore"}),
    }


def quartiles(values: list[float]) -> list[float | None]:
    """25, 50 and 75 % points (linear interpolation; a point that depends on an infinite value,
    a seed never solved, is None)."""
    if not values:
        return [None, None, None]
    big = 1e300  # stands for infinity, so that interpolating next to it stays huge
    v = np.minimum(np.asarray(values, dtype=float), big)
    q = np.quantile(v, [0.25, 0.5, 0.75])
    return [None if x >= big / 10 else float(x) for x in q]


def collect(sources: list[Path], label: str, peak_rss_mb: float | None = None) -> dict[str, Any]:
    """The entry of sweep folders or study records (``benchmarks/results/records``), their runs
    together: one study run in parts (a seed in two of them is refused)."""
    seeds: list[dict[str, Any]] = []
    for source in sources:
        try:
            sw = load_sweep(source)
        except (FileNotFoundError, ValueError) as e:
            raise SystemExit(str(e)) from None
        seeds += [seed_figures(sw, r) | {"preset": run_settings(sw, r)["name"]} for r in sw.runs]
    twice = sorted(k for k, n in Counter(s["seed"] for s in seeds).items() if n > 1)
    if twice:
        raise SystemExit(f"--collect: seed {twice[0]} is in more than one source")
    seeds.sort(key=lambda s: s["seed"])
    done = [s for s in seeds if s["finished"]]
    if not done:
        raise SystemExit(f"{', '.join(map(str, sources))}: no run has finished all its trials")
    n_trials = len(done[0]["trials"])
    run_q = quartiles([s["run_s"] for s in done])
    first_q = quartiles([s["first_success_s"] or math.inf for s in done])
    touch_q = quartiles([s["interaction_s"] or math.inf for s in done])
    solved = [
        sum(s["solved_by"] is not None and s["solved_by"] <= k for s in done)
        for k in range(1, n_trials + 1)
    ]
    per_trial = [[s["trials"][k] for s in done] for k in range(n_trials)]
    hosts: Counter[str] = Counter(h for s in done for h in s["hosts"] or ["not recorded"])
    return {
        "label": label,
        "sweep": " + ".join(
            str(p.relative_to(HERE) if p.is_relative_to(HERE) else p) for p in sources
        ),
        "preset": done[0]["preset"],
        "seeds": len(done),
        "seeds_unfinished": len(seeds) - len(done),
        "median_run_s": run_q[1],
        "run_s_quartiles": [run_q[0], run_q[2]],
        "median_first_success_s": first_q[1],
        "first_success_s_quartiles": [first_q[0], first_q[2]],
        "median_interaction_to_success_s": touch_q[1],
        "interaction_to_success_s_quartiles": [touch_q[0], touch_q[2]],
        "solved_by_trial": [k / len(done) for k in solved],
        "solved_by_trial_ci95": [wilson(k, len(done)) for k in solved],
        "median_steps": float(np.median([s["steps"] for s in done])),
        "steps_per_trial": [float(np.median([t["steps"] for t in ts])) for ts in per_trial],
        "s_per_step_per_trial": [
            float(np.median([t["s_per_step"] for t in ts])) for ts in per_trial
        ],
        "peak_rss_mb": peak_rss_mb,
        "machine": "; ".join(f"{h} ({n} runs)" for h, n in sorted(hosts.items())),
        "collected_on": machine(),
        "commit": commit(),
        "per_seed": [
            {k: s[k] for k in ("seed", "run_s", "first_success_s", "solved_by", "interaction_s")}
            | {"steps": s["steps"]}
            | {"steps_per_trial": [t["steps"] for t in s["trials"]]}
            for s in done
        ],
    }


def paired(entry: dict[str, Any], others: list[dict[str, Any]]) -> dict[str, Any]:
    """First successful trial of ``entry`` against ``others`` (their seeds together) on the
    seeds both ran."""
    from scipy.stats import binomtest

    never = len(entry["solved_by_trial"]) + 1
    mine = {s["seed"]: s["solved_by"] or never for s in entry["per_seed"]}
    theirs = {s["seed"]: s["solved_by"] or never for o in others for s in o["per_seed"]}
    common = sorted(set(mine) & set(theirs))
    earlier = [k for k in common if mine[k] < theirs[k]]
    later = [k for k in common if mine[k] > theirs[k]]
    n = len(earlier) + len(later)
    return {
        "label": " + ".join(o["label"] for o in others),
        "seeds": len(common),
        "earlier": earlier,
        "later": later,
        "same": len(common) - n,
        "sign_test_p": float(binomtest(len(earlier), n).pvalue) if n else 1.0,
    }


def run_sweep(args: argparse.Namespace) -> float:
    """Run the sweep with ``mcpilco sweep``; returns the peak RSS (MB) of its largest child."""
    cmd = [
        sys.executable,
        "-c",
        "from mcpilco.cli import main; main()",
        "sweep",
        args.preset,
        "--seeds",
        str(args.seeds),
        "--first-seed",
        str(args.first_seed),
        "--workers",
        str(args.workers),
        "--out",
        args.out,
        "-q",
    ]
    for s in args.set:
        cmd += ["--set", s]
    subprocess.run(cmd, check=True, env=os.environ.copy())
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # kB on Linux


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--label", required=True)
    ap.add_argument(
        "--collect",
        metavar="SOURCE",
        type=Path,
        action="append",
        help="summarise the finished runs of a sweep folder or a study record (runs nothing; "
        "repeated: their runs together)",
    )
    ap.add_argument("--preset", default="cartpole")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", help="sweep directory of run mode")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    ap.add_argument("--json", default=str(OUT), help="results file (default: %(default)s)")
    ap.add_argument(
        "--pair-with",
        metavar="LABEL",
        action="append",
        help="compare per seed with this entry (repeated: with their seeds together)",
    )
    args = ap.parse_args()
    if args.collect:
        entry = collect(args.collect, args.label)
    else:
        if not args.out:
            raise SystemExit("--out: run mode needs a sweep directory")
        rss = run_sweep(args)
        entry = collect([Path(args.out)], args.label, peak_rss_mb=rss)
        entry["set"] = args.set
    if args.pair_with:
        known = {e["label"]: e for e in read_results(Path(args.json))["results"]}
        missing = [k for k in args.pair_with if k not in known]
        if missing:
            raise SystemExit(f"--pair-with: no entry labelled {missing[0]!r} in {args.json}")
        entry["paired"] = paired(entry, [known[k] for k in args.pair_with])
    write_labelled(Path(args.json), entry)
    show = ("seeds", "median_run_s", "median_first_success_s", "solved_by_trial", "median_steps")
    show += ("paired",) * bool(args.pair_with)
    print(json.dumps({k: entry[k] for k in ("label", *show)}, indent=1))


if __name__ == "__main__":
    main()
