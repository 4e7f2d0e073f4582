"""Few-step imagination by distillation: ``tacimag distill-imagination``.

A trained stage-1 model (the *teacher*) samples with ``teacher_steps`` DDIM
steps (10 by default). Its *student* starts as a copy of it and learns to reach,
in ``student_steps`` steps (1 or 2), the field the teacher's sampler reaches
from the same initial noise::

    x_T ~ N(0, I), cond = G(camera, proprio)
    teacher:  x_T --(10 DDIM steps, eta = 0: deterministic)--> x_0^teacher
    student:  x_T --(1 step at t = T-1)----------------------> x_0^student
    loss = || x_0^student - x_0^teacher ||^2   (normalised target units)

Because DDIM with eta = 0 is a deterministic map from noise to field, the
student learns that map itself, so its draws keep the teacher's spread (the
uncertainty of ``imagine(..., samples=K)``) instead of collapsing to the mean.
The student samples with ``trailing`` timestep spacing (its one step at the
last training timestep, where its input, pure noise, belongs; a ``leading``
1-step draw runs the denoiser at t = 0). Both see the same random crop of the
camera image per batch element. The teacher is frozen and never saved with
the student; the student's folder is an ordinary imagination model (its
``num_inference_steps`` is ``student_steps``) that every command loads, and its
``config.json`` names the teacher (path and sha256 of its files).

Training runs in the shared loop (:func:`tacimag.models.training.run_training`):
EMA, cosine schedule, validation on the teacher's held-out episodes (the same
split: the teacher's ``val_fraction`` and seed), resumable checkpoints.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from tacimag.data.frames import load_frames, split_episodes
from tacimag.data.store import DatasetError, EpisodeStore
from tacimag.imagination.model import TactileImagination, check_num_steps
from tacimag.imagination.pretrained import (
    check_model_folder,
    load_pretrained,
    read_model_config,
    save_pretrained,
)
from tacimag.models.checkpoint import load_module_state
from tacimag.models.training import TrainSettings, check_run_folder, resolve_device, run_training
from tacimag.models.validation import check_int, check_training_fields


@dataclass(frozen=True)
class DistillationConfig:
    """Settings of one distillation run.

    student_steps: DDIM steps of the student (1 or 2).
    teacher_steps: DDIM steps of the teacher's target (None: the teacher's
        ``num_inference_steps``).
    steps, batch_size, lr, weight_decay, warmup_steps, ema_power,
    mixed_precision (``no`` | ``bf16``), val_every, checkpoint_every, seed: as in
        the stage-1 configuration; ``lr`` is lower than stage 1's because the
        student starts from trained weights.
    val_frames: held-out frames scored at each validation.
    """

    student_steps: int = 1
    teacher_steps: int | None = None
    steps: int = 2000
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 1e-6
    warmup_steps: int = 100
    ema_power: float = 0.75
    mixed_precision: str = "no"
    val_every: int = 250
    checkpoint_every: int = 250
    val_frames: int = 512
    seed: int = 0

    @classmethod
    def quick(cls, **overrides) -> DistillationConfig:
        return replace(cls(), **overrides)

    @classmethod
    def paper(cls, **overrides) -> DistillationConfig:
        return replace(cls(steps=20000, mixed_precision="bf16", val_every=2000,
                           checkpoint_every=2000), **overrides)

    @classmethod
    def preset(cls, name: str, **overrides) -> DistillationConfig:
        presets = {"quick": cls.quick, "paper": cls.paper}
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose one of {sorted(presets)}")
        return presets[name](**overrides)

    def validate(self) -> None:
        check_int("student_steps", self.student_steps, 1, 2)
        if self.teacher_steps is not None:
            check_int("teacher_steps", self.teacher_steps, 2)
        if self.mixed_precision not in ("no", "bf16"):
            raise ValueError("mixed_precision must be 'no' or 'bf16'")
        check_training_fields(self)  # the held-out split is the teacher's
        check_int("val_frames", self.val_frames, 1)

    def to_dict(self) -> dict:
        return asdict(self)


def folder_digest(folder: str | Path) -> str:
    """sha256 over a model folder's ``config.json`` and ``model.safetensors``."""
    digest = hashlib.sha256()
    for name in ("config.json", "model.safetensors"):
        digest.update((Path(folder) / name).read_bytes())
    return digest.hexdigest()


