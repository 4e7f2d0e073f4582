"""Training loop of the imagination model: ``tacimag train-imagination``.

Read top to bottom: load and split the data by episode, fit the normalisation,
build the model, then for each step draw a seeded batch, take an AdamW step
under a cosine learning rate with warm-up, update the EMA; every
``val_every`` steps measure the EMA model's loss on held-out episodes, every
``checkpoint_every`` steps save the training state (resumable after a kill) and
export the EMA model (``config.json`` + ``model.safetensors``).

Batches are drawn from ``numpy.random.default_rng([seed, step, rank])``, so a
resumed run sees exactly the batches an uninterrupted one would.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch
from accelerate import Accelerator
from diffusers.optimization import get_cosine_schedule_with_warmup
from tqdm import tqdm

from tacimag.data.frames import load_frames, split_episodes, state_keys, state_vector
from tacimag.data.store import DatasetError, EpisodeStore
from tacimag.imagination.config import DATASET_KEY, ImaginationConfig
from tacimag.imagination.model import TactileImagination, fit_spec
from tacimag.imagination.pretrained import save_pretrained
from tacimag.models.checkpoint import (
    CheckpointError,
    latest_training_state,
    load_module_state,
    load_optimizer,
    optimizer_tensors,
    read_json,
    read_tensors,
    save_training_state,
)
from tacimag.models.ema import EMA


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
    spec = fit_spec(store.attrs.get("task", "unknown"), config.modality, camera, keys_state, train,
                    state_vector(train, keys_state), background)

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


def _run_identity(data: str, config: ImaginationConfig) -> dict:
    """What makes a run: its data and configuration (JSON-normalised for comparison)."""
    return json.loads(json.dumps({"data": str(Path(data).resolve()), "config": config.to_dict()}))


def train_imagination(data: str, out: str, config: ImaginationConfig, progress: bool = True
                      ) -> Path:
    """Train (or resume) an imagination model into the folder ``out``."""
    config.validate()
    out_dir = Path(out)
    identity = _run_identity(data, config)
    run_file = out_dir / "run.json"
    if out_dir.exists() and any(out_dir.iterdir()):
        if not run_file.is_file():
            raise FileExistsError(f"{out_dir} exists and is not a tacimag imagination run; "
                                  "choose another --out")
        previous = read_json(run_file)
        if previous != identity:
            raise FileExistsError(
                f"{out_dir} holds a run with other data or settings; choose another --out "
                "(nothing was changed)"
            )

    accelerator = Accelerator(mixed_precision=config.mixed_precision,
                              cpu=not torch.cuda.is_available())
    torch.manual_seed(config.seed)
    prepared = prepare_data(data, config)
    model = TactileImagination(config, prepared["spec"], prepared["background"])
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr,
                                  weight_decay=config.weight_decay)
    lr_schedule = get_cosine_schedule_with_warmup(optimizer, config.warmup_steps, config.steps)
    ema = EMA(model, power=config.ema_power)

    start_step = 0
    state_dir = latest_training_state(out_dir)
    if state_dir is not None:
        meta = read_json(state_dir / "state.json")
        tensors = read_tensors(state_dir / "state.safetensors")
        load_module_state(model, tensors, "model.", str(state_dir))
        load_optimizer(optimizer, tensors, meta["optimizer"])
        lr_schedule.load_state_dict(meta["lr_schedule"])
        ema.load_state_tensors(tensors)
        start_step = int(meta["step"])
    elif accelerator.is_main_process:
        from tacimag.models.checkpoint import write_json

        write_json(identity, run_file)

    model, optimizer = accelerator.prepare(model, optimizer)
    train = prepared["train"]
    n_train = len(train[prepared["keys"][0]])
    extra = {
        "data": {"path": str(Path(data).resolve()), "task": prepared["spec"].task,
                 "train_episodes": prepared["train_ids"], "val_episodes": prepared["val_ids"],
                 "train_frames": n_train},
    }
    log_path = out_dir / "log.jsonl"
    bar = tqdm(total=config.steps, initial=start_step, desc=f"imagination {config.modality}",
               disable=not (progress and accelerator.is_main_process), unit="step")
    started = time.time()
    loss_value = float("nan")
    for step in range(start_step, config.steps):
        model.train()
        rng = np.random.default_rng([config.seed, step, accelerator.process_index])
        batch = _batch(train, rng.integers(0, n_train, config.batch_size))
        generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
        with accelerator.autocast():
            loss = accelerator.unwrap_model(model).compute_loss(batch, generator=generator)
        accelerator.backward(loss)
        optimizer.step()
        lr_schedule.step()
        optimizer.zero_grad(set_to_none=True)
        ema.update(accelerator.unwrap_model(model))
        loss_value = float(loss.detach())
        bar.update(1)
        bar.set_postfix(loss=f"{loss_value:.4f}")

        done = step + 1
        record = None
        if done % config.val_every == 0 or done == config.steps:
            record = {"step": done, "loss": loss_value, "lr": lr_schedule.get_last_lr()[0],
                      "elapsed_s": time.time() - started}
            if prepared["val"] is not None:
                averaged = ema.averaged_model(accelerator.unwrap_model(model))
                record["val_loss"] = validation_loss(averaged, prepared["val"], config.seed)
                bar.set_postfix(loss=f"{loss_value:.4f}", val=f"{record['val_loss']:.4f}")
        if accelerator.is_main_process and (done % config.checkpoint_every == 0
                                            or done == config.steps):
            unwrapped = accelerator.unwrap_model(model)
            opt_tensors, opt_meta = optimizer_tensors(optimizer)
            tensors = {f"model.{k}": v for k, v in unwrapped.state_dict().items()}
            tensors.update(opt_tensors)
            tensors.update(ema.state_tensors())
            save_pretrained(ema.averaged_model(unwrapped), out_dir, {**extra, "step": done})
            save_training_state(out_dir, done, tensors,
                                {"optimizer": opt_meta, "lr_schedule": lr_schedule.state_dict()})
        if record is not None and accelerator.is_main_process:
            with open(log_path, "a") as f:
                f.write(json.dumps(record) + "\n")
    bar.close()
    if start_step >= config.steps and not (out_dir / "model.safetensors").exists():
        raise CheckpointError(f"{out_dir}: training state is complete but the model is missing")
    return out_dir
