"""``plug``: power-plug insertion. A two-pin plug, held in the gripper, goes into a socket.

Geometry (mm; plug frame: x along the line of the pins, y across the plug's
thickness, i.e. the fingers' squeeze direction, z up, origin at the grasp
centre = TCP):

* Plug (41 g), after the Europlug: a body 34 x 13 x 25 mm (z from +6 to -19)
  whose faces carry a 3 x 4 grid of grip dots (0.35 mm high, 1.5 mm across, as
  tactile geometry only: the collision body is a plain box), and two round
  pins, 4.0 mm across with flat ends (collision cylinders), 19 mm apart and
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

As in ``usb``, the socket's contacts are stiff (solref 4 ms, with priority),
so that the solver's penetration stays far below the clearance; the pins are
flat-ended because rounded (capsule) tips let a 1 mm misalignment slide in.
0.8 mm off the axis, or 3.4 degrees off in yaw, the pins do not go in.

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

from tacimag.sim.meshes import to_binary_stl
from tacimag.sim.scene import TaskScene
from tacimag.sim.tasks.base import Expert, Task
from tacimag.sim.tasks.usb import (
    InsertionExpert,
    body_contact_force,
    box_geom,
    box_mesh,
    quat_yaw,
    yaw_quat,
)

# plug, metres (plug frame)
BODY_HALF_X = 0.017
BODY_HALF_Y = 0.0065  # the grip dots stand DOT_HEIGHT proud of this
BODY_TOP = 0.006
BODY_BOTTOM = -0.019
DOT_HEIGHT = 0.00035
DOT_RADIUS = 0.0010  # of the dot's sphere; the dot, a cap, is 1.5 mm across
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


def _cylinder(centre: np.ndarray, radius: float, length: float, sides: int = 24):
    """A z-aligned cylinder as (vertices, faces), outward winding."""
    angle = 2 * np.pi * np.arange(sides) / sides
    ring = np.stack([radius * np.cos(angle), radius * np.sin(angle), np.zeros(sides)], 1)
    vertices = np.concatenate([ring - [0, 0, length / 2], ring + [0, 0, length / 2],
                               [[0, 0, -length / 2], [0, 0, length / 2]]]) + centre
    i, j = np.arange(sides), (np.arange(sides) + 1) % sides
    bottom, top = 2 * sides, 2 * sides + 1
    faces = np.concatenate([
        np.stack([i, j, j + sides], 1), np.stack([i, j + sides, i + sides], 1),
        np.stack([np.full(sides, bottom), j, i], 1),
        np.stack([np.full(sides, top), i + sides, j + sides], 1),
    ])
    return vertices, faces


def _cap(centre: np.ndarray, normal_y: float, radius: float, height: float,
         rings: int = 4, sides: int = 16):
    """A spherical cap (a grip dot) of ``radius`` and ``height`` standing on a face
    whose outward normal is ``normal_y`` (+1 or -1) times y, its base centred at
    ``centre``; closed by its base. Returns (vertices, faces), outward winding."""
    theta_max = np.arccos(1.0 - height / radius)
    theta = theta_max * np.arange(rings + 1)[::-1] / rings  # base ring first, apex last
    angle = 2 * np.pi * np.arange(sides) / sides
    sin_t, cos_t = np.sin(theta)[:, None], np.cos(theta)[:, None]
    y = np.broadcast_to(radius * (cos_t - 1.0) + height, (rings + 1, sides))  # y is up here
    rings_xyz = np.stack([radius * sin_t * np.cos(angle), y, radius * sin_t * np.sin(angle)], -1)
    vertices = np.concatenate([rings_xyz[:-1].reshape(-1, 3), [[0, height, 0], [0, 0, 0]]])
    apex, base = rings * sides, rings * sides + 1
    i, j = np.arange(sides), (np.arange(sides) + 1) % sides
    faces = [np.stack([np.full(sides, base), i, j], 1)]
    for r in range(rings - 1):
        a, b = r * sides, (r + 1) * sides
        faces += [np.stack([a + i, b + i, a + j], 1), np.stack([a + j, b + i, b + j], 1)]
    a = (rings - 1) * sides
    faces.append(np.stack([a + i, np.full(sides, apex), a + j], 1))
    faces = np.concatenate(faces)
    if normal_y < 0:  # mirror onto the -y face, keeping the winding outward
        vertices = vertices * [1, -1, 1]
        faces = faces[:, ::-1]
    return vertices + centre, faces


def _merged_stl(parts) -> bytes:
    """One binary STL of several (vertices, faces) meshes."""
    offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    return to_binary_stl(np.concatenate([v for v, _ in parts]),
                         np.concatenate([f + o for (_, f), o in zip(parts, offsets)]))


class PlugInsertion(Task):
    name = "plug"
    camera = "wrist"
    uses_gripper = False
    max_episode_steps = 120

    def scene(self) -> TaskScene:
        plug, plug_meshes = self._plug_mjcf()
        socket, socket_meshes = self._socket_mjcf()
        meshes = {**plug_meshes, **socket_meshes}
        assets = "".join(f'\n    <mesh name="{name[:-4]}" file="{name}"/>' for name in meshes)
        assets += """
    <material name="plug_body" rgba="0.15 0.15 0.16 1"/>
    <material name="plug_pin" rgba="0.8 0.72 0.45 1" specular="0.8" shininess="0.6"/>
    <material name="socket" rgba="0.93 0.92 0.88 1"/>"""
        return TaskScene(worldbody=plug + socket, assets=assets, mesh_files=meshes)

    @staticmethod
    def _plug_mjcf() -> tuple[str, dict[str, bytes]]:
        bz, bc = (BODY_TOP - BODY_BOTTOM) / 2, (BODY_TOP + BODY_BOTTOM) / 2
        top = BODY_BOTTOM + 0.002  # the pins start inside the body
        geoms = [
            box_geom("plug_body", "solid", (0, 0, bc), (BODY_HALF_X, BODY_HALF_Y + DOT_HEIGHT, bz),
                     f'material="plug_body" mass="{BODY_MASS}" friction="0.6 0.02 0.001"'),
            *(f'<geom name="plug_pin{i}" class="collision" type="cylinder" size="{PIN_RADIUS}" '
              f'fromto="{x} 0 {top:.4f} {x} 0 {TIP_Z:.4f}" mass="{PIN_MASS}"/>'
              for i, x in enumerate((X_PIN, -X_PIN))),
            '<geom class="visual" type="mesh" mesh="plug_pins" material="plug_pin"/>',
            # what the gel feels: the body's core and its grip dots (the pins lie
            # outside the pads' field of view)
            box_geom("plug_tactile_body", "tactile", (0, 0, bc), (BODY_HALF_X, BODY_HALF_Y, bz)),
            '<geom name="plug_tactile_dots" class="tactile" type="mesh" mesh="plug_dots"/>',
        ]
        pins = [_cylinder(np.array([x, 0.0, (top + TIP_Z) / 2]), PIN_RADIUS, top - TIP_Z)
                for x in (X_PIN, -X_PIN)]
        dots = [_cap(np.array([x, s * BODY_HALF_Y, z]), s, DOT_RADIUS, DOT_HEIGHT)
                for s in (1.0, -1.0) for z in DOT_ZS for x in DOT_XS]
        meshes = {"plug_pins.stl": _merged_stl(pins), "plug_dots.stl": _merged_stl(dots)}
        body = "\n      ".join(geoms)
        return f"""
    <body name="plug" pos="0 0 0.3">
      <freejoint name="plug"/>
      {body}
    </body>""", meshes

    @staticmethod
    def _socket_mjcf() -> tuple[str, dict[str, bytes]]:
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
            *(box_geom(f"socket_wall{i}", "collision", pos, half, SOCKET_CONTACT)
              for i, (pos, half) in enumerate(blocks)),
            '<geom class="visual" type="mesh" mesh="socket" material="socket"/>',
        ]
        body = "\n      ".join(geoms)
        return f"""
    <body name="socket" mocap="true" pos="0 0 0">
      {body}
    </body>""", {"socket.stl": box_mesh(blocks)}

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
        return float(min(np.linalg.norm(points - t, axis=1).mean()
                         for t in (targets, targets[::-1])))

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