class DistillationObjective(nn.Module):
    """The student (trained) beside its frozen teacher; ``compute_loss`` for the loop.

    The teacher is held outside the module tree (not in ``state_dict``, not
    averaged, not checkpointed): checkpoints and the exported model hold the
    student only.
    """

    def __init__(self, student: TactileImagination, teacher: TactileImagination,
                 teacher_steps: int):
        super().__init__()
        self.student = student
        self._teacher = [teacher.eval().requires_grad_(False)]
        self.teacher_steps = teacher_steps

    @property
    def teacher(self) -> TactileImagination:
        return self._teacher[0]

    def __deepcopy__(self, memo):
        # the EMA's inference copy: a new student beside the same frozen teacher
        import copy

        return DistillationObjective(copy.deepcopy(self.student, memo), self.teacher,
                                     self.teacher_steps)

    def compute_loss(self, batch: dict[str, torch.Tensor],
                     generator: torch.Generator | None = None) -> torch.Tensor:
        """Mean squared gap (normalised units) between the student's few-step field and
        the teacher's many-step field from the same noise and the same image crop."""
        crop_state = generator.get_state() if generator is not None else None
        cond = self.student.condition(batch, train=True, generator=generator)
        if self.teacher.state_min.device != cond.device:  # the loop moved the student
            self.teacher.to(cond.device)
        with torch.no_grad():
            if generator is not None:
                after = generator.get_state()
                generator.set_state(crop_state)  # the teacher sees the student's crop
            teacher_cond = self.teacher.condition(batch, train=True, generator=generator)
            if generator is not None:
                generator.set_state(after)
            noise = torch.randn((len(cond), *self.student.target_chw),
                                generator=generator).to(cond.device)
            target = self.teacher.denoise(teacher_cond, noise, self.teacher_steps)
        prediction = self.student.denoise(cond, noise)
        return F.mse_loss(prediction.float(), target)

    @torch.no_grad()
    def validation(self, frames: dict[str, torch.Tensor], seed: int,
                   batch_size: int = 128) -> dict:
        """On held-out frames (centre crop, fixed noise): the student's gap to the
        teacher, and each one's error to the measured field (normalised units)."""
        n = len(next(iter(frames.values())))
        generator = torch.Generator().manual_seed(seed)
        target_key = self.student.spec.target_key
        sums = {"val_loss": 0.0, "val_student_error": 0.0, "val_teacher_error": 0.0}
        for start in range(0, n, batch_size):
            batch = {k: v[start:start + batch_size] for k, v in frames.items()}
            cond = self.student.condition(batch)
            noise = torch.randn((len(cond), *self.student.target_chw),
                                generator=generator).to(cond.device)
            student = self.student.denoise(cond, noise)
            teacher = self.teacher.denoise(self.teacher.condition(batch), noise,
                                           self.teacher_steps)
            real = self.student.normalize_target(batch[target_key].to(cond.device))
            part = len(cond)
            sums["val_loss"] += float(F.mse_loss(student, teacher)) * part
            sums["val_student_error"] += float(F.mse_loss(student, real)) * part
            sums["val_teacher_error"] += float(F.mse_loss(teacher, real)) * part
        return {k: v / n for k, v in sums.items()}


