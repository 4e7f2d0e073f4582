"""Checkpoint files: safetensors for tensors, JSON for everything else.

Nothing is ever unpickled. Files are written to a temporary name and moved into
place, so a killed process leaves either the old file or the new one.

Integrity. Every safetensors file written here records, in its header's metadata
(``tacimag_sha256``), the sha256 of its tensors (names, dtypes, shapes and bytes, by
name), and ``read_tensors`` refuses a file whose tensors do not match it: a flipped bit in
the weights never loads. Files without any header metadata were written before this
record existed and load unchecked (a damaged header that loses the record does not parse,
so it cannot pass for one). A model folder's ``config.json`` (format version 2) is sealed
with the sha256 of its canonical JSON (``json_sha256``, see ``tacimag.checksum``), which
``read_folder_config`` checks; version 1 folders, written before the seal, load unchecked.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from tacimag.checksum import JSON_SEAL, seal_problem, sealed
from tacimag.models.errors import CheckpointError
from tacimag.testing_hooks import kill_point

__all__ = ["CheckpointError", "read_json", "write_json", "read_folder_config",
           "write_folder_config", "config_from_dict",
           "read_tensors", "write_tensors", "tensors_sha256", "load_module_state",
           "optimizer_tensors", "load_optimizer", "save_training_state", "prune_checkpoints",
           "latest_training_state"]


def write_json(obj: Any, path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=True)
    os.replace(tmp, path)


def read_json(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such file")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path}: not valid JSON ({exc})") from None


def write_folder_config(meta: dict, path: str | Path) -> None:
    """A model folder's ``config.json``, sealed (see the module docstring)."""
    write_json(sealed(meta), path)


def read_folder_config(folder: str | Path, kind: str, version: int, what: str) -> dict:
    """``folder/config.json`` of a saved ``kind`` (e.g. ``tacimag.policy``), checked.

    Format versions 1 to ``version`` are read; from version 2 on the file must be sealed
    and match its seal. The seal is not part of the returned dict. ``what`` names the thing
    in error messages ("imagination model", ...).
    """
    folder = Path(folder)
    if not folder.exists():
        raise CheckpointError(f"{folder}: no such {what} folder")
    if not folder.is_dir():
        raise CheckpointError(f"{folder}: is a file; expected the folder of a saved {what}")
    meta = read_json(folder / "config.json")
    if meta.get("kind") != kind:
        raise CheckpointError(f"{folder}: not a tacimag {what} (kind={meta.get('kind')!r})")
    found = meta.get("format_version")
    if not isinstance(found, int) or isinstance(found, bool) or not 1 <= found <= version:
        raise CheckpointError(f"{folder}: unsupported format version {found}")
    if found >= 2 or JSON_SEAL in meta:
        problem = seal_problem(meta)
        if problem:
            raise CheckpointError(f"{folder / 'config.json'}: {problem}")
    return {k: v for k, v in meta.items() if k != JSON_SEAL}


def config_from_dict(cls, data: dict, tuple_fields: tuple[str, ...]):
    """A configuration dataclass from its JSON form (lists back to tuples).

    Unknown fields are refused with ValueError.
    """
    from dataclasses import fields

    unknown = set(data) - {f.name for f in fields(cls)}
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s): {sorted(unknown)}")
    values = dict(data)
    for key in tuple_fields:
        if values.get(key) is not None:
            values[key] = tuple(values[key])
    return cls(**values)


# the safetensors header's metadata key for the checksum of the tensors
TENSORS_SHA = "tacimag_sha256"


