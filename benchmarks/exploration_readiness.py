"""Model readiness after the exploration trial (issue 53): is the first model any closer to the
swing-up with another exploration signal?

    python benchmarks/exploration_readiness.py --seeds 0 1 2 3 [--variants random ...]

For each seed and exploration variant it runs the exploration trial of the `cartpole` preset,
fits the trial-1 model on its data and rolls out, on that model, the final (successful)
policies of the 20 recorded `cartpole` runs (50 particles each, no dropout): ``readiness`` is
the mean fraction of particles that succeed, ``oracle_cost_median`` the median predicted cost
of those policies (their real cost is about 7.7). The recorded runs come back from git
history: ``git archive f78401c benchmarks/results/runs/cartpole | tar -x``. Results:
``benchmarks/results/exploration_readiness.json``.
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from common import commit, machine, write_results
from mcpilco import config
from mcpilco.algorithms import make_algorithm
from mcpilco.runs import RunDir

torch.set_num_threads(1)
HERE = Path(__file__).resolve().parent
OLD = HERE / "results/runs/cartpole"
variants = {
    "random": {},
    "sinusoids": {"exploration": "sinusoids", "exploration_params": {"amplitude": 10.0}},
    "sinusoids-per-sine": {
        "exploration": "sinusoids",
        "exploration_params": {
            "amplitude": 10.0,
            "per_sine": True,
            "num_sines": 3,
            "f_min": 0.3,
            "f_max": 1.5,
        },
    },
}
ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
ap.add_argument("--variants", nargs="+", choices=list(variants), default=list(variants))
ap.add_argument("--runs", type=Path, default=OLD, help="recorded cartpole sweep folder")
args = ap.parse_args()
seeds, names, OLD = args.seeds, args.variants, args.runs
oracles = [
    torch.load(OLD / f"seed_{s:03d}/trial_005/policy.pt", weights_only=False) for s in range(20)
]
out = []
for seed in seeds:
    for name in names:
        t0 = time.perf_counter()
        cfg = config.load("cartpole", {"seed": seed, **variants[name]})
        with tempfile.TemporaryDirectory() as d:
            run = RunDir.create(Path(d) / "r", config.to_toml(cfg))
            algo = make_algorithm(cfg, run)
            algo._explore(0)
            true = run.read_npz("trial_000/data.npz")["true_states"]
            algo._fit_model(1)
            fr, pc = [], []
            g = torch.Generator().manual_seed(seed)
            for sd in oracles:
                algo.policy.load_state_dict(sd)
                algo.policy.eval()
                with torch.no_grad():
                    x0 = algo.initial.sample(50, g, dtype=algo.dtype)
                    st = algo.particle_rollout(algo.model, algo.policy, x0, cfg.episode_steps, g)[
                        0
                    ].numpy()
                pc.append(float(algo.cost_fn(torch.as_tensor(st)).mean(1).sum()))
                fr.append(np.mean([algo.success(st[:, i], cfg.system.dt) for i in range(50)]))
        row = {
            "seed": seed,
            "variant": name,
            "readiness": float(np.mean(fr)),
            "oracle_cost_median": float(np.median(pc)),
            "oracles_ready": int(sum(f >= 0.5 for f in fr)),
            "max_abs_theta": float(np.abs(true[:, 1]).max()),
            "max_abs_p": float(np.abs(true[:, 0]).max()),
            "s": time.perf_counter() - t0,
        }
        print(json.dumps(row), flush=True)
        out.append(row)
write_results(
    HERE / "results/exploration_readiness.json",
    {"commit": commit(), "machine": machine(), "variants": variants, "rows": out},
)
