"""Stage 2: the five sensing configurations, tactile isolation, chunking, checkpoints."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from tacimag.checksum import sealed
from tacimag.data.collect import collect
from tacimag.evaluation.rollout import rollout, wilson_interval
from tacimag.imagination.config import ImaginationConfig
from tacimag.imagination.train import train_imagination
from tacimag.models.checkpoint import CheckpointError, read_tensors
from tacimag.policy.config import TACTILE_CONFIGS, PolicyConfig
from tacimag.policy.deploy import PolicyRunner
from tacimag.policy.pretrained import file_sha256, load_policy
from tacimag.policy.train import train_policy
from tacimag.sim import make

TINY_IMAGINATION = dict(block_channels=(8, 16), steps=4, batch_size=4, val_every=4,
                        checkpoint_every=4, warmup_steps=1, tacrgb_size=(16, 20),
                        tacrgb_unshuffle=2)


def tiny_policy(tactile, **kw):
    base = dict(down_dims=(16, 32), horizon=16, steps=3, batch_size=4, val_every=3,
                checkpoint_every=3, warmup_steps=1, tactile_image_size=(24, 32))
    base.update(kw)
    return PolicyConfig.quick(tactile, **base)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("policy")
    data = str(root / "pih.zarr")
    collect("pih", 3, data, seed=0)
    imagination = {}
    for modality in ("tacff", "tacrgb"):
        imagination[modality] = str(train_imagination(
            data, str(root / f"imag-{modality}"),
            ImaginationConfig.quick(modality, **TINY_IMAGINATION), progress=False))
    return {"root": root, "data": data, "imagination": imagination}


def imagination_for(world, tactile):
    modality, source = TACTILE_CONFIGS[tactile]
    return world["imagination"][modality] if source == "imagined" else None


@pytest.fixture(scope="module")
def runs(world):
    out = {}
    for tactile in TACTILE_CONFIGS:
        out[tactile] = str(train_policy(world["data"], str(world["root"] / tactile),
                                        tiny_policy(tactile), imagination_for(world, tactile),
                                        progress=False))
    return out


class ExpertRunner:
    """The task's scripted expert behind the runner API that ``rollout`` drives."""

    def __init__(self, env):
        self.env = env
        self.policy = SimpleNamespace(tactile=SimpleNamespace(modality="tacff"),
                                      config=SimpleNamespace(source="real"))
        self.last_tactile = None
        self.expert = None
        self.calls = 0

    def reset(self, seed):
        self.expert = self.env.task.expert(self.env, np.random.default_rng(seed))

    def act(self, obs):
        self.calls += 1
        return self.expert.act(obs)


def test_rollout_of_the_scripted_expert_succeeds():
    # rollout() on a runner that is known to succeed: the reset order (env then
    # runner), the step loop and the success read-out must let it succeed
    env = make("pih", render_cameras=False)
    runner = ExpertRunner(env)
    results = [rollout(runner, env, init_seed=seed) for seed in range(10)]
    env.close()
    assert [r["init_seed"] for r in results] == list(range(10))
    successes = sum(r["success"] for r in results)
    assert successes >= 9, [r["success"] for r in results]
    assert runner.calls == sum(r["steps"] for r in results)  # one act per step
    # success ends the episode: a successful rollout stops at the step it succeeds
    assert all(1 <= r["steps"] <= env.max_episode_steps for r in results)
    assert any(r["steps"] < env.max_episode_steps for r in results if r["success"])


@pytest.mark.parametrize("tactile", list(TACTILE_CONFIGS))
def test_every_configuration_trains_and_completes_a_rollout(runs, tactile):
    runner = PolicyRunner.load(runs[tactile])
    env = make("pih", render_cameras=True)
    result = rollout(runner, env, init_seed=123, record=True)
    assert 1 <= result["steps"] <= env.max_episode_steps
    assert isinstance(result["success"], bool)
    assert len(result["frames"]) == result["steps"]  # one recorded frame per step
    assert set(result["milestones"]) == set(env.task.milestones(env))
    env.close()


