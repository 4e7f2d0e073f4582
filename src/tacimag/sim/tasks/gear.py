"""``gear``: pick a spur gear from a stand and put it on a shaft, meshing with a fixed gear.

Geometry (mm). Both gears are 8-tooth spur gears, 10 thick: a root disc of
radius 12 and eight straight teeth 4 wide reaching radius 20 (pitch radius
~17, tooth period 45 deg). The moving gear (30 g) has a bore of radius 4.5 and
starts lying on a stand (a post of radius 8, 18 tall, at x in [-90, -50],
y in [-40, 40]) with a random yaw. The assembly (its shaft at x in [20, 60],
y in [-40, 40], the whole turned by a random yaw within +-60 deg) is a shaft
of radius 4 (0.5 radial clearance in the bore, 1 mm in all) standing 40 tall,
a collar of radius 7 up to height 18 that the gear rests on, and the fixed
gear on its own post, 34 from the shaft (centre distance), at the same height
(18-28). The fixed gear is turned half a tooth so that a gap faces the shaft:
the moving gear only slides down its last 10 mm if one of its teeth points at
the fixed gear; released freely it is guided in from up to ~8 deg off, beyond
that its teeth land on the fixed gear's teeth and it stays ~7 mm up.

Collision geometry is primitives only: the moving gear is 8 boxes around the
bore plus 8 box teeth, the fixed gear a cylinder plus 8 box teeth, the shaft
and posts cylinders; the collar and the stand touch the gear through three
small spheres each (few contacts). What the cameras see is low-poly meshes
(an extruded gear, 16-sided prisms); what the gel sees is the gear mesh with
chamfered tooth tips and edges (class ``tactile``), so the pads, which squeeze
the gear by two opposite teeth, feel a tooth tip and its edges.

Success (keypoint distance, as in ManiFeel): the moving gear's centre lies
within 3 mm of its seated pose on the shaft (centre 23 above the table), it is
flat (tilt below 10 deg) and its teeth are in phase with the fixed gear's gaps
(within 6 deg): it is on the shaft and meshing. Milestones, the motion apart
from the meshing: ``lifted`` (the gear's centre has been 15 mm above its place
on the stand) and ``on_shaft`` (its bore has been around the shaft: the
centre within 2 mm of the shaft's axis and below the shaft's top).

Expert (privileged state, reacts to contact): it turns the open gripper so that
after the final alignment its fingers will lie across the line between the
gears (clear of the fixed gear) with a tooth under each pad, grasps the gear
until both pads feel 2 N, lifts it and carries it over the shaft with a
1.5-2.5 mm lateral error (more than the clearance) and an 11-16 deg error in
tooth phase. It lowers until the physics reports gear-shaft contact (the bore
is on the shaft's top), moves onto the shaft axis and lowers again until its
teeth touch the fixed gear's teeth, turns the gear (rotation about world z)
into phase and lowers it onto the collar. While it centres and while it turns
it keeps the gear lightly pressed on what it touches (its target 0.2 mm below
the TCP), so the contact lasts on the pads through each correction.
"""

from __future__ import annotations

import mujoco
import numpy as np

from tacimag.sim.meshes import prism_mesh, to_binary_stl
from tacimag.sim.scene import TaskScene
from tacimag.sim.tasks.base import (
    Expert,
    Task,
    make_action,
    move_towards,
    press_action,
    quat_yaw,
    rotation_towards,
    set_free_pose,
    start_open,
    wrap_angle,
    yaw_quat,
)

