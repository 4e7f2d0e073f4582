"""What a policy predicts for the position and rotation of an action (``PolicyConfig``'s
``position_actions``, ``rotation_actions``).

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
(``env_action``). The gripper command is unchanged.

The rotation is a velocity command as well (``ROTATION_SCALE`` rad per unit,
world frame). ``PolicyConfig.rotation_actions="relative"`` learns, likewise,
the commanded orientations of the horizon as rotation vectors relative to
the TCP's observed orientation at the query. The commanded orientation is not
observed; it is recomputed from an episode's first ``ee_quat`` (``reset``
settles the target onto the TCP) and its actions, and the runner keeps it
from the actions it sent. ``delta`` (the default) keeps the env's rotation.
"""

from __future__ import annotations

import numpy as np
import torch

from tacimag.data.frames import TARGET_KEY
from tacimag.sim.env import POSITION_SCALE, ROTATION_SCALE, commanded_position

TCP_KEY = "ee_pos"
QUAT_KEY = "ee_quat"
MIN_RELATIVE_RANGE = 0.01  # m: narrowest range a relative position dimension is stretched from
MIN_RELATIVE_TURN = 0.1  # rad: the same for a relative rotation dimension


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


def chunk_to_deltas(chunk: np.ndarray, target: np.ndarray | None,
                    quat: np.ndarray | None = None) -> np.ndarray:
    """(B, H, A) predicted actions and the target at the query -> (B, H, A) env actions,
    each a move from the step before (what the rollout executes while the controller
    keeps up). ``target`` (B, 3) m: x, y, z are commanded positions (None: they are
    moves already); ``quat`` (B, 4): the rotation dimensions are orientations."""
    chunk = np.array(chunk, dtype=np.float32)
    if target is not None:
        positions = chunk[..., :3]
        previous = np.concatenate([np.asarray(target, np.float32)[:, None], positions[:, :-1]], 1)
        chunk[..., :3] = (positions - previous) / POSITION_SCALE
    if quat is not None:
        turns = rotvec_to_quat(torch.as_tensor(chunk[..., 3:6], dtype=torch.float64))
        start = torch.as_tensor(np.asarray(quat), dtype=torch.float64)[:, None]
        previous = torch.cat([start / start.norm(dim=-1, keepdim=True), turns[:, :-1]], 1)
        delta = quat_to_rotvec(quat_multiply(turns, quat_conjugate(previous)))
        chunk[..., 3:6] = (delta / ROTATION_SCALE).numpy()
    return chunk


# ------------------------------------------------------------ rotations
# quaternions (w, x, y, z) and rotation vectors (axis * angle, rad), batched over
# leading dimensions; torch, so that the policy converts on any device
def quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(..., 4) x (..., 4) -> (..., 4): the rotation b, then a."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz,
                        aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw], dim=-1)


def quat_conjugate(q: torch.Tensor) -> torch.Tensor:
    return q * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=q.dtype, device=q.device)


def rotvec_to_quat(r: torch.Tensor) -> torch.Tensor:
    """(..., 3) rad -> (..., 4) unit quaternion."""
    angle = r.norm(dim=-1, keepdim=True)
    half = angle / 2
    # sin(angle / 2) / angle, by its series near 0
    scale = torch.where(angle > 1e-8, torch.sin(half) / angle.clamp_min(1e-8),
                        0.5 - angle**2 / 48)
    return torch.cat([torch.cos(half), r * scale], dim=-1)


def quat_to_rotvec(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) -> (..., 3) rad, the angle in [0, pi] (q and -q give the same)."""
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[..., :1] < 0, -q, q)
    sin_half = q[..., 1:].norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(sin_half, q[..., :1])
    scale = torch.where(sin_half > 1e-8, angle / sin_half.clamp_min(1e-8),
                        2.0 + sin_half**2 / 3)
    return q[..., 1:] * scale


def next_commanded_quat(quat: torch.Tensor, rotation_action: torch.Tensor) -> torch.Tensor:
    """The target orientation after one step's rotation action (..., 3), as ``step`` turns it."""
    turned = quat_multiply(rotvec_to_quat(ROTATION_SCALE * rotation_action), quat)
    return turned / turned.norm(dim=-1, keepdim=True)


