"""The insertion tasks ``usb`` and ``plug`` (their experts' success, with every
task's, is in ``test_tasks.py``): the port's pose is seeded, the fit is tight
and keyed, and touch shows the moment the plug meets the port."""

import numpy as np
import pytest

from tacimag.sensors.shading import background
from tacimag.sim import SimConfig, TacimagEnv
from tacimag.sim.tasks.plug import PlugInsertion
from tacimag.sim.tasks.usb import UsbInsertion


def rollout(env, seed, policy, on_step=None):
    obs, info = env.reset(seed=seed)
    expert = env.task.expert(env, np.random.default_rng(seed))
    for _ in range(env.max_episode_steps):
        obs, _, terminated, truncated, info = env.step(policy(expert, obs, env))
        if on_step is not None:
            on_step(obs, env)
        if terminated or truncated:
            break
    return info["success"]


def expert_policy(expert, obs, env):
    return expert.act(obs)


@pytest.fixture(scope="module", params=[UsbInsertion, PlugInsertion], ids=["usb", "plug"])
def env(request):
    # the experts read privileged state, so the cameras can stay off
    e = TacimagEnv(request.param(), SimConfig(render_cameras=False))
    yield e
    e.close()


def test_task_api(env):
    assert env.task.name in ("usb", "plug")
    assert env.task.camera == "wrist"
    assert not env.task.uses_gripper and env.action_dim == 6
    env.reset(seed=0)
    state = env.task.privileged_state(env)
    assert all(np.all(np.isfinite(v)) for v in state.values())


def test_the_port_pose_is_seeded(env):
    env.reset(seed=7)
    port_first = env.task.keypoint_targets(env)
    env.reset(seed=7)
    port_again = env.task.keypoint_targets(env)
    env.reset(seed=8)
    np.testing.assert_array_equal(port_first, port_again)
    assert not np.allclose(port_first, env.task.keypoint_targets(env))


def test_starts_holding_the_plug_above_the_port(env):
    c = env.config
    untouched = background(c.tactile_height, c.tactile_width, c.calibration).astype(int)
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        assert not info["success"]
        assert env.last_tactile_info["left"]["normal"] > 1.0  # the pad holds the plug
        # and TacRGB shows it: the grip's edge and its ribs (usb) or dots (plug)
        changed = np.abs(obs["tactile_rgb"].astype(int) - untouched).max(axis=-1) > 10
        assert changed.mean() > 0.03
        tip, _ = env.task.plug_tip(env)
        mouth, _ = env.task.port_mouth(env)
        assert tip[2] > mouth[2] + 0.03
        assert env.task.keypoint_distance(env) > 0.03


def tip_depth(env):
    """How far (m) the plug's tip is below the port's face."""
    task = env.task
    mouth, _ = type(task).port_mouth(task, env)  # the true port, where a test misleads the expert
    return mouth[2] - task.plug_tip(env)[0][2]


def _depth_reached(env, monkeypatch, offset_port=(0.0, 0.0, 0.0), yaw_offset=0.0):
    """Let the expert aim at a port moved by ``offset_port`` (port frame) and turned
    by ``yaw_offset``: the deepest the plug's tip gets below the port's face (m)."""
    task = env.task

    def wrong_mouth(e):
        mouth, yaw = type(task).port_mouth(task, e)
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return mouth + rot @ np.asarray(offset_port), yaw + yaw_offset

    depth = []
    with monkeypatch.context() as patch:
        patch.setattr(task, "port_mouth", wrong_mouth)  # the instance's, over the class's
        for seed in range(3):
            rollout(env, seed, expert_policy, on_step=lambda obs, e: depth.append(tip_depth(e)))
    return max(depth)


def test_the_fit_is_tight(env):
    # the expert inserts fine on the true axis...
    depth = []
    assert rollout(env, 0, expert_policy, on_step=lambda obs, e: depth.append(tip_depth(e)))
    assert max(depth) > 0.008


@pytest.mark.parametrize("axis", [0, 1])
def test_the_fit_is_tight_off_axis(env, monkeypatch, axis):
    # ...but the clearance is 0.25-0.3 mm per side and the 1 mm lead-in catches no
    # more than about 1.2-1.3 mm: 1.6 mm off the axis, the shell (pins) do not go in
    offset = np.zeros(3)
    offset[axis] = 0.0016
    assert _depth_reached(env, monkeypatch, offset_port=offset) < 0.001


