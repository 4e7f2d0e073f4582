"""What every task provides, and what tasks and experts share.

A task is one module in :mod:`tacimag.sim.tasks` with a :class:`Task`
subclass: its scene fragment, a seeded reset, a success test, a maximum episode
length and a scripted expert that uses privileged simulator state and reacts
to contact. Register it in ``tacimag.sim.tasks.TASKS``.

A task module imports from this module, :mod:`tacimag.sim.meshes`,
:mod:`tacimag.sim.scene` and :mod:`tacimag.sim.env` only, never from another
task: what two tasks share lives here (yaw and quaternion helpers, action
helpers, MJCF box helpers, and the held-part insertion task and expert that
``usb`` and ``plug`` are made of) or in :mod:`tacimag.sim.meshes` (procedural
meshes). Contact forces are the env's: ``env.geom_contact_force`` and
``env.body_contact_force``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from tacimag.sim.meshes import mesh_assets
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
    #: scale applied to the camera images (0.5 = the paper's dim light)
    front_brightness: float = 1.0
    wrist_brightness: float = 1.0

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

    def failed(self, env: TacimagEnv) -> bool:
        """Whether the episode can no longer succeed (e.g. a part broken): it then
        ends (``terminated``) without success. Called after ``success`` each step."""
        return False

    @abstractmethod
    def expert(self, env: TacimagEnv, rng: np.random.Generator) -> Expert:
        """A scripted expert for the episode that was just reset."""

    def privileged_state(self, env: TacimagEnv) -> dict[str, np.ndarray]:
        """Task-specific state worth recording (object poses, identity...)."""
        return {}

    def milestones(self, env: TacimagEnv) -> dict[str, bool]:
        """Partial successes worth reporting beside ``success`` (e.g. sorting's
        ``placed``: the ball lies in *a* bowl, right or wrong). Reported in the
        step ``info`` and by the evaluation."""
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


def press_action(env: TacimagEnv, press_depth: float) -> float:
    """The z part of an action that holds the gripper's target ``press_depth`` (m)
    below the TCP: a light, steady press on whatever the part touches.

    An action moves the target (the mocap body), which a blocked gripper's
    target runs ahead of; aiming it at a fixed depth below the TCP keeps the
    contact force from winding up while an expert corrects along a surface.
    """
    pressed_z = env.tcp_pos[2] - press_depth
    return float(np.clip((pressed_z - env.data.mocap_pos[0][2]) / 0.01, -1.0, 1.0))


def make_action(position, rotation, grip: float | None = None) -> np.ndarray:
    """An action (float32) from its position and rotation parts and, for tasks
    with a gripper, the finger command."""
    parts = [position, rotation] if grip is None else [position, rotation, [grip]]
    return np.concatenate(parts).astype(np.float32)


# ---------------------------------------------------------------- episode starts
#: finger opening (m) of a task that starts with the gripper open
START_OPENING = 0.05


def set_free_pose(env: TacimagEnv, joint: str, pos, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
    """Place a body by its free joint ``joint`` (writes ``qpos`` only)."""
    adr = env.model.joint(joint).qposadr[0]
    env.data.qpos[adr : adr + 3] = pos
    env.data.qpos[adr + 3 : adr + 7] = quat


def start_holding(env: TacimagEnv, tcp, opening: float, joint: str, part_pos,
                  settle_steps: int = 8) -> None:
    """Start upright at ``tcp`` squeezing a part (free joint ``joint``, placed
    upright at ``part_pos``) whose width across the pads is ``opening``."""
    env.set_gripper_pose(tcp, opening=opening)
    set_free_pose(env, joint, part_pos)
    env.set_finger_target(1.0)
    env.settle(steps=settle_steps)


def start_open(env: TacimagEnv, tcp, quat=(1.0, 0.0, 0.0, 0.0), settle_steps: int = 4) -> None:
    """Start at ``tcp`` with the fingers open (``START_OPENING``) and kept open."""
    env.set_gripper_pose(tcp, quat, opening=START_OPENING)
    env.set_finger_target(-1.0)
    env.settle(steps=settle_steps)


# ---------------------------------------------------------------- yaw and quaternions
def quat_yaw(quat_wxyz) -> float:
    """Rotation about world z of a frame given by its quaternion (radians): the
    heading of its x axis projected on the table."""
    w, x, y, z = quat_wxyz
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def yaw_quat(yaw: float) -> np.ndarray:
    """The quaternion (w, x, y, z) of a rotation by ``yaw`` about world z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def wrap_angle(angle: float, period: float = 2 * np.pi) -> float:
    """``angle`` mapped into [-period / 2, period / 2)."""
    return float((angle + period / 2) % period - period / 2)