N_TEETH = 8
TOOTH_PERIOD = 2 * np.pi / N_TEETH
ROOT_RADIUS = 0.012
TIP_RADIUS = 0.020
TOOTH_HALF_WIDTH = 0.002
GEAR_HALF_THICKNESS = 0.005
GEAR_MASS = 0.03
BORE_RADIUS = 0.0045
BORE_SEGMENTS = 8
SHAFT_RADIUS = 0.004
SHAFT_TOP = 0.040
COLLAR_RADIUS = 0.007
SEAT_Z = 0.018  # bottom face of a seated gear, also the fixed gear's bottom
CENTRE_DISTANCE = 0.034
STAND_RADIUS = 0.008
STAND_HEIGHT = 0.018
ASSEMBLY_YAW_RANGE = np.pi / 3
SUCCESS_DISTANCE = 0.003
SUCCESS_PHASE = np.deg2rad(6.0)
SUCCESS_TILT = np.deg2rad(10.0)
CARRY_Z = 0.070  # gear centre while carried: its bottom 25 mm above the shaft top
PRESS_DEPTH = 0.0002  # m below the TCP the expert holds its target while correcting
LIFTED = 0.015  # m: the gear's centre this far above its place on the stand is lifted
ON_SHAFT_LATERAL = 0.002  # m: the gear's centre this near the shaft's axis is on it


def contact_force_between(env, geoms_a: np.ndarray, geoms_b: np.ndarray) -> float:
    """Total normal force (N) of the contacts between any geom of ``a`` and of ``b``.

    The gear's checks need geom sets (a pad, the shaft, the fixed gear: each
    shares its body with other geoms); for whole bodies use
    ``env.body_contact_force``.
    """
    d = env.data
    total = 0.0
    if d.ncon == 0:
        return total
    pairs = d.contact.geom[: d.ncon]
    hits = (np.isin(pairs[:, 0], geoms_a) & np.isin(pairs[:, 1], geoms_b)) | (
        np.isin(pairs[:, 1], geoms_a) & np.isin(pairs[:, 0], geoms_b)
    )
    force = np.zeros(6)
    for i in np.flatnonzero(hits):
        mujoco.mj_contactForce(env.model, d, int(i), force)
        total += force[0]
    return total


# ---------------------------------------------------------------------- meshes
def gear_outline(chamfer: float = 0.0004, arc_points: int = 4) -> np.ndarray:
    """(M, 2) counter-clockwise outline of a gear: root circle plus straight teeth.

    Tooth ``k`` points along angle ``k * 2 pi / N``; the tip corners are
    chamfered by ``chamfer`` (m, 0 for sharp corners); ``arc_points`` points
    sample the root circle between teeth. The outline is star-shaped about the
    centre.
    """
    h, r_tip, c = TOOTH_HALF_WIDTH, TIP_RADIUS, chamfer
    root_x = np.sqrt(ROOT_RADIUS**2 - h**2)
    if c > 0:
        tooth = np.array([
            [root_x, -h], [r_tip - c, -h], [r_tip, -h + c],
            [r_tip, h - c], [r_tip - c, h], [root_x, h],
        ])
    else:
        tooth = np.array([[root_x, -h], [r_tip, -h], [r_tip, h], [root_x, h]])
    half_root = np.arcsin(h / ROOT_RADIUS)
    points = []
    for k in range(N_TEETH):
        a = k * TOOTH_PERIOD
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        points.extend(tooth @ rot.T)
        arc = np.linspace(a + half_root, a + TOOTH_PERIOD - half_root, arc_points + 2)[1:-1]
        points.extend(ROOT_RADIUS * np.stack([np.cos(arc), np.sin(arc)], axis=1))
    return np.asarray(points)


def _inset(outline: np.ndarray, distance: float) -> np.ndarray:
    """Offset a CCW polygon inwards by ``distance`` (mitred vertices)."""
    nxt = np.roll(outline, -1, axis=0) - outline
    edge_normal = np.stack([nxt[:, 1], -nxt[:, 0]], axis=1)  # outward for CCW
    edge_normal /= np.linalg.norm(edge_normal, axis=1, keepdims=True)
    prev_normal = np.roll(edge_normal, 1, axis=0)
    miter = edge_normal + prev_normal
    miter /= (1.0 + (edge_normal * prev_normal).sum(axis=1))[:, None]
    return outline - distance * miter


