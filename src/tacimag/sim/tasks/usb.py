"""``usb``: USB-A insertion. A plug, held in the gripper, goes into a keyed port.

Geometry (mm; plug frame: x across the plug's width, y across its thickness,
i.e. the fingers' squeeze direction, z up, origin at the grasp centre = TCP):

* Plug (15 g): a ribbed plastic grip 16 x 8 x 23 mm (z from +5 to -18), its
  faces carrying 0.3 mm grip ribs, and below it the metal shell, 12.0 x 4.5 mm
  and 12 mm long (tip at z = -30). The shell is hollow in its +y half only:
  the -y half holds the plug's contact insert, the +y half is a 11.2 x 1.85 mm
  slot, open at the tip, that takes the port's tongue. The ribs exist as
  tactile geometry only (what the gel feels); the collision grip is a plain box.
* Port (a mocap body on the table): an opening of 12.5 x 5.0 mm, 13 mm deep,
  in four box walls 6 mm thick, i.e. 0.25 mm clearance per side; inside it a
  tongue 10.4 x 1.15 mm, 11.5 mm tall, in the opening's +y half (0.35-0.4 mm
  clear of the plug's slot once the shell is in the opening). The plug fits
  one way round only: turned by 180 degrees its insert lands on the tongue.
  The port's position is randomised within +-40 mm and its yaw within
  +-60 degrees; the gripper starts 40-70 mm above it, up to 30 mm off laterally,
  upright with yaw 0, holding the plug.

The port's contacts are stiff (solref 4 ms, with priority over the plug's), so
that the solver's penetration (about 0.03 mm) stays far below the clearance:
with the default soft contacts the box edges acted as 1.5 mm chamfers. 0.8 mm
off the axis, or 3.4 degrees off in yaw, the shell does not go in.

Seated, the grip rests on the port's walls with the shell 12 mm deep (tip 1 mm
above the port's floor) and the fingers 3 mm above the port.

Success (keypoint distance, as in ManiFeel): the mean distance of two keypoints
at the ends of the shell's tip edge (x = +-5 mm, y = 0) to their places in the
seated pose is below 4 mm, i.e. the shell is at least 8 of its 12 mm in.

Expert (privileged state, reacts to contact): it turns the plug to the port's
yaw and approaches with a 2.5-4 mm lateral error in a random direction (ten
times the clearance, so the shell lands on the port's rim), descends until the
physics reports plug-port contact, then lifts 1.5 mm, moves onto the true port
axis (within 0.1 mm) and inserts, servoing the shell's tip onto the axis.
"""

from __future__ import annotations

import mujoco
import numpy as np

from tacimag.sim.meshes import to_binary_stl
from tacimag.sim.scene import TaskScene
from tacimag.sim.tasks.base import Expert, Task

# plug, metres (plug frame)
SHELL_HALF_X = 0.0060
SHELL_HALF_Y = 0.00225
SHELL_WALL = 0.0004
SHELL_LENGTH = 0.012
GRIP_HALF_X = 0.008
GRIP_HALF_Y = 0.004  # the ribs stand RIB_HEIGHT proud of this
GRIP_TOP = 0.005
GRIP_BOTTOM = -0.018
TIP_Z = GRIP_BOTTOM - SHELL_LENGTH  # -0.030
RIB_HEIGHT = 0.0003
RIB_HALF_WIDTH = 0.0004
RIB_PITCH = 0.0025
RIB_ZS = tuple(GRIP_TOP - 0.0015 - RIB_PITCH * k for k in range(6))
GRIP_MASS = 0.011  # kg; the shell's boxes add 4 g
# port, metres (port frame: origin on the table at the opening's axis)
PORT_HALF_X = 0.00625
PORT_HALF_Y = 0.0025
PORT_DEPTH = 0.013
PORT_WALL = 0.006
TONGUE_HALF_X = 0.0052
TONGUE_Y = (0.00035, 0.0015)  # the tongue's y extent, in the opening's +y half
TONGUE_HEIGHT = 0.0115
# stiff plug-port contacts (the port's settings win: higher priority), so that
# the solver's penetration stays well under the clearance scale
PORT_CONTACT = 'priority="2" solref="0.004 1" solimp="0.95 0.99 0.0002"'
PORT_XY_RANGE = 0.04
PORT_YAW_RANGE = np.pi / 3
# success
KEYPOINTS = np.array([[0.005, 0.0, TIP_Z], [-0.005, 0.0, TIP_Z]])  # plug frame
SEATED_TIP_Z = PORT_DEPTH - SHELL_LENGTH  # tip height in the port frame when seated
KEYPOINT_TARGETS = np.array([[0.005, 0.0, SEATED_TIP_Z], [-0.005, 0.0, SEATED_TIP_Z]])
SUCCESS_DISTANCE = 0.004


