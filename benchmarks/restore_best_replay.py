"""Replay ``optim.restore_best`` on recorded MC-PILCO traces: in which trials would the policy of
the best window have been returned instead of the last one?

    python benchmarks/restore_best_replay.py [--margin 0.1] [--window 50] [RUNS_DIR]

Reads every ``trial_*/optim.jsonl`` under ``RUNS_DIR`` (default ``results/runs``; PILCO traces,
whose entries carry ``start``, are skipped) and applies the rule of
:func:`mcpilco.optimize.optimize_policy` (:class:`mcpilco.optimize.BestWindow`) to the recorded
cost estimates: the lowest mean over ``window`` consecutive steps (``n_s // 4`` = 50 for the
presets) against the mean of the last ``window`` steps. Prints the count and one line per
trial where it fires. Reads only.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from mcpilco.optimize import BestWindow

HERE = Path(__file__).resolve().parent


def fires(costs: list[float], window: int, margin: float) -> BestWindow | None:
    """The rule's state after ``costs`` when it returns the best window's policy, else None."""
    best = BestWindow(window)
    for step, cost in enumerate(costs):
        best.update(step, cost)
    return best if best.ended_above(margin) else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="?", default=str(HERE / "results/runs"))
    ap.add_argument("--margin", type=float, default=0.1)
    ap.add_argument("--window", type=int, default=50)
    args = ap.parse_args()
    n, hits = 0, []
    for f in sorted(Path(args.runs).glob("**/trial_*/optim.jsonl")):
        rows = [json.loads(line) for line in f.read_text().splitlines() if line.strip()]
        if not rows or "start" in rows[0]:
            continue
        n += 1
        r = fires([e["cost"] for e in rows], args.window, args.margin)
        if r:
            hits.append(
                f"{f.relative_to(args.runs)}: last {r.mean():.2f}, best {r.cost:.2f} at {r.step}"
            )
    print(f"{n} MC-PILCO traces; the rule fires in {len(hits)}")
    print("\n".join(hits))


if __name__ == "__main__":
    main()
