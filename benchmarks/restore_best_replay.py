"""Replay ``optim.restore_best`` on recorded MC-PILCO traces: in which trials would the policy of
the best window have been returned instead of the last one?

    python benchmarks/restore_best_replay.py [--margin 0.1] [--window 50] [RUNS_DIR]

Reads every ``trial_*/optim.jsonl`` under ``RUNS_DIR`` (default ``results/runs``; PILCO traces,
whose entries carry ``start``, are skipped) and applies the rule of
:func:`mcpilco.optimize.optimize_policy` to the recorded cost estimates: the lowest mean over
``window`` consecutive steps (``n_s // 4`` = 50 for the presets) against the mean of the last
``window`` steps. Prints the count and one line per trial where it fires. Reads only.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HERE = Path(__file__).resolve().parent


def fires(costs: list[float], window: int, margin: float) -> tuple[float, float, int] | None:
    """``(last mean, best mean, best step)`` when the rule returns the best window's policy."""
    if len(costs) < window:
        return None
    means = [sum(costs[k - window + 1 : k + 1]) / window for k in range(window - 1, len(costs))]
    best = min(range(len(means)), key=means.__getitem__)  # first lowest, as the optimiser keeps
    last = means[-1]
    return (last, means[best], best + window - 1) if last > (1 + margin) * means[best] else None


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
            hits.append(f"{f.relative_to(args.runs)}: last {r[0]:.2f}, best {r[1]:.2f} at {r[2]}")
    print(f"{n} MC-PILCO traces; the rule fires in {len(hits)}")
    print("\n".join(hits))


if __name__ == "__main__":
    main()
