"""What a policy predicts for the position part of its actions: the env's move
(``delta``) or the commanded positions relative to the TCP (``relative``)."""

import numpy as np
import pytest
import torch

from tacimag.data.collect import collect
from tacimag.data.frames import TARGET_KEY, load_frames
from tacimag.data.store import DatasetError, EpisodeStore
from tacimag.policy.actions import chunk_to_deltas, commanded_positions, env_action
from tacimag.policy.config import PolicyConfig
from tacimag.policy.deploy import PolicyRunner
from tacimag.policy.pretrained import load_policy
from tacimag.policy.train import train_policy
from tacimag.sim import make
from tacimag.sim.env import MAX_TARGET_LEAD, commanded_position


def test_commanded_position_is_what_a_step_does_to_the_target():
    env = make("pih", render_cameras=False)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    capped = 0
    for t in range(40):
        # pushing down into the table for a while drives the target against its lead limit
        action = rng.uniform(-1, 1, 6) if t % 2 else np.array([0, 0, -1.0, 0, 0, 0])
        before, tcp = env.data.mocap_pos[0].copy(), env.tcp_pos
        expected = commanded_position(before, tcp, action[:3])
        env.step(action)
        np.testing.assert_array_equal(env.data.mocap_pos[0], expected)
        capped += np.linalg.norm(expected - tcp) > MAX_TARGET_LEAD - 1e-9
    env.close()
    assert capped > 0  # the lead limit was exercised, not only the free move


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("actions") / "pih.zarr")
    collect("pih", 3, path, seed=0)
    return path


def test_recorded_frames_give_back_the_targets_that_the_episode_observed(store):
    frames = load_frames(EpisodeStore.open(store), ["action", TARGET_KEY, "ee_pos"], [0, 1, 2])
    positions = commanded_positions(frames)[:, :3]
    same_episode = frames["episode"][1:] == frames["episode"][:-1]
    # the target after action t is the target observed at t + 1 (float32 storage)
    np.testing.assert_allclose(positions[:-1][same_episode], frames[TARGET_KEY][1:][same_episode],
                               atol=1e-6)
    np.testing.assert_array_equal(commanded_positions(frames)[:, 3:], frames["action"][:, 3:])


def test_env_action_and_chunk_to_deltas_invert_the_commanded_positions():
    target = np.array([0.1, -0.05, 0.2], np.float32)
    moves = np.array([[0.5, -0.2, 0.1], [0.3, 0.0, -0.4], [-1.0, 0.2, 0.0]], np.float32)
    positions = target + 0.01 * np.cumsum(moves, axis=0)
    chunk = np.concatenate([positions, np.full((3, 4), 0.25, np.float32)], axis=1)
    deltas = chunk_to_deltas(chunk[None], target[None])[0]
    np.testing.assert_allclose(deltas[:, :3], moves, atol=1e-4)
    np.testing.assert_array_equal(deltas[:, 3:], chunk[:, 3:])
    np.testing.assert_allclose(env_action(chunk[0], target)[:3], moves[0], atol=1e-4)


def test_a_relative_policy_learns_positions_and_acts_in_env_moves(store, tmp_path):
    config = PolicyConfig.quick("vision", position_actions="relative", down_dims=(16, 32),
                                steps=3, batch_size=4, val_every=3, checkpoint_every=3,
                                warmup_steps=1)
    run = train_policy(store, str(tmp_path / "relative"), config, progress=False)
    policy = load_policy(run)
    assert policy.config.position_actions == "relative"
    # normalised relative to the TCP: a few centimetres, not the workspace
    span = np.subtract(policy.spec.action_max, policy.spec.action_min)[:3]
    assert np.all(span >= 0.01 - 1e-9) and np.all(span < 0.3)

    runner = PolicyRunner(policy, seed=0)
    env = make("pih")
    obs, _ = env.reset(seed=5)
    chunk_runner = PolicyRunner(policy, seed=0)
    chunk_runner._observe(obs)
    chunk = chunk_runner.predict_chunk()  # commanded positions, m
    action = runner.act(obs)
    expected = np.clip(env_action(chunk[0], obs[TARGET_KEY]), -1, 1)
    np.testing.assert_allclose(action, expected, atol=1e-6)
    # predicted positions come back in world metres, anchored on the observed TCP
    assert np.all(np.abs(chunk[:, :3] - obs["ee_pos"]) < 0.3)
    env.close()