def rotation_towards(current_quat, target_quat, gain: float = 0.5) -> np.ndarray:
    """Rotation part of an action that turns the gripper towards ``target_quat``.

    The error rotation is taken the short way round in the world frame (as the
    action's rotation is) and clipped to one action unit (0.05 rad) per axis.
    """
    inverse = np.empty(4)
    mujoco.mju_negQuat(inverse, np.asarray(current_quat, dtype=float))
    error = np.empty(4)
    mujoco.mju_mulQuat(error, np.asarray(target_quat, dtype=float), inverse)
    if error[0] < 0:
        error = -error
    axis_angle = np.empty(3)
    mujoco.mju_quat2Vel(axis_angle, error, 1.0)
    return np.clip(gain * axis_angle / 0.05, -1.0, 1.0)


# ---------------------------------------------------------------- MJCF boxes
#: stiff contacts for a fixture with a tight fit (they win over the part's: higher
#: priority), so that the solver's penetration stays well under the clearance
STIFF_CONTACT = 'priority="2" solref="0.004 1" solimp="0.95 0.99 0.0002"'


def box_geom(name: str, cls: str, pos, half, extra: str = "", digits: int | None = 6,
             quat=None) -> str:
    """An MJCF box geom (``name`` may be empty); ``half`` are its half-sizes and
    ``quat`` (w, x, y, z) its orientation, if it is turned.

    Numbers are written with ``digits`` decimals, or exactly (shortest
    round-trip form) with ``digits=None``.
    """
    def number(v) -> str:
        return str(v) if digits is None else f"{v:.{digits}f}"

    p = " ".join(number(v) for v in pos)
    s = " ".join(number(v) for v in half)
    label = f'name="{name}" ' if name else ""
    turned = f'quat="{" ".join(number(v) for v in quat)}" ' if quat is not None else ""
    return f'<geom {label}class="{cls}" type="box" pos="{p}" size="{s}" {turned}{extra}/>'


def hole_walls(half_x: float, half_y: float, wall: float, depth: float) -> list:
    """Four boxes ``[(centre, half_sizes), ...]`` standing on the table (z = 0)
    that leave a rectangular hole of ``2 half_x`` by ``2 half_y``, ``depth``
    deep, centred at the origin; the +-x walls span the full outer width."""
    a, b, w, h = half_x, half_y, wall, depth
    return [
        ((a + w / 2, 0, h / 2), (w / 2, b + w, h / 2)),
        ((-a - w / 2, 0, h / 2), (w / 2, b + w, h / 2)),
        ((0, b + w / 2, h / 2), (a, w / 2, h / 2)),
        ((0, -b - w / 2, h / 2), (a, w / 2, h / 2)),
    ]


def lead_in_walls(half_x: float, half_y: float, wall: float, depth: float,
                  lead_in: float) -> list:
    """``hole_walls`` with the opening's four top edges bevelled at 45 degrees,
    ``lead_in`` (m) wide and deep: ``[(centre, half_sizes, quat_wxyz or None), ...]``.

    In a section across an edge, the bevel is a box turned 45 degrees whose face
    runs from ``lead_in`` below the face at the opening to ``lead_in`` out on the
    face; it is centred ``lead_in`` out and down from the edge, so that all of it
    lies inside the wall. Below the bevel the walls are ``hole_walls``' boxes cut
    ``lead_in`` short; beside it, a strip of the face.
    """
    a, b, w, h, c = half_x, half_y, wall, depth, lead_in
    # the walls up to the bevels' foot, lead_in below the face
    boxes = [((x, y, (h - c) / 2), (hx, hy, (h - c) / 2), None)
             for (x, y, _), (hx, hy, _) in hole_walls(a, b, w, h)]
    boxes += [
        ((a + c + (w - c) / 2, 0, h - c / 2), ((w - c) / 2, b + w, c / 2), None),
        ((-a - c - (w - c) / 2, 0, h - c / 2), ((w - c) / 2, b + w, c / 2), None),
        ((0, b + c + (w - c) / 2, h - c / 2), (a + c, (w - c) / 2, c / 2), None),
        ((0, -b - c - (w - c) / 2, h - c / 2), (a + c, (w - c) / 2, c / 2), None),
    ]
    r = c / np.sqrt(2)  # the turned box's half side: its face spans the bevel
    about_y = (np.cos(np.pi / 8), 0.0, np.sin(np.pi / 8), 0.0)
    about_x = (np.cos(np.pi / 8), np.sin(np.pi / 8), 0.0, 0.0)
    boxes += [
        ((a + c, 0, h - c), (r, b + c, r), about_y),
        ((-a - c, 0, h - c), (r, b + c, r), about_y),
        ((0, b + c, h - c), (a + c, r, r), about_x),
        ((0, -b - c, h - c), (a + c, r, r), about_x),
    ]
    return boxes


