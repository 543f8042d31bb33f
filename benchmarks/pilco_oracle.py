"""Does PILCO's policy search miss a better policy of its own objective?

    python benchmarks/pilco_oracle.py runs/native/sweep-pilco --oracle 3:13 --seeds 1 2 4 \
        --trials 3 6 9 12 15
    python benchmarks/pilco_oracle.py runs/native/sweep-pilco --oracle 3:13 --seeds 1 \
        --trials 6 --fresh 3 --target-std 0.01 0.15

For each failed seed of a ``cartpole-pilco-native`` sweep and each listed trial, the trial's
model (``trial_NNN/model.pt``) scores two policies by PILCO's own objective, the moment-matched
expected cost summed over the horizon (:meth:`mcpilco.algorithms.pilco.MomentLBFGS.expected_cost`):
the trial's own policy (where its L-BFGS ended) and an *oracle*, the policy of a seed that
solved the task (``--oracle SEED:TRIAL``). With each, 100 particles sampled through the same
model (no dropout) give the fraction the model predicts to succeed. An oracle with a lower
expected cost than the trial's own policy means the search stopped in a local optimum of its own
objective; a higher one, that the model or the moment matching disagree with the oracle.

``--fresh K`` also runs K L-BFGS starts from fresh policies of PILCO's initial kind
(``pilco.init = "initial"``) on each listed trial's model, for each ``--target-std`` (the
pseudo-targets' std as a fraction of ``u_max``; the preset's is 0.01), and reports where each
ended. Rows go to ``benchmarks/results/pilco_oracle.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from common import commit, copy_run_file, machine, predicted_success, write_results
from mcpilco import config
from mcpilco.algorithms import make_algorithm
from mcpilco.algorithms.pilco import MomentLBFGS
from mcpilco.runs import RunDir, trial_file

HERE = Path(__file__).resolve().parent


def loop_with(run_path: Path, trial: int, policy: tuple[Path, int], scratch: Path) -> Any:
    """The trial loop of ``run_path`` in a scratch run holding ``trial``'s model and the policy
    of ``policy = (run, trial)``, both loaded."""
    cfg = config.load(run_path / "config.toml")
    run = RunDir.create(scratch / f"{run_path.name}_{trial}_{policy[0].name}_{policy[1]}",
                        config.to_toml(cfg))  # fmt: skip
    algo = make_algorithm(cfg, run)
    copy_run_file(RunDir.open(run_path), run, trial_file(trial, "model.pt"))
    pol = trial_file(policy[1], "policy.pt")
    copy_run_file(RunDir.open(policy[0]), run, pol, trial_file(trial, "policy.pt"))
    algo.load_model(trial)
    algo.load_policy(trial)
    return algo


def score(algo: Any, trial: int) -> dict[str, float]:
    with torch.no_grad():
        cost = float(MomentLBFGS(algo).expected_cost())
    return {"expected_cost": round(cost, 3), "predicted_success": predicted_success(algo, trial)}


def fresh_starts(algo: Any, trial: int, starts: int, target_std: float, seed: int) -> list[dict]:
    """``starts`` L-BFGS starts from fresh PILCO initial policies on the loaded model."""
    algo.cfg.pilco.target_std = target_std
    search = MomentLBFGS(algo)
    g = torch.Generator().manual_seed(seed)
    rows = []
    for k in range(starts):
        algo.policy.train()
        search.fresh_policy(g)
        t0, trace = time.perf_counter(), []
        cost, failed = search._lbfgs(trial, k, trace)
        rows.append({"target_std": target_std, "start": k, "expected_cost": round(cost, 3),
                     "evaluations": len(trace), "failed_evaluations": failed,
                     "predicted_success": predicted_success(algo, trial),
                     "seconds": round(time.perf_counter() - t0, 1)})  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep", type=Path)
    ap.add_argument("--oracle", required=True, metavar="SEED:TRIAL")
    ap.add_argument("--seeds", type=int, nargs="+", required=True)
    ap.add_argument("--trials", type=int, nargs="+", required=True)
    ap.add_argument("--fresh", type=int, default=0, metavar="K")
    ap.add_argument("--target-std", type=float, nargs="+", default=[0.01])
    ap.add_argument("--out", type=Path, default=HERE / "results" / "pilco_oracle.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    o_seed, o_trial = (int(v) for v in args.oracle.split(":"))
    oracle = (args.sweep / f"seed_{o_seed:03d}", o_trial)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            run_path = args.sweep / f"seed_{seed:03d}"
            for trial in args.trials:
                row: dict[str, Any] = {"seed": seed, "trial": trial}
                row["own"] = score(loop_with(run_path, trial, (run_path, trial), Path(tmp)), trial)
                algo = loop_with(run_path, trial, oracle, Path(tmp))
                row["oracle"] = score(algo, trial)
                for std in args.target_std if args.fresh else []:
                    row.setdefault("fresh", []).extend(
                        fresh_starts(algo, trial, args.fresh, std, 100 + seed)
                    )
                rows.append(row)
                print(row, flush=True)
    write_results(args.out, {
        "benchmark": "pilco_oracle", "sweep": str(args.sweep), "oracle": args.oracle,
        "machine": machine(), "commit": commit(), "dtype": "float64", "threads": 1, "rows": rows,
    })  # fmt: skip


if __name__ == "__main__":
    main()
