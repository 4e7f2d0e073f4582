"""The tactile sensor against the physics: a probe sphere pressed and dragged on
the left gel pad, and the golf / ping-pong contrast of the sorting task."""

import mujoco
import numpy as np
import pytest

from tacimag.sim import SimConfig, TacimagEnv, make
from tacimag.sim.meshes import smooth_sphere, to_binary_stl
from tacimag.sim.scene import TaskScene
from tacimag.sim.tasks.base import Task

PROBE_RADIUS = 0.008
TCP = np.array([0.0, 0.0, 0.12])
OPENING = 0.04  # left gel surface at y = +0.02 from the TCP


class Probe(Task):
    """A mocap sphere that the test pushes onto the left pad."""

    name = "probe"

    def scene(self):
        body = f"""
    <body name="probe" mocap="true" pos="0 0 0.3">
      <geom class="solid" name="probe" type="sphere" size="{PROBE_RADIUS}" friction="1 0.02 0.001"/>
      <geom class="tactile" type="mesh" mesh="probe"/>
    </body>"""
        return TaskScene(
            worldbody=body,
            assets='<mesh name="probe" file="probe.stl"/>',
            mesh_files={"probe.stl": to_binary_stl(*smooth_sphere(PROBE_RADIUS))},
        )

    def reset(self, env, rng, options=None):
        env.set_gripper_pose(TCP, opening=OPENING)
        env.data.mocap_pos[self.mocap(env)] = [0.0, -0.05, 0.3]

    def mocap(self, env):
        return env.model.body("probe").mocapid[0]

    def success(self, env):
        return False

    def expert(self, env, rng):
        raise NotImplementedError


@pytest.fixture(scope="module")
def env():
    e = TacimagEnv(Probe(), SimConfig(render_cameras=False))
    yield e
    e.close()


def press(env, offset_x, offset_z, press_m=0.0015, hold_steps=6):
    """Put the probe against the left pad at (x, z) offsets from the pad centre."""
    env.reset(seed=0)
    centre = TCP + [offset_x, OPENING / 2 - PROBE_RADIUS + press_m, offset_z]
    env.data.mocap_pos[env.task.mocap(env)] = centre
    obs = None
    for _ in range(hold_steps):
        obs, *_ = env.step(np.zeros(6))
    return obs


def physics_pad_force(env):
    """Normal force on the left gel from MuJoCo's contacts, projected on the pad normal."""
    sensor = env.sensors[0]
    m, d = env.model, env.data
    z_cam = d.site_xmat[sensor.site_id].reshape(3, 3)[:, 2]
    total, points = 0.0, []
    buf = np.zeros(6)
    for i in range(d.ncon):
        if sensor.geom_id in d.contact.geom[i]:
            mujoco.mj_contactForce(m, d, i, buf)
            f = d.contact.frame[i].reshape(3, 3).T @ buf[:3]
            f = f if d.contact.geom[i][1] == sensor.geom_id else -f
            total += float(f @ z_cam)
            points.append(d.contact.pos[i].copy())
    return total, points


def centroid(field):
    w = field[..., 0]
    rows, cols = np.indices(w.shape)
    return (
        float((w * (rows + 0.5)).sum() / w.sum() / w.shape[0]),
        float((w * (cols + 0.5)).sum() / w.sum() / w.shape[1]),
    )


@pytest.mark.parametrize("offset", [(0.0, 0.0), (0.003, -0.004), (-0.004, 0.005)])
def test_press_centroid_is_at_the_contact_point(env, offset):
    obs = press(env, *offset)
    field = obs["tactile_ff"]
    assert field[..., 0].sum() > 0.5
    # the contact point, in the sensor frame: rows along +x world, cols along -z world
    _, points = physics_pad_force(env)
    site = env.data.site_xpos[env.sensors[0].site_id]
    p = np.mean(points, axis=0) - site
    expected_row = (p[0] + 0.0071) / 0.0142
    expected_col = (-p[2] + 0.00945) / 0.0189
    row, col = centroid(field)
    assert abs(row - expected_row) < 0.1, (row, expected_row)
    assert abs(col - expected_col) < 0.1, (col, expected_col)
    # and the image shows the blob on the same side
    diff = np.abs(obs["tactile_rgb"].astype(int) - env._tactile_background.astype(int)).sum(-1)
    r_img, c_img = np.unravel_index(np.argmax(diff), diff.shape)
    assert abs(r_img / diff.shape[0] - expected_row) < 0.2
    assert abs(c_img / diff.shape[1] - expected_col) < 0.2


def mujoco_gel_force_in_sensor_frame(env):
    """MuJoCo's own total contact force on the left gel, in the sensor frame.

    Computed from ``mj_contactForce`` contact by contact, independently of the
    env's ``pad_wrench``: the contact-frame force (normal along the frame's first
    row, from geom1 to geom2; tangents along rows 2 and 3) is the force of geom1
    on geom2, so on the gel it is that force, or its opposite when the gel is
    geom1. Sensor frame: x_s = camera x, y_s = -camera y, z_s = -camera z (the
    gel's outward normal), so a press into the gel is a force along -z_s.
    """
    sensor = env.sensors[0]
    m, d = env.model, env.data
    force_world = np.zeros(3)
    buf = np.zeros(6)
    for i in range(d.ncon):
        geom1, geom2 = d.contact.geom[i]
        if sensor.geom_id not in (geom1, geom2):
            continue
        mujoco.mj_contactForce(m, d, i, buf)
        normal, tangent1, tangent2 = d.contact.frame[i].reshape(3, 3)
        on_geom2 = buf[0] * normal + buf[1] * tangent1 + buf[2] * tangent2
        force_world += on_geom2 if geom2 == sensor.geom_id else -on_geom2
    cam = d.site_xmat[sensor.site_id].reshape(3, 3)  # columns: camera x, y, z in world
    x_s, y_s, z_s = cam[:, 0], -cam[:, 1], -cam[:, 2]
    return np.array([-force_world @ z_s, force_world @ x_s, force_world @ y_s]), force_world


