"""Where a trial's model puts the cart at the end, for the policy that then ran (MC-PILCO4PMS).

    python benchmarks/pms_cart_bias.py benchmarks/results/runs/cartpole-pms --trial 5 \
        --seeds 6 7 9 [--variant NAME FIELD=VALUE ...]

For each seed it takes the policy of ``--trial`` and rolls it out as 400 particles (no dropout)
through (a) the model the run saved for that trial and (b) a model refitted now, by the current
code, on the same data (the trials before it, as the loop fits it: warm-started from the
previous trial's model), with the run's config changed by each ``--variant``'s settings. It
reports the particles' mean cart position over the final second, its spread over particles, the
cart of the mean rollout (no sampling) and, beside them, where the system's cart was over that
second when the policy ran. A model whose particles centre the cart where the system's sits
off centre has a bias the policy search cannot see. Rows go to
``benchmarks/results/pms_cart_bias.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

import torch

from common import commit, copy_run_file, machine, write_results
from mcpilco import config
from mcpilco.algorithms import make_algorithm
from mcpilco.cli import _overrides
from mcpilco.runs import RunDir, data_file, model_file, policy_file

HERE = Path(__file__).resolve().parent


def cart_end(run_path: Path, trial: int, sets: list[str] | None, scratch: Path) -> dict[str, Any]:
    """The cart over the final second in the model of ``trial``: the saved one (``sets`` None)
    or one refitted with ``sets``."""
    src = RunDir.open(run_path)
    cfg = config.load(run_path / "config.toml", _overrides(argparse.Namespace(set=sets or [])))
    run = RunDir.create(scratch / f"{run_path.name}_{len(list(scratch.iterdir()))}",
                        config.to_toml(cfg))  # fmt: skip
    for rel in [data_file(j) for j in range(trial)] + [policy_file(trial), model_file(trial - 1)]:
        copy_run_file(src, run, rel)
    algo = make_algorithm(cfg, run)
    if sets is None:
        copy_run_file(src, run, model_file(trial))
        algo.load_model(trial)
    else:
        algo._fit_model(trial)
    algo.load_policy(trial)
    algo.policy.eval()
    window = round(1.0 / cfg.system.dt) + 1
    rollouts = []
    for particles, sample in ((400, True), (1, False)):
        g = torch.Generator().manual_seed(trial)
        with torch.no_grad():
            x0 = algo.initial.sample(particles, g, dtype=algo.dtype)
            out = algo.particle_rollout(algo.model, algo.policy, x0, cfg.episode_steps, g,
                                        sample=sample)  # fmt: skip
        rollouts.append(out[0][-window:, :, 0].double())
    cart = rollouts[0].mean(0)  # [particles]
    return {
        "particles_cart_mean": round(float(cart.mean()), 3),
        "particles_cart_spread": round(float(cart.std()), 3),
        "mean_rollout_cart": round(float(rollouts[1].mean()), 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep", type=Path)
    ap.add_argument("--trial", type=int, required=True)
    ap.add_argument("--seeds", type=int, nargs="+", required=True)
    ap.add_argument("--variant", nargs="+", action="append", default=[], metavar="NAME [SET]")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "pms_cart_bias.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    variants: dict[str, list[str] | None] = {"saved model": None, "refitted": []}
    variants.update({v[0]: v[1:] for v in args.variant})
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            run_path = args.sweep / f"seed_{seed:03d}"
            real = RunDir.open(run_path).read_npz(data_file(args.trial))["true_states"]
            cfg = config.load(run_path / "config.toml")
            tail = real[-(round(1.0 / cfg.system.dt) + 1) :, 0]
            row: dict[str, Any] = {"seed": seed, "trial": args.trial,
                                   "system_cart_mean": round(float(tail.mean()), 3)}  # fmt: skip
            for name, sets in variants.items():
                row[name] = {"set": sets, **cart_end(run_path, args.trial, sets, Path(tmp))}
            rows.append(row)
            print(row, flush=True)
    write_results(args.out, {
        "benchmark": "pms_cart_bias", "sweep": str(args.sweep), "machine": machine(),
        "commit": commit(), "rows": rows,
    })  # fmt: skip


if __name__ == "__main__":
    main()
