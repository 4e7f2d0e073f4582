"""``sorting``: put a golf ball or a ping-pong ball into its bowl, under dim light.

Both balls are 40 mm across and white; both cameras' images are scaled by 0.5
(the paper's dim light). The golf ball (46 g) has ~330 dimples, 3.6 mm across
and 0.3 mm deep; the ping-pong ball (2.7 g) is smooth. Golf balls go to the bowl
on +y, ping-pong balls to the bowl on -y. The identity is random per episode,
the ball's position too. Two variants:

* ``sorting`` (as in the paper): the dimples are also visual geometry, so the
  dim cameras show them as faint, low-contrast shading of a few pixels; touch
  shows them plainly (a dense texture on the gel). The information is in the
  image but hard to use: the case imagined touch is meant for.
* ``sorting_blind`` (a control): the cameras see one smooth white sphere
  whatever the ball; only touch tells them apart. Imagined touch, generated
  from the cameras and proprioception, cannot know the identity here: if it
  beats vision, something leaks.

Success: the ball rests (centre below 30 mm) within 35 mm of the centre of its
own bowl.

Expert: opens, descends around the ball, closes until both pads feel at least
2 N, lifts, and only then chooses the bowl from the ball's identity.
"""

from __future__ import annotations

import numpy as np

from tacimag.sim.meshes import dimpled_sphere, smooth_sphere, to_binary_stl
from tacimag.sim.scene import GROUP_TACTILE, GROUP_VISUAL, TaskScene
from tacimag.sim.tasks.base import (
    Expert,
    Task,
    make_action,
    move_towards,
    set_free_pose,
    start_open,
    upright_rotation,
)

BALL_RADIUS = 0.020
BOWLS = {"golf": np.array([-0.01, 0.12]), "pingpong": np.array([-0.01, -0.12])}
BOWL_RADIUS = 0.045
BOWL_WALL_HEIGHT = 0.02
SUCCESS_RADIUS = 0.035
MASS = {"golf": 0.046, "pingpong": 0.0027}
# inertia factor: a golf ball is close to solid (2/5), a ping-pong ball a shell (2/3)
INERTIA = {"golf": 0.4, "pingpong": 2.0 / 3.0}
HIDDEN_GROUP = 5


def _bowl(name: str, xy: np.ndarray, rgba: str) -> str:
    segments = []
    n = 16
    half_len = BOWL_RADIUS * np.tan(np.pi / n) + 0.001
    for k in range(n):
        angle = 2 * np.pi * k / n
        x, y = BOWL_RADIUS * np.cos(angle), BOWL_RADIUS * np.sin(angle)
        segments.append(
            f'<geom class="solid" type="box" pos="{x:.5f} {y:.5f} {BOWL_WALL_HEIGHT / 2}" '
            f'euler="0 0 {angle:.5f}" size="0.002 {half_len:.5f} {BOWL_WALL_HEIGHT / 2}" '
            f'rgba="{rgba}"/>'
        )
    return f"""
    <body name="bowl_{name}" pos="{xy[0]} {xy[1]} 0">
      <geom class="solid" type="cylinder" pos="0 0 0.001" size="{BOWL_RADIUS} 0.001" rgba="{rgba}"/>
      {''.join(segments)}
    </body>"""


