"""The training loop both stages share: AdamW, cosine learning rate with warm-up,
EMA, periodic validation, atomic checkpoints, exact resume, ``accelerate``.

Read top to bottom in :func:`run_training`: check the output folder belongs to
this run, build the optimiser and schedules, resume from the newest checkpoint,
then for each step draw a seeded batch, take a step, update the EMA; every
``val_every`` steps validate the EMA model, every ``checkpoint_every`` steps
save the training state (model, EMA, optimiser, schedule) and hand the EMA
model to ``export``. Batches come from ``numpy.random.default_rng([seed, step,
rank])``, so a resumed run sees exactly the batches an uninterrupted one would.

Killed at any moment (SIGKILL), a run resumes to the weights an uninterrupted
run of the same seed reaches, bit for bit on the same machine and thread count
(tests/test_kill_resume.py): a checkpoint, exported weights included, appears
whole in one rename or not at all; a resumed run first removes half-written
checkpoints and drops the log lines past the checkpoint it resumes from.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import torch
from accelerate import Accelerator
from diffusers.optimization import get_cosine_schedule_with_warmup
from torch import nn

from tacimag.models.checkpoint import (
    latest_training_state,
    load_module_state,
    load_optimizer,
    optimizer_tensors,
    prune_checkpoints,
    read_json,
    read_tensors,
    save_training_state,
    write_json,
)
from tacimag.models.ema import EMA
from tacimag.progress import ProgressBar
from tacimag.testing_hooks import kill_point

DEVICES = ("auto", "cpu", "cuda")


def resolve_device(device: str = "auto") -> torch.device:
    """``auto`` (a GPU when torch sees one, else the CPU), ``cpu`` or ``cuda``.

    ValueError (one line) for another name, or ``cuda`` where torch sees no GPU.
    """
    if device not in DEVICES:
        raise ValueError(f"--device must be one of {', '.join(DEVICES)}, got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: torch sees no CUDA device on this machine "
                         "(torch.cuda.is_available() is False)")
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(device)


@dataclass(frozen=True)
class TrainSettings:
    steps: int
    lr: float
    weight_decay: float
    warmup_steps: int
    ema_power: float
    mixed_precision: str
    val_every: int
    checkpoint_every: int
    keep_checkpoints: int
    seed: int
    device: str = "auto"  # not part of a run's identity: a run may resume on another device


def check_run_folder(out_dir: Path, identity: dict) -> None:
    """Refuse to reuse a folder that holds something else (nothing is changed)."""
    identity = json.loads(json.dumps(identity))
    run_file = out_dir / "run.json"
    if out_dir.is_dir():
        # a run killed while writing its first run.json leaves only that file's temporary
        # copy (write_json's ".run.json.*.tmp"): the folder holds nothing else, so start over
        leftovers = {p for p in out_dir.glob(".run.json.*.tmp") if p.is_file()}
        if leftovers and set(out_dir.iterdir()) == leftovers:
            for p in leftovers:
                p.unlink()
    if out_dir.exists() and any(out_dir.iterdir()):
        if not run_file.is_file():
            raise FileExistsError(f"{out_dir} exists and is not a tacimag training run; "
                                  "choose another --out")
        if read_json(run_file) != identity:
            raise FileExistsError(
                f"{out_dir} holds a run with other data or settings; choose another --out "
                "(nothing was changed)"
            )


def make_optimizer(parameters: list[nn.Parameter], lr: float,
                   weight_decay: float = 0.0) -> torch.optim.AdamW:
    """AdamW with the fused kernel: one pass over all ~170 parameter tensors instead
    of a loop of small ops (the quick vision policy's train step: 102-107 ms
    instead of 114-122 ms on 2 cores; BENCHMARKS.md)."""
    return torch.optim.AdamW(parameters, lr=lr, weight_decay=weight_decay, fused=True)


def run_training(model: nn.Module, out_dir: str | Path, identity: dict, settings: TrainSettings,
                 sample_batch: Callable[[np.random.Generator], dict],
                 export: Callable[[nn.Module, int, Path], None],
                 validate: Callable[[nn.Module], dict] | None = None,
                 desc: str = "train", progress: bool = True) -> Path:
    """Train ``model`` (it has ``compute_loss(batch, generator)``) into ``out_dir``.

    Args:
        identity: what defines the run (data, configuration); a rerun with the
            same identity resumes, another identity is refused.
        sample_batch: draws a training batch from the given seeded generator.
        export: called with (EMA model, step, checkpoint folder) at each
            checkpoint, to write inference weights; the folder is the
            checkpoint's temporary one, put in place once ``export`` returns.
        validate: returns metrics of the EMA model, logged to ``log.jsonl``.
    """
    out_dir = Path(out_dir)
    device = resolve_device(settings.device)
    accelerator = Accelerator(mixed_precision=settings.mixed_precision,
                              cpu=device.type == "cpu")
    if accelerator.is_main_process:
        check_run_folder(out_dir, identity)
    parameters = [p for p in model.parameters() if p.requires_grad]
    optimizer = make_optimizer(parameters, settings.lr, settings.weight_decay)
    lr_schedule = get_cosine_schedule_with_warmup(optimizer, settings.warmup_steps, settings.steps)
    ema = EMA(model, power=settings.ema_power)

    start_step = 0
    if accelerator.is_main_process:
        prune_checkpoints(out_dir, settings.keep_checkpoints)  # what a killed run left
    accelerator.wait_for_everyone()  # the others read the folder once the main one has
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
        write_json(identity, out_dir / "run.json")

    # the model is not wrapped for DistributedDataParallel: its loss is not its forward, so
    # the processes of `accelerate launch` average their gradients explicitly instead
    model.to(accelerator.device)
    optimizer = accelerator.prepare(optimizer)
    log_path = out_dir / "log.jsonl"
    if accelerator.is_main_process:
        truncate_log(log_path, start_step)
    bar = ProgressBar(total=settings.steps, initial=start_step, desc=desc, unit="step",
               disable=not (progress and accelerator.is_main_process))
    started = time.time()
    for step in range(start_step, settings.steps):
        model.train()
        rng = np.random.default_rng([settings.seed, step, accelerator.process_index])
        batch = sample_batch(rng)
        generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
        with accelerator.autocast():
            loss = model.compute_loss(batch, generator=generator)
        accelerator.backward(loss)
        if accelerator.num_processes > 1:
            average_gradients(parameters)
        optimizer.step()
        kill_point("train.step")
        lr_schedule.step()
        optimizer.zero_grad(set_to_none=True)
        ema.update(model)
        loss_value = float(loss.detach())
        bar.update(1)
        bar.set_postfix(loss=f"{loss_value:.4f}")

        done = step + 1
        last = done == settings.steps
        record = None
        if done % settings.val_every == 0 or last:
            record = {"step": done, "loss": loss_value, "lr": lr_schedule.get_last_lr()[0],
                      "elapsed_s": time.time() - started}
            if validate is not None:
                record.update(validate(ema.averaged_model(model)))
                shown = {k: f"{v:.4f}" for k, v in record.items() if k.startswith("val")}
                bar.set_postfix(loss=f"{loss_value:.4f}", **shown)
        if record is not None and accelerator.is_main_process:
            # before the checkpoint: a resumed run drops the lines past its checkpoint
            with open(log_path, "a") as f:
                f.write(json.dumps(record) + "\n")
        if accelerator.is_main_process and (done % settings.checkpoint_every == 0 or last):
            opt_tensors, opt_meta = optimizer_tensors(optimizer)
            tensors = {f"model.{k}": v for k, v in model.state_dict().items()}
            tensors.update(opt_tensors)
            tensors.update(ema.state_tensors())
            save_training_state(
                out_dir, done, tensors,
                {"optimizer": opt_meta, "lr_schedule": lr_schedule.state_dict()},
                keep=settings.keep_checkpoints,
                export=partial(export, ema.averaged_model(model), done),
            )
    bar.close()
    accelerator.wait_for_everyone()  # the last checkpoint is written when any process returns
    return out_dir


def average_gradients(parameters: list[nn.Parameter]) -> None:
    """Replace each gradient by its mean over the processes of a distributed run (one
    all-reduce of all gradients flattened; a parameter without one counts as zero), so
    that every process takes the same step: the processes stay identical, each having
    drawn its own batch (an effective batch of processes x batch size)."""
    import torch.distributed as dist

    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in parameters]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= dist.get_world_size()
    offset = 0
    for p, g in zip(parameters, grads):
        p.grad = flat[offset:offset + g.numel()].view_as(g).clone()
        offset += g.numel()


def truncate_log(log_path: Path, step: int) -> None:
    """Keep the log lines of steps up to ``step``, the checkpoint a run resumes from.

    A killed run may have logged steps past its last checkpoint; the resumed
    run logs them again, so the log ends as an uninterrupted run's does.
    """
    if not log_path.is_file():
        return
    lines = log_path.read_text().splitlines(keepends=True)
    kept = []
    for line in lines:
        try:
            if json.loads(line)["step"] <= step:
                kept.append(line)
        except (json.JSONDecodeError, KeyError, TypeError):
            pass  # a line cut short by the kill
    if kept != lines:
        tmp = log_path.with_name(f".{log_path.name}.tmp")
        tmp.write_text("".join(kept))
        os.replace(tmp, log_path)
