"""The task suite's gymnasium ids: ``tacimag/<TaskClass>-v0``, one per task.

Importing ``tacimag`` registers them, so after ``import tacimag``::

    env = gymnasium.make("tacimag/PegInHole-v0", preset="quick", render_mode="rgb_array",
                         camera_height=64)   # any SimConfig field

builds what ``tacimag.sim.make("pih", ...)`` builds: that function is the entry
point. Without the import, gymnasium's own ``"module:id"`` form does it:
``gymnasium.make("tacimag:tacimag/PegInHole-v0")``.

The environment truncates its episodes itself, at the task's
``max_episode_steps`` (``env.unwrapped.max_episode_steps``), so the ids carry no
``max_episode_steps`` and ``gymnasium.make`` adds no ``TimeLimit`` (one asked
for with ``gymnasium.make(id, max_episode_steps=N)`` can only end episodes
earlier).

This module imports neither MuJoCo nor the tasks (``import tacimag`` stays
light), so the ids are written out here; a test checks them against
``tacimag.sim.TASKS``.
"""

from __future__ import annotations

import gymnasium

ENTRY_POINT = "tacimag.sim:make"

GYM_IDS: dict[str, str] = {
    "usb": "tacimag/UsbInsertion-v0",
    "plug": "tacimag/PlugInsertion-v0",
    "pih": "tacimag/PegInHole-v0",
    "gear": "tacimag/GearAssembly-v0",
    "bulb": "tacimag/BulbInstallation-v0",
    "sorting": "tacimag/BallSorting-v0",
    "sorting_blind": "tacimag/BallSortingBlind-v0",
}
"""Task name (a key of ``tacimag.sim.TASKS``) -> gymnasium id."""


def register_envs() -> None:
    """Register every id of :data:`GYM_IDS` that is not registered yet."""
    for task, env_id in GYM_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id, entry_point=ENTRY_POINT, kwargs={"task": task}, max_episode_steps=None
            )