def test_imagination_parameters_are_untouched_by_policy_training(world, tmp_path):
    folder = world["imagination"]["tacff"]
    before = file_sha256(f"{folder}/model.safetensors")
    run = train_policy(world["data"], str(tmp_path / "iso"), tiny_policy("ff_imag", steps=4),
                       folder, progress=False)
    assert file_sha256(f"{folder}/model.safetensors") == before
    policy = load_policy(run)
    imagination = policy.tactile.model
    assert not any(p.requires_grad for p in imagination.parameters())
    # no imagination weight is part of the policy's own parameters
    policy_params = {id(p) for p in policy.parameters()}
    assert not any(id(p) in policy_params for p in imagination.parameters())


class PoisonedTactileEnv:
    """Wraps an env so that every tactile output is NaN."""

    def __init__(self, env):
        self.env = env
        self.max_episode_steps = env.max_episode_steps

    def _poison(self, obs):
        return {k: (np.full_like(v, np.nan, dtype=np.float32) if k.startswith("tactile_") else v)
                for k, v in obs.items()}

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        return self._poison(obs), info

    def step(self, action):
        obs, *rest = self.env.step(action)
        return (self._poison(obs), *rest)


@pytest.mark.parametrize("tactile", ["ff_imag", "rgb_imag", "vision"])
def test_imagined_policy_never_reads_real_tactile(runs, tactile):
    clean, poisoned = make("pih"), PoisonedTactileEnv(make("pih"))
    actions = []
    for env in (clean, poisoned):
        runner = PolicyRunner.load(runs[tactile], seed=5)
        obs, _ = env.reset(seed=9)
        seq = []
        for _ in range(10):
            action = runner.act(obs)
            seq.append(action)
            obs, *_ = env.step(action)
        actions.append(np.stack(seq))
    assert np.all(np.isfinite(actions[1]))
    np.testing.assert_array_equal(actions[0], actions[1])


def test_real_tactile_policy_does_read_the_sensor(runs):
    env = PoisonedTactileEnv(make("pih"))
    runner = PolicyRunner.load(runs["ff_real"])
    obs, _ = env.reset(seed=9)
    with pytest.raises(ValueError, match="NaN"):
        runner.act(obs)


def test_real_touch_feeds_an_imagined_policy_the_sensor(runs):
    # the diagnostic of ``evaluate --real-touch``: the ff_imag policy now reads
    # tactile_ff from the observation (a NaN there is refused) and no imagination runs
    runner = PolicyRunner.load(runs["ff_imag"], real_touch=True)
    assert runner.policy.tactile.reads == ("tactile_ff",)
    env = make("pih")
    obs, _ = env.reset(seed=9)
    action = runner.act(obs)
    assert np.all(np.isfinite(action))
    seen = runner.last_tactile
    np.testing.assert_allclose(seen, obs["tactile_ff"], rtol=0, atol=1e-6)
    poisoned = PoisonedTactileEnv(make("pih"))
    obs, _ = poisoned.reset(seed=9)
    runner.reset()
    with pytest.raises(ValueError, match="NaN"):
        runner.act(obs)


def test_real_touch_is_refused_for_a_run_that_imagines_nothing(runs):
    for tactile in ("vision", "ff_real"):
        with pytest.raises(ValueError, match="not an \\*_imag run"):
            load_policy(runs[tactile], real_touch=True)