@pytest.mark.parametrize("axis", [0, 1])
def test_the_lead_in_guides_the_part_in(env, monkeypatch, axis):
    # 0.8 mm off the axis, about three times the clearance, the bevels guide the
    # shell (pins) in; without them 0.8 mm stopped it (until the twenty-fifth
    # session plug's socket had none)
    offset = np.zeros(3)
    offset[axis] = 0.0008
    assert _depth_reached(env, monkeypatch, offset_port=offset) > 0.008


def test_orientation_matters(env, monkeypatch):
    # usb is keyed: turned by half a turn, the plug's insert lands on the port's
    # tongue (1.5 mm below the face); plug: pins a quarter turn off the holes
    wrong = np.pi if env.task.name == "usb" else np.pi / 2
    assert _depth_reached(env, monkeypatch, yaw_offset=wrong) < 0.002


def test_yaw_must_match(env, monkeypatch):
    # 5.7 degrees off: the shell's corners (pins) are 0.6 (0.95) mm off. (At 3.4
    # degrees usb's plug, pressed onto the rim by the sliding expert, turns in
    # the grasp by the last degrees and goes in; plug's does not.)
    assert _depth_reached(env, monkeypatch, yaw_offset=0.1) < 0.001


def test_tacff_shear_shows_the_contact(env):
    """The pad's shear is larger while the plug touches the port than in free motion."""
    touching, shear = [], []

    def record(obs, e):
        touching.append(e.task.touching(e))
        shear.append(float(np.linalg.norm(obs["tactile_ff"][..., 1:].sum(axis=(0, 1)))))

    for seed in range(3):
        touching.clear()
        shear.clear()
        assert rollout(env, seed, expert_policy, on_step=record)
        touching_arr, shear_arr = np.array(touching), np.array(shear)
        first = int(np.argmax(touching_arr))
        assert touching_arr.any() and first > 0
        free = shear_arr[:first]  # holding the plug in the air, moving
        assert shear_arr[touching_arr].mean() > 3.0 * free.max(), (shear_arr, touching_arr)


def test_body_contact_force(env):
    """The env's body-to-body force: symmetric, by name or id, zero in free air."""
    part, fixture = env.task.part, env.task.fixture
    ids = (env.model.body(part).id, env.model.body(fixture).id)
    forces = []

    def record(obs, e):
        force = e.body_contact_force(part, fixture)
        assert e.body_contact_force(*ids) == force
        assert e.body_contact_force(fixture, part) == pytest.approx(force)
        forces.append(force)

    env.reset(seed=0)
    assert env.body_contact_force(part, fixture) == 0.0  # held in the air
    rollout(env, 0, expert_policy, on_step=record)
    assert max(forces) > 0.5  # the expert touches the rim before it inserts
    with pytest.raises(ValueError):
        env.body_contact_force(part, "no_such_body")


NO_MILESTONES = {"turned": False, "over_axis": False, "entered": False}


def test_milestones_latch_in_order_on_an_expert_episode(env):
    """``turned`` comes first, then ``over_axis``, then ``entered``, then success; they
    stay set, and a reset clears them."""
    obs, info = env.reset(seed=2)
    assert env.task.milestones(env) == NO_MILESTONES
    expert = env.task.expert(env, np.random.default_rng(2))
    first = {}
    for step in range(env.max_episode_steps):
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        for key in ("turned", "over_axis", "entered", "success"):
            if info[key]:
                first.setdefault(key, step)
        if terminated or truncated:
            break
    assert info["success"] and all(info[k] for k in NO_MILESTONES)
    assert first["turned"] < first["over_axis"] < first["entered"] <= first["success"]
    env.reset(seed=2)
    assert env.task.milestones(env) == NO_MILESTONES


def test_milestones_of_an_insertion_that_misses_the_axis(env):
    """An expert that aims 2 mm off the axis arrives turned, but is never over the
    axis and never enters (the milestones read the true port)."""
    task = env.task

    class MisledTask:  # the task as the expert sees it: the port 2 mm off
        def __getattr__(self, name):
            return getattr(task, name)

        def port_mouth(self, e):
            mouth, yaw = task.port_mouth(e)
            return mouth + np.array([0.002, 0.0, 0.0]), yaw

    obs, info = env.reset(seed=0)
    expert = task.expert(env, np.random.default_rng(0))
    expert.task = MisledTask()
    for _ in range(env.max_episode_steps):
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        if terminated or truncated:
            break
    assert not info["success"]
    assert task.milestones(env) == {"turned": True, "over_axis": False, "entered": False}
