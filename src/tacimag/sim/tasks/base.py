"""What every task provides, and small helpers that experts share.

A task is one module in :mod:`tacimag.sim.tasks` with a :class:`Task`
subclass: its scene fragment, a seeded reset, a success test, a maximum episode
length and a scripted expert that uses privileged simulator state and reacts
to contact. Register it in ``tacimag.sim.tasks.TASKS``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING

import numpy as np

from tacimag.sim.scene import TaskScene

if TYPE_CHECKING:  # pragma: no cover
    from tacimag.sim.env import TacimagEnv


class Expert(ABC):
    """A scripted demonstrator. ``act`` sees the observation *and* the env."""

    @abstractmethod
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Return the next normalised action (values in [-1, 1])."""


class Task(ABC):
    """A manipulation task of the suite."""

    name: str = ""
    #: the camera a policy of this task looks through (``wrist`` or ``front``)
    camera: str = "wrist"
    #: whether the action has a 7th element, the gripper command
    uses_gripper: bool = False
    max_episode_steps: int = 150
    #: scale applied to the front camera image (0.5 = the paper's dim light)
    front_brightness: float = 1.0

    @abstractmethod
    def scene(self) -> TaskScene:
        """MJCF fragments this task adds to the shared scene."""

    @abstractmethod
    def reset(self, env: TacimagEnv, rng: np.random.Generator, options: dict | None = None) -> None:
        """Place objects and the gripper; ``env.data`` is freshly reset.

        ``options`` are gymnasium's reset options; a task may document keys that
        fix parts of the initial state (e.g. ``sorting``'s ``ball``).
        """

    @abstractmethod
    def success(self, env: TacimagEnv) -> bool:
        """The task's own success test on the current state."""

    @abstractmethod
    def expert(self, env: TacimagEnv, rng: np.random.Generator) -> Expert:
        """A scripted expert for the episode that was just reset."""

    def privileged_state(self, env: TacimagEnv) -> dict[str, np.ndarray]:
        """Task-specific state worth recording (object poses, identity...)."""
        return {}


def move_towards(current: np.ndarray, target: np.ndarray, max_step_m: float,
                 gain: float = 1.0) -> np.ndarray:
    """Position part of an action that moves ``current`` to ``target``.

    The action unit is 0.01 m; the step is capped at ``max_step_m``.
    """
    delta = gain * (np.asarray(target) - np.asarray(current))
    norm = float(np.linalg.norm(delta))
    if norm > max_step_m:
        delta *= max_step_m / norm
    return np.clip(delta / 0.01, -1.0, 1.0)


def upright_rotation(quat_wxyz: np.ndarray, gain: float = 0.5) -> np.ndarray:
    """Rotation part of an action that turns the gripper back to upright."""
    w, x, y, z = quat_wxyz
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    # the axis-angle of the inverse rotation, small-angle form
    axis_angle = -2.0 * np.array([x, y, z])
    return np.clip(gain * axis_angle / 0.05, -1.0, 1.0)