# ---------------------------------------------------------------- shared helpers
def quat_yaw(quat_wxyz) -> float:
    """Rotation about world z of a frame given by its quaternion (radians)."""
    w, x, y, z = quat_wxyz
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def wrap_angle(angle: float, period: float = 2 * np.pi) -> float:
    """``angle`` mapped into [-period / 2, period / 2)."""
    return float((angle + period / 2) % period - period / 2)


def rotation_towards(current_quat, target_quat, gain: float = 0.5) -> np.ndarray:
    """Rotation part of an action that turns the gripper towards ``target_quat``.

    The action's rotation is an axis-angle in the world frame, 0.05 rad per unit.
    """
    inverse = np.empty(4)
    mujoco.mju_negQuat(inverse, np.asarray(current_quat, dtype=float))
    error = np.empty(4)
    mujoco.mju_mulQuat(error, np.asarray(target_quat, dtype=float), inverse)
    axis_angle = np.empty(3)
    mujoco.mju_quat2Vel(axis_angle, error, 1.0)
    return np.clip(gain * axis_angle / 0.05, -1.0, 1.0)


def body_contact_force(env, body_a: int, body_b: int) -> float:
    """Total normal force (N) of the contacts between two bodies."""
    m, d = env.model, env.data
    if d.ncon == 0:
        return 0.0
    bodies = m.geom_bodyid[d.contact.geom[: d.ncon]]
    pair = ((bodies[:, 0] == body_a) & (bodies[:, 1] == body_b)) | (
        (bodies[:, 0] == body_b) & (bodies[:, 1] == body_a)
    )
    total = 0.0
    force = np.zeros(6)
    for i in np.flatnonzero(pair):
        mujoco.mj_contactForce(m, d, int(i), force)
        total += force[0]
    return total


def box_geom(name: str, cls: str, pos, half, extra: str = "") -> str:
    """An MJCF box geom (``name`` may be empty); ``half`` are its half-sizes."""
    p = " ".join(f"{v:.6f}" for v in pos)
    s = " ".join(f"{v:.6f}" for v in half)
    label = f'name="{name}" ' if name else ""
    return f'<geom {label}class="{cls}" type="box" pos="{p}" size="{s}" {extra}/>'


_BOX_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
_BOX_FACES = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                       [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])


def box_mesh(boxes) -> bytes:
    """Binary STL of a set of axis-aligned boxes ``[(centre, half_sizes), ...]``.

    One mesh geom renders in one draw call where separate box geoms take one
    each: the task's looks and tactile details cost less rendering time.
    """
    vertices = [np.asarray(pos) + _BOX_CORNERS * np.asarray(half) for pos, half in boxes]
    faces = [_BOX_FACES + 8 * i for i in range(len(boxes))]
    return to_binary_stl(np.concatenate(vertices), np.concatenate(faces))


class InsertionExpert(Expert):
    """Approach with a lateral error, touch, lift, correct onto the axis, insert.

    The task provides ``plug_tip(env)`` and ``port_mouth(env)`` (a point and a
    yaw each: the plug's reference point and where it enters the port) and
    ``touching(env)``. Subclasses set the tolerances.
    """

    error_range = (0.0025, 0.004)  # m, lateral approach error
    hover = 0.005  # m above the mouth before descending
    lift = 0.0015  # m above the rim for the correction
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
                self.correct_z = max(tip[2], mouth[2]) + self.lift
        elif self.phase == "correct":
            goal = np.array([*mouth[:2], self.correct_z])
            position = self._position_action(tip, goal, 0.004)
            if lateral < self.axis_tolerance and abs(yaw_error) < self.yaw_tolerance:
                self.phase = "insert"
        else:  # insert: push down, keep the tip on the axis
            goal = np.array([*mouth[:2], tip[2] - self.insert_step])
            position = self._position_action(tip, goal, self.insert_step)
        target_quat = np.empty(4)
        mujoco.mju_mulQuat(target_quat, yaw_quat(yaw_error), yaw_quat(quat_yaw(env.tcp_quat)))
        rotation = rotation_towards(env.tcp_quat, target_quat)
        return np.concatenate([position, rotation]).astype(np.float32)


