"""Control for the Furuta diagnosis: does the policy search swing the cart-pole up when the model
is the plant's own equations?

    python benchmarks/cartpole_plant_model.py                      # 3 rounds, about 1 h of a core
    python benchmarks/cartpole_plant_model.py --rounds 1 --particles 400 --steps 2000

``furuta_diagnosis.py --part plant-model`` runs one policy search from a fresh policy on the
Furuta's own equations and finds that it does not swing up. This runs the same kind of search on
the ``cartpole`` preset, which the trial loop solves in every seed, so that the two can be read
side by side: the preset's settings except ``--particles`` and ``--steps`` (default 100 and 1500,
the Furuta probe's), the model the cart-pole's equations (RK4, 2 steps per sample, noiseless;
:class:`furuta_diagnosis.PlantModel`), and ``--rounds`` policy optimisations one after the other,
each warm-started from the last and seeded as that trial's policy phase, as the trial loop would
run them (but with nothing new to learn between them). After each round the policy runs on the
plant (noiseless start spread as the preset) and the round's row is written to
``results/cartpole_plant_model.json`` (``--out``): the row of ``furuta_diagnosis.on_plant``
(steps, stop reason, restored step, seconds, predicted and real cost, success, largest pole
angle).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import torch

from common import commit, machine
from furuta_diagnosis import PlantModel, scratch, search_rounds
from mcpilco import config
from mcpilco.runs import atomic_write_bytes

HERE = Path(__file__).resolve().parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--particles", type=int, default=100)
    ap.add_argument("--steps", type=int, default=1500, help="optimisation steps per round")
    ap.add_argument("--out", default=str(HERE / "results/cartpole_plant_model.json"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    over = {"optim": {"particles": args.particles, "max_steps": args.steps}}
    cfg = config.load(HERE.parent / "configs/cartpole.toml", over)
    result = {
        "benchmark": "cartpole_plant_model",
        "machine": machine(),
        "commit": commit(),
        "threads": 1,
        "dtype": "float64",
        "overrides": over,
        "rounds": [],
    }
    with tempfile.TemporaryDirectory() as tmp:
        alg, rd = scratch(cfg, Path(tmp), "cartpole")
        model = PlantModel(alg.system, substeps=2)
        rounds = search_rounds(alg, rd, model, cfg, cfg, range(1, args.rounds + 1), "theta")
        for k, row in rounds:
            result["rounds"].append({"round": k, **row})
            out = Path(args.out)
            atomic_write_bytes(out, (json.dumps(result, indent=1) + "\n").encode())
            print(json.dumps(result["rounds"][-1]), flush=True)


if __name__ == "__main__":
    main()
