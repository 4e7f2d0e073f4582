"""The gymnasium-style environment: a task in the shared scene with cameras and
GelSight-style tactile sensors.

Timing: one ``step`` is one control period (1 / ``control_hz`` s, 20 Hz by
default) of ``config.substeps`` physics steps. The observation returned by
``step(a_t)`` is taken after those physics steps::

    obs_0 --a_0--> obs_1 --a_1--> obs_2 ...   (reset gives obs_0)

Action (float32, values clipped to [-1, 1]): ``[dx, dy, dz, rx, ry, rz(, g)]``
where the position delta is scaled by 0.01 m and the axis-angle rotation (world
frame, about the TCP) by 0.05 rad, and ``g`` (tasks with a gripper) is the
finger command: -1 fully open (52 mm), +1 closed.

Episodes end by ``terminated`` on the task's success or failure (a state it
cannot succeed from, such as ``bulb``'s cracked glass) and by ``truncated`` at
the task's ``max_episode_steps``: the environment owns its time limit (the gymnasium
ids add no ``TimeLimit``). ``render_mode="rgb_array"`` makes ``render()`` the
front camera image for gymnasium's wrappers (``RecordVideo``), at ``render_fps``
= the control rate.
"""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from tacimag.sensors import gel
from tacimag.sensors.shading import TactileShader
from tacimag.sim.config import SimConfig
from tacimag.sim.scene import (
    FINGER_TRAVEL,
    GROUP_TACTILE,
    TACTILE_CAMERA_BEHIND,
    build_mjcf,
)
from tacimag.sim.tasks.base import Task

POSITION_SCALE = 0.01  # m per action unit
ROTATION_SCALE = 0.05  # rad per action unit
MAX_TARGET_LEAD = 0.02  # m: the mocap target never runs further ahead of the TCP
WORKSPACE_LOW = np.array([-0.3, -0.3, 0.0])
WORKSPACE_HIGH = np.array([0.3, 0.3, 0.35])


def commanded_position(target: np.ndarray, tcp: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """The controller's next target (..., 3) m, as ``step`` moves it: the current
    ``target`` (..., 3) m plus ``delta`` (..., 3) position actions (units of
    ``POSITION_SCALE``), held within ``MAX_TARGET_LEAD`` of the ``tcp`` (..., 3) m
    and inside the workspace.

    Recorded episodes hold ``ee_target_pos`` and ``ee_pos`` before each action,
    so a learner can recompute the position every action commanded from them.
    """
    target, tcp = np.asarray(target, dtype=np.float64), np.asarray(tcp, dtype=np.float64)
    moved = target + POSITION_SCALE * np.asarray(delta, dtype=np.float64)
    lead = moved - tcp
    dist = np.linalg.norm(lead, axis=-1, keepdims=True)
    capped = tcp + lead * (MAX_TARGET_LEAD / np.maximum(dist, 1e-12))
    return np.clip(np.where(dist > MAX_TARGET_LEAD, capped, moved), WORKSPACE_LOW, WORKSPACE_HIGH)


class _TactileSensor:
    """One sensorised finger: its gel geom, depth camera and sensor frame."""

    def __init__(self, model: mujoco.MjModel, side: str, config: SimConfig):
        self.side = side
        self.geom_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"gel_{side}")
        self.camera_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, f"tactile_{side}")
        self.site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"gel_{side}")
        self.suffix = "" if side == "left" or config.sensor_side != "both" else "_right"
        half_x, _, half_z = model.geom_size[self.geom_id]
        # field of view: rows span 2*half_x, cols span 2*half_z
        self.half_rows_m, self.half_cols_m = float(half_x), float(half_z)


