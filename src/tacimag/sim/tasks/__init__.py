"""The task suite. Adding a task = one module here plus one line in ``TASKS``."""

from __future__ import annotations

from tacimag.sim.tasks.base import Expert, Task
from tacimag.sim.tasks.bulb import BulbInstallation
from tacimag.sim.tasks.gear import GearAssembly
from tacimag.sim.tasks.pih import PegInHole
from tacimag.sim.tasks.plug import PlugInsertion
from tacimag.sim.tasks.sorting import BallSorting, BallSortingBlind
from tacimag.sim.tasks.usb import UsbInsertion

TASKS: dict[str, type[Task]] = {
    "usb": UsbInsertion,
    "plug": PlugInsertion,
    "pih": PegInHole,
    "gear": GearAssembly,
    "bulb": BulbInstallation,
    "sorting": BallSorting,
    "sorting_blind": BallSortingBlind,
}

__all__ = ["TASKS", "Expert", "Task"]
