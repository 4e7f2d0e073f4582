"""The MuJoCo simulator: scenes, the gripper controller, tasks, scripted experts.

``tacimag.sim.make(task, **config)`` returns a gymnasium environment; it is also
the entry point of the gymnasium ids ``tacimag/<Task>-v0`` (``tacimag.registration``).
"""

from __future__ import annotations

from typing import Any

from tacimag.sim.gl import select_backend

select_backend()  # must run before mujoco is imported

from tacimag.sim.config import SimConfig  # noqa: E402
from tacimag.sim.env import TacimagEnv  # noqa: E402
from tacimag.sim.tasks import TASKS  # noqa: E402


def make(
    task: str, preset: str = "quick", render_mode: str | None = None, **config: Any
) -> TacimagEnv:
    """Build the environment of ``task`` (see ``TASKS``) with a config preset.

    Keyword arguments override fields of :class:`SimConfig`, e.g.
    ``make("pih", tactile_height=240, tactile_width=320)``. ``render_mode`` is
    gymnasium's: ``None`` or ``"rgb_array"`` (``render()`` gives the front camera).
    ``gymnasium.make("tacimag/PegInHole-v0", ...)`` calls this function.
    """
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; available: {', '.join(sorted(TASKS))}")
    unknown = set(config) - set(SimConfig.__dataclass_fields__)
    if unknown:
        raise ValueError(f"unknown simulator setting(s): {', '.join(sorted(unknown))}")
    return TacimagEnv(TASKS[task](), SimConfig.preset(preset, **config), render_mode=render_mode)


__all__ = ["TASKS", "SimConfig", "TacimagEnv", "make"]
