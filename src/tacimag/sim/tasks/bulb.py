"""``bulb``: screw a loose light bulb into its socket, re-grasping as one would by hand.

Geometry (mm). The socket (random position within +-40 x +-40) is a cylinder of
radius 12, 16 tall, with a bottom contact whose top is 4 above the table. The
bulb (30 g) is a G40-style globe: a glass sphere of radius 20 (40 across; the
gripper opens to 52) on an E14-style screw base of radius 7 and length 16,
ending in a solder tip (a sphere of radius 2) that presses on the socket's
bottom contact when the bulb is seated. The thread is not collision geometry:
the bulb has a hinge about its axis (world z) and a slide along it, coupled by
an equality constraint ``hinge = 2 pi / pitch * slide`` with a 2.5 mm pitch
(right-handed: turning clockwise seen from above, i.e. negative rotation about
z, screws it in), and joint friction (3 mN m) so that it neither spins freely
nor screws itself in under its weight. Seated means hinge = slide = 0; the
episode starts 0.5-1.5 turns (1.25-3.75 mm) short of it. What the gel can feel
is tactile-only meshes: 24 narrow grooves (0.5 deep) ribbing the glass, where
the pads grasp, and the thread (0.5 deep) on the base. The cameras see
low-poly meshes. The gripper starts 30-50 above the glass centre, within 10
of the bulb's axis, open, with a random yaw within +-90 deg.

Success ("installed"): the bulb has been screwed home -- within 0.25 mm (0.1
turn) of its seated depth with its tip pressing on the bottom contact with at
least 1.5 N -- and the hand has let go of it (neither pad touches the glass)
and withdrawn, the TCP 30 mm or more above the glass centre. The glass then
glows (its material turns emissive; the episode ends there, so the glow never
tells a policy when to stop). Failure: turned on past home, the tip force
climbs ~0.9 N per 0.05 rad step; above 12 N the glass cracks and the episode
ends. Home is a jump of the pads' shear (summed |shear| 0.2-0.6 N while
turning, ~2.3 N at home, measured) that the cameras do not show: whether to
turn again or let go and withdraw is the decision touch tells. 12 N leaves a
policy that executes 8-step action chunks time to see the jump and stop
(home is 4.5-4.9 N; 7 more steps reach ~11 N).

Expert (privileged state, reacts to contact): it moves above the bulb, opens,
descends around the glass and closes until both pads feel 1.5 N, turns
clockwise by 0.6 rad (12 rotation actions of 0.05 rad about world z) while
following the bulb down, opens until the pads are free, turns back and grasps
again; it repeats until the tip-contact force reaches 1.5 N, then stops
turning, lets go and withdraws upwards. A cycle takes about 30 steps, 1.5
turns about 480, hence the 600-step limit.
"""

from __future__ import annotations

import mujoco
import numpy as np

from tacimag.sim.meshes import closed_tube, prism_mesh, to_binary_stl
from tacimag.sim.scene import TaskScene
from tacimag.sim.tasks.base import (
    Expert,
    Task,
    make_action,
    move_towards,
    quat_yaw,
    start_open,
    wrap_angle,
    yaw_quat,
)

PITCH = 0.0025  # m per turn
LEAD = PITCH / (2 * np.pi)  # m per rad
SOCKET_RADIUS = 0.012
SOCKET_HEIGHT = 0.016
CONTACT_TOP = 0.004  # top of the socket's bottom contact: the seated bulb's origin
BASE_RADIUS = 0.007
BASE_BOTTOM, BASE_TOP = 0.001, 0.017  # screw base, in the bulb frame
THREAD_DEPTH = 0.0005
TIP_RADIUS = 0.002
GLASS_RADIUS = 0.020
GLASS_Z = 0.034  # glass centre in the bulb frame
RIBS = 24
RIB_DEPTH = 0.0005
BULB_MASS = 0.03
HINGE_FRICTION = 0.003  # N m
LOOSENESS_TURNS = (0.5, 1.5)
SEATED_TOLERANCE = 0.00025  # m of slide, 0.1 turn
LIGHT_FORCE = 1.5  # N on the bottom contact
TURN_PER_GRASP = 0.6  # rad
CRACK_FORCE = 12.0  # N on the bottom contact: over-tightened, the glass cracks
WITHDRAWN = 0.030  # m: the TCP this far above the glass centre has withdrawn
FREE_FORCE = 0.05  # N: below this on both pads the glass is let go
GLOW = np.array([1.0, 0.85, 0.35, 1.0])
UNLIT = np.array([0.93, 0.93, 0.88, 1.0])


