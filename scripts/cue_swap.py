"""Where does a sorting policy's bowl decision come from? Remove the visual cue and see.

Rolls a policy trained on ``sorting`` (the golf ball's dimples faintly visible)
out in ``sorting_blind`` (the same scene and balls, no visible dimples) from
the same initial states, and prints success and *placed* (a ball in either
bowl) for both. A policy that decides from touch, real or imagined from a
visible cue, keeps or loses its success accordingly:

* unchanged: the decision does not use the visual cue (vision that only
  guesses; or the real sensor, which does not need the camera);
* falls to a guess while *placed* stays: the decision was read from the cue.

    python scripts/cue_swap.py --run runs/study/sorting/ff_imag/seed0 --inits 40
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp

from tacimag.evaluation.rollout import INIT_SEED_BASE


def _start(run: str, task: str) -> None:
    global RUNNER, ENV
    import torch

    from tacimag.policy.deploy import PolicyRunner
    from tacimag.sim import make

    torch.set_num_threads(1)
    RUNNER, ENV = PolicyRunner.load(run), make(task)


def _rollout(seed: int) -> tuple[bool, bool]:
    from tacimag.evaluation.rollout import rollout

    result = rollout(RUNNER, ENV, seed)
    return bool(result["success"]), bool(result["milestones"]["placed"])


def outcomes(run: str, task: str, seeds: list[int], workers: int) -> dict:
    with mp.get_context("spawn").Pool(workers, _start, (run, task)) as pool:
        results = pool.map(_rollout, seeds)
    return {"task": task, "n": len(results), "success": sum(s for s, _ in results),
            "placed": sum(p for _, p in results)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, help="a policy run trained on sorting")
    parser.add_argument("--inits", type=int, default=40)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    seeds = list(range(INIT_SEED_BASE, INIT_SEED_BASE + args.inits))
    rows = [outcomes(args.run, task, seeds, args.workers) for task in ("sorting", "sorting_blind")]
    print(json.dumps({"run": args.run, "init_seeds": [seeds[0], seeds[-1]], "rows": rows}))


if __name__ == "__main__":
    main()
