"""The gymnasium face of the simulator: ids, check_env, render_mode, RecordVideo, time limit."""

import importlib
import subprocess
import sys
import warnings

import gymnasium
import imageio.v3 as iio
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.wrappers import RecordVideo, TimeLimit

import tacimag
from tacimag.registration import GYM_IDS, register_envs
from tacimag.sim import TASKS, make
from tacimag.sim.scene import FINGER_TRAVEL

# small images keep the file fast; the tactile image's minimum is the 10 x 14 TacFF grid
SMALL = {"camera_height": 32, "camera_width": 32, "tactile_height": 20, "tactile_width": 28}

# check_env's heuristic warns about any infinite Box bound; these keys are
# physically unbounded (forces in newtons, a position the physics may push
# anywhere), so those two warnings are expected and every other one fails
UNBOUNDED_KEYS = {"ee_pos", "tactile_ff"}
INFINITE_BOUND_WARNINGS = (
    "A Box observation space minimum value is -infinity",
    "A Box observation space maximum value is infinity",
)


def test_one_id_per_task_named_after_its_class():
    assert set(GYM_IDS) == set(TASKS)
    for task, env_id in GYM_IDS.items():
        assert env_id == f"tacimag/{TASKS[task].__name__}-v0"
        spec = gymnasium.spec(env_id)
        assert spec.entry_point == "tacimag.sim:make" and spec.kwargs == {"task": task}
        assert spec.max_episode_steps is None  # the env truncates itself


def test_registration_is_idempotent():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        importlib.reload(tacimag)
        register_envs()
    assert all(env_id in gymnasium.registry for env_id in GYM_IDS.values())


def test_import_tacimag_alone_registers():
    code = (
        "import gymnasium, sys, tacimag\n"
        "assert 'mujoco' not in sys.modules\n"  # registration stays light
        "env = gymnasium.make('tacimag/PegInHole-v0', render_cameras=False,"
        " tactile_height=20, tactile_width=28)\n"
        "print(env.unwrapped.task.name)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "pih"


@pytest.mark.parametrize("task", sorted(TASKS))
def test_check_env_passes(task):
    env = gymnasium.make(GYM_IDS[task], render_mode="rgb_array", **SMALL)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env.unwrapped)
    finally:
        env.close()
    unexpected = [
        str(w.message) for w in caught
        if not any(text in str(w.message) for text in INFINITE_BOUND_WARNINGS)
    ]
    assert not unexpected, unexpected
    infinite = {
        key for key, space in env.observation_space.spaces.items()
        if not (np.isfinite(space.low).all() and np.isfinite(space.high).all())
    }
    assert infinite == UNBOUNDED_KEYS


def test_gripper_observation_stays_in_its_space():
    # MuJoCo's joint limits are soft: under load a finger overshoots its travel
    env = make("gear", render_cameras=False, tactile_height=20, tactile_width=28)
    env.reset(seed=0)
    space = env.observation_space["gripper"]
    for finger in (-0.001, FINGER_TRAVEL + 0.001):
        env.data.qpos[env._finger_qpos] = finger
        assert space.contains(env._observe()["gripper"]), env.opening
    env.close()


def test_kwargs_reach_simconfig():
    env = gymnasium.make("tacimag/GearAssembly-v0", preset="paper", render_cameras=False,
                         tactile_height=24, tactile_width=30, sensor_side="both")
    config = env.unwrapped.config
    assert (config.tactile_height, config.tactile_width, config.sensor_side) == (24, 30, "both")
    assert config.camera_height == 256  # the paper preset's, not overridden
    assert env.observation_space["tactile_rgb_right"].shape == (24, 30, 3)
    env.close()
    with pytest.raises(ValueError, match="unknown simulator setting"):
        gymnasium.make("tacimag/GearAssembly-v0", camera_hieght=32)


@pytest.mark.parametrize("build", [
    lambda mode: make("pih", render_mode=mode, **SMALL),
    lambda mode: gymnasium.make("tacimag/PegInHole-v0", render_mode=mode, **SMALL),
], ids=["tacimag.sim.make", "gymnasium.make"])
def test_render_mode(build):
    env = build("rgb_array")
    assert env.render_mode == "rgb_array"
    assert env.metadata["render_modes"] == ["rgb_array"]
    assert env.metadata["render_fps"] == env.unwrapped.config.control_hz == 20
    obs, _ = env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (32, 32, 3)
    np.testing.assert_array_equal(frame, obs["rgb_front"])
    env.close()
    with pytest.raises(ValueError, match="render_mode='human' is not supported") as error:
        build("human")
    assert error.value.__cause__ is None and error.value.__context__ is None


def test_render_without_camera_observations():
    env = make("pih", render_mode="rgb_array", render_cameras=False, **SMALL)
    obs, _ = env.reset(seed=0)
    assert "rgb_front" not in obs and env.render().shape == (32, 32, 3)
    env.close()


def test_record_video_writes_an_mp4(tmp_path):
    # gymnasium's RecordVideo writes with moviepy (a dev dependency)
    env = gymnasium.make("tacimag/PegInHole-v0", render_mode="rgb_array",
                         render_cameras=False, **SMALL)
    folder = tmp_path / "videos"
    env = RecordVideo(env, str(folder), episode_trigger=lambda episode: True,
                      disable_logger=True)
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.zeros(6, np.float32))
    env.close()
    videos = list(folder.glob("*.mp4"))
    assert len(videos) == 1
    frames = iio.imread(videos[0])
    assert frames.shape == (6, 32, 32, 3)  # reset + 5 steps, the front camera


def test_time_limit_exists_once():
    env = gymnasium.make("tacimag/UsbInsertion-v0", render_cameras=False,
                         tactile_height=20, tactile_width=28)
    wrapper = env
    while wrapper is not env.unwrapped:
        assert not isinstance(wrapper, TimeLimit)
        wrapper = wrapper.env
    limit = env.unwrapped.max_episode_steps
    assert limit == TASKS["usb"].max_episode_steps
    env.reset(seed=0)
    truncations = []
    for _ in range(limit):
        _, _, terminated, truncated, _ = env.step(np.zeros(6, np.float32))
        assert not terminated
        truncations.append(truncated)
    assert truncations.index(True) == limit - 1 and sum(truncations) == 1
    env.close()
