"""The ``mcpilco`` command line. It owns progress bars, tables and figures."""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from mcpilco import config as config_mod
from mcpilco.config import ExperimentConfig
from mcpilco.errors import ConfigError, RunFailure

log = logging.getLogger("mcpilco")


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    o: dict[str, Any] = {}
    for name in ("seed", "trials", "device", "dtype", "threads", "processes"):
        v = getattr(args, name, None)
        if v is not None:
            o[name] = v
    if getattr(args, "particles", None) is not None:
        o.setdefault("optim", {})["particles"] = args.particles
    whole: set[str] = set()  # fields set as a whole table by --set
    for item in getattr(args, "set", None) or []:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ConfigError(f"--set {item!r}: expected FIELD=VALUE, e.g. optim.lr=0.005")
        import tomllib

        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        d = o
        parts = key.split(".")
        for i, p in enumerate(parts[:-1]):
            d = d.setdefault(p, {})
            prefix = ".".join(parts[: i + 1])
            if not isinstance(d, dict):
                raise ConfigError(
                    f"--set {item!r}: {prefix!r} is already set to a value, not a table"
                )
            if prefix in whole:
                raise ConfigError(
                    f"--set {item!r}: {prefix!r} is already set as a whole table (by an earlier "
                    "option); set it either whole or field by field"
                )
        if parts[-1] in d:  # two values for one field: which one was meant is not known
            what = (
                "is already set field by field"
                if isinstance(d[parts[-1]], dict) and key not in whole
                else "is already set"
            )
            raise ConfigError(
                f"--set {item!r}: {key!r} {what} (by an earlier option); give each field once"
            )
        d[parts[-1]] = value
        if isinstance(value, dict):
            whole.add(key)
    return o


def _source(args: argparse.Namespace) -> str | Path:
    """The preset name or the ``--config`` path (never both: which one was meant is unknown)."""
    if args.config and args.preset:
        raise ConfigError(
            f"preset {args.preset!r} and --config {args.config}: give one of them, not both"
        )
    if args.config:
        return Path(args.config)
    if args.preset is None:
        raise ConfigError(
            f"name a preset ({', '.join(config_mod.preset_names())}) or give --config FILE"
        )
    return config_mod.preset_path(args.preset)


def _load_config(args: argparse.Namespace) -> ExperimentConfig:
    return config_mod.load(_source(args), _overrides(args))


def _check_device(cfg: ExperimentConfig) -> None:
    import torch

    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device: {cfg.device!r} requested but no CUDA device is available")
    if cfg.device == "mps" and not torch.backends.mps.is_available():
        raise ConfigError("device: 'mps' requested but MPS is not available")


class _Progress:
    """Turns trial-loop events into tqdm bars."""

    def __init__(self, cfg: ExperimentConfig, quiet: bool) -> None:
        self.cfg = cfg
        self.quiet = quiet
        self.bar = None

    def __call__(self, kind: str, info: dict[str, Any]) -> None:
        if self.quiet:
            return
        from tqdm import tqdm

        if kind == "phase_start":
            phase = info["phase"]
            if phase == "policy":
                total = (
                    self.cfg.optim.max_steps_first
                    if info["trial"] == self.cfg.exploration_trials
                    else self.cfg.optim.max_steps
                )
                self.bar = tqdm(
                    total=total,
                    desc=f"trial {info['trial']} policy",
                    leave=False,
                    dynamic_ncols=True,
                )
            elif phase == "model":
                it = self.cfg.model.fit_iterations
                self.bar = tqdm(
                    total=it if self.cfg.model.fit_optimizer == "adam" else None,
                    desc=f"trial {info['trial']} model",
                    leave=False,
                    dynamic_ncols=True,
                )
        elif kind == "fit_step" and self.bar is not None:
            self.bar.update(1)
            if info["step"] % 10 == 0:
                self.bar.set_postfix(loss=f"{info['loss']:.3f}", refresh=False)
        elif kind == "optim_resume" and self.bar is not None:
            self.bar.update(info["step"])  # continued from the checkpoint
        elif kind == "optim_step" and self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(
                cost=f"{info['cost']:.3f}",
                lr=f"{info['lr']:.4f}",
                dropout=f"{info['dropout']:.3f}",
                refresh=False,
            )
        elif kind == "phase_end":
            if self.bar is not None:
                self.bar.close()
                self.bar = None
            tqdm.write("  " + _phase_line(info))