def test_evaluate_with_real_touch_writes_its_own_file(runs, tmp_path):
    import shutil

    from tacimag.evaluation.rollout import evaluate_policy

    run = tmp_path / "ff_imag"
    shutil.copytree(runs["ff_imag"], run)
    report = evaluate_policy(str(run), checkpoints=1, inits=1, workers=1, videos=0,
                             progress=False, device="cpu", real_touch=True)
    assert report["tactile_feed"] == "real" and report["n_rollouts"] == 1
    assert (run / "eval-real-touch.json").is_file()
    assert not (run / "eval.json").exists()  # the configuration's own result is untouched
    assert "imagination_at_rollout" not in report  # nothing was imagined
    report = evaluate_policy(str(run), checkpoints=1, inits=1, workers=1, videos=0,
                             progress=False, device="cpu")
    assert "tactile_feed" not in report and (run / "eval.json").is_file()
    queries = -(-report["rollouts"][0]["steps"] // 8)
    assert report["imagination_at_rollout"]["n_frames"] == queries
    with pytest.raises(ValueError, match="not an \\*_imag run"):
        evaluate_policy(runs["vision"], checkpoints=1, inits=1, workers=1, videos=0,
                        progress=False, device="cpu", real_touch=True)


@pytest.mark.parametrize("tactile", ["ff_imag", "rgb_imag"])
def test_rollout_scores_the_imagination_at_every_query(runs, tactile):
    from tacimag.evaluation.rollout import imagination_at_rollout

    runner = PolicyRunner.load(runs[tactile])
    env = make("pih")
    result = rollout(runner, env, init_seed=3)
    env.close()
    # one pair per query: the runner queries when its queue of n_action_steps is empty
    queries = -(-result["steps"] // runner.policy.config.n_action_steps)
    assert len(result["imagination_pairs"]) == queries
    summary = imagination_at_rollout(result["imagination_pairs"], runner.policy.tactile.modality)
    assert summary["n_frames"] == queries
    if tactile == "ff_imag":
        real, imagined = result["imagination_pairs"][0]
        assert real.shape == imagined.shape == (10, 14, 3)
        assert not np.array_equal(real, imagined)  # the imagined frame, not the sensor's
        assert summary["mae_n"] == pytest.approx(np.mean(
            [np.abs(r - m).mean() for r, m in result["imagination_pairs"]]), rel=1e-5)
        assert 0.0 <= summary["contact_accuracy"] <= 1.0
    else:
        assert -1.0 <= summary["ssim"] <= 1.0 and summary["psnr_db"] > 0


def test_rollouts_of_other_policies_keep_no_imagination_pairs(runs):
    runner = PolicyRunner.load(runs["ff_real"])
    env = make("pih")
    assert rollout(runner, env, init_seed=3)["imagination_pairs"] == []
    env.close()


def test_action_chunking_executes_the_first_8_of_16_from_the_current_step(runs):
    runner = PolicyRunner.load(runs["vision"])
    calls = []

    def fake_chunk():
        calls.append(len(runner.history))
        base = 10.0 * len(calls)
        return np.stack([np.full(6, (base + i) / 100.0, np.float32) for i in range(16)])

    runner.predict_chunk = fake_chunk
    env = make("pih")
    obs, _ = env.reset(seed=0)
    executed = []
    for _ in range(17):
        executed.append(runner.act(obs)[3])  # a rotation: passed on as predicted
        obs, *_ = env.step(np.zeros(6))
    # queries at steps 0, 8, 16; each executes predicted actions 0..7 in order
    assert len(calls) == 3
    np.testing.assert_allclose(executed[:8], [(10 + i) / 100 for i in range(8)], rtol=1e-6)
    np.testing.assert_allclose(executed[8:16], [(20 + i) / 100 for i in range(8)], rtol=1e-6)
    assert executed[16] == pytest.approx(0.30)
    assert calls[0] == 2  # the first observation is repeated to fill the history


def test_checkpoint_round_trip_gives_the_same_actions(runs, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(runs["ff_real"], copy)
    import json

    cfg = json.loads((copy / "config.json").read_text())
    cfg["run_dir"] = str(copy)
    (copy / "config.json").write_text(json.dumps(sealed(cfg)))
    env = make("pih")
    obs, _ = env.reset(seed=3)
    a = PolicyRunner.load(runs["ff_real"], seed=1).act(obs)
    b = PolicyRunner.load(copy, seed=1).act(obs)
    np.testing.assert_array_equal(a, b)


def test_mismatched_checkpoints_are_refused(world, runs, tmp_path):
    with pytest.raises(CheckpointError, match="tacff|tacrgb"):
        train_policy(world["data"], str(tmp_path / "wrong"), tiny_policy("ff_imag"),
                     world["imagination"]["tacrgb"], progress=False)
    # an imagination model trained on another task
    other = str(tmp_path / "sorting.zarr")
    collect("sorting", 1, other, seed=0)
    with pytest.raises(CheckpointError):
        train_policy(other, str(tmp_path / "other"), tiny_policy("ff_imag"),
                     world["imagination"]["tacff"], progress=False)
    # a policy whose imagination model changed after training
    import shutil

    imag = tmp_path / "imag-copy"
    shutil.copytree(world["imagination"]["tacff"], imag)
    run = train_policy(world["data"], str(tmp_path / "changed"), tiny_policy("ff_imag"),
                       str(imag), progress=False)
    weights = imag / "model.safetensors"
    from safetensors.torch import load_file, save_file

    tensors = load_file(str(weights))
    name = next(iter(tensors))
    tensors[name] = tensors[name] + 1.0
    save_file(tensors, str(weights))
    with pytest.raises(CheckpointError, match="changed"):
        load_policy(run)


def test_damaged_policy_weights_and_config_are_refused(runs, tmp_path):
    import json
    import shutil

    run = tmp_path / "run"
    shutil.copytree(runs["ff_real"], run)
    for weights in [run / "policy.safetensors", *sorted(run.glob("checkpoints/*/*.safetensors"))]:
        original = weights.read_bytes()
        flipped = bytearray(original)
        flipped[-5] ^= 0x01
        weights.write_bytes(bytes(flipped))
        with pytest.raises(CheckpointError, match="the tensors do not match their recorded"):
            if weights.name == "policy.safetensors":
                load_policy(run, weights)
            else:  # the training state, read when a run resumes
                read_tensors(weights)
        weights.write_bytes(original)
    cfg = json.loads((run / "config.json").read_text())
    cfg["spec"]["action_min"][0] -= 0.5
    (run / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="config.json: does not match its json_sha256"):
        load_policy(run)


def test_wilson_interval_known_values():
    low, high = wilson_interval(5, 10)
    assert low == pytest.approx(0.2366, abs=1e-3) and high == pytest.approx(0.7634, abs=1e-3)
    low, high = wilson_interval(0, 20)
    assert low == 0.0 and high == pytest.approx(0.1611, abs=1e-3)


def test_unknown_tactile_configuration_is_refused():
    with pytest.raises(ValueError, match="--tactile"):
        PolicyConfig.quick("touch").validate()


def test_a_config_saved_before_the_force_field_settings_loads_as_it_was_trained():
    saved = PolicyConfig.quick("ff_real").to_dict()
    del saved["force_field_pool"], saved["force_field_input"]  # files of the earlier studies
    old = PolicyConfig.from_dict(saved)
    assert (old.force_field_pool, old.force_field_input) == ("mean", "linear")
    new = PolicyConfig.quick("ff_real", force_field_pool="flatten", force_field_input="asinh")
    assert PolicyConfig.from_dict(new.to_dict()) == new  # a saved option loads as saved
    with pytest.raises(ValueError, match="force_field_pool"):
        PolicyConfig.quick("ff_real", force_field_pool="max").validate()
    with pytest.raises(ValueError, match="force_field_input"):
        PolicyConfig.quick("ff_real", force_field_input="log").validate()


def test_newcombe_interval_known_values():
    from tacimag.evaluation.rollout import newcombe_interval

    # Newcombe (1998), Table II example: 56/70 vs 48/80 -> difference 0.2, [0.0524, 0.3339]
    low, high = newcombe_interval(56, 70, 48, 80)
    assert (round(low, 4), round(high, 4)) == (0.0524, 0.3339)
    low, high = newcombe_interval(10, 20, 10, 20)
    assert low < 0 < high


def test_frames_resized_once_before_training_encode_as_a_query_does(world, runs):
    """train_policy resizes the dataset's camera once; a query resizes inside encode.
    Both must give the policy the same input, or training and rollouts disagree."""
    import torch

    from tacimag.data.store import EpisodeStore
    from tacimag.policy.model import resize_camera
    from tacimag.policy.train import _resized

    policy = load_policy(runs["vision"]).eval()
    size = policy.config.image_size
    state_keys = list(policy.spec.state_keys)
    ep = EpisodeStore.open(world["data"]).episode(0, keys=["rgb_wrist", *state_keys])
    raw = ep["rgb_wrist"][:6]
    assert raw.shape[1:3] != tuple(size)
    once = _resized(raw, size, chunk=4)  # chunked as a large dataset would be
    assert once.shape[1:3] == tuple(size) and once.dtype == np.uint8
    np.testing.assert_array_equal(once, resize_camera(torch.from_numpy(raw), size).numpy())
    def two_steps(frames):  # (6, ...) -> (3, T_obs=2, ...)
        return torch.from_numpy(np.stack([frames[:3], frames[3:6]], 1))

    state = {k: two_steps(ep[k][:6]) for k in state_keys}
    with torch.no_grad():
        from_raw = policy.encode({**state, "rgb_wrist": two_steps(raw)}, train=False)
        from_once = policy.encode({**state, "rgb_wrist": two_steps(once)}, train=False)
    torch.testing.assert_close(from_raw, from_once, rtol=0, atol=0)


def test_a_policy_reads_every_camera_it_was_given(world, tmp_path):
    import torch

    from tacimag.policy.server import observation_spec

    run = train_policy(world["data"], str(tmp_path / "two"),
                       tiny_policy("vision", cameras=("rgb_wrist", "rgb_front")), progress=False)
    policy = load_policy(run)
    assert policy.spec.camera_keys == ("rgb_wrist", "rgb_front")
    assert len(policy.camera_encoders) == 2
    assert list(observation_spec(policy))[:2] == ["rgb_wrist", "rgb_front"]
    env = make("pih")
    obs, _ = env.reset(seed=2)
    batch = {k: torch.from_numpy(np.stack([obs[k]] * 2)[None]) for k in policy.observation_keys}

    def predicted(observation):
        return policy.predict_actions(observation, torch.Generator().manual_seed(0))

    base = predicted(batch)
    np.testing.assert_array_equal(base, predicted(batch))  # the same input, the same output
    for key in ("rgb_wrist", "rgb_front"):  # each camera reaches the actions
        dark = {**batch, key: torch.zeros_like(batch[key])}
        assert not torch.equal(predicted(dark), base), key
    with pytest.raises(ValueError, match="distinct camera keys"):
        tiny_policy("vision", cameras=("rgb_wrist", "rgb_wrist")).validate()


def test_an_imagination_from_a_camera_the_policy_does_not_read_gets_that_camera(
        world, tmp_path):
    # a wrist policy beside an imagination from the front camera: its rollouts, the
    # runner's history and the server's contract carry the front camera too
    from tacimag.policy.server import observation_spec

    front = train_imagination(world["data"], str(tmp_path / "imag-front"),
                              ImaginationConfig.quick("tacff", camera="rgb_front",
                                                      **TINY_IMAGINATION), progress=False)
    run = train_policy(world["data"], str(tmp_path / "wrist"),
                       tiny_policy("ff_imag", cameras=("rgb_wrist",)), str(front),
                       progress=False)
    runner = PolicyRunner.load(run)
    assert runner.policy.spec.camera_keys == ("rgb_wrist",)
    assert "rgb_front" in runner.keys
    assert observation_spec(runner.policy)["rgb_front"].dtype == "uint8"
    env = make("pih")
    result = rollout(runner, env, init_seed=1)
    env.close()
    assert len(result["imagination_pairs"]) >= 1


def test_a_run_saved_with_one_camera_under_the_old_names_loads(runs, tmp_path):
    """Runs saved before policies read several cameras name one ``camera_key`` and
    their weights ``vision_encoder.*``: they load and act as they did."""
    import json
    import shutil

    from tacimag.models.checkpoint import write_tensors

    old = tmp_path / "old"
    shutil.copytree(runs["ff_real"], old)
    cfg = json.loads((old / "config.json").read_text())
    cfg["run_dir"] = str(old)
    cfg["config"]["camera"] = cfg["config"].pop("cameras")
    spec = cfg["spec"]
    spec["camera_key"], = spec.pop("camera_keys")
    spec["camera_shape"], = spec.pop("camera_shapes")
    (old / "config.json").write_text(json.dumps(sealed({k: v for k, v in cfg.items()
                                                        if k != "json_sha256"})))
    tensors = read_tensors(old / "policy.safetensors")
    write_tensors({k.replace("camera_encoders.0.", "vision_encoder."): v
                   for k, v in tensors.items()}, old / "policy.safetensors")
    assert any(k.startswith("vision_encoder.") for k in read_tensors(old / "policy.safetensors"))
    env = make("pih")
    obs, _ = env.reset(seed=3)
    np.testing.assert_array_equal(PolicyRunner.load(runs["ff_real"], seed=1).act(obs),
                                  PolicyRunner.load(old, seed=1).act(obs))


def test_a_policy_reads_only_the_proprioception_it_was_given(world, tmp_path):
    run = train_policy(world["data"], str(tmp_path / "no-quat"),
                       tiny_policy("vision", state_keys=("ee_pos", "ee_target_pos")),
                       progress=False)
    runner = PolicyRunner.load(run)
    assert runner.policy.spec.state_keys == ("ee_pos", "ee_target_pos")
    assert "ee_quat" not in runner.keys and len(runner.policy.spec.state_min) == 6
    env = make("pih")
    obs, _ = env.reset(seed=1)
    del obs["ee_quat"]  # nothing it reads is missing
    assert np.all(np.isfinite(runner.act(obs)))
    with pytest.raises(ValueError, match="state_keys must include it"):
        tiny_policy("vision", state_keys=("ee_pos",), rotation_actions="relative").validate()
    with pytest.raises(ValueError, match="state_keys must include it"):
        tiny_policy("vision", state_keys=("ee_quat", "ee_target_pos")).validate()


def test_tactile_swap_moves_whole_elements_and_only_some_of_them():
    from tacimag.policy.model import swap_tactile

    # element i holds the value i at every step and cell: a swapped element is another's
    tactile = torch.arange(256.0).reshape(256, 1, 1).expand(256, 2, 3).clone()
    out = swap_tactile(tactile, 0.5, torch.Generator().manual_seed(0))
    assert torch.equal(out, out[:, :1, :1].expand_as(out))  # all T steps and cells together
    moved = (out[:, 0, 0] != tactile[:, 0, 0]).float().mean().item()
    assert 0.35 < moved < 0.65, moved  # about half (a permutation may keep an element)
    assert set(out[:, 0, 0].tolist()) <= set(range(256))  # values are the batch's own
    unchanged = swap_tactile(tactile, 0.0, torch.Generator().manual_seed(0))
    assert torch.equal(unchanged, tactile)


def test_tactile_swap_changes_training_inputs_not_queries(world, tmp_path, monkeypatch):
    from tacimag.policy import model as policy_model

    run = train_policy(world["data"], str(tmp_path / "swap"),
                       tiny_policy("ff_real", tactile_swap=0.5), progress=False)
    policy = load_policy(run)
    assert policy.config.tactile_swap == 0.5  # saved and loaded with the run
    env = make("pih")
    obs, _ = env.reset(seed=2)
    env.close()
    batch = {k: torch.as_tensor(np.stack([np.stack([obs[k]] * 2)] * 6))
             for k in policy.observation_keys}  # (B=6, T=2, ...)
    calls = []
    real_swap = policy_model.swap_tactile
    monkeypatch.setattr(policy_model, "swap_tactile",
                        lambda t, f, g: calls.append(f) or real_swap(t, f, g))
    policy.encode(batch, train=True, generator=torch.Generator().manual_seed(1))
    _, seen = policy.encode(batch, train=False, return_tactile=True)
    assert calls == [0.5]  # the training encode swaps; a query never does
    assert torch.equal(seen, batch["tactile_ff"])
    with pytest.raises(ValueError, match="tactile_swap"):
        tiny_policy("vision", tactile_swap=0.5).validate()
    with pytest.raises(ValueError, match="tactile_swap"):
        tiny_policy("ff_imag", tactile_swap=1.0).validate()