# ---------------------------------------------------------------- held-part insertion
class InsertionExpert(Expert):
    """Approach with a lateral error, touch, slide onto the axis on the rim, insert.

    After the touch the plug's tip slides along the rim towards the axis,
    ``slide_step`` a step, pressed lightly (the gripper's target held
    ``press_depth`` below the TCP), so that every frame of the correction shows
    on the pad where the rim holds the part, not only the frame of the touch.

    The task provides ``plug_tip(env)`` and ``port_mouth(env)`` (a point and a
    yaw each: the plug's reference point and where it enters the port) and
    ``touching(env)``. Subclasses set the tolerances.
    """

    error_range = (0.0025, 0.004)  # m, lateral approach error
    hover = 0.005  # m above the mouth before descending
    slide_step = 0.001  # m per step along the rim during the correction
    press_depth = 0.0001  # m the gripper's target is held below the TCP while sliding
    axis_tolerance = 0.0001  # m, lateral error accepted before inserting
    yaw_tolerance = 0.004  # rad
    yaw_period = 2 * np.pi  # the plug's symmetry about its axis
    descend_step = 0.001  # m per step, until contact
    insert_step = 0.002  # m the target leads the plug's tip downwards

    def __init__(self, task, env, rng: np.random.Generator):
        self.task, self.env = task, env
        angle = rng.uniform(0.0, 2 * np.pi)
        self.error = rng.uniform(*self.error_range) * np.array([np.cos(angle), np.sin(angle)])
        self.phase = "approach"
        self.touched_at: int | None = None  # step of the first plug-port contact
        self.steps = 0

    def _position_action(self, tip: np.ndarray, goal: np.ndarray, max_step: float) -> np.ndarray:
        """Move the plug's tip towards ``goal`` by at most ``max_step``.

        The action shifts the gripper's target (the mocap body); aiming the
        target at ``tcp + step`` rather than adding to it keeps a blocked plug
        from winding the target up: the contact force stays bounded.
        """
        env = self.env
        delta = goal - tip
        norm = float(np.linalg.norm(delta))
        if norm > max_step:
            delta *= max_step / norm
        desired = env.tcp_pos + delta
        return np.clip((desired - env.data.mocap_pos[0]) / 0.01, -1.0, 1.0)

    def act(self, obs) -> np.ndarray:
        env, task = self.env, self.task
        self.steps += 1
        tip, tip_yaw = task.plug_tip(env)
        mouth, port_yaw = task.port_mouth(env)
        touching = task.touching(env)
        if touching and self.touched_at is None:
            self.touched_at = self.steps
        yaw_error = wrap_angle(port_yaw - tip_yaw, self.yaw_period)
        lateral = np.linalg.norm(tip[:2] - mouth[:2])
        if self.phase == "approach":
            goal = np.array([*(mouth[:2] + self.error), mouth[2] + self.hover])
            position = self._position_action(tip, goal, 0.01)
            if np.linalg.norm(goal - tip) < 0.0015 and abs(yaw_error) < 0.02:
                self.phase = "descend"
        elif self.phase == "descend":
            goal = np.array([*(mouth[:2] + self.error), tip[2] - self.descend_step])
            position = self._position_action(tip, goal, self.descend_step)
            if touching or tip[2] < mouth[2] - 0.003:
                self.phase = "correct"
        elif self.phase == "correct":
            goal = np.array([*mouth[:2], tip[2]])
            position = self._position_action(tip, goal, self.slide_step)
            position[2] = press_action(env, self.press_depth)
            if lateral < self.axis_tolerance and abs(yaw_error) < self.yaw_tolerance:
                self.phase = "insert"
        else:  # insert: push down, keep the tip on the axis
            goal = np.array([*mouth[:2], tip[2] - self.insert_step])
            position = self._position_action(tip, goal, self.insert_step)
        target_quat = np.empty(4)
        mujoco.mju_mulQuat(target_quat, yaw_quat(yaw_error), yaw_quat(quat_yaw(env.tcp_quat)))
        rotation = rotation_towards(env.tcp_quat, target_quat)
        return make_action(position, rotation)


