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
* Socket (a mocap body on the table): a block 39.6 x 20.6 x 20 mm that leaves
  two square holes, 4.6 x 4.6 mm and 20 mm deep, 19 mm apart: 0.3 mm clearance
  per side around each pin. Each hole's top edges carry a 1 mm lead-in
  (45-degree bevels, collision geometry only), as the chamfered entries of a
  real socket. The socket's position is
  randomised within +-40 mm and its yaw within +-60 degrees (the plug is
  symmetric under a half turn, so either way round fits); the gripper starts
  40-70 mm above it, up to 30 mm off laterally, upright with yaw 0, holding the
  plug.

As in ``usb``, the socket's contacts are stiff (solref 4 ms, with priority),
so that the solver's penetration stays far below the clearance; the pins are
flat-ended because rounded (capsule) tips let any misalignment the lead-in
does not catch slide in. Pins up to about 1 mm off the axis (1.3 mm on some
approaches), pushed, are guided in by the bevels; 1.4 mm off, or 3.4 degrees
off in yaw, they do not go in. (Until the twenty-fifth session the holes had
no lead-in and 0.8 mm off the axis stopped the pins, ``docs/results.md``
section 34.)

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

Like ``usb``, this is an :class:`~tacimag.sim.tasks.base.InsertionTask` with an
:class:`~tacimag.sim.tasks.base.InsertionExpert`: only the geometry and the
tolerances are this module's.
"""

from __future__ import annotations

import numpy as np

from tacimag.sim.meshes import (
    box_mesh,
    merge_meshes,
    prism_mesh,
    spherical_cap,
    to_binary_stl,
)
from tacimag.sim.tasks.base import (
    STIFF_CONTACT,
    InsertionExpert,
    InsertionTask,
    box_geom,
    lead_in_walls,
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
SOCKET_LEAD_IN = 0.001  # the bevel on each hole's top edges
SOCKET_XY_RANGE = 0.04
SOCKET_YAW_RANGE = np.pi / 3
# success
X_PIN = PIN_SPACING / 2
KEYPOINTS = np.array([[X_PIN, 0.0, TIP_Z], [-X_PIN, 0.0, TIP_Z]])  # the pin tips, plug frame
SEATED_TIP_Z = SOCKET_HEIGHT - PIN_LENGTH
KEYPOINT_TARGETS = np.array([[X_PIN, 0.0, SEATED_TIP_Z], [-X_PIN, 0.0, SEATED_TIP_Z]])
SUCCESS_DISTANCE = 0.005


class PlugInsertionExpert(InsertionExpert):
    """The insertion expert with power-plug tolerances (0.3 mm, half-turn symmetric)."""

    axis_tolerance = 0.0001
    yaw_tolerance = 0.003  # 19 mm between the pins: 0.03 mm at each pin
    yaw_period = np.pi  # the plug fits either way round


class PlugInsertion(InsertionTask):
    name = "plug"
    part, fixture = "plug", "socket"
    fixture_xy_range = SOCKET_XY_RANGE
    fixture_yaw_range = SOCKET_YAW_RANGE
    mouth_height = SOCKET_HEIGHT
    tip_z = TIP_Z  # the midpoint of the pin tips
    grasp_opening = 2 * (BODY_HALF_Y + DOT_HEIGHT)
    part_keypoints = KEYPOINTS
    seated_keypoints = KEYPOINT_TARGETS
    half_turn_symmetric = True
    success_distance = SUCCESS_DISTANCE
    expert_type = PlugInsertionExpert
    # the lead-in catches the pins this far off the axis (the clearance and the bevel)
    fit_lateral = HOLE_HALF - PIN_RADIUS + SOCKET_LEAD_IN
    materials = """
    <material name="plug_body" rgba="0.15 0.15 0.16 1"/>
    <material name="plug_pin" rgba="0.8 0.72 0.45 1" specular="0.8" shininess="0.6"/>
    <material name="socket" rgba="0.93 0.92 0.88 1"/>"""

    def part_geoms(self) -> tuple[list[str], dict[str, bytes]]:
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
        pins = []
        for x in (X_PIN, -X_PIN):
            vertices, faces = prism_mesh(PIN_RADIUS, (top - TIP_Z) / 2, sides=24)
            pins.append((vertices + np.array([x, 0.0, (top + TIP_Z) / 2]), faces))
        dots = [spherical_cap(np.array([x, s * BODY_HALF_Y, z]), s, DOT_RADIUS, DOT_HEIGHT)
                for s in (1.0, -1.0) for z in DOT_ZS for x in DOT_XS]
        meshes = {"plug_pins.stl": to_binary_stl(*merge_meshes(pins)),
                  "plug_dots.stl": to_binary_stl(*merge_meshes(dots))}
        return geoms, meshes

    def fixture_geoms(self) -> tuple[list[str], dict[str, bytes]]:
        h, w, x, z = HOLE_HALF, SOCKET_WALL, X_PIN, SOCKET_HEIGHT / 2
        # collision: each hole in its own bevelled block, the blocks overlapping
        # between the holes (one body: they never collide with each other)
        walls = [((cx + dx, cy, cz), half, quat)
                 for dx in (x, -x)
                 for (cx, cy, cz), half, quat in lead_in_walls(h, h, w, SOCKET_HEIGHT,
                                                               SOCKET_LEAD_IN)]
        geoms = [
            *(box_geom(f"socket_wall{i}", "collision", pos, half, STIFF_CONTACT, quat=quat)
              for i, (pos, half, quat) in enumerate(walls)),
            '<geom class="visual" type="mesh" mesh="socket" material="socket"/>',
        ]
        # seen: the block with its two square holes (the bevels are not drawn)
        out_x = x + h + w
        blocks = [
            ((0, h + w / 2, z), (out_x, w / 2, z)),  # +y wall
            ((0, -h - w / 2, z), (out_x, w / 2, z)),  # -y wall
            ((0, 0, z), (x - h, h, z)),  # between the holes
            ((x + h + w / 2, 0, z), (w / 2, h, z)),  # outer ends
            ((-x - h - w / 2, 0, z), (w / 2, h, z)),
        ]
        return geoms, {"socket.stl": to_binary_stl(*box_mesh(blocks))}
