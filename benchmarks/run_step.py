"""Seconds per policy-optimisation step on a model a run saved, compiled kernel against the torch
path, interleaved in one process.

    python benchmarks/run_step.py RUN_DIR --trial K [--repeats 12] [--label LABEL]

It loads the run's config and ``trial_K/model.pt``, draws ``optim.particles`` initial particles
and times, ``--repeats`` times in turn for ``optim.kernel = "auto"`` and ``"torch"``, one step of
the run's own particle rollout (MC-PILCO4PMS's measurement chain where the run has one) with
dropout 0.25, its expected cost and the backward (the Adam update itself is left out: it is the
same for both). The first two repeats of each are dropped (compilation, caches); the medians and
their ratio go to ``benchmarks/results/run_step.json`` (list ``results``, keyed by ``--label``).
Where the kernel does not apply both columns are the torch path's.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch

from common import commit, machine, write_labelled
from mcpilco import config
from mcpilco.algorithms import make_algorithm
from mcpilco.optimize import expected_cost
from mcpilco.runs import RunDir, model_file

OUT = Path(__file__).resolve().parent / "results/run_step.json"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--trial", type=int, required=True)
    ap.add_argument("--repeats", type=int, default=12)
    ap.add_argument("--label")
    args = ap.parse_args()
    torch.set_num_threads(1)
    src = RunDir.open(args.run)
    cfg = config.load(args.run / "config.toml")
    times: dict[str, list[float]] = {"auto": [], "torch": []}
    nodes: dict[str, str] = {}
    with tempfile.TemporaryDirectory() as tmp:
        algo = make_algorithm(cfg, RunDir.create(Path(tmp) / "run", config.to_toml(cfg)))
        algo.model.load_state_dict(src.read_torch(model_file(args.trial)))
        x0 = algo.initial.sample(
            cfg.optim.particles, torch.Generator().manual_seed(0), dtype=algo.dtype
        )
        rollout = algo.chain.rollout
        for rep in range(args.repeats):
            for kernel in times:
                g = torch.Generator().manual_seed(rep)
                t0 = time.perf_counter()
                states, inputs = rollout(
                    algo.model, algo.policy, x0, cfg.episode_steps, g, dropout=0.25, kernel=kernel
                )
                expected_cost(states, algo.cost_fn, inputs).backward()
                times[kernel].append(time.perf_counter() - t0)
                nodes[kernel] = states.grad_fn.name()
                algo.policy.zero_grad()
    med = {k: statistics.median(v[2:]) for k, v in times.items()}
    entry = {
        "label": args.label or f"{cfg.name} trial {args.trial}",
        "run": str(args.run),
        "trial": args.trial,
        "preset": cfg.name,
        "dtype": cfg.dtype,
        "particles": cfg.optim.particles,
        "steps": cfg.episode_steps,
        "s_per_step": med,
        "torch_over_kernel": med["torch"] / med["auto"],
        "nodes": nodes,
        "repeats": args.repeats,
        "threads": 1,
        "machine": machine(),
        "commit": commit(),
    }
    write_labelled(OUT, entry)
    print(entry)


if __name__ == "__main__":
    main()
