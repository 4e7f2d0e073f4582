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
with the default soft contacts the box edges acted as 1.5 mm chamfers. The
opening's top edges carry a 1 mm lead-in instead (45-degree bevels, collision
geometry only), as the flared frame of a real receptacle: a shell up to about
1.2 mm off the axis, pushed in, is guided into the opening; 1.6 mm off, or
5.7 degrees off in yaw, it does not go in. (Until the twenty-second session the
port had no lead-in and 0.8 mm off the axis stopped the shell: the policies came
to about a millimetre of the axis and stayed on the rim, ``docs/results.md``.)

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

The reset, the success test and the expert are the ones ``plug`` uses too
(:class:`~tacimag.sim.tasks.base.InsertionTask`,
:class:`~tacimag.sim.tasks.base.InsertionExpert`); this module sets the
geometry and the tolerances.
"""

from __future__ import annotations

import numpy as np

from tacimag.sim.meshes import box_mesh, to_binary_stl
from tacimag.sim.tasks.base import (
    STIFF_CONTACT,
    InsertionExpert,
    InsertionTask,
    box_geom,
    hole_walls,
    lead_in_walls,
)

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
PORT_LEAD_IN = 0.001  # the bevel on the opening's top edges
TONGUE_HALF_X = 0.0052
TONGUE_Y = (0.00035, 0.0015)  # the tongue's y extent, in the opening's +y half
TONGUE_HEIGHT = 0.0115
PORT_XY_RANGE = 0.04
PORT_YAW_RANGE = np.pi / 3
# success
KEYPOINTS = np.array([[0.005, 0.0, TIP_Z], [-0.005, 0.0, TIP_Z]])  # plug frame
SEATED_TIP_Z = PORT_DEPTH - SHELL_LENGTH  # tip height in the port frame when seated
KEYPOINT_TARGETS = np.array([[0.005, 0.0, SEATED_TIP_Z], [-0.005, 0.0, SEATED_TIP_Z]])
SUCCESS_DISTANCE = 0.004


# ---------------------------------------------------------------- the task
class UsbInsertionExpert(InsertionExpert):
    """The insertion expert with USB tolerances (0.25 mm clearance, keyed)."""

    axis_tolerance = 0.0001
    yaw_tolerance = 0.004
    yaw_period = 2 * np.pi  # keyed: only one way round fits


class UsbInsertion(InsertionTask):
    name = "usb"
    part, fixture = "plug", "port"
    fixture_xy_range = PORT_XY_RANGE
    fixture_yaw_range = PORT_YAW_RANGE
    mouth_height = PORT_DEPTH
    tip_z = TIP_Z
    grasp_opening = 2 * (GRIP_HALF_Y + RIB_HEIGHT)
    part_keypoints = KEYPOINTS
    seated_keypoints = KEYPOINT_TARGETS
    success_distance = SUCCESS_DISTANCE
    expert_type = UsbInsertionExpert
    # the lead-in catches the shell this far off the axis (the clearance and the bevel)
    fit_lateral = PORT_HALF_Y - SHELL_HALF_Y + PORT_LEAD_IN
    materials = """
    <material name="usb_grip" rgba="0.12 0.12 0.13 1"/>
    <material name="usb_metal" rgba="0.78 0.78 0.8 1" specular="0.8" shininess="0.6"/>
    <material name="usb_housing" rgba="0.28 0.3 0.34 1"/>
    <material name="usb_tongue" rgba="0.1 0.35 0.85 1"/>"""

    def part_geoms(self) -> tuple[list[str], dict[str, bytes]]:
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
            "usb_shell.stl": to_binary_stl(*box_mesh([(pos, half) for _, pos, half, _ in shell])),
            "usb_ribs.stl": to_binary_stl(*box_mesh(ribs)),
        }
        return geoms, meshes

    def fixture_geoms(self) -> tuple[list[str], dict[str, bytes]]:
        a, b, h = PORT_HALF_X, PORT_HALF_Y, PORT_DEPTH
        walls = hole_walls(a, b, PORT_WALL, h)
        ty0, ty1 = TONGUE_Y
        geoms = [
            *(box_geom(f"port_wall{i}", "collision", pos, half, STIFF_CONTACT, quat=quat)
              for i, (pos, half, quat) in enumerate(
                  lead_in_walls(a, b, PORT_WALL, h, PORT_LEAD_IN))),
            box_geom("port_tongue", "solid", (0, (ty0 + ty1) / 2, TONGUE_HEIGHT / 2),
                     (TONGUE_HALF_X, (ty1 - ty0) / 2, TONGUE_HEIGHT / 2),
                     f'material="usb_tongue" {STIFF_CONTACT}'),
            '<geom class="visual" type="mesh" mesh="usb_housing" material="usb_housing"/>',
            '<geom class="visual" type="mesh" mesh="usb_frame" material="usb_metal"/>',
        ]
        # seen: the walls with a floor, and a metal frame around the opening
        r, z = 0.0006, h + 0.00005
        frame = [((a + r, 0, z), (r, b + 2 * r, 0.00005)),
                 ((-a - r, 0, z), (r, b + 2 * r, 0.00005)),
                 ((0, b + r, z), (a, r, 0.00005)), ((0, -b - r, z), (a, r, 0.00005))]
        meshes = {
            "usb_housing.stl": to_binary_stl(
                *box_mesh([*walls, ((0, 0, 0.0001), (a, b, 0.0001))])),
            "usb_frame.stl": to_binary_stl(*box_mesh(frame)),
        }
        return geoms, meshes
