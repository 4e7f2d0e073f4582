"""MJCF for the shared scene: table, lights, cameras and the sensorised gripper.

Frames and geometry (metres, world z up, table top at z = 0):

* ``gripper``: a floating body (free joint, gravity compensated) dragged by a
  mocap body ``tcp_target`` through a soft weld, i.e. task-space impedance
  control. Its frame is world-aligned when ``ee_quat = (1, 0, 0, 0)``, the
  fingers hanging along -z. The ``tcp`` site sits between the finger pads.
* Two fingers slide along +-y. The *left* finger is on +y; a finger's slide
  coordinate is the y of its inner gel surface, so the opening is twice it.
* Each sensorised finger carries a 2 mm gel pad (class ``gel``), 14.2 mm
  (along x) by 18.9 mm (along z), and an orthographic depth camera 10 mm behind
  the gel surface that renders only geom group 4 (``tactile``). Sensor frame:
  x_s = image columns, y_s = image rows (downwards), z_s = out of the gel
  towards the object. TacFF rows/cols follow the image rows/cols.

Geom classes follow MuJoCo Menagerie: ``visual`` (group 2, no contact),
``collision`` (group 3, hidden from cameras), ``solid`` (group 0, both), and
``tactile`` (group 4, no contact, massless: what the gel can feel; e.g. golf
ball dimples that the collision sphere does not have).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tacimag.sim.config import SimConfig

# Gripper and sensor geometry, metres.
GEL_THICKNESS = 0.002
GEL_HALF_X = 0.0071  # image height direction: 14.2 mm field of view
GEL_HALF_Z = 0.00945  # image width direction: 18.9 mm field of view
TACTILE_CAMERA_BEHIND = 0.010  # camera to gel surface
FINGER_TRAVEL = 0.026  # slide range of each finger: opening 0..52 mm
TCP_BELOW_PALM = 0.045
FINGER_KP = 1000.0  # N/m; with FINGER_FORCE this squeezes at most 8 N
FINGER_FORCE = 8.0
GRIPPER_MASS = 0.5

GROUP_VISUAL = 2
GROUP_TACTILE = 4


@dataclass
class TaskScene:
    """What a task adds to the shared scene (MJCF fragments)."""

    worldbody: str
    assets: str = ""
    mesh_files: dict[str, bytes] = field(default_factory=dict)
    contact: str = ""
    equality: str = ""


def look_at_xyaxes(eye, target, up=(0.0, 0.0, 1.0)) -> str:
    """MJCF ``xyaxes`` for a camera at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
    forward = target - eye
    forward /= np.linalg.norm(forward)
    x = np.cross(forward, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, forward)
    return " ".join(f"{v:.6f}" for v in (*x, *y))


def _finger(side: str, sensor: bool) -> str:
    """One finger body. ``side`` is 'left' (+y) or 'right' (-y)."""
    s = 1.0 if side == "left" else -1.0
    z_pad = -TCP_BELOW_PALM
    finger_half_y = 0.004
    finger_y = s * (GEL_THICKNESS + finger_half_y)
    pad_y = s * GEL_THICKNESS / 2
    # Camera axes: x_cam = -z (along the finger), y_cam = -s*x, looks along -s*y.
    cam_xyaxes = f"0 0 -1 {-s} 0 0"
    camera = (
        f'<camera name="tactile_{side}" pos="0 {s * TACTILE_CAMERA_BEHIND} {z_pad}" '
        f'xyaxes="{cam_xyaxes}" projection="orthographic" fovy="{2 * GEL_HALF_X}"/>'
        if sensor
        else ""
    )
    return f"""
      <body name="finger_{side}" pos="0 0 0" gravcomp="1">
        <joint name="finger_{side}" type="slide" axis="0 {s} 0" range="0 {FINGER_TRAVEL}"
               damping="2" armature="0.01"/>
        <geom class="solid" name="finger_{side}" type="box" material="finger"
              pos="0 {finger_y} -0.035" size="0.009 {finger_half_y} 0.025" mass="0.02"/>
        <geom class="gel" name="gel_{side}" pos="0 {pad_y} {z_pad}"
              size="{GEL_HALF_X} {GEL_THICKNESS / 2} {GEL_HALF_Z}"/>
        <site name="gel_{side}" pos="0 0 {z_pad}" xyaxes="{cam_xyaxes}" size="0.001"/>
        {camera}
      </body>"""


