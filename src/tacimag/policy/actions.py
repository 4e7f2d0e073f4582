"""What the policy predicts for the position part of an action (``PolicyConfig.position_actions``).

The environment's action moves the controller's target (the commanded TCP
position, observed as ``ee_target_pos``) by ``POSITION_SCALE`` m per unit:
a velocity command. Learnt as is (``delta``), every prediction error is
integrated into the target, which nothing pulls back: in contact, where the
TCP cannot follow, a policy's target ran up to the 20 mm lead limit while the
expert held it 0.2 mm below the TCP (docs/results.md, section 10), and its
pads pressed 14-27 times harder than the expert's.

``relative`` (UMI's relative trajectory; Diffusion Policy's position control)
learns the *commanded positions* of the next ``horizon`` steps, each relative to
the TCP observed at the query::

    step:           t            t+1          ...  t+15
    observed:       tcp_t, target_t
    label (x,y,z):  p_t - tcp_t  p_t+1 - tcp_t ...  p_t+15 - tcp_t
    where p_k = commanded_position(target_k, tcp_k, delta_k), the target after a_k

An error in one chunk no longer accumulates: every query starts again from
what the robot's proprioception shows, and the runner turns each predicted
position into the env's delta from the target it observes at that step
(``env_action``). Rotation and gripper dimensions are unchanged (the rotation
stays a delta: the tasks turn little and the quaternion is observed).
"""

from __future__ import annotations

import numpy as np

from tacimag.data.frames import TARGET_KEY
from tacimag.sim.env import POSITION_SCALE, commanded_position

POSITION_ACTIONS = ("delta", "relative")
TCP_KEY = "ee_pos"
MIN_RELATIVE_RANGE = 0.01  # m: narrowest range a relative position dimension is stretched from


def commanded_positions(frames: dict[str, np.ndarray]) -> np.ndarray:
    """Recorded frames (``action`` (N, A), ``ee_target_pos`` and ``ee_pos`` (N, 3) m,
    observed before each action) -> (N, A) actions whose x, y, z are the commanded
    TCP position after each action (m, world frame)."""
    actions = np.array(frames["action"], dtype=np.float32)
    positions = commanded_position(frames[TARGET_KEY], frames[TCP_KEY], actions[:, :3])
    actions[:, :3] = positions.astype(np.float32)
    return actions


def env_action(predicted: np.ndarray, target: np.ndarray) -> np.ndarray:
    """One predicted action (A,) whose x, y, z are a commanded position (m) and the
    controller's current target (3,) m -> the env's action (A,), unclipped."""
    action = np.array(predicted, dtype=np.float32)
    action[:3] = (action[:3] - np.asarray(target, dtype=np.float32)) / POSITION_SCALE
    return action


def chunk_to_deltas(chunk: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(B, H, A) predicted actions with commanded positions and the target (B, 3) m at
    the query -> (B, H, A) env actions, each position a delta from the one before
    (what the rollout executes while the controller keeps its target)."""
    chunk = np.array(chunk, dtype=np.float32)
    positions = chunk[..., :3]
    previous = np.concatenate([np.asarray(target, np.float32)[:, None], positions[:, :-1]], 1)
    chunk[..., :3] = (positions - previous) / POSITION_SCALE
    return chunk