def test_force_field_totals_match_mujoco_contact_forces(env):
    # the sensor frame of the left pad in this pose, from the scene's geometry:
    # the gel faces -y world (towards the probe), rows run along +x world (y_s),
    # columns along -z world (x_s)
    press(env, 0.0, 0.0)
    cam = env.data.site_xmat[env.sensors[0].site_id].reshape(3, 3)
    np.testing.assert_allclose(cam[:, 0], [0, 0, -1], atol=0.01)  # x_s
    np.testing.assert_allclose(-cam[:, 1], [1, 0, 0], atol=0.01)  # y_s
    np.testing.assert_allclose(-cam[:, 2], [0, -1, 0], atol=0.01)  # z_s, out of the gel
    probe = env.model.body("probe").id
    for offset, press_m in (((0.001, 0.002), 0.0005), ((0.001, 0.002), 0.0015),
                            ((0.001, 0.002), 0.003), ((-0.003, 0.004), 0.002)):
        obs = press(env, *offset, press_m=press_m)
        physics, force_world = mujoco_gel_force_in_sensor_frame(env)
        # the probe pushes the gel away from itself: along +y world, into the pad
        assert force_world[1] > 0.1, force_world
        # an independent check of the sum: MuJoCo's external force on the probe
        # body (its only contact is the gel) is the opposite of the force on the gel
        assert all(env.sensors[0].geom_id in g for g in env.data.contact.geom[: env.data.ncon])
        mujoco.mj_rnePostConstraint(env.model, env.data)
        np.testing.assert_allclose(-env.data.cfrc_ext[probe][3:], force_world,
                                   rtol=1e-6, atol=1e-9)
        # the taxel field spreads exactly these totals: [normal, shear_x, shear_y]
        measured = obs["tactile_ff"].astype(np.float64).sum(axis=(0, 1))
        np.testing.assert_allclose(measured, physics, rtol=1e-5, atol=1e-6,
                                   err_msg=f"offset {offset}, press {press_m}")


@pytest.mark.parametrize("direction", [+1.0, -1.0])
def test_drag_gives_shear_of_the_drag_sign(env, direction):
    press(env, 0.0, 0.0, press_m=0.002, hold_steps=20)
    shear_x = []
    for _ in range(4):
        # Move the pad, not the probe: a teleported mocap body has no velocity, and
        # MuJoCo's friction acts on velocities. The pad moving by +z world is the
        # probe moving by -z world = +x_s (image columns) across the gel.
        action = np.zeros(6)
        action[2] = direction * 0.1
        obs, *_ = env.step(action)
        shear_x.append(float(obs["tactile_ff"][..., 1].sum()))
    assert np.sign(np.mean(shear_x)) == direction, shear_x
    assert abs(np.mean(shear_x)) > 0.3


def test_no_contact_gives_background_and_zero_force(env):
    obs, _ = env.reset(seed=0)
    assert not obs["tactile_ff"].any()
    np.testing.assert_array_equal(obs["tactile_rgb"], env._tactile_background)


def _grasped_ball(identity, seed=3):
    """The sorting expert's observation just after lifting the given ball."""
    env = make("sorting")
    obs, _ = env.reset(seed=seed, options={"ball": identity})
    expert = env.task.expert(env, np.random.default_rng(seed))
    while expert.phase != "transport":
        obs, *_ = env.step(expert.act(obs))
    env.close()
    return obs


def texture_energy(image, background):
    """High-frequency energy of the tactile image inside the contact patch.

    The patch's rim is common to both balls; the eroded interior is where a
    textured surface differs from a smooth one.
    """
    import cv2

    diff = image.astype(np.float32) - background.astype(np.float32)
    patch = (np.abs(diff).sum(-1) > 6).astype(np.uint8)
    interior = cv2.erode(patch, np.ones((9, 9), np.uint8)).astype(bool)
    assert interior.mean() > 0.05, "the ball should make a sizeable contact patch"
    high_pass = diff - cv2.GaussianBlur(diff, (0, 0), 2)
    return float((high_pass[interior] ** 2).mean())


def test_golf_ball_has_much_more_tactile_texture_than_ping_pong():
    from tacimag.sensors import background

    golf, pingpong = _grasped_ball("golf"), _grasped_ball("pingpong")
    bg = background(*golf["tactile_rgb"].shape[:2])
    e_golf = texture_energy(golf["tactile_rgb"], bg)
    e_pp = texture_energy(pingpong["tactile_rgb"], bg)
    assert e_golf > 3.0 * e_pp, (e_golf, e_pp)
    # Same seed, same moment: the dim front camera sees near-identical scenes,
    # the tactile images differ a lot.
    assert golf["rgb_front"].mean() < 0.5 * 255  # dim light
    tactile_diff = np.abs(golf["tactile_rgb"].astype(np.float32) - pingpong["tactile_rgb"]).mean()
    front_diff = np.abs(golf["rgb_front"].astype(np.float32) - pingpong["rgb_front"]).mean()
    assert front_diff < 0.5 * tactile_diff, (front_diff, tactile_diff)