def build_mjcf(config: SimConfig, task: TaskScene) -> str:
    """The whole model as an MJCF string."""
    sides = {"left": ("left",), "right": ("right",), "both": ("left", "right")}[config.sensor_side]
    fingers = "".join(_finger(side, side in sides) for side in ("left", "right"))
    wrist_xyaxes = look_at_xyaxes((0.07, 0.0, 0.01), (0.0, 0.0, -0.07))
    front_xyaxes = look_at_xyaxes((0.32, 0.0, 0.26), (0.0, 0.0, 0.02))
    return f"""
<mujoco model="tacimag">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{config.physics_dt}" cone="elliptic" impratio="10"
          integrator="implicitfast" gravity="0 0 -9.81"/>
  <statistic extent="1" center="0 0 0.1"/>
  <visual>
    <map znear="0.001" zfar="3"/>
    <quality shadowsize="0" numslices="16" numstacks="16"/>
    <global offwidth="{max(config.camera_width, config.tactile_width, 64)}"
            offheight="{max(config.camera_height, config.tactile_height, 64)}"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
  </visual>
  <default>
    <default class="solid">
      <geom group="0" condim="4" friction="0.8 0.02 0.001"/>
    </default>
    <default class="visual">
      <geom group="{GROUP_VISUAL}" contype="0" conaffinity="0" density="0"/>
    </default>
    <default class="collision">
      <geom group="3" condim="4" friction="0.8 0.02 0.001"/>
    </default>
    <default class="tactile">
      <geom group="{GROUP_TACTILE}" contype="0" conaffinity="0" density="0" rgba="1 1 1 1"/>
    </default>
    <default class="gel">
      <geom type="box" group="0" condim="4" friction="1.2 0.02 0.002" priority="1"
            solref="0.005 1" solimp="0.95 0.99 0.001" mass="0.002" material="gel"/>
    </default>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.45 0.45 0.47" rgb2="0.4 0.4 0.42"
             width="64" height="64"/>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.6 0.68" rgb2="0.2 0.22 0.25"
             width="32" height="32"/>
    <material name="table" texture="grid" texrepeat="8 8" rgba="1 1 1 1"/>
    <material name="finger" rgba="0.2 0.2 0.22 1"/>
    <material name="palm" rgba="0.3 0.3 0.33 1"/>
    <material name="gel" rgba="0.75 0.75 0.8 1"/>
    {task.assets}
  </asset>
  <worldbody>
    <light name="top" pos="0 0 1.2" dir="0 0 -1" directional="true" castshadow="false"
           diffuse="0.6 0.6 0.6"/>
    <geom class="solid" name="table" type="box" pos="0 0 -0.02" size="0.4 0.4 0.02"
          material="table"/>
    <camera name="front" pos="0.32 0 0.26" xyaxes="{front_xyaxes}" fovy="50"/>
    <body name="tcp_target" mocap="true" pos="0 0 0.15"/>
    <body name="gripper" pos="0 0 {0.15 + TCP_BELOW_PALM}" gravcomp="1">
      <freejoint name="gripper"/>
      <inertial pos="0 0 0" mass="{GRIPPER_MASS}" diaginertia="0.002 0.002 0.002"/>
      <geom class="solid" name="palm" type="box" size="0.016 0.042 0.01" material="palm"
            mass="0"/>
      <site name="tcp" pos="0 0 {-TCP_BELOW_PALM}" size="0.002" rgba="1 0 0 0" group="5"/>
      <camera name="wrist" pos="0.07 0 0.01" xyaxes="{wrist_xyaxes}" fovy="70"/>
      {fingers}
    </body>
    {task.worldbody}
  </worldbody>
  <contact>
    <exclude body1="gripper" body2="finger_left"/>
    <exclude body1="gripper" body2="finger_right"/>
    {task.contact}
  </contact>
  <equality>
    <weld name="tcp_weld" body1="tcp_target" body2="gripper"
          relpose="0 0 {TCP_BELOW_PALM} 1 0 0 0" solref="0.02 1"/>
    {task.equality}
  </equality>
  <actuator>
    <position name="finger_left" joint="finger_left" kp="{FINGER_KP}" dampratio="1"
              ctrlrange="0 {FINGER_TRAVEL}" forcerange="-{FINGER_FORCE} {FINGER_FORCE}"/>
    <position name="finger_right" joint="finger_right" kp="{FINGER_KP}" dampratio="1"
              ctrlrange="0 {FINGER_TRAVEL}" forcerange="-{FINGER_FORCE} {FINGER_FORCE}"/>
  </actuator>
</mujoco>
"""
