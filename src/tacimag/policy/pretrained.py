"""Saving and loading a trained policy run.

A run folder (``--out`` of ``train-policy``) holds ``config.json`` (policy
config, spec, tactile configuration, the imagination model it was trained
with and that model's weights hash, the data) and, per kept checkpoint,
``checkpoints/step_<N>/policy.safetensors`` (EMA weights); the newest is also
``policy.safetensors`` at the top. Loading an ``*_imag`` policy loads its
imagination model and refuses one whose weights changed since training.
``config.json`` is sealed and every weights file records the sha256 of its tensors,
both checked at load (``tacimag.models.checkpoint``).
"""

from __future__ import annotations

import re
from pathlib import Path

from tacimag.checksum import file_sha256
from tacimag.imagination.pretrained import load_pretrained as load_imagination
from tacimag.models.checkpoint import (
    CheckpointError,
    load_module_state,
    read_folder_config,
    read_tensors,
    write_folder_config,
    write_tensors,
)
from tacimag.models.training import resolve_device
from tacimag.policy.config import TACTILE_CONFIGS, PolicyConfig
from tacimag.policy.model import DiffusionPolicy, PolicySpec
from tacimag.policy.tactile import ImaginedTactile, RealTactile, TactileSource

KIND = "tacimag.policy"
FORMAT_VERSION = 2  # 2: config.json sealed (version 1 folders load unchecked)


def make_tactile_source(config: PolicyConfig, imagination: str | None) -> TactileSource:
    """The source for ``config.tactile``; ``*_imag`` needs the imagination model folder."""
    if config.source == "none":
        return TactileSource()
    if config.source == "real":
        return RealTactile(config.modality)
    if imagination is None:
        raise ValueError(f"--tactile {config.tactile} needs --imagination MODEL")
    return ImaginedTactile(load_imagination(imagination, modality=config.modality))


def check_real_touch(run_dir: str | Path, tactile: str) -> None:
    """ValueError (one line) unless ``tactile`` imagines its touch: real touch (a
    diagnostic of ``load_policy`` and ``evaluate --real-touch``) replaces an imagination."""
    if TACTILE_CONFIGS.get(tactile, (None, None))[1] != "imagined":
        raise ValueError(f"{run_dir}: real touch replaces an imagination; this run is "
                         f"{tactile!r}, not an *_imag run")


def save_policy(policy: DiffusionPolicy, folder: Path, step: int, extra: dict) -> None:
    write_tensors(dict(policy.state_dict()), folder / "policy.safetensors")
    write_folder_config({"kind": KIND, "format_version": FORMAT_VERSION, "step": step,
                         "config": policy.config.to_dict(), "spec": policy.spec.to_dict(),
                         **extra}, Path(extra["run_dir"]) / "config.json")


def read_policy_config(run_dir: str | Path) -> dict:
    return read_folder_config(run_dir, KIND, FORMAT_VERSION, "policy run")


def run_imagination(run_dir: str | Path, meta: dict) -> Path | None:
    """The imagination model folder an ``*_imag`` run was trained with; None for other runs.

    ``meta`` is :func:`read_policy_config` of ``run_dir``. Refuses (CheckpointError)
    a model that is missing or whose weights changed since the policy was trained.
    """
    tactile = meta.get("config", {}).get("tactile")
    if TACTILE_CONFIGS.get(tactile, (None, None))[1] != "imagined":
        return None
    imagination = meta.get("imagination")
    if not imagination:
        raise CheckpointError(f"{run_dir}: an imagined-tactile policy without its model")
    weights_file = Path(imagination["path"]) / "model.safetensors"
    if not weights_file.is_file():
        raise CheckpointError(f"{run_dir}: its imagination model {imagination['path']} "
                              "is missing")
    if file_sha256(weights_file) != imagination["sha256"]:
        raise CheckpointError(f"{run_dir}: the imagination model at {imagination['path']} "
                              "changed since this policy was trained")
    return Path(imagination["path"])


OLD_CAMERA_ENCODER = re.compile(r"^vision_encoder\.")


def policy_checkpoints(run_dir: str | Path) -> list[Path]:
    """Weights files of the kept checkpoints, oldest first."""
    return sorted(Path(run_dir).glob("checkpoints/step_*/policy.safetensors"))


def load_policy(run_dir: str | Path, weights: str | Path | None = None,
                device: str = "cpu", real_touch: bool = False) -> DiffusionPolicy:
    """Load a policy (newest weights unless ``weights`` names a checkpoint's file) onto
    ``device`` (``cpu``, ``cuda`` or ``auto``: ``models.training.resolve_device``).

    ``real_touch`` (``*_imag`` runs only, a diagnostic): the policy is fed the
    sensor's measured signal where it was trained on its imagination, so that a
    rollout tells what the imagination's errors cost apart from what the policy
    learned. The observations must then carry the tactile key.
    """
    target = resolve_device(device)
    run_dir = Path(run_dir)
    meta = read_policy_config(run_dir)
    try:
        config = PolicyConfig.from_dict(meta["config"])
        spec = PolicySpec.from_dict(meta["spec"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{run_dir}/config.json: malformed ({exc})") from None
    if real_touch:
        check_real_touch(run_dir, config.tactile)
        source = RealTactile(config.modality)
    else:
        imagination = run_imagination(run_dir, meta) if config.source == "imagined" else None
        source = make_tactile_source(config, str(imagination) if imagination else None)
    policy = DiffusionPolicy(config, spec, source)
    path = Path(weights) if weights else run_dir / "policy.safetensors"
    tensors = read_tensors(path)
    # saved when a policy read one camera, through ``vision_encoder``
    tensors = {OLD_CAMERA_ENCODER.sub("camera_encoders.0.", k): v for k, v in tensors.items()}
    load_module_state(policy, tensors, "", str(path))
    return policy.to(target).eval().requires_grad_(False)