class InsertionTask(Task):
    """A part held in the gripper (body and free joint ``part``) goes into a
    fixture (the mocap body ``fixture``) on the table: what ``usb`` and ``plug``
    share.

    Frames: the part frame has its origin at the grasp centre (the TCP), z up;
    the fixture frame has its origin on the table at the insertion axis. A
    subclass writes the scene and sets the class attributes below. Reset: the
    fixture at a random position (+-``fixture_xy_range``) and yaw
    (+-``fixture_yaw_range``); the gripper 40-70 mm above the part's seat, up to
    30 mm off laterally, upright with yaw 0, squeezing the part. Success: the
    mean distance of ``part_keypoints`` (part frame) to ``seated_keypoints``
    (fixture frame) is below ``success_distance``; with ``half_turn_symmetric``
    the nearer of the two assignments counts (the part fits either way round).

    Milestones, each latched at the first step it holds (where a failed episode
    stopped): ``turned``, the tip within ``near_mouth`` of the mouth and its yaw
    within ``fit_yaw`` of the fixture's; ``over_axis``, turned and within
    ``fit_lateral`` of the axis, at most ``at_face`` above the face (on the rim
    or in: ready to go in); ``entered``, the tip ``entered_depth`` below the face
    inside the opening.
    """

    camera = "wrist"
    uses_gripper = False
    max_episode_steps = 120
    part = "plug"
    fixture = "port"
    fixture_xy_range = 0.04
    fixture_yaw_range = np.pi / 3
    #: height (m) of the fixture's face, where the part's tip enters
    mouth_height = 0.0
    #: z (m) of the part's tip in the part frame (negative: below the TCP)
    tip_z = 0.0
    #: finger opening (m) of the grasp, the part's width across the pads
    grasp_opening = 0.0
    part_keypoints = np.zeros((0, 3))
    seated_keypoints = np.zeros((0, 3))
    half_turn_symmetric = False
    success_distance = 0.0
    expert_type: type[InsertionExpert] = InsertionExpert
    # past these the part does not go in (tests/test_tasks_insertion.py)
    fit_lateral = 0.0008  # m off the axis (a fixture with a lead-in catches more)
    fit_yaw = float(np.deg2rad(3.4))  # rad off the fixture's yaw
    near_mouth = 0.01  # m: how close the tip must be to count as at the mouth
    at_face = 0.001  # m above the face: the tip on the rim, not passing over it
    entered_depth = 0.002  # m below the face

    #: MJCF ``<material>`` assets of the part and the fixture
    materials = ""

    def part_geoms(self) -> tuple[list[str], dict[str, bytes]]:
        """The part's MJCF geoms (part frame) and their mesh files."""
        raise NotImplementedError

    def fixture_geoms(self) -> tuple[list[str], dict[str, bytes]]:
        """The fixture's MJCF geoms (fixture frame) and their mesh files."""
        raise NotImplementedError

    def scene(self) -> TaskScene:
        part, part_meshes = self.part_geoms()
        fixture, fixture_meshes = self.fixture_geoms()
        meshes = {**part_meshes, **fixture_meshes}
        indent = "\n      "
        worldbody = f"""
    <body name="{self.part}" pos="0 0 0.3">
      <freejoint name="{self.part}"/>
      {indent.join(part)}
    </body>
    <body name="{self.fixture}" mocap="true" pos="0 0 0">
      {indent.join(fixture)}
    </body>"""
        return TaskScene(worldbody=worldbody, assets=mesh_assets(meshes) + self.materials,
                         mesh_files=meshes)

    def reset(self, env, rng: np.random.Generator, options: dict | None = None) -> None:
        m, d = env.model, env.data
        xy = rng.uniform(-self.fixture_xy_range, self.fixture_xy_range, size=2)
        self.fixture_yaw = float(rng.uniform(-self.fixture_yaw_range, self.fixture_yaw_range))
        mocap = m.body(self.fixture).mocapid[0]
        d.mocap_pos[mocap] = [xy[0], xy[1], 0.0]
        d.mocap_quat[mocap] = yaw_quat(self.fixture_yaw)
        start_xy = xy + rng.uniform(-0.03, 0.03, size=2)
        start_z = self.mouth_height - self.tip_z + rng.uniform(0.04, 0.07)
        tcp = np.array([start_xy[0], start_xy[1], start_z])
        start_holding(env, tcp, self.grasp_opening, self.part, tcp)
        self._part_body = m.body(self.part).id
        self._fixture_body = m.body(self.fixture).id
        self.turned = self.over_axis = self.entered = False

    def fixture_pose(self, env) -> tuple[np.ndarray, np.ndarray]:
        """The fixture's position and (3, 3) rotation matrix."""
        mocap = env.model.body(self.fixture).mocapid[0]
        pos = env.data.mocap_pos[mocap].copy()
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, env.data.mocap_quat[mocap])
        return pos, rot.reshape(3, 3)

    def keypoints(self, env) -> np.ndarray:
        """(K, 3) world positions of the part's keypoints."""
        body = env.data.body(self.part)
        return body.xpos + self.part_keypoints @ body.xmat.reshape(3, 3).T

    def keypoint_targets(self, env) -> np.ndarray:
        """(K, 3) where the keypoints are when the part is seated."""
        pos, rot = self.fixture_pose(env)
        return pos + self.seated_keypoints @ rot.T

    def keypoint_distance(self, env) -> float:
        points, targets = self.keypoints(env), self.keypoint_targets(env)
        orders = (targets, targets[::-1]) if self.half_turn_symmetric else (targets,)
        return float(min(np.linalg.norm(points - t, axis=1).mean() for t in orders))

    def success(self, env) -> bool:
        self._update_milestones(env)  # the env calls success first each step
        return self.keypoint_distance(env) < self.success_distance

    def _update_milestones(self, env) -> None:
        tip, tip_yaw = self.plug_tip(env)
        mouth, fixture_yaw = self.port_mouth(env)
        period = np.pi if self.half_turn_symmetric else 2 * np.pi
        lateral = float(np.linalg.norm(tip[:2] - mouth[:2]))
        height = float(tip[2] - mouth[2])  # above the face: positive
        turned = (abs(wrap_angle(fixture_yaw - tip_yaw, period)) < self.fit_yaw
                  and float(np.linalg.norm(tip - mouth)) < self.near_mouth)
        self.turned |= turned
        self.over_axis |= turned and lateral < self.fit_lateral and height < self.at_face
        # inside the opening, not beside the fixture: an entered tip stays within the catch
        self.entered |= height < -self.entered_depth and lateral < 2 * self.fit_lateral

    def milestones(self, env) -> dict[str, bool]:
        """``turned``, ``over_axis`` and ``entered`` (the class docstring): where
        the episodes that did not succeed stopped."""
        return {"turned": bool(self.turned), "over_axis": bool(self.over_axis),
                "entered": bool(self.entered)}

    def plug_tip(self, env) -> tuple[np.ndarray, float]:
        """The part's tip on its axis (z = ``tip_z`` in the part frame) and its yaw."""
        body = env.data.body(self.part)
        rot = body.xmat.reshape(3, 3)
        return body.xpos + rot @ np.array([0.0, 0.0, self.tip_z]), quat_yaw(body.xquat)

    def port_mouth(self, env) -> tuple[np.ndarray, float]:
        """The centre of the fixture's face on the insertion axis and its yaw."""
        pos, _ = self.fixture_pose(env)
        return pos + np.array([0.0, 0.0, self.mouth_height]), self.fixture_yaw

    def touching(self, env, threshold: float = 0.5) -> bool:
        """Whether the physics reports more than ``threshold`` N of part-fixture contact."""
        return env.body_contact_force(self._part_body, self._fixture_body) > threshold

    def privileged_state(self, env) -> dict[str, np.ndarray]:
        pos, _ = self.fixture_pose(env)
        body = env.data.body(self.part)
        return {
            f"{self.fixture}_pos": pos.astype(np.float32),
            f"{self.fixture}_yaw": np.array([self.fixture_yaw], dtype=np.float32),
            f"{self.part}_pos": body.xpos.astype(np.float32),
            f"{self.part}_quat": body.xquat.astype(np.float32),
            "keypoint_distance": np.array([self.keypoint_distance(env)], dtype=np.float32),
        }

    def expert(self, env, rng: np.random.Generator) -> Expert:
        return self.expert_type(self, env, rng)