def gear_mesh(bore_radius: float, chamfer: float = 0.0004, arc_points: int = 4
              ) -> tuple[np.ndarray, np.ndarray]:
    """Extruded gear with a bore, centred at 0; with ``chamfer`` > 0 its tooth
    tips and top and bottom edges are chamfered (the tactile copy), with 0 it is
    a plain low-poly prism (the visual copy, cheap to render).

    Returns (vertices (V, 3) in metres, faces (F, 3)), outward winding.
    """
    outline = gear_outline(chamfer, arc_points)
    m = len(outline)
    t = GEAR_HALF_THICKNESS
    inset = _inset(outline, chamfer) if chamfer > 0 else outline
    angles = np.arctan2(outline[:, 1], outline[:, 0])
    bore = bore_radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    rings = [  # outer wall bottom to top, then the bore's bottom and top
        (inset, -t), (outline, -t + chamfer), (outline, t - chamfer), (inset, t),
        (bore, -t), (bore, t),
    ]
    verts = np.concatenate([np.column_stack([xy, np.full(m, z)]) for xy, z in rings])
    i = np.arange(m)
    j = (i + 1) % m

    def ring(k, idx):
        return k * m + idx

    faces = []
    bands = ((0, 1), (1, 2), (2, 3)) if chamfer > 0 else ((0, 3),)
    for a, b in bands:  # outer wall, bottom chamfer to top chamfer
        faces += [np.stack([ring(a, i), ring(a, j), ring(b, j)], 1),
                  np.stack([ring(a, i), ring(b, j), ring(b, i)], 1)]
    faces += [np.stack([ring(5, i), ring(3, i), ring(3, j)], 1),  # top cap
              np.stack([ring(5, i), ring(3, j), ring(5, j)], 1),
              np.stack([ring(4, i), ring(0, j), ring(0, i)], 1),  # bottom cap
              np.stack([ring(4, i), ring(4, j), ring(0, j)], 1),
              np.stack([ring(4, i), ring(5, i), ring(5, j)], 1),  # bore wall
              np.stack([ring(4, i), ring(5, j), ring(4, j)], 1)]
    return verts, np.concatenate(faces)


# ---------------------------------------------------------------------- MJCF
def _teeth(prefix: str, cls: str, yaw0: float = 0.0, centre=(0.0, 0.0), z: float = 0.0) -> str:
    half_len = (TIP_RADIUS - ROOT_RADIUS + 0.0005) / 2
    r = TIP_RADIUS - half_len
    out = []
    for k in range(N_TEETH):
        a = yaw0 + k * TOOTH_PERIOD
        out.append(
            f'<geom class="{cls}" name="{prefix}_tooth{k}" type="box" '
            f'pos="{centre[0] + r * np.cos(a):.6f} {centre[1] + r * np.sin(a):.6f} {z:.6f}" '
            f'euler="0 0 {a:.6f}" size="{half_len:.6f} {TOOTH_HALF_WIDTH} {GEAR_HALF_THICKNESS}"/>'
        )
    return "".join(out)


def _bore_ring() -> str:
    half_len = (ROOT_RADIUS - BORE_RADIUS) / 2
    r = BORE_RADIUS + half_len
    half_tangent = ROOT_RADIUS * np.tan(np.pi / BORE_SEGMENTS)
    out = []
    for k in range(BORE_SEGMENTS):
        a = (k + 0.5) * 2 * np.pi / BORE_SEGMENTS
        out.append(
            f'<geom class="collision" name="gear_web{k}" type="box" '
            f'pos="{r * np.cos(a):.6f} {r * np.sin(a):.6f} 0" euler="0 0 {a:.6f}" '
            f'size="{half_len:.6f} {half_tangent:.6f} {GEAR_HALF_THICKNESS}"/>'
        )
    return "".join(out)


