"""The assembly tasks ``gear`` and ``bulb``: how the experts react, resets are
seeded, and the mechanisms (teeth that must mesh, a thread) behave.

The tasks are built directly (the suite's ``TASKS`` registry is not needed).
"""

import mujoco
import numpy as np
import pytest

from tacimag.sim import SimConfig, TacimagEnv, meshes
from tacimag.sim.tasks import bulb as bulb_task
from tacimag.sim.tasks import gear as gear_task
from tacimag.sim.tasks.bulb import BulbInstallation
from tacimag.sim.tasks.gear import GearAssembly

TASK_CLASSES = {"gear": GearAssembly, "bulb": BulbInstallation}


def make_env(name: str) -> TacimagEnv:
    # the experts read privileged state, so the cameras can stay off
    return TacimagEnv(TASK_CLASSES[name](), SimConfig(render_cameras=False))


@pytest.fixture(scope="module", params=sorted(TASK_CLASSES))
def env(request):
    e = make_env(request.param)
    yield e
    e.close()


@pytest.fixture(scope="module")
def gear_env():
    e = make_env("gear")
    yield e
    e.close()


@pytest.fixture(scope="module")
def bulb_env():
    e = make_env("bulb")
    yield e
    e.close()


def test_task_attributes(env):
    task = env.task
    assert task.uses_gripper and env.action_dim == 7
    assert task.camera == "wrist"
    assert env.max_episode_steps == (600 if task.name == "bulb" else 200)


@pytest.mark.parametrize("task", sorted(TASK_CLASSES))
def test_expert_reacts_to_what_it_touches(task, expert_episodes):
    """Its success rate is checked with every task's (``test_tasks.py``); here, how it got there."""
    episodes = expert_episodes(task)
    if task == "gear":
        # the expert's deliberate errors make it touch the shaft top and then the
        # fixed gear's teeth, and it corrects after each contact
        reacted = [{"centre", "align"} <= phases for _, phases in episodes]
        assert np.mean(reacted) >= 0.9
    else:
        # more than one grasp is needed: the expert re-grasps
        assert all("return" in phases for _, phases in episodes)


def test_reset_is_seeded(env):
    first, _ = env.reset(seed=7)
    state_first = env.task.privileged_state(env)
    again, _ = env.reset(seed=7)
    state_again = env.task.privileged_state(env)
    other, _ = env.reset(seed=8)
    state_other = env.task.privileged_state(env)
    for key in first:
        np.testing.assert_array_equal(first[key], again[key])
    for key in state_first:
        np.testing.assert_array_equal(state_first[key], state_again[key])
    assert not np.array_equal(first["ee_pos"], other["ee_pos"])
    assert any(not np.array_equal(state_first[k], state_other[k]) for k in state_first)


