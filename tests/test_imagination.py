"""Stage 1: the imagination model's API, training, checkpoints and refusals."""

import json
import shutil

import numpy as np
import pytest
import torch

from tacimag.checksum import sealed
from tacimag.cli import main
from tacimag.data import EpisodeStore
from tacimag.data.frames import state_keys
from tacimag.imagination.config import ImaginationConfig
from tacimag.imagination.pretrained import load_pretrained
from tacimag.imagination.train import train_imagination
from tacimag.models.checkpoint import CheckpointError

CAM = 32


def synthetic_store(path, n_episodes=4, length=6, seed=0, task="synthetic"):
    """Tactile that is a function of the state: a force blob whose column follows ee_pos[0]."""
    rng = np.random.default_rng(seed)
    store = EpisodeStore.create(path, {"task": task, "action_dim": 6, "camera": "wrist",
                                       "sensor": {"calibration": "gelsight"}})
    from tacimag.sensors import shade_height_map

    for _ in range(n_episodes):
        x = rng.uniform(-1, 1, length).astype(np.float32)
        ee_pos = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1).astype(np.float32)
        ee_quat = np.tile(np.array([1, 0, 0, 0], np.float32), (length, 1))
        ff = np.zeros((length, 10, 14, 3), np.float32)
        rgb = np.zeros((length, 30, 40, 3), np.uint8)
        cols = np.clip(((x + 1) / 2 * 13).round().astype(int), 0, 13)
        yy, xx = np.mgrid[0:30, 0:40]
        for t, c in enumerate(cols):
            ff[t, 3:7, c, 0] = 1.0
            ff[t, 3:7, c, 1] = 0.3 * x[t]
            height = -0.5 * np.exp(-((xx - (c + 0.5) * 40 / 14) ** 2 + (yy - 15) ** 2) / 20.0)
            rgb[t] = shade_height_map(height)
        images = rng.integers(0, 255, (length, CAM, CAM, 3), dtype=np.uint8)
        store.add_episode({"rgb_wrist": images, "ee_pos": ee_pos, "ee_quat": ee_quat,
                           "gripper": np.zeros((length, 1), np.float32), "tactile_ff": ff,
                           "tactile_rgb": rgb, "action": np.zeros((length, 6), np.float32)})
    return store


def tiny_config(modality="tacff", **kw):
    base = dict(block_channels=(16, 32), steps=20, batch_size=8, val_every=10,
                checkpoint_every=10, warmup_steps=2, tacrgb_size=(16, 20), tacrgb_unshuffle=2,
                lr=1e-3)
    base.update(kw)
    return ImaginationConfig.quick(modality, **base)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    path = tmp_path_factory.mktemp("imag") / "syn.zarr"
    synthetic_store(str(path))
    return str(path)


@pytest.fixture(scope="module")
def trained(data, tmp_path_factory):
    out = {}
    for modality in ("tacff", "tacrgb"):
        folder = tmp_path_factory.mktemp(f"run-{modality}")
        out[modality] = str(train_imagination(data, str(folder / "m"), tiny_config(modality),
                                              progress=False))
    return out


def obs_batch(store, n=3):
    ep = store.episode(0)
    return {k: ep[k][:n] for k in ("rgb_wrist", *state_keys(store))}


@pytest.mark.parametrize("modality, shape, dtype", [("tacff", (3, 10, 14, 3), np.float32),
                                                    ("tacrgb", (3, 30, 40, 3), np.uint8)])
def test_imagine_has_the_dataset_shape_dtype_and_units(trained, data, modality, shape, dtype):
    model = load_pretrained(trained[modality])
    out = model.imagine(obs_batch(EpisodeStore.open(data)))
    assert out.shape == shape and out.dtype == dtype
    if modality == "tacff":
        # newtons, not normalised units: the scale of the training data (1 N peaks)
        assert np.abs(out).max() < 20.0


