"""Figures drawn only from what a run wrote to its directory."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from mcpilco.runs import (
    TRACE,
    RunDir,
    atomic_write_bytes,
    data_file,
    particles_file,
    read_jsonl,
    trial_dir,
)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: Path, dpi: int) -> None:
    """Lay ``fig`` out, write it as a PNG atomically (a run killed while drawing leaves no
    half-written figure) and close it."""
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    atomic_write_bytes(path, buf.getvalue())
    plt.close(fig)


def _spec_names(run: RunDir) -> list[str]:
    import tomllib

    from mcpilco.systems import build_system

    s = tomllib.loads(run.config_path.read_text())["system"]
    return list(
        build_system(
            s["name"], s["dt"], s["u_max"], s["noise_std"], s["params"], s.get("layout")
        ).spec.names
    )


def _save_cost_per_trial(plt, real: list[dict], path: Path) -> None:
    """The real cumulative cost of each real trial (``real``: its metrics rows), a star where
    the trial succeeded."""
    fig, ax = plt.subplots(figsize=(5, 3.2))
    trials = [r["trial"] for r in real]
    ax.plot(trials, [r["cost"] for r in real], "o-", color="C0")
    for r in real:
        if r.get("success"):
            ax.plot(r["trial"], r["cost"], "*", color="C2", markersize=14)
    ax.set_xlabel("trial (0 = exploration)")
    ax.set_ylabel("cumulative cost")
    ax.set_title("real cost per trial (star: success)")
    ax.set_xticks(trials)
    _save(plt, fig, path, dpi=100)


def _save_optim_trace(plt, run: RunDir, traced: list[int], path: Path) -> None:
    """The predicted cost J per optimisation step, one line per trial in ``traced``."""
    fig, ax = plt.subplots(figsize=(6, 3.2))
    for k in traced:
        trace = read_jsonl(run.trial_path(k, TRACE))
        ax.plot([e["cost"] for e in trace], label=f"trial {k}", lw=1)
    ax.set_xlabel("optimisation step")
    ax.set_ylabel("predicted cost J")
    ax.legend(fontsize=8)
    _save(plt, fig, path, dpi=100)


def _save_particles(plt, run: RunDir, k: int, executed: bool, names: list[str], path: Path) -> None:
    """Trial ``k``'s predicted particles, one panel per state, with the real trajectory over
    them when the trial was ``executed``."""
    part = run.read_npz(particles_file(k))["states"]  # [T+1, P, dx]
    real_states = None
    if executed:
        real_states = run.read_npz(data_file(k))["true_states"]
    dx = part.shape[-1]
    fig, axes = plt.subplots(dx, 1, figsize=(6, 1.8 * dx), sharex=True)
    axes = np.atleast_1d(axes)
    t = np.arange(part.shape[0])
    for i, ax in enumerate(axes):
        ax.plot(t, part[:, :, i], color="C0", alpha=0.15, lw=0.8)
        if real_states is not None:
            ax.plot(t, real_states[:, i], color="C3", lw=1.8, label="real")
        ax.set_ylabel(names[i] if i < len(names) else f"x{i}")
    axes[0].set_title(f"trial {k}: predicted particles (blue) and real trajectory (red)")
    axes[-1].set_xlabel("time step")
    _save(plt, fig, path, dpi=90)


def save_run_figures(run_dir: Path) -> list[Path]:
    """Write ``figures/cost_per_trial.png``, ``figures/optim_trace.png`` and one
    ``figures/particles_trial_KKK.png`` per optimised trial. Returns the paths written."""
    plt = _plt()
    run = RunDir.open(run_dir)
    figdir = run.figures_dir
    figdir.mkdir(exist_ok=True)
    metrics = run.metrics()
    written: list[Path] = []

    real = [r for r in metrics if r["phase"] in ("explore", "execute")]
    if real:
        written.append(figdir / "cost_per_trial.png")
        _save_cost_per_trial(plt, real, written[-1])

    policy_trials = sorted(r["trial"] for r in metrics if r["phase"] == "policy")
    traced = [k for k in policy_trials if run.trial_path(k, TRACE).is_file()]
    if traced:  # traces are written with optim.save_trace only
        written.append(figdir / "optim_trace.png")
        _save_optim_trace(plt, run, traced, written[-1])

    names = _spec_names(run) if policy_trials else []
    executed = {r["trial"] for r in metrics if r["phase"] == "execute"}
    for k in policy_trials:
        written.append(figdir / f"particles_{trial_dir(k)}.png")
        _save_particles(plt, run, k, k in executed, names, written[-1])
    return written