def _phase_line(r: dict[str, Any]) -> str:
    parts = [f"trial {r['trial']} {r['phase']}: {r['seconds']:.1f} s"]
    if r["phase"] in ("explore", "execute"):
        parts.append(f"cost {r['cost']:.2f}")
        if r.get("success") is not None:
            parts.append("success" if r["success"] else "no success")
    elif r["phase"] == "model":
        parts.append(f"{r['transitions']} transitions, kept {r['kept_points']}")
        if r.get("fit_points", r["transitions"]) < r["transitions"]:
            parts.append(f"fitted on {r['fit_points']}")
    elif r["phase"] == "policy":
        # no step taken (the starting policy passed the solved check): no step's cost; the
        # saved particles' estimate stands in for it
        cost = r["cost"] if r.get("cost") is not None else r.get("predicted_cost")
        shown = "-" if cost is None else f"{cost:.2f}"
        parts.append(f"{r['steps']} steps ({r['stop_reason']}), predicted cost {shown}")
    return ", ".join(parts)


def summary_rows(metrics: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per trial: real cost, success and the time of each phase."""
    by: dict[int, dict[str, Any]] = {}
    for r in metrics:
        row = by.setdefault(r["trial"], {"trial": r["trial"]})
        row[f"{r['phase']}_s"] = r["seconds"]
        if r["phase"] in ("explore", "execute"):
            row["cost"] = r["cost"]
            row["success"] = r.get("success")
        if r["phase"] == "policy":
            row["steps"] = r["steps"]
    return [by[k] for k in sorted(by)]


def format_table(rows: list[dict[str, Any]]) -> str:
    head = ["trial", "cost", "success", "model s", "policy s", "steps", "run s"]
    lines = [" | ".join(f"{h:>8}" for h in head)]
    lines.append("-" * len(lines[0]))
    for r in rows:
        run_s = r.get("explore_s", r.get("execute_s"))

        def f(v, fmt):
            return f"{v:{fmt}}" if v is not None else "-"

        cells = [
            str(r["trial"]),
            f(r.get("cost"), ".2f"),
            {True: "yes", False: "no", None: "-"}[r.get("success")],
            f(r.get("model_s"), ".1f"),
            f(r.get("policy_s"), ".1f"),
            f(r.get("steps"), "d"),
            f(run_s, ".2f"),
        ]
        lines.append(" | ".join(f"{c:>8}" for c in cells))
    return "\n".join(lines)


def _finish_run(run_dir: Path, metrics: list[dict[str, Any]], quiet: bool) -> None:
    from mcpilco.experiments.plots import save_run_figures

    if not quiet:
        print(format_table(summary_rows(metrics)))
    figs = save_run_figures(run_dir)
    if not quiet:
        print(f"run directory: {run_dir}")
        print(f"figures: {', '.join(str(p.relative_to(run_dir)) for p in figs)}")


def _default_out(cfg: ExperimentConfig) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path("runs") / f"{cfg.name}-seed{cfg.seed}-{stamp}"
    out, k = base, 1
    while out.exists():
        out = base.with_name(f"{base.name}-{k}")
        k += 1
    return out


def cmd_run(args: argparse.Namespace) -> int:
    from mcpilco.algorithms import make_algorithm
    from mcpilco.layout import prepare
    from mcpilco.runs import CHECKSUMS, CONFIG, LOCK_NAME, RunDir

    cfg = _load_config(args)
    _check_device(cfg)
    cfg = prepare(cfg)  # checked against the system; what the run uses goes to config.toml
    out = Path(args.out) if args.out else _default_out(cfg)
    created = not out.exists()
    # The lock is taken before anything in the folder is touched and kept until the run ends.
    run = RunDir.create(out, config_mod.to_toml(cfg), keep_lock=True)
    try:
        try:
            algo = make_algorithm(cfg, run, _Progress(cfg, args.quiet))
            algo.check_memory()
        except Exception:
            # The config was refused by a component: leave no run directory behind.
            for name in (CONFIG, CHECKSUMS):
                (out / name).unlink(missing_ok=True)
            run.release()
            (out / LOCK_NAME).unlink(missing_ok=True)
            if created and not any(out.iterdir()):
                out.rmdir()
            raise
        metrics = algo.run()
    finally:
        run.release()
    _finish_run(out, metrics, args.quiet)
    return 0


def cmd_resume(args: argparse.Namespace) -> int:
    from mcpilco.algorithms import make_algorithm
    from mcpilco.experiments import sweep as sweep_mod
    from mcpilco.runs import RunDir, is_run

    path = Path(args.run_dir)
    if (path / sweep_mod.SWEEP_TOML).is_file() and not is_run(path):
        _check_device(config_mod.load(path / sweep_mod.SWEEP_TOML))
        progress = _SweepProgress(args.quiet)
        try:
            results = sweep_mod.resume_sweep(
                path, trials=args.trials, workers=args.workers or 1, events=progress
            )
        finally:
            progress.close()
        return _sweep_summary(path, results, args.quiet)
    if args.workers is not None:
        raise ConfigError(
            f"--workers {args.workers}: {path} is a run, not a sweep directory; one run is "
            "resumed by one process"
        )
    run = RunDir.open(path)
    cfg = config_mod.load(run.config_path)
    _check_device(cfg)
    if args.trials is not None:
        cfg = sweep_mod.raise_trials(run, cfg, args.trials)
    metrics = make_algorithm(cfg, run, _Progress(cfg, args.quiet)).run()
    _finish_run(run.path, metrics, args.quiet)
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from mcpilco.evaluate import evaluate_run

    bar = None
    if not args.json and not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=args.episodes, desc="episodes", unit="ep", leave=False, dynamic_ncols=True)
    try:
        res = evaluate_run(
            Path(args.run_dir),
            episodes=args.episodes,
            seed=args.seed,
            trial=args.trial,
            progress=None if bar is None else (lambda k: bar.update(1)),
        )
    finally:
        if bar is not None:
            bar.close()
    if args.json:
        print(json.dumps(res))
    else:
        rate = res["success_rate"]
        success = (
            f"success rate {rate:.2f}"
            if rate is not None
            else "no success criterion defined (success = 'none')"
        )
        print(
            f"policy of trial {res['trial']}: {res['episodes']} episodes, {success}, "
            f"mean cost {res['mean_cost']:.2f}"
        )
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from mcpilco.evaluate import export_run

    paths = export_run(
        Path(args.run_dir), out=Path(args.out) if args.out else None, trial=args.trial
    )
    for p in paths:
        print(p)
    return 0


class _SweepProgress:
    """One tqdm bar over seeds with a live count of successes."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.bar = None
        self.successes = 0
        self.failed = 0

    def __call__(self, kind: str, info: dict[str, Any]) -> None:
        if self.quiet:
            return
        from tqdm import tqdm

        if kind == "sweep_start":
            self.bar = tqdm(total=len(info["seeds"]), desc="seeds", unit="seed", dynamic_ncols=True)
        elif kind == "seed_end" and self.bar is not None:
            r = info["result"]
            self.successes += r.succeeded
            self.failed += r.status == "failed"
            self.bar.update(1)
            post = {"success": self.successes}
            if self.failed:
                post["failed"] = self.failed
            self.bar.set_postfix(post)
            if r.status == "failed":
                tqdm.write(f"  seed {r.seed} failed: {r.error}")
            elif r.status == "busy":
                tqdm.write(f"  seed {r.seed} left to the process writing it ({r.error})")
            elif r.status == "done":
                solved = f"solved by trial {r.solved_by}" if r.solved_by is not None else "unsolved"
                tqdm.write(f"  seed {r.seed}: {solved}, last trial cost {r.cost[-1]:.2f}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def cmd_sweep(args: argparse.Namespace) -> int:
    from mcpilco.experiments import sweep as sweep_mod

    source = _source(args)
    if any(item.partition("=")[0].strip() == "seed" for item in args.set or []):
        raise ConfigError(
            "--set seed: a sweep sets the seed of each run; choose them with --first-seed and "
            "--seeds"
        )
    cfg = config_mod.load(source, _overrides(args))
    _check_device(cfg)
    out = Path(args.out) if args.out else Path("runs") / f"sweep-{cfg.name}"
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    progress = _SweepProgress(args.quiet)
    try:
        results = sweep_mod.sweep(
            source,
            seeds,
            out,
            overrides=_overrides(args),
            workers=args.workers,
            ray=args.ray,
            events=progress,
        )
    finally:
        progress.close()
    return _sweep_summary(out, results, args.quiet)


SUCCESS_MARK = {True: "S", False: ".", None: "-"}
"""A trial's success in ``mcpilco status``: succeeded, failed, not judged (no criterion)."""


def _rate(v: float | None) -> str:
    """A success rate of a sweep summary; ``n/a`` where no seed was judged."""
    return "n/a" if v is None else f"{v:.2f}"


def _sweep_summary(out: Path, results: list[Any], quiet: bool) -> int:
    """Print a finished sweep's success rates and its failed seeds; the exit code."""
    from mcpilco.experiments import sweep as sweep_mod

    s = sweep_mod.summarise(results)
    failed = [r for r in results if r.status == "failed"]
    if not quiet:
        print(f"sweep directory: {out}")
        print(f"seeds succeeded: {s.get('successes', 0)} of {len(results)}")
        if s["success_rate_per_trial"]:
            rates = " ".join(_rate(v) for v in s["success_rate_per_trial"])
            solved = " ".join(_rate(v) for v in s["solved_by_trial_rate"])
            print(f"success rate per trial: {rates}")
            print(f"solved by trial k:      {solved}")
    for r in failed:
        print(
            f"mcpilco: seed {r.seed} failed: {r.error} (see {sweep_mod.seed_dir(out, r.seed)}/"
            f"{sweep_mod.ERROR_TXT})",
            file=sys.stderr,
        )
    busy = [r.seed for r in results if r.status == "busy"]
    if busy and not quiet:
        print(
            f"seeds left to the processes writing them (not counted above): "
            f"{', '.join(map(str, busy))}; 'mcpilco status {out}' shows where they stand"
        )
    return 1 if failed else 0


def cmd_report(args: argparse.Namespace) -> int:
    from mcpilco.experiments.report import write_report

    paths = write_report([Path(d) for d in args.dirs], Path(args.out), args.finished)
    for p in paths:
        print(p)
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    from mcpilco.experiments.record import load_sweep, write_record

    dirs = [Path(d) for d in args.dirs]
    labels = args.label or [d.name or str(d) for d in dirs]
    if len(labels) != len(dirs):
        raise ValueError(f"--label: {len(labels)} labels for {len(dirs)} folders")
    if len(set(labels)) < len(labels):
        raise ValueError("--label: two sweeps share a label; name them with --label")
    for d in dirs:
        if d.is_file():
            raise ValueError(f"{d}: a record reads run or sweep folders, not files")
    out = Path(args.out)
    if out.exists() and not args.force:
        raise FileExistsError(f"{out}: exists; give --force to replace it")
    sweeps = [load_sweep(d, lab) for d, lab in zip(dirs, labels)]
    write_record(sweeps, out)
    runs = sum(len(sw.runs) for sw in sweeps)
    print(f"{out}: {len(sweeps)} sweep{'s' * (len(sweeps) != 1)}, {runs} runs")
    return 0


def _clock(seconds: float) -> str:
    s = round(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def _next_phase(st: Any, now: float) -> str:
    """``trial K PHASE``, and for a running run how far the phase is (from its progress record:
    step and cost or loss, the steps in its checkpoint, minutes since it started) or, without
    one, minutes since the last phase finished; for a stopped run the step its checkpoint lets
    it resume at."""
    text = f"trial {st.next_phase[0]} {st.next_phase[1]}"
    p = st.progress
    if st.state not in ("running", "unfinished"):
        if p is not None and "checkpoint" in p:
            text += f" (resumes at step {p['checkpoint'] + 1})"
        elif st.checkpointed:  # e.g. a cloned run directory: the progress record is not in it
            text += " (resumes from its checkpoint)"
        return text
    if p is None:
        return text if st.updated is None else f"{text} ({(now - st.updated) / 60:.0f} min)"
    parts = []
    if "step" in p:
        of = f"/{st.max_steps}" if st.max_steps else ""
        parts.append(f"step {p['step'] + 1}{of}")
        for key in ("cost", "loss"):
            if isinstance(p.get(key), int | float):
                parts.append(f"{key} {p[key]:.4g}")
    if "checkpoint" in p:
        parts.append(f"checkpoint {p['checkpoint']}")
    parts.append(f"{(now - p['started']) / 60:.0f} min")
    return f"{text} ({', '.join(parts)})"


def _sweep_line(where: Path, sts: list) -> str:
    """A sweep's summary: counts by state, seeds asked for but not begun (or why
    ``seeds.json`` could not be read), the median time of a done run and, from it, about how
    much time of one worker the rest needs."""
    from mcpilco.experiments.sweep import asked_seeds

    count = {k: sum(st.state == k for st in sts) for k in ("done", "running", "stopped")}
    done_ok = sum(st.state == "done" and bool(st.success) and st.success[-1] for st in sts)
    other = len(sts) - sum(count.values())
    try:
        not_begun = len(set(asked_seeds(where)) - {st.seed for st in sts})
        unread = ""
    except ValueError as e:  # status only reads: it goes on without the seeds asked for
        not_begun, unread = 0, f"; {e}"
    line = (
        f"{where}: {len(sts)} run{'s' if len(sts) > 1 else ''}, {count['done']} done "
        f"({done_ok} with a successful last trial), {count['running']} running, "
        f"{count['stopped']} stopped"
        + (f", {other} failed or unfinished" if other else "")
        + (f", {not_begun} more seed{'s' if not_begun > 1 else ''} not begun" if not_begun else "")
        + unread
    )
    took = [st.seconds for st in sts if st.state == "done"]
    if not took:
        return line
    median = statistics.median(took)
    line += f"; a done run took {_clock(median)} (median)"
    rest = sum(max(median - st.seconds, 0.0) for st in sts if st.state != "done")
    left = not_begun * median + rest
    if left > 0:
        line += f", so the rest needs about {_clock(left)} of one worker"
    return line


def status_lines(dirs: list[Path], now: float | None = None) -> list[str]:
    """The table of ``mcpilco status``: one line per run, then one summary line per sweep."""
    from mcpilco.experiments.status import statuses

    now = time.time() if now is None else now
    head = ("run", "state", "trials", "success", "last cost", "solved", "next", "time")
    rows: list[tuple[str, ...]] = []
    sweeps: dict[Path, list] = {}
    for d in dirs:
        for st in statuses(d):
            if st.path == d:
                label = str(d)
            else:
                sweeps.setdefault(st.path.parent, []).append(st)
                label = str(st.path.relative_to(d.parent))
            state = st.state if st.writer is None else f"{st.state} (pid {st.writer})"
            nxt = "-" if st.next_phase is None else _next_phase(st, now)
            rows.append(
                (
                    label,
                    state,
                    f"{len(st.cost)}/{st.planned}",
                    "".join(SUCCESS_MARK[s] for s in st.success) or "-",
                    f"{st.cost[-1]:.2f}" if st.cost else "-",
                    "-" if st.solved_by is None else str(st.solved_by),
                    nxt,
                    _clock(st.seconds),
                )
            )
            notes = []  # lines under the run, in the state column
            if st.state == "failed":
                notes.append(f"error: {st.error}")
            if st.waiting_for is not None:
                notes.append(f"waiting for {st.waiting_for} (or .npz)")
            if st.refused is not None:
                notes.append(f"last file refused: {st.refused}")
            rows += [("", n, *[""] * (len(head) - 2)) for n in notes]
    sums = [_sweep_line(where, sts) for where, sts in sweeps.items()]
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(head, widths)).rstrip()]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    return lines + sums


def cmd_status(args: argparse.Namespace) -> int:
    dirs = [Path(d) for d in args.dirs]
    if args.json:
        from mcpilco.experiments.status import statuses

        print(json.dumps([st.to_dict() for d in dirs for st in statuses(d)], indent=1))
    else:
        print("\n".join(status_lines(dirs)))
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    from mcpilco.runs import RunDir, is_run

    out = Path(args.out)
    if is_run(out):
        if args.preset or args.config:
            raise ConfigError(
                f"{out}: already holds a run; to continue it give only --out {out} "
                "(no preset or --config)"
            )
        run = RunDir.open(out)  # the whole run verified
        cfg = config_mod.load(run.config_path)
    else:
        if args.replace is not None:
            raise ConfigError(f"--replace {args.replace}: {out} holds no run yet")
        from mcpilco.layout import prepare

        cfg = prepare(_load_config(args))
        _check_device(cfg)
        run = RunDir.create(out, config_mod.to_toml(cfg), keep_lock=True)
    try:
        return _serve(args, out, run, cfg)
    finally:
        run.release()  # a no-op unless this call created the run and kept its lock


def _serve(args: argparse.Namespace, out: Path, run: Any, cfg: ExperimentConfig) -> int:
    from mcpilco.runs import inbox_file
    from mcpilco.serve import make_served

    def events(kind: str, info: dict[str, Any]) -> None:
        if args.quiet:
            return
        if kind == "rejected":
            print(f"refused: {info['reason']}", file=sys.stderr)
        elif kind == "phase_start" and info["phase"] in ("explore", "execute"):
            print(f"trial {info['trial']}: waiting for {out / inbox_file(info['trial'], '.csv')}")
        elif kind == "phase_end":
            print("  " + _phase_line(info))

    algo = make_served(cfg, run, events, poll_s=args.poll, timeout_s=args.timeout)
    if args.replace is not None:
        aside = algo.replace_trial(args.replace)
        if not args.quiet:
            kept = f"; the file stored is kept as {aside}" if aside is not None else ""
            print(f"trial {args.replace}: stored data undone{kept}")
    try:
        metrics = algo.run()
    except TimeoutError as e:
        print(f"mcpilco: {e}", file=sys.stderr)
        return 3
    if not args.quiet:
        print(format_table(summary_rows(metrics)))
    return 0


def cmd_animate(args: argparse.Namespace) -> int:
    from mcpilco.experiments.animate import animate_run

    out = animate_run(Path(args.run_dir), args.trial, Path(args.out) if args.out else None)
    print(out)
    return 0


def _int_option(lo: int | None, hi: int | None = None, field: str | None = None):
    """An argparse type: an integer in ``lo .. hi`` (the range of config ``field`` when given),
    refused with argparse's message, which names the option."""
    if field is not None:
        lo_f, hi_f, _ = config_mod.RANGES[field]
        lo, hi = int(lo_f) if lo_f is not None else None, int(hi_f) if hi_f is not None else None

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            rng = f"{lo} .. {hi}" if hi is not None else f">= {lo}"
            raise argparse.ArgumentTypeError(f"{v} is out of range; must be {rng}")
        return v

    parse.__name__ = "integer"
    return parse


def _float_option(lo: float, hi: float | None = None):
    """An argparse type: a finite number in ``lo .. hi``."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if v != v or v in (float("inf"), float("-inf")):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        if v < lo or (hi is not None and v > hi):
            rng = f"{lo:g} .. {hi:g}" if hi is not None else f">= {lo:g}"
            raise argparse.ArgumentTypeError(f"{v:g} is out of range; must be {rng}")
        return v

    parse.__name__ = "number"
    return parse


MAX_EPISODES = 10000
"""The most episodes ``mcpilco eval`` runs in one call."""
MAX_TRIAL = 1100  # exploration_trials (<= 100) + trials (<= 1000)
MAX_WORKERS = 1024
MAX_SEEDS = 10000


def _config_arguments(p: argparse.ArgumentParser) -> None:
    """The options that choose and override a config, shared by ``run`` and ``sweep``."""
    p.add_argument("preset", nargs="?", help=f"one of: {', '.join(config_mod.preset_names())}")
    p.add_argument("--config", help="a TOML config file instead of a preset")
    p.add_argument(
        "--trials",
        type=_int_option(None, field="trials"),
        help="number of learning trials after exploration",
    )
    p.add_argument("--particles", type=_int_option(None, field="optim.particles"))
    p.add_argument(
        "--threads",
        type=_int_option(None, field="threads"),
        help="torch threads (per seed in a sweep; default 1)",
    )
    p.add_argument(
        "--processes",
        type=_int_option(None, field="processes"),
        help="processes sharing each policy optimisation step's particles (per seed in a "
        "sweep; default 1)",
    )
    p.add_argument(
        "--set",
        action="append",
        metavar="FIELD=VALUE",
        help="override any config field, e.g. --set optim.lr=0.005 (repeatable)",
    )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mcpilco",
        description="Data-efficient reinforcement learning with MC-PILCO.",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run a preset or a config file from scratch")
    _config_arguments(r)
    r.add_argument("--seed", type=_int_option(None, field="seed"))
    r.add_argument("--out", help="run directory (must not exist or be empty)")
    r.add_argument("--device", help="cpu or cuda")
    r.add_argument("--dtype", choices=["float32", "float64"])
    r.add_argument("-q", "--quiet", action="store_true", help="no progress bars or table")
    r.set_defaults(func=cmd_run)

    s = sub.add_parser(
        "resume", help="continue a run (or every seed of a sweep) from its last finished phase"
    )
    s.add_argument("run_dir", metavar="RUN_OR_SWEEP_DIR")
    s.add_argument(
        "--trials",
        type=_int_option(None, field="trials"),
        help="raise the number of learning trials to this (a finished run or sweep goes on)",
    )
    s.add_argument(
        "--workers",
        type=_int_option(1, MAX_WORKERS),
        help="parallel processes for a sweep (default 1; a sweep directory only)",
    )
    s.add_argument("-q", "--quiet", action="store_true")
    s.set_defaults(func=cmd_resume)

    e = sub.add_parser("eval", help="run the learned policy N times on the system")
    e.add_argument("run_dir")
    e.add_argument(
        "--episodes",
        type=_int_option(1, MAX_EPISODES),
        default=10,
        help=f"number of episodes (1 .. {MAX_EPISODES}, default 10)",
    )
    e.add_argument("--seed", type=_int_option(None, field="seed"), default=0)
    e.add_argument(
        "--trial", type=_int_option(0, MAX_TRIAL), help="policy of this trial (default: the last)"
    )
    e.add_argument("--json", action="store_true", help="print one JSON object")
    e.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    e.set_defaults(func=cmd_eval)

    x = sub.add_parser(
        "export", help="write the learned policy as numpy/JSON and a C header (policy.h)"
    )
    x.add_argument("run_dir")
    x.add_argument("--out", help="output folder (default: RUN_DIR/export)")
    x.add_argument(
        "--trial", type=_int_option(0, MAX_TRIAL), help="policy of this trial (default: the last)"
    )
    x.set_defaults(func=cmd_export)

    w = sub.add_parser("sweep", help="run one config over many seeds in parallel")
    _config_arguments(w)
    w.add_argument(
        "--seeds", type=_int_option(1, MAX_SEEDS), default=10, help="number of seeds (default 10)"
    )
    w.add_argument(
        "--first-seed",
        type=_int_option(None, field="seed"),
        default=0,
        help="seeds FIRST .. FIRST+N-1",
    )
    w.add_argument(
        "--workers",
        type=_int_option(1, MAX_WORKERS),
        default=1,
        help="parallel processes (default 1)",
    )
    w.add_argument("--out", help="sweep directory (default runs/sweep-NAME); resumed if it exists")
    w.add_argument(
        "--ray",
        metavar="ADDRESS|local",
        help="run one Ray task per seed on the cluster at ADDRESS (or a local Ray instance)",
    )
    w.add_argument("-q", "--quiet", action="store_true", help="no progress bar or summary")
    w.set_defaults(func=cmd_sweep)

    rc = sub.add_parser(
        "record",
        help="a compact study record (JSON lines) of sweep or run directories",
        description="Per run and trial: real and predicted cost, success, optimisation steps and "
        "stop reason, phase seconds, kept points, hosts, code version and config hash. "
        "'mcpilco report' reads records like sweep directories. See docs/experiments.md.",
    )
    rc.add_argument("dirs", nargs="+", metavar="DIR", help="sweep (seed_*/ runs) or run folders")
    rc.add_argument("-o", "--out", required=True, help="record file to write (.jsonl)")
    rc.add_argument("--label", nargs="+", help="one label per folder (default: folder names)")
    rc.add_argument("--force", action="store_true", help="replace an existing record file")
    rc.set_defaults(func=cmd_record)

    rp = sub.add_parser(
        "report", help="figures, tables and an HTML page from sweep directories or records"
    )
    rp.add_argument(
        "dirs",
        nargs="+",
        metavar="SOURCE",
        help="sweep directories (seed_*/ runs) or study records (mcpilco record)",
    )
    rp.add_argument("--out", required=True, help="output folder")
    rp.add_argument(
        "--finished",
        action="store_true",
        help="only runs that have run every planned trial (a sweep in progress otherwise "
        "mixes runs that stand at different trials)",
    )
    rp.set_defaults(func=cmd_report)

    st = sub.add_parser(
        "status",
        help="where runs and sweeps stand (reads their directories only)",
        description="One line per run: state (done, running, stopped, failed), trials finished, "
        "success per trial, last real cost, first successful trial, next phase, time spent.",
    )
    st.add_argument("dirs", nargs="+", metavar="DIR", help="run or sweep directories")
    st.add_argument("--json", action="store_true", help="print a JSON list instead")
    st.set_defaults(func=cmd_status)

    an = sub.add_parser("animate", help="GIF of the real trajectory of one trial")
    an.add_argument("run_dir")
    an.add_argument("--trial", type=_int_option(0, MAX_TRIAL), required=True)
    an.add_argument("--out", help="GIF file (default: RUN_DIR/figures/trial_KKK.gif)")
    an.set_defaults(func=cmd_animate)

    sv = sub.add_parser(
        "serve",
        help="run the trial loop against a real rig through RUN_DIR/outbox and RUN_DIR/inbox",
        description="Writes a request (and the policy) to RUN_DIR/outbox/ for every trial, waits "
        "for the rig's data in RUN_DIR/inbox/trial_NNN.csv|npz, validates and filters it, and "
        "continues. Run it again with only --out to resume. See docs/hardware.md.",
    )
    _config_arguments(sv)
    sv.add_argument("--seed", type=_int_option(None, field="seed"))
    sv.add_argument(
        "--out", required=True, help="run directory (created, or resumed if it holds one)"
    )
    sv.add_argument(
        "--poll",
        type=_float_option(0.01, 3600),
        default=0.5,
        help="seconds between inbox checks (0.01 .. 3600, default 0.5)",
    )
    sv.add_argument(
        "--timeout",
        type=_float_option(0),
        help="give up after this many seconds per trial (finite, >= 0)",
    )
    sv.add_argument(
        "--replace",
        type=_int_option(0, MAX_TRIAL),
        metavar="K",
        help="undo the stored data of trial K (the last stored one, e.g. a file stored by "
        "mistake) and wait for a new file for it",
    )
    sv.add_argument("-q", "--quiet", action="store_true")
    sv.set_defaults(func=cmd_serve)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return args.func(args)
    except ConfigError as e:
        print(f"mcpilco: config error: {e}", file=sys.stderr)
        return 2
    except (FileExistsError, FileNotFoundError, ValueError, ConnectionError) as e:
        print(f"mcpilco: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # disk full, read-only directory, ...: nothing was written half
        print(f"mcpilco: error: {e}", file=sys.stderr)
        return 1
    except RunFailure as e:
        print(f"mcpilco: run stopped: {e}; finished phases are kept", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("mcpilco: interrupted; continue with 'mcpilco resume RUN_DIR'", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