class TacimagEnv(gym.Env):
    """A task of the suite. Make one with :func:`tacimag.sim.make`."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self, task: Task, config: SimConfig | None = None, render_mode: str | None = None
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode={render_mode!r} is not supported: use 'rgb_array' (render() "
                "returns the front camera image) or None"
            )
        self.render_mode = render_mode
        self.config = config or SimConfig()
        self.config.validate()
        self.task = task
        scene = task.scene()
        self.mjcf = build_mjcf(self.config, scene)
        self.model = mujoco.MjModel.from_xml_string(self.mjcf, assets=scene.mesh_files)
        self.data = mujoco.MjData(self.model)
        self.action_dim = 7 if task.uses_gripper else 6
        self.max_episode_steps = task.max_episode_steps
        self.metadata = {**self.metadata, "render_fps": self.config.control_hz}

        m = self.model
        self._tcp_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
        self._gripper_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "gripper")
        self._finger_qpos = [
            m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"finger_{s}")]
            for s in ("left", "right")
        ]
        self._finger_act = [
            mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"finger_{s}")
            for s in ("left", "right")
        ]
        side = self.config.sensor_side
        sides = ("left", "right") if side == "both" else (side,)
        self.sensors = [_TactileSensor(m, side, self.config) for side in sides]

        c = self.config
        self._shader = TactileShader(c.tactile_height, c.tactile_width, c.calibration)
        self._tactile_background = self._shader.shade(
            np.zeros((c.tactile_height, c.tactile_width), dtype=np.float32)
        )
        self._tactile_renderer = mujoco.Renderer(m, c.tactile_height, c.tactile_width)
        self._tactile_renderer.enable_depth_rendering()
        self._tactile_option = mujoco.MjvOption()
        self._tactile_option.geomgroup[:] = 0
        self._tactile_option.geomgroup[GROUP_TACTILE] = 1
        self._tactile_option.sitegroup[:] = 0
        self._camera_renderer = None
        self._camera_option = mujoco.MjvOption()
        self._camera_option.geomgroup[:] = 0
        self._camera_option.geomgroup[:3] = 1
        self._camera_option.sitegroup[:] = 0
        if c.render_cameras or render_mode == "rgb_array":
            self._camera_renderer = mujoco.Renderer(m, c.camera_height, c.camera_width)

        self.action_space = spaces.Box(-1.0, 1.0, (self.action_dim,), dtype=np.float32)
        self.observation_space = spaces.Dict(self._observation_spaces())
        self._elapsed = 0
        self._force_buffer = np.zeros(6)
        self.last_tactile_info: dict = {}

    # ------------------------------------------------------------------ API
    def _observation_spaces(self) -> dict[str, spaces.Space]:
        c = self.config
        out: dict[str, spaces.Space] = {}
        if c.render_cameras:
            for name in ("rgb_wrist", "rgb_front"):
                out[name] = spaces.Box(0, 255, (c.camera_height, c.camera_width, 3), np.uint8)
        for sensor in self.sensors:
            out["tactile_rgb" + sensor.suffix] = spaces.Box(
                0, 255, (c.tactile_height, c.tactile_width, 3), np.uint8
            )
            out["tactile_ff" + sensor.suffix] = spaces.Box(
                -np.inf, np.inf, gel.FORCE_FIELD_SHAPE, np.float32
            )
        out["ee_pos"] = spaces.Box(-np.inf, np.inf, (3,), np.float32)
        out["ee_quat"] = spaces.Box(-1.0, 1.0, (4,), np.float32)
        # actions move the target within the workspace (``_apply_action`` clips it)
        out["ee_target_pos"] = spaces.Box(WORKSPACE_LOW.astype(np.float32),
                                          WORKSPACE_HIGH.astype(np.float32), (3,), np.float32)
        out["gripper"] = spaces.Box(0.0, 2 * FINGER_TRAVEL, (1,), np.float32)
        return out

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        self.task.reset(self, self.np_random, options)
        mujoco.mj_forward(self.model, self.data)
        self._elapsed = 0
        return self._observe(), {"success": bool(self.task.success(self))}

    def step(self, action):
        action = self.validate_action(action)
        self._apply_action(action)
        for _ in range(self.config.substeps):
            mujoco.mj_step(self.model, self.data)
        self._elapsed += 1
        success = bool(self.task.success(self))
        terminated = success or bool(self.task.failed(self))
        obs = self._observe()
        truncated = self._elapsed >= self.max_episode_steps
        info = {"success": success, **self.task.milestones(self)}
        return obs, float(success), terminated, truncated, info

    def render(self) -> np.ndarray:
        """The front camera image, uint8 H x W x 3 (gymnasium's ``rgb_array`` mode;
        also without a render mode, where the cameras are on)."""
        return self._render_camera("front")

    def close(self):
        for renderer in (self._tactile_renderer, self._camera_renderer):
            if renderer is not None:
                renderer.close()
        self._tactile_renderer = self._camera_renderer = None

    # ------------------------------------------------------------ actions
    def validate_action(self, action) -> np.ndarray:
        """Check shape and finiteness; clip to [-1, 1]. Raises ValueError."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.action_dim,):
            raise ValueError(
                f"action for task {self.task.name!r} must have shape ({self.action_dim},), "
                f"got {a.shape}"
            )
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action contains NaN or inf: {a.tolist()}")
        return np.clip(a, -1.0, 1.0)

    def _apply_action(self, a: np.ndarray) -> None:
        d = self.data
        d.mocap_pos[0] = commanded_position(d.mocap_pos[0], d.site_xpos[self._tcp_site], a[:3])
        rotation = ROTATION_SCALE * a[3:6]
        angle = float(np.linalg.norm(rotation))
        if angle > 0.0:
            dq = np.empty(4)
            mujoco.mju_axisAngle2Quat(dq, rotation / angle, angle)
            q = np.empty(4)
            mujoco.mju_mulQuat(q, dq, d.mocap_quat[0])
            mujoco.mju_normalize4(q)
            d.mocap_quat[0] = q
        if self.task.uses_gripper:
            self.set_finger_target(float(a[6]))

    def set_finger_target(self, command: float) -> None:
        """Finger command in [-1 (open), +1 (closed)] to actuator targets."""
        q = FINGER_TRAVEL * (1.0 - float(np.clip(command, -1.0, 1.0))) / 2.0
        self.data.ctrl[self._finger_act] = q

    # ------------------------------------------------------------ helpers for tasks
    def set_gripper_pose(self, tcp_pos, quat=(1.0, 0.0, 0.0, 0.0), opening: float | None = None):
        """Teleport the gripper (and its target) so that the TCP is at ``tcp_pos``."""
        m, d = self.model, self.data
        quat = np.asarray(quat, dtype=float)
        offset = np.zeros(3)
        mujoco.mju_rotVecQuat(offset, -m.site_pos[self._tcp_site], quat)
        jnt = m.body_jntadr[self._gripper_body]
        adr = m.jnt_qposadr[jnt]
        d.qpos[adr : adr + 3] = np.asarray(tcp_pos) + offset
        d.qpos[adr + 3 : adr + 7] = quat
        d.mocap_pos[0] = tcp_pos
        d.mocap_quat[0] = quat
        if opening is not None:
            half = float(np.clip(opening / 2.0, 0.0, FINGER_TRAVEL))
            d.qpos[self._finger_qpos] = half
            d.ctrl[self._finger_act] = half

    def settle(self, steps: int) -> None:
        """Run ``steps`` control periods holding the target (used inside ``reset``)."""
        for _ in range(steps * self.config.substeps):
            mujoco.mj_step(self.model, self.data)
        # the target follows what settling did, so the first action starts from rest
        self.data.mocap_pos[0] = self.tcp_pos
        self.data.mocap_quat[0] = self.tcp_quat

    @property
    def tcp_pos(self) -> np.ndarray:
        return self.data.site_xpos[self._tcp_site].copy()

    @property
    def tcp_quat(self) -> np.ndarray:
        return self.data.xquat[self._gripper_body].copy()

    @property
    def opening(self) -> float:
        return float(self.data.qpos[self._finger_qpos].sum())

    def body_pos(self, name: str) -> np.ndarray:
        return self.data.body(name).xpos.copy()

    def geom_contact_force(self, geom_a: str | int, geom_b: str | int | None = None) -> float:
        """Total normal force (N) between geom ``a`` and ``b`` (any geom if None)."""
        m, d = self.model, self.data
        def geom_id(geom):
            if geom is None or isinstance(geom, int):
                return geom
            return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, geom)

        ga, gb = geom_id(geom_a), geom_id(geom_b)
        total = 0.0
        for i in range(d.ncon):
            g1, g2 = d.contact.geom[i]
            if ga not in (g1, g2):
                continue
            if gb is not None and gb not in (g1, g2):
                continue
            mujoco.mj_contactForce(m, d, i, self._force_buffer)
            total += self._force_buffer[0]
        return total

    def body_contact_force(self, body_a: str | int, body_b: str | int) -> float:
        """Total normal force (N) of the contacts between a geom of body ``a`` and
        one of body ``b`` (a body's geoms are those attached to it directly)."""
        m, d = self.model, self.data

        def body_id(body):
            if isinstance(body, (int, np.integer)):
                return int(body)
            found = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)
            if found < 0:
                raise ValueError(f"no body named {body!r}")
            return found

        ba, bb = body_id(body_a), body_id(body_b)
        if d.ncon == 0:
            return 0.0
        bodies = m.geom_bodyid[d.contact.geom[: d.ncon]]
        pair = ((bodies[:, 0] == ba) & (bodies[:, 1] == bb)) | (
            (bodies[:, 0] == bb) & (bodies[:, 1] == ba)
        )
        total = 0.0
        for i in np.flatnonzero(pair):
            mujoco.mj_contactForce(m, d, int(i), self._force_buffer)
            total += self._force_buffer[0]
        return total

    # ------------------------------------------------------------ observation
    def _render_camera(self, name: str) -> np.ndarray:
        if self._camera_renderer is None:
            raise RuntimeError("cameras are off (render_cameras=False and no render_mode)")
        self._camera_renderer.update_scene(self.data, name, self._camera_option)
        image = self._camera_renderer.render()
        brightness = {"front": self.task.front_brightness,
                      "wrist": self.task.wrist_brightness}.get(name, 1.0)
        if brightness != 1.0:
            image = (image.astype(np.float32) * brightness).astype(np.uint8)
        return image

    def pad_wrench(self, sensor: _TactileSensor) -> tuple[float, np.ndarray, np.ndarray]:
        """Physics' force on a gel pad in its sensor frame.

        Returns:
            normal force (N, >= 0, pressing into the gel), shear (2,) in N along
            x_s, y_s, and the (K, 2) fractional (row, col) of the contact points.
        """
        m, d = self.model, self.data
        rot = d.site_xmat[sensor.site_id].reshape(3, 3)  # columns: camera x, y, z in world
        origin = d.site_xpos[sensor.site_id]
        force_world = np.zeros(3)
        points = []
        if d.ncon:
            geoms = d.contact.geom[: d.ncon]
            for i in np.flatnonzero((geoms == sensor.geom_id).any(axis=1)):
                mujoco.mj_contactForce(m, d, int(i), self._force_buffer)
                frame = d.contact.frame[i].reshape(3, 3)
                # mj_contactForce gives the force of geom1 on geom2 in the contact frame
                f = frame.T @ self._force_buffer[:3]
                force_world += f if d.contact.geom[i][1] == sensor.geom_id else -f
                points.append(d.contact.pos[i] - origin)
        # sensor frame: x_s = x_cam, y_s = -y_cam, z_s = -z_cam
        f_cam = rot.T @ force_world
        normal = max(0.0, f_cam[2])  # pushing into the gel = along the camera's +z (backwards)
        shear = np.array([f_cam[0], -f_cam[1]])
        rc = np.zeros((len(points), 2))
        if points:
            p_cam = np.asarray(points) @ rot
            rc[:, 0] = (-p_cam[:, 1] + sensor.half_rows_m) / (2 * sensor.half_rows_m)
            rc[:, 1] = (p_cam[:, 0] + sensor.half_cols_m) / (2 * sensor.half_cols_m)
        return normal, shear, rc

    def _tactile(self, sensor: _TactileSensor) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        normal, shear, rc = self.pad_wrench(sensor)
        if normal <= gel.CONTACT_FORCE_EPS:
            self.last_tactile_info[sensor.side] = {"normal": 0.0, "rendered": False}
            return self._tactile_background.copy(), np.zeros(gel.FORCE_FIELD_SHAPE, np.float32)
        self._tactile_renderer.update_scene(self.data, sensor.camera_id, self._tactile_option)
        depth = self._tactile_renderer.render()
        press = gel.indentation_mm(normal, c.gel_max_indentation_mm, c.gel_saturation_force_n)
        height = gel.height_map(depth, TACTILE_CAMERA_BEHIND, press)
        image = self._shader.shade(height)
        field = gel.force_field(-height, normal, shear, rc)
        self.last_tactile_info[sensor.side] = {"normal": normal, "rendered": True}
        return image, field

    def _observe(self) -> dict[str, np.ndarray]:
        obs: dict[str, np.ndarray] = {}
        if self.config.render_cameras:
            obs["rgb_wrist"] = self._render_camera("wrist")
            obs["rgb_front"] = self._render_camera("front")
        for sensor in self.sensors:
            image, field = self._tactile(sensor)
            obs["tactile_rgb" + sensor.suffix] = image
            obs["tactile_ff" + sensor.suffix] = field
        obs["ee_pos"] = self.tcp_pos.astype(np.float32)
        obs["ee_quat"] = self.tcp_quat.astype(np.float32)
        # the commanded TCP position (the controller's target, which actions move):
        # a robot's controller knows it; without it a policy cannot tell how far a
        # blocked gripper's target has run ahead, i.e. how hard it is pressing
        obs["ee_target_pos"] = self.data.mocap_pos[0].astype(np.float32)
        # MuJoCo's soft joint limits let a finger overshoot its travel slightly
        # under load; the observation stays in the declared range
        opening = min(max(self.opening, 0.0), 2 * FINGER_TRAVEL)
        obs["gripper"] = np.array([opening], dtype=np.float32)
        return obs
