"""Timing for the ``tacimag bench`` commands."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np


def median_seconds(fn: Callable[[], object], repeats: int, warmup: int = 1,
                   device: str = "cpu") -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls, after ``warmup`` calls.

    On a ``cuda`` device each call is timed to the end of its GPU work (the
    kernels run asynchronously; without a synchronisation the clock stops early).
    """
    sync = _no_sync
    if str(device).startswith("cuda"):
        import torch

        sync = torch.cuda.synchronize
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        sync()
        start = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def _no_sync() -> None:
    pass