# ---------------------------------------------------------------------- meshes
def threaded_base(columns: int = 40, rows: int = 57) -> tuple[np.ndarray, np.ndarray]:
    """The screw base: a closed cylinder whose radius follows a right-hand thread."""
    theta = np.linspace(0.0, 2 * np.pi, columns, endpoint=False)
    z = np.linspace(BASE_BOTTOM, BASE_TOP, rows)
    zz, tt = np.meshgrid(z, theta, indexing="ij")
    phase = 2 * np.pi * (zz / PITCH - tt / (2 * np.pi))
    radius = BASE_RADIUS - THREAD_DEPTH * (0.5 - 0.5 * np.cos(phase))
    side = np.stack([radius * np.cos(tt), radius * np.sin(tt), zz], -1)
    return closed_tube(side, [0.0, 0.0, BASE_BOTTOM], [0.0, 0.0, BASE_TOP])


def ribbed_glass(columns: int = 120, rings: int = 40, rib_depth: float = RIB_DEPTH
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The glass globe, centred at 0, with ``RIBS`` narrow vertical grooves
    (``rib_depth=0``: a plain low-poly sphere)."""
    theta = np.linspace(0.0, 2 * np.pi, columns, endpoint=False)
    polar = np.linspace(0.0, np.pi, rings + 1)[1:-1][::-1]  # bottom ring first
    pp, tt = np.meshgrid(polar, theta, indexing="ij")
    groove = np.maximum(np.cos(RIBS * tt), 0.0) ** 3  # narrow grooves between flat lands
    radius = GLASS_RADIUS - rib_depth * groove * np.sin(pp) ** 2
    side = np.stack(
        [radius * np.sin(pp) * np.cos(tt), radius * np.sin(pp) * np.sin(tt), radius * np.cos(pp)],
        -1,
    )
    return closed_tube(side, [0.0, 0.0, -GLASS_RADIUS], [0.0, 0.0, GLASS_RADIUS])


class BulbInstallation(Task):
    name = "bulb"
    camera = "wrist"
    uses_gripper = True
    max_episode_steps = 600

    def scene(self) -> TaskScene:
        meshes = {
            "bulb_base_tactile.stl": to_binary_stl(*threaded_base()),
            "bulb_glass_tactile.stl": to_binary_stl(*ribbed_glass()),
            # what the cameras see: low-poly (cheap for the software renderer)
            "bulb_glass.stl": to_binary_stl(*ribbed_glass(32, 16, rib_depth=0.0)),
            "prism.stl": to_binary_stl(*prism_mesh(1.0, 1.0, sides=20)),
        }
        base_half = (BASE_TOP - BASE_BOTTOM) / 2
        assets = f"""
    <mesh name="bulb_base_tactile" file="bulb_base_tactile.stl"/>
    <mesh name="bulb_glass_tactile" file="bulb_glass_tactile.stl"/>
    <mesh name="bulb_glass" file="bulb_glass.stl"/>
    <mesh name="bulb_base" file="prism.stl" scale="{BASE_RADIUS} {BASE_RADIUS} {base_half}"/>
    <mesh name="socket" file="prism.stl"
          scale="{SOCKET_RADIUS} {SOCKET_RADIUS} {SOCKET_HEIGHT / 2}"/>
    <material name="bulb_glass" rgba="{' '.join(map(str, UNLIT))}" specular="0.8"
              shininess="0.9" emission="0"/>
    <material name="bulb_base" rgba="0.75 0.72 0.6 1" specular="0.7" shininess="0.6"/>
    <material name="socket" rgba="0.15 0.15 0.16 1" specular="0.2"/>
    <material name="socket_contact" rgba="0.8 0.6 0.3 1"/>"""
        iz = 0.4 * BULB_MASS * GLASS_RADIUS**2
        ix = iz + BULB_MASS * 0.5 * (GLASS_Z - 0.01) ** 2
        socket = f"""
    <body name="socket" mocap="true" pos="0 0 0">
      <geom class="visual" name="socket" type="mesh" mesh="socket" material="socket"
            pos="0 0 {SOCKET_HEIGHT / 2}"/>
      <body name="bulb" pos="0 0 {CONTACT_TOP}">
        <joint name="bulb_slide" type="slide" axis="0 0 1" range="-0.001 0.0065"
               damping="2"/>
        <joint name="bulb_hinge" type="hinge" axis="0 0 1" frictionloss="{HINGE_FRICTION}"
               damping="0.0005" armature="5e-4"/>
        <inertial pos="0 0 {GLASS_Z - 0.01}" mass="{BULB_MASS}"
                  diaginertia="{ix:.3e} {ix:.3e} {iz:.3e}"/>
        <geom class="collision" name="bulb_tip" type="sphere" size="{TIP_RADIUS}"
              pos="0 0 {TIP_RADIUS}" priority="2" solref="0.004 1"/>
        <geom class="collision" name="bulb_glass" type="sphere" size="{GLASS_RADIUS}"
              pos="0 0 {GLASS_Z}"/>
        <geom class="visual" name="bulb_glass_visual" type="mesh" mesh="bulb_glass"
              pos="0 0 {GLASS_Z}" material="bulb_glass"/>
        <geom class="tactile" name="bulb_glass_tactile" type="mesh" mesh="bulb_glass_tactile"
              pos="0 0 {GLASS_Z}"/>
        <geom class="visual" name="bulb_base" type="mesh" mesh="bulb_base"
              material="bulb_base" pos="0 0 {(BASE_TOP + BASE_BOTTOM) / 2}"/>
        <geom class="tactile" name="bulb_base_tactile" type="mesh" mesh="bulb_base_tactile"/>
      </body>
    </body>
    <!-- the bottom contact is its own body: MuJoCo ignores parent-child contacts -->
    <body name="socket_bottom" mocap="true" pos="0 0 0">
      <geom class="collision" name="socket_contact" type="box" material="socket_contact"
            pos="0 0 {CONTACT_TOP - 0.001}" size="0.003 0.003 0.001"/>
    </body>"""
        # hinge = slide / lead. Written this way round (not slide = lead * hinge)
        # because MuJoCo sizes a joint equality's softness from the two dofs'
        # inverse weights without the coefficient: with the slide as joint1 the
        # tiny hinge inertia made the coupling so soft that the bulb fell through it.
        equality = (
            f'<joint name="bulb_thread" joint1="bulb_hinge" joint2="bulb_slide" '
            f'polycoef="0 {1.0 / LEAD:.6f} 0 0 0" solref="0.005 1"/>'
        )
        return TaskScene(worldbody=socket, assets=assets, mesh_files=meshes, equality=equality)

    # ------------------------------------------------------------------ state
    def _ids(self, env) -> None:
        m = env.model
        if getattr(self, "_model", None) is m:
            return
        self._model = m
        self.slide_adr = m.joint("bulb_slide").qposadr[0]
        self.hinge_adr = m.joint("bulb_hinge").qposadr[0]
        self.tip_geom = m.geom("bulb_tip").id
        self.contact_geom = m.geom("socket_contact").id
        self.glass_geom = m.geom("bulb_glass").id
        self.glass_material = m.material("bulb_glass").id
        self.pad_geoms = [m.geom(f"gel_{side}").id for side in ("left", "right")]

    def reset(self, env, rng: np.random.Generator, options: dict | None = None) -> None:
        """Options: ``turns`` (float) fixes how many turns the bulb is short of seated."""
        self._ids(env)
        m, d = env.model, env.data
        socket_xy = rng.uniform(-0.04, 0.04, size=2)
        for body in ("socket", "socket_bottom"):
            d.mocap_pos[m.body(body).mocapid[0]] = [*socket_xy, 0.0]
        drawn = rng.uniform(*LOOSENESS_TURNS)
        self.turns = float((options or {}).get("turns", drawn))
        if not 0.0 <= self.turns <= 2.5:
            raise ValueError(f"turns must be in [0, 2.5], got {self.turns!r}")
        hinge = 2 * np.pi * self.turns
        d.qpos[self.hinge_adr] = hinge
        d.qpos[self.slide_adr] = LEAD * hinge
        self._set_light(env, False)
        # what happened so far this episode (success and failure latch on them)
        self.home, self.cracked = False, False
        glass = self.glass_centre_at(socket_xy, LEAD * hinge)
        start = glass + [*rng.uniform(-0.01, 0.01, size=2), rng.uniform(0.03, 0.05)]
        yaw = rng.uniform(-np.pi / 2, np.pi / 2)
        start_open(env, start, yaw_quat(yaw), settle_steps=3)

    @staticmethod
    def glass_centre_at(socket_xy, slide: float) -> np.ndarray:
        return np.array([socket_xy[0], socket_xy[1], CONTACT_TOP + slide + GLASS_Z])

    def glass_centre(self, env) -> np.ndarray:
        return env.data.geom_xpos[self.glass_geom].copy()

    def depth_to_go(self, env) -> float:
        """How far (m) the bulb still is above its seated depth."""
        return float(env.data.qpos[self.slide_adr])

    def contact_force(self, env) -> float:
        """Normal force (N) of the bulb's tip on the socket's bottom contact."""
        return env.geom_contact_force(self.tip_geom, self.contact_geom)

    def pad_forces(self, env) -> list[float]:
        """Normal force (N) of the glass on the left and the right pad."""
        return [env.geom_contact_force(pad, self.glass_geom) for pad in self.pad_geoms]

    def _update(self, env) -> None:
        """Latch ``home`` (screwed home once) and ``cracked`` (over-tightened once)."""
        force = self.contact_force(env)
        self.home |= bool(self.depth_to_go(env) < SEATED_TOLERANCE and force >= LIGHT_FORCE)
        self.cracked |= bool(force > CRACK_FORCE)

    def _set_light(self, env, on: bool) -> None:
        m = env.model
        m.mat_emission[self.glass_material] = 0.8 if on else 0.0
        m.mat_rgba[self.glass_material] = GLOW if on else UNLIT

    def success(self, env) -> bool:
        """Screwed home, let go and withdrawn, not cracked; switches the light on."""
        self._ids(env)
        self._update(env)
        withdrawn = env.tcp_pos[2] >= self.glass_centre(env)[2] + WITHDRAWN
        released = max(self.pad_forces(env)) < FREE_FORCE
        installed = bool(self.home and not self.cracked and released and withdrawn)
        self._set_light(env, installed)
        return installed

    def failed(self, env) -> bool:
        # latched by ``success``, which the env calls first each step
        return self.cracked

    def milestones(self, env) -> dict[str, bool]:
        """``home``: screwed home at some step (the motion, whether or not the
        hand then let go); ``cracked``: turned on past home until the glass cracked."""
        return {"home": bool(self.home), "cracked": bool(self.cracked)}

    def privileged_state(self, env) -> dict[str, np.ndarray]:
        return {
            "bulb_angle": np.array([env.data.qpos[self.hinge_adr]], dtype=np.float32),
            "depth_to_go": np.array([self.depth_to_go(env)], dtype=np.float32),
            "contact_force": np.array([self.contact_force(env)], dtype=np.float32),
            "glass_pos": self.glass_centre(env).astype(np.float32),
        }

    def expert(self, env, rng: np.random.Generator) -> Expert:
        return BulbInstallationExpert(self, env, rng)


def _tilt_correction(quat_wxyz: np.ndarray, gain: float = 1.0) -> np.ndarray:
    """World x, y rotation action that brings the gripper's z axis back to vertical."""
    z_axis = np.empty(3)
    mujoco.mju_rotVecQuat(z_axis, np.array([0.0, 0.0, 1.0]), np.asarray(quat_wxyz, dtype=float))
    # rotation taking z_axis to world z: axis z_axis x e_z, angle ~ its norm
    axis_angle = np.cross(z_axis, [0.0, 0.0, 1.0])
    return np.clip(gain * axis_angle[:2] / 0.05, -1.0, 1.0)


class BulbInstallationExpert(Expert):
    """Grasp, turn 0.6 rad, let go, turn back, grasp again -- until the bulb is home;
    then let go and withdraw."""

    def __init__(self, task: BulbInstallation, env, rng: np.random.Generator):
        task._ids(env)
        self.task, self.env = task, env
        self.phase = "approach"
        self.timer = 0
        self.grasp_force = 1.5  # N on each pad
        self.yaw_grasp = 0.0

    def act(self, obs) -> np.ndarray:
        env, task = self.env, self.task
        tcp, glass = env.tcp_pos, task.glass_centre(env)
        # yaw is commanded on the target (mocap) orientation, which the gripper follows
        commanded_yaw = quat_yaw(env.data.mocap_quat[0])
        yaw_goal = commanded_yaw
        grip = 1.0
        target = glass.copy()
        if self.phase == "approach":
            target, grip = glass + [0.0, 0.0, 0.035], -1.0
            if np.linalg.norm(target - tcp) < 0.0025:
                self.phase = "descend"
        elif self.phase == "descend":
            grip = -1.0
            if np.linalg.norm(target - tcp) < 0.0015:
                self.phase, self.timer = "close", 0
        elif self.phase == "close":
            self.timer += 1
            if min(task.pad_forces(env)) > self.grasp_force and self.timer >= 2:
                self.phase, self.yaw_grasp = "turn", commanded_yaw
        elif self.phase == "turn":
            if task.contact_force(env) >= LIGHT_FORCE:  # home: stop turning, let go
                self.phase, self.timer = "let_go", 0
            else:
                yaw_goal = self.yaw_grasp - TURN_PER_GRASP
                if wrap_angle(yaw_goal - commanded_yaw) >= -1e-3:
                    self.phase, self.timer = "release", 0
        elif self.phase in ("release", "let_go"):
            grip = -1.0
            self.timer += 1
            if max(task.pad_forces(env)) < FREE_FORCE and self.timer >= 2:
                self.phase = "return" if self.phase == "release" else "withdraw"
        elif self.phase == "withdraw":  # open, straight up
            target, grip = glass + [0.0, 0.0, WITHDRAWN + 0.01], -1.0
        else:  # return: turn back with the fingers open, then grasp again
            grip, yaw_goal = -1.0, self.yaw_grasp
            if abs(wrap_angle(yaw_goal - commanded_yaw)) < 1e-3:
                self.phase, self.timer = "close", 0
        step = move_towards(tcp, target, 0.01)
        rz = np.clip(wrap_angle(yaw_goal - commanded_yaw) / 0.05, -1.0, 1.0)
        rotation = np.array([*_tilt_correction(env.tcp_quat), rz])
        return make_action(step, rotation, grip)
