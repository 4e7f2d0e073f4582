"""Which bowl did each placed ball go to? The bowl decision of sorting policies, by ball.

A policy that always takes one bowl scores "right bowl when placed" at the share
of that bowl's ball among the balls it placed, which can be far from 50%
when it places one ball more often than the other. This script splits an
evaluation's rollouts by the ball (re-created from each rollout's initial state,
``env.reset(seed=init_seed)``) and by the bowl it ended in (success: its own;
placed without success: the other), and prints per run:

* the 2 x 2 table ball -> bowl, and the balls not placed;
* the balanced accuracy of the bowl decision: the mean over the two balls of
  P(its own bowl | placed), 0.5 for a policy that ignores the ball, whatever
  bowl it prefers.

    python scripts/sorting_bowls.py runs/study/sorting/vision/seed0 runs/sorting-rgb_real
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tacimag.sim import make


def bowls_by_ball(rollouts: list[dict], ball_of: dict[int, str]) -> dict[str, dict[str, int]]:
    """ball ("golf" | "pingpong") -> {"own": n, "other": n, "unplaced": n}."""
    table = {ball: {"own": 0, "other": 0, "unplaced": 0} for ball in ("golf", "pingpong")}
    for rollout in rollouts:
        row = table[ball_of[rollout["init_seed"]]]
        if not rollout["milestones"]["placed"]:
            row["unplaced"] += 1
        else:
            row["own" if rollout["success"] else "other"] += 1
    return table


def balanced_accuracy(table: dict[str, dict[str, int]]) -> float:
    rates = [row["own"] / (row["own"] + row["other"]) for row in table.values()
             if row["own"] + row["other"]]
    return sum(rates) / len(rates) if rates else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run folders holding an eval.json of sorting")
    args = parser.parse_args()
    ball_of: dict[int, str] = {}
    env = None
    for run in args.runs:
        report = json.loads((Path(run) / "eval.json").read_text())
        if report["task"] not in ("sorting", "sorting_blind"):
            raise SystemExit(f"{run}: an evaluation of {report['task']!r}, not of sorting")
        env = env or make(report["task"], render_cameras=False)
        for seed in {r["init_seed"] for r in report["rollouts"]} - set(ball_of):
            env.reset(seed=seed)
            ball_of[seed] = env.task.identity
        table = bowls_by_ball(report["rollouts"], ball_of)
        cells = "; ".join(f"{ball}: own bowl {row['own']}, other {row['other']}, not placed "
                          f"{row['unplaced']}" for ball, row in table.items())
        print(f"{run}: {cells}; balanced accuracy {balanced_accuracy(table):.2f}")
    if env is not None:
        env.close()


if __name__ == "__main__":
    main()