def test_relative_actions_need_the_commanded_position(store, tmp_path):
    # a store without ee_target_pos (written before it was observed, or imported)
    source = EpisodeStore.open(store)
    path = tmp_path / "no-target.zarr"
    old = EpisodeStore.create(path, {k: v for k, v in source.attrs.items()
                                     if k in ("task", "camera", "action_dim", "control_hz")})
    for i in range(len(source)):
        episode = source.episode(i)
        old.add_episode({k: v for k, v in episode.items() if k != TARGET_KEY})
    config = PolicyConfig.quick("vision", position_actions="relative", steps=2)
    with pytest.raises(DatasetError, match="position_actions=.relative. learns from"):
        train_policy(str(path), str(tmp_path / "run"), config, progress=False)
    assert not (tmp_path / "run" / "policy.safetensors").exists()


def test_position_actions_are_validated_and_old_configs_load_as_delta():
    with pytest.raises(ValueError, match="position_actions"):
        PolicyConfig.quick("vision", position_actions="absolute").validate()
    saved = PolicyConfig.quick("vision").to_dict()
    del saved["position_actions"]
    assert PolicyConfig.from_dict(saved).position_actions == "delta"


def test_quaternion_helpers_invert_each_other():
    import torch

    from tacimag.policy.actions import quat_multiply, quat_to_rotvec, rotvec_to_quat

    r = torch.tensor([[0.3, -0.2, 1.1], [0.0, 0.0, 0.0], [1e-9, 0.0, 2.5]], dtype=torch.float64)
    np.testing.assert_allclose(quat_to_rotvec(rotvec_to_quat(r)), r, atol=1e-9)
    q = rotvec_to_quat(r)
    np.testing.assert_allclose(q.norm(dim=-1), 1.0, atol=1e-12)
    # two turns about z add up
    z = rotvec_to_quat(torch.tensor([[0.0, 0.0, 0.4]], dtype=torch.float64))
    np.testing.assert_allclose(quat_to_rotvec(quat_multiply(z, z)), [[0, 0, 0.8]], atol=1e-12)


def test_commanded_orientations_are_what_the_steps_did_to_the_target():
    from tacimag.policy.actions import commanded_rotations, quat_to_rotvec

    env = make("usb", render_cameras=False)
    obs, _ = env.reset(seed=2)
    rng = np.random.default_rng(1)
    frames = {"action": [], "ee_quat": [], "t": []}
    targets = []
    for t in range(12):
        action = np.concatenate([np.zeros(3), rng.uniform(-1, 1, 3)])  # usb: no gripper
        frames["action"].append(action), frames["ee_quat"].append(obs["ee_quat"])
        frames["t"].append(t)
        obs, *_ = env.step(action)
        targets.append(env.data.mocap_quat[0].copy())
    env.close()
    frames = {k: np.asarray(v) for k, v in frames.items()}
    expected = quat_to_rotvec(torch.as_tensor(np.asarray(targets))).numpy()
    np.testing.assert_allclose(commanded_rotations(frames), expected, atol=1e-5)


def test_a_policy_with_relative_rotations_turns_by_the_predicted_orientation(store, tmp_path):
    from tacimag.policy.actions import QUAT_KEY, rotation_action

    config = PolicyConfig.quick("vision", rotation_actions="relative", down_dims=(16, 32),
                                steps=3, batch_size=4, val_every=3, checkpoint_every=3,
                                warmup_steps=1)
    policy = load_policy(train_policy(store, str(tmp_path / "turn"), config, progress=False))
    span = np.subtract(policy.spec.action_max, policy.spec.action_min)[3:6]
    assert np.all(span >= 0.1 - 1e-9) and np.all(span < 2 * np.pi)  # radians
    env = make("pih")
    obs, _ = env.reset(seed=5)
    probe = PolicyRunner(policy, seed=0)
    probe._observe(obs)
    chunk = probe.predict_chunk()  # x, y, z commanded positions; rotations orientations
    runner = PolicyRunner(policy, seed=0)
    action = runner.act(obs)
    turn = np.clip(rotation_action(chunk[0, 3:6], obs[QUAT_KEY]), -1, 1)
    np.testing.assert_allclose(action[3:6], turn, atol=1e-5)
    # the runner's target orientation follows the turn it sent, as the env's does
    env.step(action)
    np.testing.assert_allclose(runner.commanded_quat, env.data.mocap_quat[0], atol=1e-6)
    env.close()