def test_imagine_is_deterministic_for_a_generator(trained, data):
    model = load_pretrained(trained["tacff"])
    obs = obs_batch(EpisodeStore.open(data))
    a = model.imagine(obs, generator=torch.Generator().manual_seed(3))
    b = model.imagine(obs, generator=torch.Generator().manual_seed(3))
    c = model.imagine(obs, generator=torch.Generator().manual_seed(4))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_imagine_samples_in_eval_mode_and_leaves_the_mode_as_it_found_it(trained, data):
    model = load_pretrained(trained["tacff"])
    obs = obs_batch(EpisodeStore.open(data))
    in_eval = model.imagine(obs, generator=torch.Generator().manual_seed(3))
    model.train()
    in_train = model.imagine(obs, generator=torch.Generator().manual_seed(3))
    assert model.training and all(m.training for m in model.modules())
    np.testing.assert_array_equal(in_eval, in_train)  # it samples in eval mode either way
    model.eval()
    model.imagine(obs)
    assert not any(m.training for m in model.modules())


def test_checkpoint_round_trip_gives_identical_outputs(trained, data, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(trained["tacrgb"], copy)
    obs = obs_batch(EpisodeStore.open(data))
    a = load_pretrained(trained["tacrgb"]).imagine(obs, generator=torch.Generator().manual_seed(0))
    b = load_pretrained(copy).imagine(obs, generator=torch.Generator().manual_seed(0))
    np.testing.assert_array_equal(a, b)


def test_training_resumes_after_a_kill_exactly(data, tmp_path):
    config = tiny_config(steps=20, checkpoint_every=10)
    full = train_imagination(data, str(tmp_path / "full"), config, progress=False)
    part = tmp_path / "part"
    train_imagination(data, str(part), config, progress=False)
    # simulate a kill after step 10: drop the later checkpoint and the export
    shutil.rmtree(part / "checkpoints" / "step_00000020")
    # a damaged training state is refused, not resumed from
    damaged = tmp_path / "damaged"
    shutil.copytree(part, damaged)
    state = damaged / "checkpoints" / "step_00000010" / "state.safetensors"
    flipped = bytearray(state.read_bytes())
    flipped[-3] ^= 0x08
    state.write_bytes(bytes(flipped))
    with pytest.raises(CheckpointError, match="state.safetensors: the tensors do not match"):
        train_imagination(data, str(damaged), config, progress=False)
    train_imagination(data, str(part), config, progress=False)
    a = load_pretrained(full).state_dict()
    b = load_pretrained(part).state_dict()
    for key in a:
        torch.testing.assert_close(a[key], b[key], msg=key)


def test_overfit_few_samples_loss_falls_and_samples_correlate(tmp_path):
    path = tmp_path / "few.zarr"
    synthetic_store(str(path), n_episodes=2, length=4, seed=1)
    config = tiny_config(steps=400, batch_size=8, val_every=400, checkpoint_every=400,
                         val_fraction=0.0, lr=2e-3, warmup_steps=10, crop=1.0)
    out = train_imagination(str(path), str(tmp_path / "m"), config, progress=False)
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    model = load_pretrained(out)
    store = EpisodeStore.open(str(path))
    ep = store.episode(0)
    obs = {k: ep[k] for k in ("rgb_wrist", *state_keys(store))}
    imagined = model.imagine(obs, generator=torch.Generator().manual_seed(0))
    real = ep["tactile_ff"]
    corr = np.corrcoef(real.ravel(), imagined.ravel())[0, 1]
    assert corr > 0.6, corr
    first_loss = float(model.compute_loss(
        {**{k: torch.as_tensor(v) for k, v in obs.items()},
         "tactile_ff": torch.as_tensor(real)}, generator=torch.Generator().manual_seed(0)))
    assert log[-1]["loss"] < 0.5 and first_loss < 0.5


def test_mismatched_and_broken_checkpoints_are_refused(trained, tmp_path):
    with pytest.raises(CheckpointError, match="tacff"):
        load_pretrained(trained["tacff"], modality="tacrgb")
    truncated = tmp_path / "trunc"
    shutil.copytree(trained["tacff"], truncated)
    weights = truncated / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: 1000])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_pretrained(truncated)
    reshaped = tmp_path / "reshaped"
    shutil.copytree(trained["tacff"], reshaped)
    cfg = json.loads((reshaped / "config.json").read_text())
    cfg["config"]["block_channels"] = [8, 16]
    (reshaped / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="config.json: does not match its json_sha256"):
        load_pretrained(reshaped)
    (reshaped / "config.json").write_text(json.dumps(sealed(cfg)))  # an edit, resealed
    with pytest.raises(CheckpointError, match="shape"):
        load_pretrained(reshaped)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "config.json").write_text(json.dumps({"kind": "something-else"}))
    with pytest.raises(CheckpointError, match="not a tacimag imagination model"):
        load_pretrained(foreign)