# ---------------------------------------------------------------------- gear
def _drop_gear(env, phase_offset_deg: float, seed: int = 3) -> tuple[bool, float]:
    """Release the gear 12 mm above its seat, on the shaft axis, turned by
    ``phase_offset_deg`` from meshing; returns (success, height above the seat)."""
    task, m, d = env.task, env.model, env.data
    env.reset(seed=seed)
    env.set_gripper_pose([0.2, 0.2, 0.2], opening=0.05)  # out of the way
    seat = task.seat_pos(env)
    yaw = task.assembly_yaw + np.deg2rad(phase_offset_deg)
    adr = m.joint("gear").qposadr[0]
    d.qpos[adr : adr + 3] = seat + [0.0, 0.0, 0.012]
    d.qpos[adr + 3 : adr + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    d.qvel[:] = 0.0
    for _ in range(400):
        mujoco.mj_step(m, d)
    return task.success(env), float(task.gear_pos(env)[2] - seat[2])


@pytest.mark.parametrize("offset", [0.0, 2.0, -2.0, np.rad2deg(gear_task.TOOTH_PERIOD)])
def test_gear_in_phase_slides_onto_the_shaft(gear_env, offset):
    ok, height = _drop_gear(gear_env, offset)
    assert ok and abs(height) < 0.001


@pytest.mark.parametrize("offset", [12.0, -12.0, 22.5])
def test_gear_out_of_phase_is_stopped_by_the_teeth(gear_env, offset):
    ok, height = _drop_gear(gear_env, offset)
    assert not ok and height > 0.005


def test_gear_milestones_latch_in_order_on_an_expert_episode(gear_env):
    """``lifted`` comes before ``on_shaft``, both before success, and they stay set;
    a reset clears them."""
    env = gear_env
    obs, info = env.reset(seed=1)
    assert env.task.milestones(env) == {"lifted": False, "on_shaft": False}
    expert = env.task.expert(env, np.random.default_rng(1))
    first = {}
    for step in range(env.max_episode_steps):
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        for key in ("lifted", "on_shaft", "success"):
            if info[key]:
                first.setdefault(key, step)
        if terminated or truncated:
            break
    assert info["success"] and info["lifted"] and info["on_shaft"]
    assert first["lifted"] < first["on_shaft"] < first["success"]
    env.reset(seed=1)
    assert env.task.milestones(env) == {"lifted": False, "on_shaft": False}


def test_gear_geometry():
    assert 0 < 2 * (gear_task.BORE_RADIUS - gear_task.SHAFT_RADIUS) <= 0.001
    # a tooth reaches into the fixed gear's gaps but clears its root
    depth = gear_task.CENTRE_DISTANCE - gear_task.TIP_RADIUS
    assert gear_task.ROOT_RADIUS < depth < gear_task.TIP_RADIUS


# ---------------------------------------------------------------------- bulb
def test_bulb_thread_couples_depth_and_turns(bulb_env):
    env, task = bulb_env, bulb_env.task
    env.reset(seed=0, options={"turns": 1.0})
    d = env.data
    assert task.depth_to_go(env) == pytest.approx(bulb_task.PITCH, abs=2e-5)
    # a clockwise torque (about -z) screws it in: one turn, one pitch deeper
    for _ in range(2000):
        d.qfrc_applied[env.model.joint("bulb_hinge").dofadr[0]] = -0.02
        mujoco.mj_step(env.model, d)
        if d.qpos[task.hinge_adr] <= np.pi:
            break
    hinge, slide = d.qpos[task.hinge_adr], d.qpos[task.slide_adr]
    assert hinge <= np.pi
    assert slide == pytest.approx(bulb_task.LEAD * hinge, abs=2e-5)


def test_bulb_holds_still_and_needs_torque_to_be_home(bulb_env):
    env, task = bulb_env, bulb_env.task
    env.reset(seed=1, options={"turns": 0.5})
    before = env.data.qpos[task.hinge_adr]
    for _ in range(100):
        env.step(np.zeros(7))
    # joint friction: neither its weight nor the idle gripper screws it in
    assert abs(env.data.qpos[task.hinge_adr] - before) < 0.01
    assert not task.success(env)
    # seated exactly but not pressed: not home, and the light stays off
    env.reset(seed=1, options={"turns": 0.0})
    _, _, _, _, info = env.step(np.zeros(7))
    assert task.depth_to_go(env) < bulb_task.SEATED_TOLERANCE
    assert not info["home"] and not task.success(env)
    with pytest.raises(ValueError):
        env.reset(seed=1, options={"turns": -1.0})


def test_bulb_is_installed_when_screwed_home_let_go_and_withdrawn(bulb_env):
    env, task = bulb_env, bulb_env.task
    obs, info = env.reset(seed=4, options={"turns": 0.5})
    expert = task.expert(env, np.random.default_rng(4))
    material = env.model.material("bulb_glass").id
    assert env.model.mat_emission[material] == 0 and not info["success"]
    home_at = None
    for step in range(env.max_episode_steps):
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        if info["home"] and home_at is None:
            home_at = step
            # home, still held: not installed, and the glass does not glow yet
            assert not info["success"] and env.model.mat_emission[material] == 0
        if terminated or truncated:
            break
    assert info["success"] and info["home"] and not info["cracked"] and terminated
    assert step > home_at  # letting go and withdrawing took steps of their own
    assert max(task.pad_forces(env)) < bulb_task.FREE_FORCE
    assert env.tcp_pos[2] >= task.glass_centre(env)[2] + bulb_task.WITHDRAWN
    assert env.model.mat_emission[material] > 0
    env.reset(seed=4)
    assert env.model.mat_emission[material] == 0


def test_bulb_turned_on_past_home_cracks_and_ends_the_episode(bulb_env):
    env, task = bulb_env, bulb_env.task
    obs, info = env.reset(seed=4, options={"turns": 0.5})
    expert = task.expert(env, np.random.default_rng(4))
    while not info.get("home"):
        obs, _, terminated, _, info = env.step(expert.act(obs))
        assert not terminated
    forces, shear = [task.contact_force(env)], []
    for _ in range(30):  # keep turning clockwise, still holding the glass
        obs, _, terminated, _, info = env.step(np.array([0, 0, 0, 0, 0, -1.0, 1.0]))
        forces.append(task.contact_force(env))
        shear.append(np.abs(obs["tactile_ff"][..., 1:]).sum())
        if terminated:
            break
    assert terminated and info["cracked"] and not info["success"]
    assert forces[-1] > bulb_task.CRACK_FORCE
    assert 4 <= len(forces) - 1 <= 20  # a few steps past home, not at once
    # the pads feel the tightening: the shear grows with the tip force
    assert shear[-1] > 2 * shear[0]


@pytest.mark.parametrize(
    "mesh",
    [
        bulb_task.threaded_base(),
        bulb_task.ribbed_glass(),
        meshes.prism_mesh(1.0, 1.0),
        meshes.box_mesh([((0.0, 0.0, 0.0), (0.01, 0.02, 0.03))]),
        meshes.spherical_cap(np.zeros(3), 1.0, 0.001, 0.00035),
        meshes.spherical_cap(np.zeros(3), -1.0, 0.001, 0.00035),
        gear_task.gear_mesh(gear_task.BORE_RADIUS),
        gear_task.gear_mesh(gear_task.BORE_RADIUS, chamfer=0.0, arc_points=2),
    ],
)
def test_procedural_meshes_are_closed_and_outward(mesh):
    vertices, faces = mesh
    tri = vertices[faces]
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
    # every edge is shared by exactly two faces, in opposite directions
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    forward = {tuple(e) for e in edges}
    assert len(forward) == len(edges)
    assert all((b, a) in forward for a, b in forward)
    assert volume > 0
