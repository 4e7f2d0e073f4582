"""``plug``: power-plug insertion. A two-pin plug, held in the gripper, goes into a socket.

Geometry (mm; plug frame: x along the line of the pins, y across the plug's
thickness, i.e. the fingers' squeeze direction, z up, origin at the grasp
centre = TCP):

* Plug (41 g), after the Europlug: a body 34 x 13 x 25 mm (z from +6 to -19)
  whose faces carry a 3 x 4 grid of grip dots (0.35 mm high, 1.6 mm across, as
  tactile geometry only: the collision body is a plain box), a cable sleeve on
  top, and two round pins, 4.0 mm across with rounded tips, 19 mm apart and
  19 mm long (tips at z = -38). The pins lie outside the pads' 14.2 mm field of
  view: the sensor sees the body it holds, and a pin touching the socket shows
  as a change of the force and shear on the pad.
* Socket (a mocap body on the table): a block 39.6 x 20.6 x 20 mm built of five
  boxes that leave two square holes, 4.6 x 4.6 mm and 20 mm deep, 19 mm apart:
  0.3 mm clearance per side around each pin. The socket's position is
  randomised within +-40 mm and its yaw within +-60 degrees (the plug is
  symmetric under a half turn, so either way round fits); the gripper starts
  40-70 mm above it, up to 30 mm off laterally, upright with yaw 0, holding the
  plug.

Seated, the body rests on the socket with the pins 19 mm deep (tips 1 mm above
the holes' floor) and the fingers 4 mm above the socket.

Success (keypoint distance, as in ManiFeel): the mean distance of the two pin
tips to their places in the seated pose (the nearer of the two assignments) is
below 5 mm, i.e. the pins are at least 14 of their 19 mm in.

Expert (privileged state, reacts to contact): it turns the plug to the
socket's yaw and approaches with a 2.5-4 mm lateral error in a random direction
(about ten times the clearance, so the pins land on the socket's face), descends
until the physics reports plug-socket contact, then lifts 1.5 mm, moves onto the
true axis (within 0.1 mm) and inserts, servoing the pins onto the holes.
"""

from __future__ import annotations

import mujoco
import numpy as np

from tacimag.sim.scene import TaskScene
from tacimag.sim.tasks.base import Expert, Task
from tacimag.sim.tasks.usb import (
    InsertionExpert,
    body_contact_force,
    box_geom,
    quat_yaw,
    yaw_quat,
)

# plug, metres (plug frame)
BODY_HALF_X = 0.017
BODY_HALF_Y = 0.0065  # the grip dots stand DOT_HEIGHT proud of this
BODY_TOP = 0.006
BODY_BOTTOM = -0.019
DOT_HEIGHT = 0.00035
DOT_RADIUS = 0.0010  # sphere radius; the dot is a cap 1.6 mm across
DOT_XS = (-0.0042, 0.0, 0.0042)
DOT_ZS = (0.0025, -0.001, -0.0045, -0.008)
PIN_RADIUS = 0.002
PIN_SPACING = 0.019
PIN_LENGTH = 0.019
TIP_Z = BODY_BOTTOM - PIN_LENGTH  # -0.038
BODY_MASS = 0.035
PIN_MASS = 0.003
# socket, metres (socket frame: origin on the table, midway between the holes)
HOLE_HALF = 0.0023
SOCKET_HEIGHT = 0.020
SOCKET_WALL = 0.008
SOCKET_CONTACT = 'priority="2" solref="0.004 1" solimp="0.95 0.99 0.0002"'
SOCKET_XY_RANGE = 0.04
SOCKET_YAW_RANGE = np.pi / 3
# success
X_PIN = PIN_SPACING / 2
KEYPOINTS = np.array([[X_PIN, 0.0, TIP_Z], [-X_PIN, 0.0, TIP_Z]])  # the pin tips, plug frame
SEATED_TIP_Z = SOCKET_HEIGHT - PIN_LENGTH
KEYPOINT_TARGETS = np.array([[X_PIN, 0.0, SEATED_TIP_Z], [-X_PIN, 0.0, SEATED_TIP_Z]])
SUCCESS_DISTANCE = 0.005


