"""The task suite. Adding a task = one module here plus one line in ``TASKS``."""

from __future__ import annotations

from tacimag.sim.tasks.base import Expert, Task
from tacimag.sim.tasks.pih import PegInHole
from tacimag.sim.tasks.sorting import BallSorting

TASKS: dict[str, type[Task]] = {
    "pih": PegInHole,
    "sorting": BallSorting,
}

__all__ = ["TASKS", "Expert", "Task"]
