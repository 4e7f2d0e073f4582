"""``pih``: peg-in-hole. A square peg, held in the gripper, goes into a square hole.

Geometry (metres): peg 12 x 12 x 50 mm (30 g); hole 12.8 x 12.8 mm, 20 mm deep
(0.4 mm clearance per side, 0.8 mm in all), through an 80 x 80 mm block,
under dim light (both cameras scaled by 0.5, as in ``sorting``). The hole's
position is randomised per episode within +-40 mm, and so is its place in the
block (within +-15 mm of the block's centre): the block's outline says nothing
about where the hole is, and only the dark opening itself does. The gripper
starts 40-70 mm above the hole with up to 30 mm of lateral offset, holding the
peg. Once the peg is over the hole it hides most of the opening from the wrist
camera (the paper's "heavily occluded during contact-rich manipulation").

Success (keypoint distance, as in ManiFeel): the centre of the peg's bottom face
lies within 5 mm of the centre of the hole's bottom, i.e. the peg is at least
15 mm deep in the hole.

Expert (privileged state, reacts to contact): it approaches the hole with a
2.5-4 mm lateral error in a random direction (more than the clearance, so the
peg lands on the rim) and descends until the physics reports peg-block contact.
Then it slides the peg along the rim towards the hole, 1 mm a step, pressed
lightly (its target held 0.2 mm below the TCP: ~4 N), until the peg is over the
hole, and inserts. While it slides, the rim keeps pushing on one side of the
peg's bottom face, so the contact the pad feels lasts through the correction
instead of one frame. The expert of the earlier studies lifted 3 mm after the
touch and moved across in the air, so that the direction showed in one frame
only, the one of the touch (a linear probe on that frame: TacFF 17 deg, wrist
camera 21 deg, ``scripts/decision_probe.py``), and neither policy learnt it
from 45 demonstrations (vision 25%, ff_real 22%; ``docs/results.md``).
"""

from __future__ import annotations

import numpy as np

from tacimag.sim.scene import TaskScene
from tacimag.sim.tasks.base import (
    Expert,
    Task,
    box_geom,
    make_action,
    move_towards,
    press_action,
    start_holding,
    upright_rotation,
)

PEG_HALF = 0.006
PEG_HALF_LENGTH = 0.025
HOLE_HALF = 0.0064
HOLE_DEPTH = 0.020
BLOCK_HALF = 0.040  # the block is 80 x 80 mm whatever the hole's place in it
HOLE_OFFSET = 0.015  # m, the hole sits anywhere within +-15 mm of the block's centre
GRASP_BELOW_TCP = 0.010  # peg centre below the TCP
SUCCESS_DISTANCE = 0.005
SLIDE_STEP = 0.001  # m per step while the expert slides the peg along the rim
PRESS_DEPTH = 0.0002  # m: how far below the TCP the sliding expert holds its target


def off_centre_hole_walls(block_centre: np.ndarray) -> list:
    """Four boxes ``[(centre, half_sizes), ...]`` in the hole's frame (hole centred at
    the origin, table at z = 0): an 80 x 80 mm block centred at ``block_centre``
    (m, (2,)) with the 12.8 x 12.8 mm hole through it."""
    a, depth = HOLE_HALF, HOLE_DEPTH
    cx, cy = (float(v) for v in block_centre)
    lo_x, hi_x = cx - BLOCK_HALF, cx + BLOCK_HALF
    lo_y, hi_y = cy - BLOCK_HALF, cy + BLOCK_HALF
    z, hz = depth / 2, depth / 2
    return [
        (((a + hi_x) / 2, cy, z), ((hi_x - a) / 2, BLOCK_HALF, hz)),  # +x, full width
        (((lo_x - a) / 2, cy, z), ((-a - lo_x) / 2, BLOCK_HALF, hz)),  # -x, full width
        ((0.0, (a + hi_y) / 2, z), (a, (hi_y - a) / 2, hz)),  # +y, between them
        ((0.0, (lo_y - a) / 2, z), (a, (-a - lo_y) / 2, hz)),  # -y
    ]


def widest_hole_walls() -> list:
    """Each wall of ``off_centre_hole_walls`` grown to cover all its placements."""
    a, reach, z = HOLE_HALF, BLOCK_HALF + HOLE_OFFSET, HOLE_DEPTH / 2
    return [
        (((a + reach) / 2, 0.0, z), ((reach - a) / 2, reach, z)),
        ((-(a + reach) / 2, 0.0, z), ((reach - a) / 2, reach, z)),
        ((0.0, (a + reach) / 2, z), (a, (reach - a) / 2, z)),
        ((0.0, -(a + reach) / 2, z), (a, (reach - a) / 2, z)),
    ]


