"""How long an ``ff_imag`` policy query takes with fewer imagination steps.

Builds the quick-preset ``vision`` and ``ff_imag`` policies of ``tacimag bench
policy`` (random weights, simulator shapes) and times one query at batch 1 with
``--threads`` torch threads (default 1; imagine the 2 observation steps, encode,
10 DDIM action steps) with the imagination source's DDIM steps set to each of
``--steps`` (1: what a distilled student, ``tacimag distill-imagination``, runs); the
variants are interleaved round by round so that a change in load hits them
alike. Prints one JSON line per variant: the median and the median of the
per-round ratios to the first ``ff_imag`` variant.

``--eager`` adds every variant once more with the denoisers run eagerly
(``tacimag.models.frozen`` off), to measure what the frozen graphs give; each
round then queries each variant ``--block`` times in a row (a deployed policy
is queried again and again) and keeps the median of the block.

    python scripts/policy_query_steps.py --steps 10,2,1 --repeats 30 [--threads 2] [--eager]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from tacimag.models import frozen
from tacimag.policy.bench import _obs, _policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", default="10,2", help="imagination DDIM steps to compare")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--eager", action="store_true",
                        help="also time every variant with the denoisers run eagerly")
    parser.add_argument("--block", type=int, default=1, help="queries per variant per round")
    args = parser.parse_args()
    steps = [int(s) for s in args.steps.split(",") if s.strip()]
    torch.set_num_threads(args.threads)
    vision, imagined = _policy("vision", "quick").eval(), _policy("ff_imag", "quick").eval()
    one = {k: v[:1] for k, v in _obs(imagined, 1, "quick").items() if k != "action"}
    variants = [("vision", None, True)] + [("ff_imag", n, True) for n in steps]
    if args.eager:
        variants += [(name, n, False) for name, n, _ in variants]

    def query(name: str, n: int | None, use_frozen: bool) -> float:
        policy = vision if name == "vision" else imagined
        if name == "ff_imag":
            policy.tactile.num_steps = n
        frozen.FrozenDenoiser.enabled = use_frozen
        start = time.perf_counter()
        policy.predict_actions(one)
        return time.perf_counter() - start

    for variant in variants:  # warm-up
        query(*variant)
        query(*variant)
    times = {v: [] for v in variants}
    for _ in range(args.repeats):
        for variant in variants:
            query(*variant)  # the first query after a switch pays for the switch
            times[variant].append(np.median([query(*variant) for _ in range(args.block)]))
    reference = np.asarray(times[variants[1]])
    for (name, n, use_frozen), t in times.items():
        t = np.asarray(t)
        print(json.dumps({"config": name, "imagination_steps": n, "frozen": use_frozen,
                          "threads": args.threads,
                          "query_ms_median": round(1e3 * float(np.median(t)), 2),
                          f"ratio_to_ff_imag_{steps[0]}": round(float(np.median(t / reference)),
                                                                 3)}))


if __name__ == "__main__":
    main()
