"""Shared set-up for the benchmarks: a preset's model with a chosen number of kept points, the
sweeps of a comparison restricted to its seeds (from sweep folders or study records)."""

from __future__ import annotations

import json
import subprocess
import time
from collections import Counter
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mcpilco import config
from mcpilco.algorithms.mcpilco import MCPILCO
from mcpilco.experiments import report
from mcpilco.experiments.sweep import seed_dir
from mcpilco.policies.exploration import RandomPolicy
from mcpilco.runs import RunDir, atomic_write_bytes, host_description
from mcpilco.systems import run_episode
from mcpilco.systems.cartpole import angular_distance


def machine() -> str:
    """The machine without its thread setting (the benchmarks record their threads apart)."""
    return host_description(threads=False)


def commit() -> str:
    try:
        return subprocess.check_output(["git", "rev-parse", "--short", "HEAD"], text=True).strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def seed_sweeps(dirs: dict[str, Path], seeds: Iterable[int]) -> list[report.Sweep] | None:
    """The sweeps in ``dirs`` (label: sweep folder or record file) with only the runs of
    ``seeds``; None while a folder is missing or holds no runs."""
    names = {seed_dir(Path(), s).name for s in seeds}
    sweeps = []
    for label, path in dirs.items():
        try:
            sw = report.load_sweep(path, label)
        except (FileNotFoundError, ValueError):
            return None
        sw.runs = [r for r in sw.runs if r.name in names]
        sweeps.append(sw)
    return sweeps


def hosts(sweep: report.Sweep) -> str:
    """Where the phases of a sweep's runs were computed: each host with its number of runs
    (a run resumed elsewhere counts for both)."""
    count: Counter[str] = Counter()
    for r in sweep.runs:
        count.update({m.get("host", "not recorded") for m in r.rows if m["phase"] != "explore"})
    return "; ".join(f"{h} ({n} runs)" for h, n in sorted(count.items()))


def read_results(path: Path) -> dict[str, Any]:
    """A benchmark's results file (``{"results": [...]}`` and any other keys), empty if new."""
    return json.loads(path.read_text()) if path.exists() else {"results": []}


def copy_run_file(src: RunDir, dst: RunDir, rel: str, as_rel: str | None = None) -> None:
    """Copy a recorded file of run ``src`` into run ``dst`` byte for byte, its checksum
    verified (as ``as_rel``, default the same name)."""
    src.verify(rel)
    dst.write_bytes(as_rel or rel, (src.path / rel).read_bytes())


def predicted_success(algo: Any, trial: int, particles: int = 100) -> float:
    """Fraction of ``particles`` model rollouts (no dropout; initial states and noise from
    the seed ``trial``) of a loop's loaded policy on its loaded model that succeed."""
    algo.policy.eval()
    g = torch.Generator().manual_seed(trial)
    with torch.no_grad():
        x0 = algo.initial.sample(particles, g, dtype=algo.dtype)
        states = algo.particle_rollout(algo.model, algo.policy, x0, algo.cfg.episode_steps, g)[0]
    x = states.double().numpy()
    dt = algo.cfg.system.dt
    return sum(bool(algo.success(x[:, i], dt)) for i in range(particles)) / particles


def final_second(states: np.ndarray, dt: float, last_seconds: float = 1.0) -> tuple[float, float]:
    """Largest pole angle from upright (rad) and cart offset (m) of a cart-pole trajectory
    ``[T+1, dx]`` (``[p, theta, ...]``) over its final ``last_seconds``."""
    tail = states[-(round(last_seconds / dt) + 1) :]
    return float(angular_distance(tail[:, 1], np.pi).max()), float(np.abs(tail[:, 0]).max())


def write_results(path: Path, data: dict[str, Any]) -> None:
    atomic_write_bytes(path, (json.dumps(data, indent=1) + "\n").encode())


def write_labelled(path: Path, entry: dict[str, Any]) -> None:
    """Put ``entry`` into the results file's ``results`` list in place of the one with its
    ``label``."""
    data = read_results(path)
    data["results"] = [r for r in data["results"] if r["label"] != entry["label"]] + [entry]
    write_results(path, data)


def git_commit_of(path: Path) -> str | None:
    """The commit that last changed ``path/metrics.jsonl`` in git (None: not committed)."""
    try:
        out = subprocess.check_output(
            ["git", "log", "-1", "--format=%h", "--", "metrics.jsonl"],
            cwd=path,
            text=True,
            stderr=subprocess.DEVNULL,
        ).strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return out or None


def gemm_rate(dtype: torch.dtype, n: int = 512, repeats: int = 20) -> float:
    """Measured FLOP/s of an n x n matmul in ``dtype`` on the current thread setting."""
    a = torch.randn(n, n, dtype=dtype)
    b = torch.randn(n, n, dtype=dtype)
    for _ in range(3):
        a @ b
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t)
    return 2 * n**3 / float(np.median(times))


def model_setup(
    n_points: int,
    dtype: torch.dtype,
    tmp: str,
    seed: int = 0,
    fit_iterations: int = 100,
    preset: str = "cartpole-paper",
):
    """An MCPILCO object on ``preset`` (default the paper's cart-pole, 400 particles) whose
    model keeps exactly ``n_points`` points per GP (random-input data of its system, SoD off,
    hyper-parameters fitted briefly)."""
    cfg = config.load(
        preset,
        {
            "dtype": {torch.float32: "float32", torch.float64: "float64"}[dtype],
            "model": {"sod": False, "fit_iterations": fit_iterations},
        },
    )
    algo = MCPILCO(cfg, RunDir.create(tmp, config.to_toml(cfg)))
    rng = np.random.default_rng(seed)
    episodes = -(-n_points // cfg.episode_steps)
    trajs = [
        run_episode(algo.system, RandomPolicy(algo.system.u_max, rng), cfg.episode_steps, rng)
        for _ in range(episodes)
    ]
    data = [(t.states, t.inputs) for t in trajs]
    excess = episodes * cfg.episode_steps - n_points
    if excess:
        s, u = data[-1]
        data[-1] = (s[: len(u) - excess + 1], u[: len(u) - excess])
    algo.model.fit(data)
    assert algo.model.num_points == [n_points] * algo.model.num_outputs
    return algo