# ---------------------------------------------------------------- the task
class UsbInsertion(Task):
    name = "usb"
    camera = "wrist"
    uses_gripper = False
    max_episode_steps = 120

    def scene(self) -> TaskScene:
        plug, plug_meshes = self._plug_mjcf()
        port, port_meshes = self._port_mjcf()
        meshes = {**plug_meshes, **port_meshes}
        assets = "".join(f'\n    <mesh name="{name[:-4]}" file="{name}"/>' for name in meshes)
        assets += """
    <material name="usb_grip" rgba="0.12 0.12 0.13 1"/>
    <material name="usb_metal" rgba="0.78 0.78 0.8 1" specular="0.8" shininess="0.6"/>
    <material name="usb_housing" rgba="0.28 0.3 0.34 1"/>
    <material name="usb_tongue" rgba="0.1 0.35 0.85 1"/>"""
        return TaskScene(worldbody=plug + port, assets=assets, mesh_files=meshes)

    @staticmethod
    def _plug_mjcf() -> tuple[str, dict[str, bytes]]:
        gx, gy = GRIP_HALF_X, GRIP_HALF_Y + RIB_HEIGHT
        gz, gc = (GRIP_TOP - GRIP_BOTTOM) / 2, (GRIP_TOP + GRIP_BOTTOM) / 2
        sx, sy, t = SHELL_HALF_X, SHELL_HALF_Y, SHELL_WALL
        sz, sc = SHELL_LENGTH / 2, GRIP_BOTTOM - SHELL_LENGTH / 2
        shell = [
            # the -y half of the shell with the contact insert, solid
            ("low", (0, -sy / 2, sc), (sx, sy / 2, sz), 0.003),
            ("top", (0, sy - t / 2, sc), (sx - t, t / 2, sz), 0.0005),
            ("side0", (sx - t / 2, sy / 2, sc), (t / 2, sy / 2, sz), 0.00025),
            ("side1", (-sx + t / 2, sy / 2, sc), (t / 2, sy / 2, sz), 0.00025),
        ]
        ribs = [((0, s * (GRIP_HALF_Y + RIB_HEIGHT / 2), z), (gx - 0.0005, RIB_HEIGHT / 2,
                 RIB_HALF_WIDTH)) for z in RIB_ZS for s in (1.0, -1.0)]
        geoms = [
            # the grip collides and is seen; the shell's boxes collide, one mesh is seen
            box_geom("plug_grip", "solid", (0, 0, gc), (gx, gy, gz),
                     f'material="usb_grip" mass="{GRIP_MASS}" friction="0.6 0.02 0.001"'),
            *(box_geom(f"plug_shell_{n}", "collision", pos, half, f'mass="{mass}"')
              for n, pos, half, mass in shell),
            '<geom class="visual" type="mesh" mesh="usb_shell" material="usb_metal"/>',
            # what the gel feels: the grip's core and its ribs
            box_geom("plug_tactile_grip", "tactile", (0, 0, gc), (gx, GRIP_HALF_Y, gz)),
            '<geom name="plug_tactile_ribs" class="tactile" type="mesh" mesh="usb_ribs"/>',
        ]
        meshes = {
            "usb_shell.stl": box_mesh([(pos, half) for _, pos, half, _ in shell]),
            "usb_ribs.stl": box_mesh(ribs),
        }
        body = "\n      ".join(geoms)
        return f"""
    <body name="plug" pos="0 0 0.3">
      <freejoint name="plug"/>
      {body}
    </body>""", meshes

    @staticmethod
    def _port_mjcf() -> tuple[str, dict[str, bytes]]:
        a, b, w, h = PORT_HALF_X, PORT_HALF_Y, PORT_WALL, PORT_DEPTH
        walls = [
            ((a + w / 2, 0, h / 2), (w / 2, b + w, h / 2)),
            ((-a - w / 2, 0, h / 2), (w / 2, b + w, h / 2)),
            ((0, b + w / 2, h / 2), (a, w / 2, h / 2)),
            ((0, -b - w / 2, h / 2), (a, w / 2, h / 2)),
        ]
        ty0, ty1 = TONGUE_Y
        geoms = [
            *(box_geom(f"port_wall{i}", "collision", pos, half, PORT_CONTACT)
              for i, (pos, half) in enumerate(walls)),
            box_geom("port_tongue", "solid", (0, (ty0 + ty1) / 2, TONGUE_HEIGHT / 2),
                     (TONGUE_HALF_X, (ty1 - ty0) / 2, TONGUE_HEIGHT / 2),
                     f'material="usb_tongue" {PORT_CONTACT}'),
            '<geom class="visual" type="mesh" mesh="usb_housing" material="usb_housing"/>',
            '<geom class="visual" type="mesh" mesh="usb_frame" material="usb_metal"/>',
        ]
        # seen: the walls with a floor, and a metal frame around the opening
        r, z = 0.0006, h + 0.00005
        frame = [((a + r, 0, z), (r, b + 2 * r, 0.00005)),
                 ((-a - r, 0, z), (r, b + 2 * r, 0.00005)),
                 ((0, b + r, z), (a, r, 0.00005)), ((0, -b - r, z), (a, r, 0.00005))]
        meshes = {
            "usb_housing.stl": box_mesh([*walls, ((0, 0, 0.0001), (a, b, 0.0001))]),
            "usb_frame.stl": box_mesh(frame),
        }
        body = "\n      ".join(geoms)
        return f"""
    <body name="port" mocap="true" pos="0 0 0">
      {body}
    </body>""", meshes

    # ------------------------------------------------------------ episode
    def reset(self, env, rng: np.random.Generator, options: dict | None = None) -> None:
        m, d = env.model, env.data
        port_xy = rng.uniform(-PORT_XY_RANGE, PORT_XY_RANGE, size=2)
        self.port_yaw = float(rng.uniform(-PORT_YAW_RANGE, PORT_YAW_RANGE))
        mocap = m.body("port").mocapid[0]
        d.mocap_pos[mocap] = [port_xy[0], port_xy[1], 0.0]
        d.mocap_quat[mocap] = yaw_quat(self.port_yaw)
        start_xy = port_xy + rng.uniform(-0.03, 0.03, size=2)
        start_z = PORT_DEPTH - TIP_Z + rng.uniform(0.04, 0.07)
        tcp = np.array([start_xy[0], start_xy[1], start_z])
        env.set_gripper_pose(tcp, opening=2 * (GRIP_HALF_Y + RIB_HEIGHT))
        adr = m.joint("plug").qposadr[0]
        d.qpos[adr : adr + 3] = tcp
        d.qpos[adr + 3 : adr + 7] = [1.0, 0.0, 0.0, 0.0]
        env.set_finger_target(1.0)
        env.settle(steps=8)
        self._plug_body = m.body("plug").id
        self._port_body = m.body("port").id

    def _port_pose(self, env) -> tuple[np.ndarray, np.ndarray]:
        mocap = env.model.body("port").mocapid[0]
        pos = env.data.mocap_pos[mocap].copy()
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, env.data.mocap_quat[mocap])
        return pos, rot.reshape(3, 3)

    def keypoints(self, env) -> np.ndarray:
        """(2, 3) world positions of the plug's keypoints."""
        body = env.data.body("plug")
        return body.xpos + KEYPOINTS @ body.xmat.reshape(3, 3).T

    def keypoint_targets(self, env) -> np.ndarray:
        """(2, 3) where the keypoints are when the plug is seated."""
        pos, rot = self._port_pose(env)
        return pos + KEYPOINT_TARGETS @ rot.T

    def keypoint_distance(self, env) -> float:
        distances = np.linalg.norm(self.keypoints(env) - self.keypoint_targets(env), axis=1)
        return float(distances.mean())

    def success(self, env) -> bool:
        return self.keypoint_distance(env) < SUCCESS_DISTANCE

    def plug_tip(self, env) -> tuple[np.ndarray, float]:
        """The centre of the shell's tip edge and the plug's yaw."""
        body = env.data.body("plug")
        rot = body.xmat.reshape(3, 3)
        return body.xpos + rot @ np.array([0.0, 0.0, TIP_Z]), quat_yaw(body.xquat)

    def port_mouth(self, env) -> tuple[np.ndarray, float]:
        """The centre of the port's opening (top face) and the port's yaw."""
        pos, _ = self._port_pose(env)
        return pos + np.array([0.0, 0.0, PORT_DEPTH]), self.port_yaw

    def touching(self, env, threshold: float = 0.5) -> bool:
        return body_contact_force(env, self._plug_body, self._port_body) > threshold

    def privileged_state(self, env) -> dict[str, np.ndarray]:
        pos, _ = self._port_pose(env)
        body = env.data.body("plug")
        return {
            "port_pos": pos.astype(np.float32),
            "port_yaw": np.array([self.port_yaw], dtype=np.float32),
            "plug_pos": body.xpos.astype(np.float32),
            "plug_quat": body.xquat.astype(np.float32),
            "keypoint_distance": np.array([self.keypoint_distance(env)], dtype=np.float32),
        }

    def expert(self, env, rng: np.random.Generator) -> Expert:
        return UsbInsertionExpert(self, env, rng)


class UsbInsertionExpert(InsertionExpert):
    """The insertion expert with USB tolerances (0.25 mm clearance, keyed)."""

    axis_tolerance = 0.0001
    yaw_tolerance = 0.004
    yaw_period = 2 * np.pi  # keyed: only one way round fits