def test_folders_written_before_checksums_still_load(trained, tmp_path):
    # format version 1: config.json without a seal, weights without header metadata
    from safetensors.torch import load_file, save_file

    old = tmp_path / "old"
    shutil.copytree(trained["tacff"], old)
    cfg = json.loads((old / "config.json").read_text())
    assert cfg.pop("json_sha256") and cfg["format_version"] == 2
    (old / "config.json").write_text(json.dumps({**cfg, "format_version": 1}, indent=2))
    weights = old / "model.safetensors"
    save_file(load_file(str(weights)), str(weights))
    a, b = load_pretrained(trained["tacff"]).state_dict(), load_pretrained(old).state_dict()
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)
    # a version 2 folder must be sealed
    (old / "config.json").write_text(json.dumps(cfg, indent=2))
    with pytest.raises(CheckpointError, match="config.json: has no json_sha256"):
        load_pretrained(old)


def test_cli_eval_refuses_a_dataset_of_other_shapes(trained, tmp_path, capsys):
    other = tmp_path / "other.zarr"
    store = EpisodeStore.create(str(other), {"task": "x", "action_dim": 6})
    store.add_episode({"rgb_wrist": np.zeros((3, 48, 48, 3), np.uint8),
                       "ee_pos": np.zeros((3, 3), np.float32),
                       "ee_quat": np.zeros((3, 4), np.float32),
                       "tactile_ff": np.zeros((3, 10, 14, 3), np.float32),
                       "action": np.zeros((3, 6), np.float32)})
    code = main(["eval-imagination", "--model", trained["tacff"], "--data", str(other)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "48" in err[0]


def test_cli_eval_writes_metrics_and_figures(trained, data, tmp_path, capsys):
    out = tmp_path / "eval"
    code = main(["eval-imagination", "--model", trained["tacrgb"], "--data", data,
                 "--out", str(out), "--json"])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["modality"] == "tacrgb"
    assert "ssim" in report["model"] and "baseline_background" in report
    assert report["lpips"]["computed"] in (True, False)
    for name in ("metrics.json", "metrics.md", "samples.png", "denoising.png"):
        assert (out / name).stat().st_size > 0
    table = (out / "metrics.md").read_text()
    if not report["lpips"]["computed"]:
        assert "not computed" in table


def test_rerun_with_other_settings_is_refused(data, trained):
    with pytest.raises(FileExistsError, match="other data or settings"):
        train_imagination(data, trained["tacff"], tiny_config(steps=21), progress=False)


def test_a_residual_force_field_model_diffuses_the_deviation_from_the_training_mean(
        data, tmp_path):
    from tacimag.data.frames import load_frames, split_episodes

    config = tiny_config(force_field_target="residual", steps=4, val_every=4, checkpoint_every=4)
    folder = train_imagination(data, str(tmp_path / "residual"), config, progress=False)
    model = load_pretrained(folder)  # the mean field travels in the weights file
    store = EpisodeStore.open(data)
    train_ids, _ = split_episodes(len(store), config.val_fraction, config.seed)
    mean = load_frames(store, ["tactile_ff"], train_ids)["tactile_ff"].mean(axis=0)
    # a diffused target of 0 is the training mean, in newtons
    zero = torch.zeros(1, *model.target_chw)
    np.testing.assert_allclose(model.unnormalize_target(zero)[0].numpy(), mean, atol=1e-6)
    fields = torch.from_numpy(load_frames(store, ["tactile_ff"], [0])["tactile_ff"])
    np.testing.assert_allclose(model.unnormalize_target(model.normalize_target(fields)).numpy(),
                               fields.numpy(), atol=1e-5)
    # a scaled model (the default, and every model saved before the option) has no offset
    scaled = load_pretrained(train_imagination(data, str(tmp_path / "scaled"),
                                               tiny_config(steps=4, val_every=4,
                                                           checkpoint_every=4), progress=False))
    assert float(scaled.background.abs().max()) == 0.0
    with pytest.raises(ValueError, match="force_field_target"):
        tiny_config(force_field_target="centred").validate()


def test_a_model_reads_the_tracking_error_where_the_data_has_it(data, tmp_path):
    """ee_target_pos - ee_pos is a feature of its own, over its std; off, or without
    ee_target_pos in the data, or in a model saved before it, the state is as before."""
    from tacimag.data.frames import load_frames, split_episodes
    from tacimag.imagination.model import ImaginationSpec

    rng = np.random.default_rng(3)
    store = EpisodeStore.create(str(tmp_path / "target.zarr"),
                                {"task": "synthetic", "action_dim": 6, "camera": "wrist"})
    for _ in range(4):
        ep = synthetic_store(str(tmp_path / "one.zarr"), 1, seed=int(rng.integers(99))).episode(0)
        shutil.rmtree(tmp_path / "one.zarr")
        offset = rng.normal(0.0, 0.002, ep["ee_pos"].shape).astype(np.float32)  # ~2 mm
        store.add_episode({**{k: ep[k] for k in ("rgb_wrist", "ee_pos", "ee_quat", "tactile_ff",
                                                 "action")},
                           "ee_target_pos": ep["ee_pos"] + offset})
    config = tiny_config(steps=2, val_every=2, checkpoint_every=2)
    model = load_pretrained(train_imagination(store.path, str(tmp_path / "m"), config,
                                              progress=False))
    spec = model.spec
    assert spec.state_keys == ("ee_pos", "ee_quat", "ee_target_pos")
    train_ids, _ = split_episodes(len(store), config.val_fraction, config.seed)
    frames = load_frames(store, ["ee_pos", "ee_target_pos"], train_ids)
    error = frames["ee_target_pos"] - frames["ee_pos"]
    np.testing.assert_allclose(spec.tracking_error_scale, error.std(0), rtol=1e-4)
    assert spec.conditioning_state_dim == spec.state_dim + 3 == 13
    # the MLP reads the error over its std, beside the min-max-normalised state keys
    obs = {k: torch.from_numpy(np.asarray(store.episode(0)[k][:3]))
           for k in ("ee_pos", "ee_quat", "ee_target_pos")}
    state = torch.cat([obs[k] for k in spec.state_keys] + [obs["ee_target_pos"] - obs["ee_pos"]],
                      -1)
    normalized = model.normalize_state(state)
    np.testing.assert_allclose(normalized[:, 10:].numpy(),
                               (state[:, 10:] / torch.tensor(spec.tracking_error_scale)).numpy(),
                               rtol=1e-5)
    # a 1 mm change of the target alone changes the conditioning
    shifted = {**obs, "ee_target_pos": obs["ee_target_pos"] + 0.001}
    images = {"rgb_wrist": torch.from_numpy(np.asarray(store.episode(0)["rgb_wrist"][:3]))}
    model.eval()
    assert not torch.allclose(model.condition({**images, **obs}),
                              model.condition({**images, **shifted}))
    # switched off, the model reads the state keys only
    off = load_pretrained(train_imagination(store.path, str(tmp_path / "off"),
                                            tiny_config(steps=2, val_every=2, checkpoint_every=2,
                                                        tracking_error=False), progress=False))
    assert off.spec.tracking_error_scale is None and off.spec.conditioning_state_dim == 10
    # without ee_target_pos in the data (the module's store), likewise
    assert load_pretrained(train_imagination(data, str(tmp_path / "no-target"), config,
                                             progress=False)).spec.tracking_error_scale is None
    # saved before the option: neither config nor spec names it, and neither reads it
    saved = model.config.to_dict()
    del saved["tracking_error"]
    assert ImaginationConfig.from_dict(saved).tracking_error is False
    old_spec = {k: v for k, v in spec.to_dict().items() if k != "tracking_error_scale"}
    assert ImaginationSpec.from_dict(old_spec).tracking_error_scale is None
    with pytest.raises(ValueError, match="tracking_error"):
        tiny_config(tracking_error="yes").validate()


def test_sampler_spacing_defaults_to_leading_for_saved_configs_and_is_checked():
    saved = ImaginationConfig().to_dict()
    del saved["sampler_spacing"]  # written before the option existed
    assert ImaginationConfig.from_dict(saved).sampler_spacing == "leading"
    from tacimag.imagination.model import make_schedulers

    _, trailing = make_schedulers(ImaginationConfig(sampler_spacing="trailing"))
    trailing.set_timesteps(1)
    assert trailing.timesteps.tolist() == [99]  # one step from pure noise, at t = T - 1
    with pytest.raises(ValueError, match="sampler_spacing must be one of"):
        ImaginationConfig(sampler_spacing="linspace").validate()