def tensors_sha256(tensors: dict[str, torch.Tensor]) -> str:
    """sha256 over every tensor's name, dtype, shape and bytes, in name order."""
    digest = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().contiguous().cpu()
        digest.update(f"{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        digest.update(t.reshape(-1).view(torch.uint8).numpy())
    return digest.hexdigest()


def write_tensors(tensors: dict[str, torch.Tensor], path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    flat = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    save_file(flat, tmp, metadata={TENSORS_SHA: tensors_sha256(flat)})
    os.replace(tmp, path)


def read_tensors(path: str | Path) -> dict[str, torch.Tensor]:
    """The tensors of a safetensors file, checked against their recorded sha256."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such file")
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata()
            tensors = {name: f.get_tensor(name) for name in f.keys()}
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: unreadable safetensors file (truncated or corrupt?): "
                              f"{exc}") from None
    if metadata is None:
        return tensors  # written before the checksum was recorded: nothing to check
    recorded = metadata.get(TENSORS_SHA)
    if recorded is None:
        raise CheckpointError(f"{path}: no {TENSORS_SHA} in its header metadata (damaged?)")
    if tensors_sha256(tensors) != recorded:
        raise CheckpointError(f"{path}: the tensors do not match their recorded {TENSORS_SHA} "
                              "(damaged or edited)")
    return tensors


def load_module_state(module: torch.nn.Module, tensors: dict[str, torch.Tensor], prefix: str,
                      where: str) -> None:
    """Load ``prefix``-ed tensors into ``module``, refusing any name or shape mismatch."""
    own = module.state_dict()
    given = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
    missing = sorted(set(own) - set(given))
    unexpected = sorted(set(given) - set(own))
    if missing or unexpected:
        raise CheckpointError(
            f"{where}: weights do not match the model (missing {missing[:3]}, "
            f"unexpected {unexpected[:3]})"
        )
    for name, value in given.items():
        if tuple(own[name].shape) != tuple(value.shape):
            raise CheckpointError(
                f"{where}: weight {name} has shape {tuple(value.shape)}, the model expects "
                f"{tuple(own[name].shape)}"
            )
    module.load_state_dict(given)


def optimizer_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """Split an optimizer's state into flat tensors and a JSON-able remainder."""
    state = optimizer.state_dict()
    tensors, scalars = {}, {}
    for index, entry in state["state"].items():
        for key, value in entry.items():
            if torch.is_tensor(value):
                tensors[f"optim.{index}.{key}"] = value
            else:
                scalars[f"{index}.{key}"] = value
    return tensors, {"param_groups": state["param_groups"], "scalars": scalars}


def load_optimizer(optimizer: torch.optim.Optimizer, tensors: dict[str, torch.Tensor],
                   meta: dict) -> None:
    state: dict[int, dict] = {}
    for name, value in tensors.items():
        if name.startswith("optim."):
            _, index, key = name.split(".", 2)
            state.setdefault(int(index), {})[key] = value
    for name, value in meta["scalars"].items():
        index, key = name.split(".", 1)
        state.setdefault(int(index), {})[key] = value
    optimizer.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


def save_training_state(folder: Path, step: int, tensors: dict[str, torch.Tensor], meta: dict,
                        keep: int = 2, export: Callable[[Path], None] | None = None) -> Path:
    """Write ``folder/checkpoints/step_<N>`` atomically; keep the newest ``keep``.

    Everything goes into a temporary folder first, ``export``'s files (the
    inference weights) included, and one rename puts it in place: a killed
    process leaves the checkpoint whole or absent, never without its weights.
    """
    root = Path(folder) / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"step_{step:08d}"
    tmp = Path(tempfile.mkdtemp(dir=root, prefix=f".step_{step:08d}."))
    write_tensors(tensors, tmp / "state.safetensors")
    write_json({**meta, "step": step}, tmp / "state.json")
    kill_point("checkpoint.write")
    if export is not None:
        export(tmp)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    prune_checkpoints(folder, keep)
    return final


def prune_checkpoints(folder: Path, keep: int) -> None:
    """Remove all but the newest ``keep`` checkpoints and any a killed process left half-written.

    Half-written ones are the temporary ``.step_*`` folders; nothing ever reads them.
    """
    root = Path(folder) / "checkpoints"
    for partial in root.glob(".step_*"):
        shutil.rmtree(partial, ignore_errors=True)
    for old in sorted(root.glob("step_*"))[:-keep]:
        shutil.rmtree(old, ignore_errors=True)


def latest_training_state(folder: Path) -> Path | None:
    candidates = sorted((Path(folder) / "checkpoints").glob("step_*"))
    for candidate in reversed(candidates):
        if (candidate / "state.json").is_file() and (candidate / "state.safetensors").is_file():
            return candidate
    return None
