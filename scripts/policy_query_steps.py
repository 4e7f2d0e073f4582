"""How long an ``ff_imag`` policy query takes with fewer imagination steps.

Builds the quick-preset ``vision`` and ``ff_imag`` policies of ``tacimag bench
policy`` (random weights, simulator shapes) and times one query at batch 1 with
``--threads`` torch threads (default 1; imagine the 2 observation steps, encode,
10 DDIM action steps) with the imagination source's DDIM steps set to each of
``--steps`` (1: what a distilled student, ``tacimag distill-imagination``, runs); the
variants are interleaved round by round so that a change in load hits them
alike. Prints one JSON line per variant: the median and the median of the
per-round ratios to the first ``ff_imag`` variant.

    python scripts/policy_query_steps.py --steps 10,2,1 --repeats 30 [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from tacimag.policy.bench import _obs, _policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", default="10,2", help="imagination DDIM steps to compare")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = parser.parse_args()
    steps = [int(s) for s in args.steps.split(",") if s.strip()]
    torch.set_num_threads(args.threads)
    vision, imagined = _policy("vision", "quick").eval(), _policy("ff_imag", "quick").eval()
    one = {k: v[:1] for k, v in _obs(imagined, 1, "quick").items() if k != "action"}
    variants = [("vision", None)] + [("ff_imag", n) for n in steps]

    def query(name: str, n: int | None) -> float:
        policy = vision if name == "vision" else imagined
        if name == "ff_imag":
            policy.tactile.num_steps = n
        start = time.perf_counter()
        policy.predict_actions(one)
        return time.perf_counter() - start

    for variant in variants:  # warm-up
        query(*variant)
        query(*variant)
    times = {v: [] for v in variants}
    for _ in range(args.repeats):
        for variant in variants:
            times[variant].append(query(*variant))
    reference = np.asarray(times[variants[1]])
    for (name, n), t in times.items():
        t = np.asarray(t)
        print(json.dumps({"config": name, "imagination_steps": n, "threads": args.threads,
                          "query_ms_median": round(1e3 * float(np.median(t)), 2),
                          f"ratio_to_ff_imag_{steps[0]}": round(float(np.median(t / reference)),
                                                                 3)}))


if __name__ == "__main__":
    main()