def _tripod(prefix: str, top: float) -> str:
    """Three small collision spheres whose tops are at ``top``: a support that
    touches the gear's flat bottom at three points (few contacts, fast)."""
    r, ring = 0.003, 0.007
    return "".join(
        f'<geom class="collision" name="{prefix}_support{k}" type="sphere" size="{r}" '
        f'priority="2" solref="0.004 1" '
        f'pos="{ring * np.cos(a):.6f} {ring * np.sin(a):.6f} {top - r:.6f}"/>'
        for k, a in enumerate(np.arange(3) * 2 * np.pi / 3 + np.pi / 6)
    )


class GearAssembly(Task):
    name = "gear"
    camera = "wrist"
    uses_gripper = True
    max_episode_steps = 200

    def scene(self) -> TaskScene:
        meshes = {
            "gear_moving.stl": to_binary_stl(*gear_mesh(BORE_RADIUS, chamfer=0.0, arc_points=2)),
            "gear_moving_tactile.stl": to_binary_stl(*gear_mesh(BORE_RADIUS)),
            "gear_fixed.stl": to_binary_stl(*gear_mesh(0.0025, chamfer=0.0, arc_points=2)),
            "gear_fixed_tactile.stl": to_binary_stl(*gear_mesh(0.0025)),
            "prism.stl": to_binary_stl(*prism_mesh(1.0, 1.0)),
        }
        t = GEAR_HALF_THICKNESS
        # cylinders drawn as 16-sided prisms: (name, radius, half height)
        prisms = [("shaft", SHAFT_RADIUS, SHAFT_TOP / 2), ("collar", COLLAR_RADIUS, SEAT_Z / 2),
                  ("stand", STAND_RADIUS, STAND_HEIGHT / 2)]
        prism_assets = "".join(
            f'<mesh name="{n}_prism" file="prism.stl" scale="{r} {r} {h}"/>' for n, r, h in prisms
        )
        assets = f"""
    <mesh name="gear_moving" file="gear_moving.stl"/>
    <mesh name="gear_moving_tactile" file="gear_moving_tactile.stl"/>
    <mesh name="gear_fixed" file="gear_fixed.stl"/>
    <mesh name="gear_fixed_tactile" file="gear_fixed_tactile.stl"/>
    {prism_assets}
    <material name="gear_moving" rgba="0.85 0.6 0.15 1" specular="0.4" shininess="0.5"/>
    <material name="gear_fixed" rgba="0.35 0.45 0.6 1" specular="0.3"/>
    <material name="steel" rgba="0.7 0.7 0.72 1" specular="0.5"/>
    <material name="stand" rgba="0.3 0.25 0.22 1"/>"""
        # an annulus of outer radius 16 mm (root disc plus teeth) around the bore
        r2 = 0.016**2 + BORE_RADIUS**2
        iz = GEAR_MASS * r2 / 2
        ix = GEAR_MASS * (3 * r2 + (2 * GEAR_HALF_THICKNESS) ** 2) / 12
        gear = f"""
    <body name="gear" pos="0 0 {STAND_HEIGHT + t}">
      <freejoint name="gear"/>
      <inertial pos="0 0 0" mass="{GEAR_MASS}" diaginertia="{ix:.3e} {ix:.3e} {iz:.3e}"/>
      {_bore_ring()}
      {_teeth("gear", "collision")}
      <geom class="visual" name="gear_visual" type="mesh" mesh="gear_moving"
            material="gear_moving"/>
      <geom class="tactile" name="gear_tactile" type="mesh" mesh="gear_moving_tactile"/>
    </body>"""
        stand = f"""
    <body name="gear_stand" mocap="true" pos="-0.06 0 0">
      <geom class="visual" name="gear_stand" type="mesh" mesh="stand_prism" material="stand"
            pos="0 0 {STAND_HEIGHT / 2}"/>
      {_tripod("stand", STAND_HEIGHT)}
    </body>"""
        # the fixed gear is turned half a tooth so that a gap faces the shaft (-x)
        fixed_yaw = TOOTH_PERIOD / 2
        cz = SEAT_Z + t
        cd = CENTRE_DISTANCE
        assembly = f"""
    <body name="gear_base" mocap="true" pos="0.04 0 0">
      <geom class="collision" name="shaft" type="cylinder"
            pos="0 0 {SHAFT_TOP / 2}" size="{SHAFT_RADIUS} {SHAFT_TOP / 2}"/>
      <geom class="visual" name="shaft_visual" type="mesh" mesh="shaft_prism" material="steel"
            pos="0 0 {SHAFT_TOP / 2}"/>
      <geom class="tactile" name="shaft_tactile" type="mesh" mesh="shaft_prism"
            pos="0 0 {SHAFT_TOP / 2}"/>
      <geom class="visual" name="collar" type="mesh" mesh="collar_prism" material="steel"
            pos="0 0 {SEAT_Z / 2}"/>
      {_tripod("collar", SEAT_Z)}
      <geom class="collision" name="fixed_post" type="cylinder"
            pos="{cd} 0 {SEAT_Z / 2}" size="{COLLAR_RADIUS} {SEAT_Z / 2}"/>
      <geom class="visual" name="fixed_post_visual" type="mesh" mesh="collar_prism"
            material="steel" pos="{cd} 0 {SEAT_Z / 2}"/>
      <geom class="collision" name="fixed_root" type="cylinder"
            pos="{cd} 0 {cz}" size="{ROOT_RADIUS} {t}"/>
      {_teeth("fixed", "collision", fixed_yaw, (cd, 0.0), cz)}
      <geom class="visual" name="fixed_visual" type="mesh" mesh="gear_fixed"
            material="gear_fixed" pos="{cd} 0 {cz}" euler="0 0 {fixed_yaw:.6f}"/>
      <geom class="tactile" name="fixed_tactile" type="mesh" mesh="gear_fixed_tactile"
            pos="{cd} 0 {cz}" euler="0 0 {fixed_yaw:.6f}"/>
    </body>"""
        return TaskScene(worldbody=gear + stand + assembly, assets=assets, mesh_files=meshes)

    # ------------------------------------------------------------------ state
    def _ids(self, env) -> None:
        m = env.model
        if getattr(self, "_model", None) is m:
            return
        self._model = m
        self.gear_geoms = np.flatnonzero(m.geom_bodyid == m.body("gear").id)
        self.shaft_geoms = np.array([m.geom("shaft").id])
        self.fixed_geoms = np.array(
            [m.geom("fixed_root").id] + [m.geom(f"fixed_tooth{k}").id for k in range(N_TEETH)]
        )
        self.pad_geoms = [m.geom(f"gel_{s}").id for s in ("left", "right")]

    def reset(self, env, rng: np.random.Generator, options: dict | None = None) -> None:
        self._ids(env)
        m, d = env.model, env.data
        stand_xy = np.array([rng.uniform(-0.09, -0.05), rng.uniform(-0.04, 0.04)])
        base_xy = np.array([rng.uniform(0.02, 0.06), rng.uniform(-0.04, 0.04)])
        self.assembly_yaw = float(rng.uniform(-ASSEMBLY_YAW_RANGE, ASSEMBLY_YAW_RANGE))
        d.mocap_pos[m.body("gear_stand").mocapid[0]] = [*stand_xy, 0.0]
        base = m.body("gear_base").mocapid[0]
        d.mocap_pos[base] = [*base_xy, 0.0]
        d.mocap_quat[base] = yaw_quat(self.assembly_yaw)
        gear_yaw = rng.uniform(-np.pi, np.pi)
        gear_xy = stand_xy + rng.uniform(-0.002, 0.002, size=2)
        set_free_pose(env, "gear", [*gear_xy, STAND_HEIGHT + GEAR_HALF_THICKNESS + 0.0005],
                      yaw_quat(gear_yaw))
        start = np.array(
            [*(stand_xy + rng.uniform(-0.03, 0.03, size=2)), rng.uniform(0.09, 0.12)]
        )
        start_open(env, start)
        self.lifted, self.on_shaft = False, False

    def gear_pos(self, env) -> np.ndarray:
        return env.body_pos("gear")

    def gear_yaw(self, env) -> float:
        return quat_yaw(env.data.body("gear").xquat)

    def seat_pos(self, env) -> np.ndarray:
        base = env.data.mocap_pos[env.model.body("gear_base").mocapid[0]]
        return np.array([base[0], base[1], SEAT_Z + GEAR_HALF_THICKNESS])

    def phase_error(self, env) -> float:
        """Signed angle (rad) to turn the gear by so that a tooth points at the fixed gear."""
        return wrap_angle(self.assembly_yaw - self.gear_yaw(env), TOOTH_PERIOD)

    def _update(self, env) -> None:
        """Latch the milestones ``lifted`` and ``on_shaft`` (reached once)."""
        gear, seat = self.gear_pos(env), self.seat_pos(env)
        self.lifted |= bool(gear[2] > STAND_HEIGHT + GEAR_HALF_THICKNESS + LIFTED)
        self.on_shaft |= bool(np.linalg.norm(gear[:2] - seat[:2]) < ON_SHAFT_LATERAL
                              and gear[2] < SHAFT_TOP)

    def success(self, env) -> bool:
        self._update(env)  # the env calls success first each step
        distance = np.linalg.norm(self.gear_pos(env) - self.seat_pos(env))
        tilt = np.arccos(np.clip(env.data.body("gear").xmat[8], -1.0, 1.0))
        return bool(
            distance < SUCCESS_DISTANCE
            and tilt < SUCCESS_TILT
            and abs(self.phase_error(env)) < SUCCESS_PHASE
        )

    def milestones(self, env) -> dict[str, bool]:
        """``lifted``: off its stand at some step; ``on_shaft``: its bore around the
        shaft at some step (whether or not it then meshed and went down)."""
        return {"lifted": bool(self.lifted), "on_shaft": bool(self.on_shaft)}

    def privileged_state(self, env) -> dict[str, np.ndarray]:
        return {
            "gear_pos": self.gear_pos(env).astype(np.float32),
            "gear_yaw": np.array([self.gear_yaw(env)], dtype=np.float32),
            "seat_pos": self.seat_pos(env).astype(np.float32),
            "assembly_yaw": np.array([self.assembly_yaw], dtype=np.float32),
        }

    def expert(self, env, rng: np.random.Generator) -> Expert:
        return GearAssemblyExpert(self, env, rng)