def distill_imagination(teacher_folder: str, data: str, out: str, config: DistillationConfig,
                        progress: bool = True, device: str = "auto") -> Path:
    """Distil the teacher model in ``teacher_folder`` into a few-step student in ``out``
    (rerunning resumes it), on the frames of ``data`` (a store of the teacher's task)."""
    config.validate()
    resolve_device(device)  # before any work
    check_model_folder(teacher_folder, "--model ")
    teacher = load_pretrained(teacher_folder)
    teacher_meta = read_model_config(teacher_folder)
    teacher_steps = config.teacher_steps or teacher.config.num_inference_steps
    check_num_steps(teacher_steps, teacher.config.num_train_timesteps)
    if teacher_steps <= config.student_steps:
        raise ValueError(f"teacher_steps ({teacher_steps}) must exceed student_steps "
                         f"({config.student_steps}): nothing to distil")
    store = EpisodeStore.open(data)
    task = store.attrs.get("task", "unknown")
    if task != teacher.spec.task:
        raise DatasetError(data, f"holds task {task!r}, but the model {teacher_folder} "
                                 f"imagines {teacher.spec.task!r}")
    keys = [*teacher.required_keys, teacher.spec.target_key]
    missing = [k for k in keys if k not in store.keys()]
    if missing:
        raise DatasetError(data, f"has no {', '.join(map(repr, missing))}, which the model "
                                 f"{teacher_folder} reads")

    identity = {"teacher": {"path": str(Path(teacher_folder).resolve()),
                            "sha256": folder_digest(teacher_folder)},
                "data": str(Path(data).resolve()), "distillation": config.to_dict()}
    check_run_folder(Path(out), identity)
    torch.manual_seed(config.seed)
    # the teacher's own split, so that its held-out episodes stay held out
    train_ids, val_ids = split_episodes(len(store), teacher.config.val_fraction,
                                        teacher.config.seed)

    def tensors(frames):
        return {k: torch.from_numpy(np.ascontiguousarray(frames[k])) for k in keys}

    train = tensors(load_frames(store, keys, train_ids))
    val = None
    if val_ids:
        frames = load_frames(store, keys, val_ids)
        n_val = len(frames[keys[0]])
        index = np.linspace(0, n_val - 1, min(n_val, config.val_frames)).astype(np.int64)
        val = tensors({k: v[index] for k, v in frames.items()})
    n_train = len(train[keys[0]])

    student_config = replace(teacher.config, num_inference_steps=config.student_steps,
                             sampler_spacing="trailing")
    student = TactileImagination(student_config, teacher.spec,
                                 background=_background(teacher))
    load_module_state(student, dict(teacher.state_dict()), "", str(teacher_folder))
    objective = DistillationObjective(student, teacher, teacher_steps)
    extra = {
        "data": {"path": str(Path(data).resolve()), "task": task, "train_episodes": train_ids,
                 "val_episodes": val_ids, "train_frames": n_train},
        "distilled_from": {**identity["teacher"], "teacher_steps": teacher_steps,
                           "student_steps": config.student_steps,
                           "teacher_data": teacher_meta.get("data", {}).get("path"),
                           "settings": config.to_dict()},
    }

    def sample_batch(rng: np.random.Generator) -> dict:
        index = torch.from_numpy(rng.integers(0, n_train, config.batch_size))
        return {k: v[index] for k, v in train.items()}

    def validate(averaged: DistillationObjective) -> dict:
        return {} if val is None else averaged.validation(val, config.seed)

    def export(averaged: DistillationObjective, step: int, _checkpoint: Path) -> None:
        save_pretrained(averaged.student, out, {**extra, "step": step})

    settings = TrainSettings(
        steps=config.steps, lr=config.lr, weight_decay=config.weight_decay,
        warmup_steps=config.warmup_steps, ema_power=config.ema_power,
        mixed_precision=config.mixed_precision, val_every=config.val_every,
        checkpoint_every=config.checkpoint_every, keep_checkpoints=2, seed=config.seed,
        device=device,
    )
    return run_training(objective, out, identity, settings, sample_batch, export, validate,
                        desc=f"distil {teacher.spec.modality} {teacher_steps}->"
                             f"{config.student_steps} steps", progress=progress)


def _background(model: TactileImagination) -> np.ndarray | None:
    """The background a copy of ``model`` is built with (TacRGB frame; residual TacFF
    mean), in the layout ``TactileImagination`` takes; loaded over by the state dict."""
    if model.spec.modality == "tacrgb" or model.config.force_field_target == "residual":
        return model.background.permute(1, 2, 0).numpy()
    return None
