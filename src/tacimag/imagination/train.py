"""Training of the imagination model: ``tacimag train-imagination``.

Load and split the data by episode, fit the normalisation, build the model, and
hand it to the shared loop (:func:`tacimag.models.training.run_training`:
AdamW, cosine schedule with warm-up, EMA, validation on held-out episodes,
resumable checkpoints); each checkpoint exports the EMA model as
``config.json`` + ``model.safetensors`` in ``out``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from tacimag.data.frames import load_frames, split_episodes, state_keys, state_vector
from tacimag.data.store import DatasetError, EpisodeStore
from tacimag.imagination.config import DATASET_KEY, ImaginationConfig
from tacimag.imagination.model import TactileImagination, fit_spec
from tacimag.imagination.pretrained import save_pretrained
from tacimag.models.training import TrainSettings, check_run_folder, resolve_device, run_training


def sensor_background(store: EpisodeStore, tactile: np.ndarray) -> np.ndarray:
    """The no-contact TacRGB frame: from the store's calibration, else a per-pixel median."""
    calibration = (store.attrs.get("sensor") or {}).get("calibration")
    h, w = tactile.shape[1:3]
    if calibration:
        from tacimag.sensors import background

        return background(h, w, calibration)
    step = max(1, len(tactile) // 500)
    return np.median(tactile[::step], axis=0).astype(np.uint8)


def prepare_data(data: str, config: ImaginationConfig) -> dict:
    """Frames of the train and validation episodes, as tensors, plus the spec."""
    store = EpisodeStore.open(data)
    target_key = DATASET_KEY[config.modality]
    if target_key not in store.keys():
        raise DatasetError(data, f"has no {target_key!r}: cannot train a {config.modality} model")
    camera = config.camera or f"rgb_{store.attrs.get('camera', 'wrist')}"
    if camera not in store.keys():
        raise DatasetError(data, f"has no camera key {camera!r}")
    keys_state = state_keys(store)
    train_ids, val_ids = split_episodes(len(store), config.val_fraction, config.seed)
    keys = [camera, *keys_state, target_key]
    train = load_frames(store, keys, train_ids)
    val = load_frames(store, keys, val_ids) if val_ids else None
    background = None
    if config.modality == "tacrgb":
        background = sensor_background(store, train[target_key])
    elif config.force_field_target == "residual":
        background = train[target_key].mean(axis=0)  # (rows, cols, 3) N
    spec = fit_spec(store.attrs.get("task", "unknown"), config.modality, camera, keys_state, train,
                    state_vector(train, keys_state), background,
                    with_tracking_error=config.tracking_error)

    def tensors(frames):
        return {k: torch.from_numpy(np.ascontiguousarray(frames[k])) for k in keys}

    return {
        "store": store, "spec": spec, "background": background, "keys": keys,
        "train": tensors(train), "val": tensors(val) if val is not None else None,
        "train_ids": train_ids, "val_ids": val_ids,
    }


def _batch(frames: dict[str, torch.Tensor], index: np.ndarray) -> dict[str, torch.Tensor]:
    idx = torch.from_numpy(index)
    return {k: v[idx] for k, v in frames.items()}


@torch.no_grad()
def validation_loss(model: TactileImagination, frames: dict[str, torch.Tensor], seed: int,
                    max_frames: int = 512, batch_size: int = 128) -> float:
    """Mean denoising loss on held-out frames with fixed noise (comparable across steps)."""
    n = len(next(iter(frames.values())))
    index = np.linspace(0, n - 1, min(n, max_frames)).astype(np.int64)
    generator = torch.Generator().manual_seed(seed)
    losses = []
    model.eval()
    for start in range(0, len(index), batch_size):
        part = index[start : start + batch_size]
        # eval-mode conditioning (centre crop) with the training loss
        batch = _batch(frames, part)
        cond = model.condition(batch, train=False)
        x0 = model.normalize_target(batch[model.spec.target_key])
        noise = torch.randn(x0.shape, generator=generator)
        steps = torch.randint(0, model.config.num_train_timesteps, (len(x0),), generator=generator)
        pred = model.denoiser(model.noise_scheduler.add_noise(x0, noise, steps), steps, cond)
        target = noise if model.config.prediction_type == "epsilon" else x0
        losses.append(float(torch.nn.functional.mse_loss(pred, target)) * len(part))
    return sum(losses) / len(index)


def train_imagination(data: str, out: str, config: ImaginationConfig, progress: bool = True,
                      device: str = "auto") -> Path:
    """Train (or resume) an imagination model into the folder ``out`` on ``device``
    (``models.training.resolve_device``)."""
    config.validate()
    resolve_device(device)  # before any work
    identity = {"data": str(Path(data).resolve()), "config": config.to_dict()}
    check_run_folder(Path(out), identity)
    torch.manual_seed(config.seed)
    prepared = prepare_data(data, config)
    model = TactileImagination(config, prepared["spec"], prepared["background"])
    train = prepared["train"]
    n_train = len(train[prepared["keys"][0]])
    extra = {
        "data": {"path": str(Path(data).resolve()), "task": prepared["spec"].task,
                 "train_episodes": prepared["train_ids"], "val_episodes": prepared["val_ids"],
                 "train_frames": n_train},
    }

    def sample_batch(rng: np.random.Generator) -> dict:
        return _batch(train, rng.integers(0, n_train, config.batch_size))

    def validate(averaged: TactileImagination) -> dict:
        if prepared["val"] is None:
            return {}
        return {"val_loss": validation_loss(averaged, prepared["val"], config.seed)}

    def export(averaged: TactileImagination, step: int, _checkpoint: Path) -> None:
        save_pretrained(averaged, out, {**extra, "step": step})

    settings = TrainSettings(
        steps=config.steps, lr=config.lr, weight_decay=config.weight_decay,
        warmup_steps=config.warmup_steps, ema_power=config.ema_power,
        mixed_precision=config.mixed_precision, val_every=config.val_every,
        checkpoint_every=config.checkpoint_every, keep_checkpoints=2, seed=config.seed,
        device=device,
    )
    return run_training(model, out, identity, settings, sample_batch, export, validate,
                        desc=f"imagination {config.modality}", progress=progress)
