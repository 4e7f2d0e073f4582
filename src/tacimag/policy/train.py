"""Training of the touch-informed policy: ``tacimag train-policy``.

Load the episodes (split by episode), fit the normalisation, build the tactile
source (none / real / the frozen imagination model, online) and the policy, and
hand it to the shared loop (:func:`tacimag.models.training.run_training`).
Each checkpoint exports the EMA weights to ``checkpoints/step_<N>/`` (the last
``keep_checkpoints`` are kept for evaluation) and ``policy.safetensors``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from tacimag.data.frames import TARGET_KEY, load_frames, split_episodes, state_keys
from tacimag.data.sequences import SequenceSampler
from tacimag.data.store import DatasetError, EpisodeStore
from tacimag.imagination.config import DATASET_KEY
from tacimag.imagination.pretrained import check_model_folder
from tacimag.models.checkpoint import CheckpointError, write_tensors
from tacimag.models.training import (
    TrainSettings,
    check_run_folder,
    resolve_device,
    run_training,
)
from tacimag.policy.actions import QUAT_KEY, TCP_KEY, commanded_actions, relative_poses
from tacimag.policy.config import PolicyConfig
from tacimag.policy.model import DiffusionPolicy, fit_policy_spec, resize_camera
from tacimag.policy.pretrained import file_sha256, make_tactile_source, save_policy
from tacimag.policy.tactile import IMAGINED_KEY, PrecomputedImagination
from tacimag.progress import ProgressBar


def check_imagination_matches(source, store: EpisodeStore) -> None:
    model = source.model
    spec = model.spec
    if spec.task != store.attrs.get("task", spec.task):
        raise CheckpointError(f"imagination model was trained on task {spec.task!r}, the data "
                              f"is {store.attrs.get('task')!r}")
    for key in model.required_keys:
        if key not in store.keys():
            raise CheckpointError(f"imagination model needs {key!r}, which {store.path} lacks")
    shape = tuple(store.get(spec.camera_key).shape[1:3])
    if shape != tuple(spec.camera_shape):
        raise CheckpointError(f"imagination model expects {spec.camera_key} of "
                              f"{tuple(spec.camera_shape)} px, the data holds {shape}")


def _resized(camera: np.ndarray, size: tuple[int, int], chunk: int = 1024) -> np.ndarray:
    """(N, H, W, 3) uint8 -> (N, h, w, 3) uint8, as ``encode`` resizes a query's frames."""
    parts = [resize_camera(torch.from_numpy(camera[i : i + chunk]), size).numpy()
             for i in range(0, len(camera), chunk)]
    return np.concatenate(parts) if parts else camera