class PlugInsertion(Task):
    name = "plug"
    camera = "wrist"
    uses_gripper = False
    max_episode_steps = 120

    def scene(self) -> TaskScene:
        assets = """
    <material name="plug_body" rgba="0.15 0.15 0.16 1"/>
    <material name="plug_pin" rgba="0.8 0.72 0.45 1" specular="0.8" shininess="0.6"/>
    <material name="plug_sleeve" rgba="0.1 0.1 0.1 1"/>
    <material name="socket" rgba="0.93 0.92 0.88 1"/>"""
        return TaskScene(worldbody=self._plug_mjcf() + self._socket_mjcf(), assets=assets)

    @staticmethod
    def _plug_mjcf() -> str:
        bz, bc = (BODY_TOP - BODY_BOTTOM) / 2, (BODY_TOP + BODY_BOTTOM) / 2
        geoms = [
            box_geom("plug_body", "solid", (0, 0, bc), (BODY_HALF_X, BODY_HALF_Y + DOT_HEIGHT, bz),
                 f'material="plug_body" mass="{BODY_MASS}" friction="0.6 0.02 0.001"'),
            f'<geom class="visual" type="cylinder" pos="0 0 {BODY_TOP + 0.006:.4f}" '
            'size="0.0035 0.006" material="plug_sleeve"/>',
            box_geom("plug_tactile_body", "tactile", (0, 0, bc), (BODY_HALF_X, BODY_HALF_Y, bz)),
        ]
        top = BODY_BOTTOM + 0.002  # the pins start inside the body
        for i, x in enumerate((X_PIN, -X_PIN)):
            geoms.append(
                f'<geom name="plug_pin{i}" class="solid" type="cylinder" size="{PIN_RADIUS}" '
                f'fromto="{x} 0 {top:.4f} {x} 0 {TIP_Z:.4f}" '
                f'material="plug_pin" mass="{PIN_MASS}"/>'
            )
            geoms.append(
                f'<geom class="tactile" type="cylinder" size="{PIN_RADIUS}" '
                f'fromto="{x} 0 {top:.4f} {x} 0 {TIP_Z:.4f}"/>'
            )
        centre_offset = BODY_HALF_Y + DOT_HEIGHT - DOT_RADIUS  # sphere centre, inside the face
        for side, s in (("l", 1.0), ("r", -1.0)):
            for j, z in enumerate(DOT_ZS):
                for k, x in enumerate(DOT_XS):
                    geoms.append(
                        f'<geom name="plug_dot_{side}{j}{k}" class="tactile" type="sphere" '
                        f'size="{DOT_RADIUS}" pos="{x} {s * centre_offset:.5f} {z}"/>'
                    )
        body = "\n      ".join(geoms)
        return f"""
    <body name="plug" pos="0 0 0.3">
      <freejoint name="plug"/>
      {body}
    </body>"""

    @staticmethod
    def _socket_mjcf() -> str:
        h, w, x, z = HOLE_HALF, SOCKET_WALL, X_PIN, SOCKET_HEIGHT / 2
        out_x = x + h + w
        blocks = [
            ((0, h + w / 2, z), (out_x, w / 2, z)),  # +y wall
            ((0, -h - w / 2, z), (out_x, w / 2, z)),  # -y wall
            ((0, 0, z), (x - h, h, z)),  # between the holes
            ((x + h + w / 2, 0, z), (w / 2, h, z)),  # outer ends
            ((-x - h - w / 2, 0, z), (w / 2, h, z)),
        ]
        geoms = [
            box_geom(f"socket_wall{i}", "solid", pos, half, f'material="socket" {SOCKET_CONTACT}')
            for i, (pos, half) in enumerate(blocks)
        ]
        for s in (1.0, -1.0):  # dark hole floors (looks only)
            geoms.append(box_geom("", "visual", (s * x, 0, 0.0001), (h, h, 0.0001),
                              'rgba="0.05 0.05 0.05 1"'))
        body = "\n      ".join(geoms)
        return f"""
    <body name="socket" mocap="true" pos="0 0 0">
      {body}
    </body>"""

    # ------------------------------------------------------------ episode
    def reset(self, env, rng: np.random.Generator, options: dict | None = None) -> None:
        m, d = env.model, env.data
        xy = rng.uniform(-SOCKET_XY_RANGE, SOCKET_XY_RANGE, size=2)
        self.socket_yaw = float(rng.uniform(-SOCKET_YAW_RANGE, SOCKET_YAW_RANGE))
        mocap = m.body("socket").mocapid[0]
        d.mocap_pos[mocap] = [xy[0], xy[1], 0.0]
        d.mocap_quat[mocap] = yaw_quat(self.socket_yaw)
        start_xy = xy + rng.uniform(-0.03, 0.03, size=2)
        start_z = SOCKET_HEIGHT - TIP_Z + rng.uniform(0.04, 0.07)
        tcp = np.array([start_xy[0], start_xy[1], start_z])
        env.set_gripper_pose(tcp, opening=2 * (BODY_HALF_Y + DOT_HEIGHT))
        adr = m.joint("plug").qposadr[0]
        d.qpos[adr : adr + 3] = tcp
        d.qpos[adr + 3 : adr + 7] = [1.0, 0.0, 0.0, 0.0]
        env.set_finger_target(1.0)
        env.settle(steps=8)
        self._plug_body = m.body("plug").id
        self._socket_body = m.body("socket").id

    def _socket_pose(self, env) -> tuple[np.ndarray, np.ndarray]:
        mocap = env.model.body("socket").mocapid[0]
        pos = env.data.mocap_pos[mocap].copy()
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, env.data.mocap_quat[mocap])
        return pos, rot.reshape(3, 3)

    def keypoints(self, env) -> np.ndarray:
        """(2, 3) world positions of the pin tips."""
        body = env.data.body("plug")
        return body.xpos + KEYPOINTS @ body.xmat.reshape(3, 3).T

    def keypoint_targets(self, env) -> np.ndarray:
        """(2, 3) where the pin tips are when the plug is seated."""
        pos, rot = self._socket_pose(env)
        return pos + KEYPOINT_TARGETS @ rot.T

    def keypoint_distance(self, env) -> float:
        points, targets = self.keypoints(env), self.keypoint_targets(env)
        return float(min(np.linalg.norm(points - t, axis=1).mean() for t in (targets, targets[::-1])))

    def success(self, env) -> bool:
        return self.keypoint_distance(env) < SUCCESS_DISTANCE

    def plug_tip(self, env) -> tuple[np.ndarray, float]:
        """The midpoint of the pin tips and the plug's yaw."""
        body = env.data.body("plug")
        rot = body.xmat.reshape(3, 3)
        return body.xpos + rot @ np.array([0.0, 0.0, TIP_Z]), quat_yaw(body.xquat)

    def port_mouth(self, env) -> tuple[np.ndarray, float]:
        """The centre of the socket's face and the socket's yaw."""
        pos, _ = self._socket_pose(env)
        return pos + np.array([0.0, 0.0, SOCKET_HEIGHT]), self.socket_yaw

    def touching(self, env, threshold: float = 0.5) -> bool:
        return body_contact_force(env, self._plug_body, self._socket_body) > threshold

    def privileged_state(self, env) -> dict[str, np.ndarray]:
        pos, _ = self._socket_pose(env)
        body = env.data.body("plug")
        return {
            "socket_pos": pos.astype(np.float32),
            "socket_yaw": np.array([self.socket_yaw], dtype=np.float32),
            "plug_pos": body.xpos.astype(np.float32),
            "plug_quat": body.xquat.astype(np.float32),
            "keypoint_distance": np.array([self.keypoint_distance(env)], dtype=np.float32),
        }

    def expert(self, env, rng: np.random.Generator) -> Expert:
        return PlugInsertionExpert(self, env, rng)


class PlugInsertionExpert(InsertionExpert):
    """The insertion expert with power-plug tolerances (0.3 mm, half-turn symmetric)."""

    axis_tolerance = 0.0001
    yaw_tolerance = 0.003  # 19 mm between the pins: 0.03 mm at each pin
    yaw_period = np.pi  # the plug fits either way round