class PegInHole(Task):
    name = "pih"
    camera = "wrist"
    uses_gripper = False
    max_episode_steps = 150
    front_brightness = 0.5
    wrist_brightness = 0.5

    def scene(self) -> TaskScene:
        # reset() sizes and places the walls of each episode. MuJoCo's mid-phase
        # culls with bounding boxes computed once, at compile time, from these
        # sizes: so each wall starts as the union of every place it can take.
        boxes = widest_hole_walls()
        walls = [box_geom(f"hole_wall{i}", "solid", pos, half, 'material="block"', digits=None)
                 for i, (pos, half) in enumerate(boxes)]
        peg = f"""
    <body name="peg" pos="0 0 0.3">
      <freejoint name="peg"/>
      <geom class="solid" name="peg" type="box" size="{PEG_HALF} {PEG_HALF} {PEG_HALF_LENGTH}"
            mass="0.03" material="peg" friction="0.6 0.02 0.001"/>
      <geom class="tactile" name="peg_tactile" type="box"
            size="{PEG_HALF} {PEG_HALF} {PEG_HALF_LENGTH}"/>
    </body>"""
        hole = f"""
    <body name="hole" mocap="true" pos="0 0 0">
      {''.join(walls)}
    </body>"""
        assets = """
    <material name="block" rgba="0.55 0.42 0.3 1"/>
    <material name="peg" rgba="0.25 0.5 0.8 1"/>"""
        return TaskScene(worldbody=peg + hole, assets=assets)

    def reset(self, env, rng: np.random.Generator, options: dict | None = None) -> None:
        d = env.data
        hole_xy = rng.uniform(-0.04, 0.04, size=2)
        d.mocap_pos[env.model.body("hole").mocapid[0]] = [hole_xy[0], hole_xy[1], 0.0]
        # the block's outline says nothing about where the hole is in it
        block_centre = rng.uniform(-HOLE_OFFSET, HOLE_OFFSET, size=2)
        m = env.model
        for i, (pos, half) in enumerate(off_centre_hole_walls(block_centre)):
            g = m.geom(f"hole_wall{i}").id
            m.geom_pos[g], m.geom_size[g] = pos, half
            m.geom_rbound[g] = np.linalg.norm(half)
            m.geom_aabb[g] = [0.0, 0.0, 0.0, *half]
        start_xy = hole_xy + rng.uniform(-0.03, 0.03, size=2)
        start_z = HOLE_DEPTH + PEG_HALF_LENGTH + GRASP_BELOW_TCP + rng.uniform(0.04, 0.07)
        tcp = np.array([start_xy[0], start_xy[1], start_z])
        start_holding(env, tcp, 2 * PEG_HALF, "peg", tcp - [0.0, 0.0, GRASP_BELOW_TCP])

    def peg_bottom(self, env) -> np.ndarray:
        d = env.data
        rot = d.body("peg").xmat.reshape(3, 3)
        return d.body("peg").xpos - rot[:, 2] * PEG_HALF_LENGTH

    def hole_bottom(self, env) -> np.ndarray:
        return env.data.mocap_pos[env.model.body("hole").mocapid[0]].copy()

    def success(self, env) -> bool:
        return bool(np.linalg.norm(self.peg_bottom(env) - self.hole_bottom(env)) < SUCCESS_DISTANCE)

    def privileged_state(self, env) -> dict[str, np.ndarray]:
        return {
            "hole_pos": self.hole_bottom(env).astype(np.float32),
            "peg_pos": env.body_pos("peg").astype(np.float32),
        }

    def expert(self, env, rng: np.random.Generator) -> Expert:
        return PegInHoleExpert(self, env, rng)


class PegInHoleExpert(Expert):
    """Approach with a lateral error, touch, correct, insert."""

    def __init__(self, task: PegInHole, env, rng: np.random.Generator):
        self.task, self.env = task, env
        angle = rng.uniform(0.0, 2 * np.pi)
        self.error = rng.uniform(0.0025, 0.004) * np.array([np.cos(angle), np.sin(angle)])
        self.phase = "approach"
        self.contact_force = 0.5  # N, peg-block force that counts as touching

    def _touching(self) -> bool:
        return self.env.body_contact_force("peg", "hole") > self.contact_force

    def act(self, obs) -> np.ndarray:
        env, task = self.env, self.task
        tcp = env.tcp_pos
        bottom = task.peg_bottom(env)
        hole = task.hole_bottom(env)
        offset = tcp - bottom  # where the TCP is relative to the peg's bottom
        above_rim = HOLE_DEPTH + 0.005
        if self.phase == "approach":
            goal_xy = hole[:2] + self.error
            target = np.array([*goal_xy, above_rim]) + offset
            step = move_towards(tcp, target, 0.01)
            if np.linalg.norm(target - tcp) < 0.0015:
                self.phase = "descend"
        elif self.phase == "descend":
            goal_xy = hole[:2] + self.error
            target = np.array([*goal_xy, bottom[2] - 0.002]) + offset
            step = move_towards(tcp, target, 0.002)
            if self._touching() or bottom[2] < HOLE_DEPTH - 0.003:
                self.phase = "correct"
        elif self.phase == "correct":
            # slide towards the hole with the peg pressed lightly on the rim, so
            # that the contact lasts through the correction, not one frame
            lateral = move_towards(bottom[:2], hole[:2], SLIDE_STEP)
            step = np.array([*lateral, press_action(env, PRESS_DEPTH)])
            if np.linalg.norm(bottom[:2] - hole[:2]) < 0.0004:
                self.phase = "insert"
        else:  # insert
            target = np.array([*hole[:2], bottom[2] - 0.004]) + offset
            step = move_towards(tcp, target, 0.003)
        rotation = upright_rotation(env.tcp_quat)
        return make_action(step, rotation)