def commanded_rotations(frames: dict[str, np.ndarray]) -> np.ndarray:
    """Recorded frames (``action`` (N, A), ``ee_quat`` (N, 4), ``t`` (N,): the step in
    its episode) -> (N, 3) the commanded orientation after each action, as a rotation
    vector (rad, world frame), integrated from each episode's first ``ee_quat``."""
    actions = torch.as_tensor(np.asarray(frames["action"]), dtype=torch.float64)
    observed = torch.as_tensor(np.asarray(frames[QUAT_KEY]), dtype=torch.float64)
    out = torch.empty(len(actions), 3, dtype=torch.float64)
    quat = None
    for row, step in enumerate(np.asarray(frames["t"])):
        if step == 0 or quat is None:
            quat = observed[row] / observed[row].norm()
        quat = next_commanded_quat(quat, actions[row, 3:6])
        out[row] = quat_to_rotvec(quat)
    return out.numpy().astype(np.float32)


def relative_rotations(rotvec: torch.Tensor, anchor: torch.Tensor, sign: float) -> torch.Tensor:
    """(B, H, 3) orientations as rotation vectors <-> relative to ``anchor`` (B, 4):
    ``sign`` -1 from world to relative, +1 back."""
    anchor = (anchor / anchor.norm(dim=-1, keepdim=True))[:, None].expand(
        *rotvec.shape[:-1], 4)
    if sign < 0:
        return quat_to_rotvec(quat_multiply(rotvec_to_quat(rotvec), quat_conjugate(anchor)))
    return quat_to_rotvec(quat_multiply(rotvec_to_quat(rotvec), anchor))


def rotation_action(orientation: np.ndarray, commanded_quat: np.ndarray) -> np.ndarray:
    """A predicted orientation (3,) rad and the current target (4,) -> the env's
    rotation action (3,), unclipped: the turn from the one to the other."""
    turn = quat_multiply(rotvec_to_quat(torch.as_tensor(orientation, dtype=torch.float64)),
                         quat_conjugate(torch.as_tensor(commanded_quat, dtype=torch.float64)))
    return (quat_to_rotvec(turn) / ROTATION_SCALE).numpy().astype(np.float32)


def commanded_actions(frames: dict[str, np.ndarray], position_actions: str,
                      rotation_actions: str) -> np.ndarray:
    """(N, A) what a policy learns from recorded frames, in world terms: the
    recorded actions with, where ``relative``, x, y, z replaced by the commanded
    position (m) and the rotation by the commanded orientation (rotation vector,
    rad). The policy makes them relative to each query's TCP."""
    actions = np.array(frames["action"], dtype=np.float32)
    if position_actions == "relative":
        actions[:, :3] = commanded_positions(frames)[:, :3]
    if rotation_actions == "relative":
        actions[:, 3:6] = commanded_rotations(frames)
    return actions


def in_action_units(relative: np.ndarray, position_actions: str,
                    rotation_actions: str) -> np.ndarray:
    """(..., A) relative poses -> the env's action units (a relative position in
    ``POSITION_SCALE`` units, a turn in ``ROTATION_SCALE`` units), so that errors
    compare with those of a ``delta`` policy."""
    out = np.array(relative, dtype=np.float32)
    if position_actions == "relative":
        out[..., :3] /= POSITION_SCALE
    if rotation_actions == "relative":
        out[..., 3:6] /= ROTATION_SCALE
    return out


def relative_poses(actions: torch.Tensor, obs: dict, position_actions: str,
                   rotation_actions: str, sign: float) -> torch.Tensor:
    """(B, H, A) actions, where the settings say ``relative``, from world poses to
    poses relative to the TCP of the last observation step (``sign`` -1) or back
    (+1): x, y, z by ``obs[TCP_KEY]`` (B, T_obs, 3), the rotation by
    ``obs[QUAT_KEY]`` (B, T_obs, 4)."""
    parts = [actions[..., :3], actions[..., 3:6], actions[..., 6:]]
    if position_actions == "relative":
        tcp = obs[TCP_KEY][:, -1].to(actions.device).float()
        parts[0] = parts[0] + sign * tcp[:, None]
    if rotation_actions == "relative":
        quat = obs[QUAT_KEY][:, -1].to(actions.device).float()
        parts[1] = relative_rotations(parts[1], quat, sign)
    return torch.cat(parts, dim=-1)
