"""Saving and loading a trained imagination model: ``config.json`` + ``model.safetensors``.

The folder a training run writes (``--out``) is the model: ``config.json``
holds the configuration, the dataset spec (keys, shapes, normalisation) and
where the data came from; ``model.safetensors`` holds the EMA weights used for
inference. Nothing is unpickled. ``config.json`` is sealed with the sha256 of its
canonical JSON and the weights file records the sha256 of its tensors; loading checks
both (``tacimag.models.checkpoint``), so an edited normalisation range or a flipped bit
in a weight is refused, never loaded.
"""

from __future__ import annotations

from pathlib import Path

import torch

from tacimag.imagination.config import ImaginationConfig
from tacimag.imagination.model import ImaginationSpec, TactileImagination
from tacimag.models.checkpoint import (
    CheckpointError,
    load_module_state,
    read_folder_config,
    read_tensors,
    write_folder_config,
    write_tensors,
)

KIND = "tacimag.imagination"
FORMAT_VERSION = 2  # 2: config.json sealed (version 1 folders load unchecked)


def check_model_folder(path: str | Path, label: str = "") -> None:
    """``path`` is an existing folder holding an imagination model (CheckpointError if not)."""
    folder = Path(path)
    if not folder.exists():
        raise CheckpointError(f"{label}{path}: no such folder")
    if not folder.is_dir():
        raise CheckpointError(f"{label}{path}: is a file, not an imagination model "
                              "folder (the --out of train-imagination)")
    if not (folder / "model.safetensors").is_file():
        raise CheckpointError(f"{label}{path}: holds no model.safetensors, so it is not "
                              "an imagination model folder (the --out of train-imagination)")


def save_pretrained(model: TactileImagination, folder: str | Path, extra: dict) -> None:
    folder = Path(folder)
    write_tensors(dict(model.state_dict()), folder / "model.safetensors")
    write_folder_config({"kind": KIND, "format_version": FORMAT_VERSION,
                         "config": model.config.to_dict(), "spec": model.spec.to_dict(),
                         **extra}, folder / "config.json")


def read_model_config(folder: str | Path) -> dict:
    return read_folder_config(folder, KIND, FORMAT_VERSION, "imagination model")


def load_pretrained(folder: str | Path, modality: str | None = None,
                    device: str | torch.device = "cpu") -> TactileImagination:
    """Load an imagination model for inference (eval mode, frozen).

    Raises CheckpointError for a missing, foreign, truncated or mismatched
    checkpoint, or one of another ``modality`` than asked for.
    """
    folder = Path(folder)
    meta = read_model_config(folder)
    try:
        config = ImaginationConfig.from_dict(meta["config"])
        spec = ImaginationSpec.from_dict(meta["spec"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{folder}/config.json: malformed ({exc})") from None
    if modality is not None and spec.modality != modality:
        raise CheckpointError(
            f"{folder}: an imagination model for {spec.modality}, but {modality} was asked for"
        )
    tensors = read_tensors(folder / "model.safetensors")
    background = None
    if spec.modality == "tacrgb":
        if "background" not in tensors:
            raise CheckpointError(f"{folder}/model.safetensors: no background frame")
        # the stored buffer is already at the internal resolution
        background = tensors["background"].permute(1, 2, 0).numpy()
    model = TactileImagination(config, spec, background=background)
    load_module_state(model, tensors, "", str(folder / "model.safetensors"))
    return model.to(device).eval().requires_grad_(False)