class BallSorting(Task):
    name = "sorting"
    # the wrist camera: the ball is a few pixels in the dim front view (measured:
    # vision policies on the front camera placed 1/80 balls, on the wrist camera
    # 85-95%; docs/results.md)
    camera = "wrist"
    uses_gripper = True
    max_episode_steps = 160
    front_brightness = 0.5
    wrist_brightness = 0.5
    #: the golf ball's dimples are visible to the cameras (``sorting``) or not
    #: (``sorting_blind``)
    visible_dimples = True

    def scene(self) -> TaskScene:
        meshes = {
            "golf.stl": to_binary_stl(*dimpled_sphere(BALL_RADIUS)),
            "pingpong.stl": to_binary_stl(*smooth_sphere(BALL_RADIUS)),
        }
        assets = """
    <mesh name="golf" file="golf.stl"/>
    <mesh name="pingpong" file="pingpong.stl"/>"""
        ball = f"""
    <body name="ball" pos="0 0 {BALL_RADIUS}">
      <freejoint name="ball"/>
      <geom class="collision" name="ball" type="sphere" size="{BALL_RADIUS}" mass="{MASS['golf']}"
            friction="0.8 0.02 0.002"/>
      <geom class="visual" name="ball_visual" type="sphere" size="{BALL_RADIUS}"
            rgba="0.92 0.92 0.9 1"/>
      <geom class="visual" name="ball_visual_golf" type="mesh" mesh="golf"
            rgba="0.92 0.92 0.9 1" group="{HIDDEN_GROUP}"/>
      <geom class="tactile" name="ball_golf" type="mesh" mesh="golf"/>
      <geom class="tactile" name="ball_pingpong" type="mesh" mesh="pingpong"/>
    </body>"""
        bowls = _bowl("golf", BOWLS["golf"], "0.3 0.55 0.3 1") + _bowl(
            "pingpong", BOWLS["pingpong"], "0.55 0.3 0.3 1"
        )
        return TaskScene(worldbody=ball + bowls, assets=assets, mesh_files=meshes)

    def reset(self, env, rng: np.random.Generator, options: dict | None = None) -> None:
        """Options: ``ball`` = ``golf`` or ``pingpong`` fixes the identity."""
        m = env.model
        drawn = "golf" if rng.random() < 0.5 else "pingpong"
        self.identity = (options or {}).get("ball", drawn)
        if self.identity not in MASS:
            raise ValueError(f"ball must be one of {sorted(MASS)}, got {self.identity!r}")
        for kind in MASS:
            m.geom(f"ball_{kind}").group = GROUP_TACTILE if kind == self.identity else HIDDEN_GROUP
        dimpled = self.visible_dimples and self.identity == "golf"
        m.geom("ball_visual_golf").group = GROUP_VISUAL if dimpled else HIDDEN_GROUP
        m.geom("ball_visual").group = HIDDEN_GROUP if dimpled else GROUP_VISUAL
        ball = m.body("ball")
        ball.mass = MASS[self.identity]
        ball.inertia = INERTIA[self.identity] * MASS[self.identity] * BALL_RADIUS**2
        xy = np.array([rng.uniform(-0.03, 0.05), rng.uniform(-0.03, 0.03)])
        set_free_pose(env, "ball", [xy[0], xy[1], BALL_RADIUS])
        start = np.array([*(xy + rng.uniform(-0.03, 0.03, size=2)), rng.uniform(0.10, 0.13)])
        start_open(env, start)

    def ball_pos(self, env) -> np.ndarray:
        return env.body_pos("ball")

    def _in_bowl(self, env, bowl: str) -> bool:
        ball = self.ball_pos(env)
        return bool(np.linalg.norm(ball[:2] - BOWLS[bowl]) < SUCCESS_RADIUS and ball[2] < 0.03)

    def success(self, env) -> bool:
        return self._in_bowl(env, self.identity)

    def milestones(self, env) -> dict[str, bool]:
        # the motion (a ball in either bowl) apart from the decision (the right bowl)
        return {"placed": any(self._in_bowl(env, bowl) for bowl in BOWLS)}

    def privileged_state(self, env) -> dict[str, np.ndarray]:
        return {
            "ball_pos": self.ball_pos(env).astype(np.float32),
            "is_golf": np.array([self.identity == "golf"], dtype=np.float32),
        }

    def expert(self, env, rng: np.random.Generator) -> Expert:
        return BallSortingExpert(self, env, rng)


class BallSortingBlind(BallSorting):
    """The control: the cameras see the same smooth sphere for both balls."""

    name = "sorting_blind"
    visible_dimples = False


class BallSortingExpert(Expert):
    """Grasp first; decide the bowl from the ball's identity once it is held."""

    def __init__(self, task: BallSorting, env, rng: np.random.Generator):
        self.task, self.env = task, env
        self.phase = "above"
        self.timer = 0
        self.bowl: np.ndarray | None = None
        self.grasp_force = 2.0  # N on each pad

    def _held(self) -> bool:
        env = self.env
        return min(env.geom_contact_force(f"gel_{s}", "ball") for s in ("left", "right")) > (
            self.grasp_force
        )

    def act(self, obs) -> np.ndarray:
        env, task = self.env, self.task
        tcp, ball = env.tcp_pos, task.ball_pos(env)
        grip = 1.0
        if self.phase == "above":
            target, grip = ball + [0.0, 0.0, 0.06], -1.0
            if np.linalg.norm(target - tcp) < 0.003:
                self.phase = "descend"
        elif self.phase == "descend":
            target, grip = ball.copy(), -1.0
            if np.linalg.norm(target - tcp) < 0.002:
                self.phase = "close"
        elif self.phase == "close":
            target = tcp
            self.timer += 1
            if self._held() and self.timer >= 3:
                self.phase = "lift"
        elif self.phase == "lift":
            target = np.array([tcp[0], tcp[1], 0.10])
            if tcp[2] > 0.09:
                # the decision comes after the grasp: this is what touch reveals
                self.bowl = BOWLS[task.identity]
                self.phase = "transport"
        elif self.phase == "transport":
            target = np.array([*self.bowl, 0.10])
            if np.linalg.norm(target[:2] - tcp[:2]) < 0.004:
                self.phase = "lower"
        elif self.phase == "lower":
            target = np.array([*self.bowl, 0.055])
            if tcp[2] < 0.06:
                self.phase, self.timer = "release", 0
        else:  # release, then back off upwards
            grip = -1.0
            self.timer += 1
            target = np.array([*self.bowl, 0.055 if self.timer < 4 else 0.10])
        step = move_towards(tcp, target, 0.01)
        rotation = upright_rotation(env.tcp_quat)
        return make_action(step, rotation, grip)