class GearAssemblyExpert(Expert):
    """Grasp, carry with errors, touch the shaft, centre, touch the teeth, turn, seat."""

    def __init__(self, task: GearAssembly, env, rng: np.random.Generator):
        task._ids(env)
        self.task, self.env = task, env
        angle = rng.uniform(0.0, 2 * np.pi)
        self.xy_error = rng.uniform(0.0015, 0.0025) * np.array([np.cos(angle), np.sin(angle)])
        self.phase_error = float(rng.choice([-1.0, 1.0]) * np.deg2rad(rng.uniform(11.0, 16.0)))
        # grasp yaw: after turning the gear into phase the fingers lie across the
        # line between the gears (gripper x axis along it), clear of the fixed gear
        self.grasp_yaw = task.assembly_yaw - task.phase_error(env)
        self.phase = "approach"
        self.timer = 0
        self.hold_z = 0.0
        self.grasp_force = 2.0  # N on each pad
        self.touch_force = 0.3  # N, gear-shaft or gear-gear force that counts as touching

    def _held(self) -> bool:
        t, env = self.task, self.env
        return min(contact_force_between(env, t.gear_geoms, [p]) for p in t.pad_geoms) > (
            self.grasp_force
        )

    def act(self, obs) -> np.ndarray:
        env, task = self.env, self.task
        tcp, gear = env.tcp_pos, task.gear_pos(env)
        offset = tcp - gear  # TCP relative to the gear's centre, fixed once grasped
        seat = task.seat_pos(env)
        gripper_yaw = quat_yaw(env.tcp_quat)
        yaw_target = gripper_yaw
        grip, max_step = 1.0, 0.01
        if self.phase == "approach":
            target, grip = gear + [0.0, 0.0, 0.04], -1.0
            yaw_target = self.grasp_yaw
            if np.linalg.norm(target - tcp) < 0.003 and abs(
                wrap_angle(self.grasp_yaw - gripper_yaw)
            ) < np.deg2rad(2):
                self.phase = "descend"
        elif self.phase == "descend":
            target, grip, yaw_target = gear.copy(), -1.0, self.grasp_yaw
            if np.linalg.norm(target - tcp) < 0.0015:
                self.phase, self.timer = "close", 0
        elif self.phase == "close":
            target = tcp
            self.timer += 1
            if self._held() and self.timer >= 3:
                self.phase = "lift"
        elif self.phase == "lift":
            target = np.array([tcp[0], tcp[1], CARRY_Z]) + [0.0, 0.0, offset[2]]
            if gear[2] > CARRY_Z - 0.005:
                self.phase = "transport"
        else:
            target, yaw_target, max_step = self._place(tcp, gear, offset, seat, gripper_yaw)
        step = move_towards(tcp, target, max_step)
        if self.phase in ("centre", "align"):
            # correct with the gear kept lightly pressed on what it touched (the
            # gripper's target held PRESS_DEPTH below the TCP), so that every
            # frame of the correction shows the contact on the pads
            step[2] = press_action(env, PRESS_DEPTH)
        rotation = rotation_towards(env.tcp_quat, yaw_quat(yaw_target), gain=1.0)
        return make_action(step, rotation, grip)

    def _place(self, tcp, gear, offset, seat, gripper_yaw):
        """Phases once the gear is held: returns (TCP target, gripper yaw, max step)."""
        env, task = self.env, self.task
        phase_error = task.phase_error(env)
        # turn by the phase error, less the deliberate error until the teeth have touched
        wrong = self.phase in ("transport", "descend_shaft", "centre", "descend_teeth")
        yaw_target = gripper_yaw + phase_error + (self.phase_error if wrong else 0.0)
        max_step = 0.01
        if self.phase == "transport":
            goal = np.array([*(seat[:2] + self.xy_error), CARRY_Z])
            if np.linalg.norm(goal - gear) < 0.001 and abs(yaw_target - gripper_yaw) < 0.02:
                self.phase = "descend_shaft"
        elif self.phase == "descend_shaft":
            goal = np.array([*(seat[:2] + self.xy_error), gear[2] - 0.003])
            max_step = 0.002
            touching = contact_force_between(env, task.gear_geoms, task.shaft_geoms)
            if touching > self.touch_force or gear[2] < SHAFT_TOP - GEAR_HALF_THICKNESS:
                self.phase = "centre"
                self.hold_z = max(gear[2], SHAFT_TOP + GEAR_HALF_THICKNESS) + 0.001
        elif self.phase == "centre":
            goal = np.array([*seat[:2], self.hold_z])
            max_step = 0.004
            if np.linalg.norm(gear[:2] - seat[:2]) < 0.0002:
                self.phase = "descend_teeth"
        elif self.phase == "descend_teeth":
            goal = np.array([*seat[:2], gear[2] - 0.003])
            max_step = 0.002
            touching = contact_force_between(env, task.gear_geoms, task.fixed_geoms)
            if touching > self.touch_force:
                self.phase = "align"
                self.hold_z = gear[2] + 0.0015
            elif gear[2] < seat[2] + 0.004:  # already in phase: nothing to correct
                self.phase = "seat"
        elif self.phase == "align":
            goal = np.array([*seat[:2], self.hold_z])
            if abs(phase_error) < np.deg2rad(0.7):
                self.phase = "seat"
        else:  # seat: press gently onto the collar
            goal = np.array([*seat[:2], seat[2] - 0.001])
            max_step = 0.003
        return goal + offset, yaw_target, max_step