def train_policy(data: str, out: str, config: PolicyConfig, imagination: str | None = None,
                 progress: bool = True, device: str = "auto") -> Path:
    """Train (or resume) a policy into the folder ``out`` on ``device``
    (``models.training.resolve_device``); see the module docstring."""
    config.validate()
    resolve_device(device)  # before any work
    out_dir = Path(out)
    imagination_meta = None
    if config.source == "imagined":
        if imagination is None:
            raise ValueError(f"--tactile {config.tactile} needs --imagination MODEL")
        check_model_folder(imagination)
        imagination_meta = {"path": str(Path(imagination).resolve()),
                            "sha256": file_sha256(Path(imagination) / "model.safetensors")}
    identity = {"data": str(Path(data).resolve()), "config": config.to_dict(),
                "imagination": imagination_meta}
    check_run_folder(out_dir, identity)

    store = EpisodeStore.open(data)
    cameras = config.cameras or (f"rgb_{store.attrs.get('camera', 'wrist')}",)
    for camera in cameras:
        if camera not in store.keys():
            raise DatasetError(data, f"has no camera key {camera!r}")
    keys_state = config.state_keys or state_keys(store)
    for key in keys_state:
        if key not in store.keys():
            raise DatasetError(data, f"has no proprioception key {key!r}")
    source = make_tactile_source(config, imagination)
    if config.source == "imagined":
        check_imagination_matches(source, store)
    tactile_key = DATASET_KEY[config.modality] if config.modality else None
    if config.source == "real" and tactile_key not in store.keys():
        raise DatasetError(data, f"has no {tactile_key!r} for --tactile {config.tactile}")
    # the keys the policy's encoders and its tactile source read
    obs_keys = [*cameras, *keys_state, *source.reads]
    if config.source == "imagined":
        obs_keys += [k for k in source.model.required_keys if k not in obs_keys]

    relative = config.position_actions == "relative"
    turning = config.rotation_actions == "relative"
    if relative and TARGET_KEY not in store.keys():
        raise DatasetError(data, f"has no {TARGET_KEY!r} (the commanded position), which "
                                 "position_actions='relative' learns from; train it with "
                                 "--position-actions delta")

    train_ids, val_ids = split_episodes(len(store), config.val_fraction, config.seed)
    all_ids = list(range(len(store)))
    # the TCP's pose builds the labels even where the policy does not observe it
    pose_keys = (TCP_KEY, QUAT_KEY, TARGET_KEY) if relative else (TCP_KEY, QUAT_KEY)
    label_keys = [k for k in pose_keys if k not in obs_keys]
    frames = load_frames(store, [*obs_keys, *label_keys, "action"], all_ids)
    episode_ends = np.cumsum([np.sum(frames["episode"] == i) for i in all_ids])
    label_values = None
    if relative or turning:
        # the sampler hands out commanded poses; the policy makes them relative to the
        # TCP of each query, so the statistics are those of every (query, step) pair
        frames["action"] = commanded_actions(frames, config.position_actions,
                                             config.rotation_actions)
        labels = SequenceSampler({k: frames[k] for k in (TCP_KEY, QUAT_KEY, "action")},
                                 episode_ends, [TCP_KEY, QUAT_KEY], n_obs=config.n_obs_steps,
                                 horizon=config.horizon, episodes=train_ids)
        pairs = {k: torch.from_numpy(v) for k, v in labels.sample(np.arange(len(labels))).items()}
        relative_pairs = relative_poses(pairs["action"], pairs, config.position_actions,
                                        config.rotation_actions, sign=-1.0)
        label_values = relative_pairs.reshape(-1, relative_pairs.shape[-1]).numpy()
    train_rows = np.isin(frames["episode"], train_ids)
    fit_frames = {k: v[train_rows] for k, v in frames.items()}
    data_arrays = {k: frames[k] for k in [*obs_keys, "action"]}
    training_source = source
    tactile_values = None
    if config.modality is not None and config.source == "real":
        tactile_values = fit_frames[tactile_key]
    elif config.source == "imagined":
        # statistics of what the policy will actually see: imagined tactile
        if config.imagination_samples > 0:
            bar = ProgressBar(total=len(frames["action"]), desc="imagine the dataset's tactile",
                       unit="frame", disable=not progress)
            imagined = source.imagine_frames({k: frames[k] for k in source.model.required_keys},
                                             config.imagination_samples, config.seed,
                                             progress=bar.update)
            bar.close()
            data_arrays[IMAGINED_KEY] = imagined
            obs_keys = [*cameras, *keys_state, IMAGINED_KEY]
            training_source = PrecomputedImagination(config.modality)
            tactile_values = imagined[train_rows].reshape(-1, *imagined.shape[2:])
        else:
            sample = {k: torch.as_tensor(fit_frames[k][:: max(1, train_rows.sum() // 256)])
                      for k in source.model.required_keys}
            tactile_values = source({k: v[:, None] for k, v in sample.items()},
                                    torch.Generator().manual_seed(config.seed))[:, 0].numpy()
    spec = fit_policy_spec(store.attrs.get("task", "unknown"), cameras, keys_state, fit_frames,
                           config.modality, tactile_values, actions=label_values,
                           relative_positions=relative, relative_turns=turning)
    torch.manual_seed(config.seed)  # the initial weights: the same seed, the same run
    policy = DiffusionPolicy(config, spec, training_source)

    for camera in cameras:
        if config.image_size and tuple(data_arrays[camera].shape[1:3]) != tuple(config.image_size):
            # once, not in every batch: ~15-20% of a vision step at batch 64 (BENCHMARKS.md)
            data_arrays[camera] = _resized(data_arrays[camera], config.image_size)
    train_sampler = SequenceSampler(data_arrays, episode_ends, obs_keys, n_obs=config.n_obs_steps,
                                    horizon=config.horizon, episodes=train_ids)
    val_sampler = (SequenceSampler(data_arrays, episode_ends, obs_keys, n_obs=config.n_obs_steps,
                                   horizon=config.horizon, episodes=val_ids) if val_ids else None)

    def to_torch(batch: dict) -> dict:
        return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}

    def sample_batch(rng: np.random.Generator) -> dict:
        return to_torch(train_sampler.random_batch(rng, config.batch_size))

    def validate(averaged: DiffusionPolicy) -> dict:
        if val_sampler is None:
            return {}
        index = np.linspace(0, len(val_sampler) - 1, min(len(val_sampler), 256)).astype(int)
        generator = torch.Generator().manual_seed(config.seed)
        with torch.no_grad():
            loss = averaged.compute_loss(to_torch(val_sampler.sample(index)), generator)
        return {"val_loss": float(loss)}

    extra = {"run_dir": str(out_dir), "tactile": config.tactile, "imagination": imagination_meta,
             "data": {"path": str(Path(data).resolve()), "task": spec.task,
                      "train_episodes": train_ids, "val_episodes": val_ids}}

    def export(averaged: DiffusionPolicy, step: int, checkpoint: Path) -> None:
        weights = dict(averaged.state_dict())
        write_tensors(weights, checkpoint / "policy.safetensors")
        save_policy(averaged, out_dir, step, extra)

    settings = TrainSettings(
        steps=config.steps, lr=config.lr, weight_decay=config.weight_decay,
        warmup_steps=config.warmup_steps, ema_power=config.ema_power,
        mixed_precision=config.mixed_precision, val_every=config.val_every,
        checkpoint_every=config.checkpoint_every, keep_checkpoints=config.keep_checkpoints,
        seed=config.seed, device=device,
    )
    return run_training(policy, out_dir, identity, settings, sample_batch, export, validate,
                        desc=f"policy {config.tactile}", progress=progress)
