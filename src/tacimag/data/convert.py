"""What the importers share: writing a new tacimag store without losing an old one.

An import writes its store into a hidden sibling folder (``.<name>.importing-<id>``)
and moves it into place only once every episode is committed, so a failed or killed
import leaves nothing at ``out`` and never half a store. With ``overwrite`` an existing
*tacimag* store at ``out`` is replaced only then (moved aside, the new one moved in,
the old one deleted); anything else at ``out`` is refused before any work starts.
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from tacimag.data.store import DatasetError, EpisodeStore, _is_tacimag_dir

__all__ = ["check_store_target", "write_new_store", "images_to_uint8"]


def check_store_target(out: str | os.PathLike[str], overwrite: bool) -> None:
    """Refuse ``out`` (DatasetError, one line) unless a store may be written there."""
    path = Path(out)
    if not os.path.lexists(path):
        return
    if not overwrite:
        raise DatasetError(out, "already exists; pass --overwrite to replace it")
    if path.is_symlink() or not _is_tacimag_dir(path):
        raise DatasetError(out, "refusing to overwrite: it is not a tacimag store")


def _move_into_place(new: Path, out: Path, overwrite: bool) -> None:
    if not os.path.lexists(out):
        os.rename(new, out)
        return
    check_store_target(out, overwrite)  # still a tacimag store, still allowed
    old = out.with_name(f".{out.name}.replaced-{uuid.uuid4().hex[:8]}")
    os.rename(out, old)
    os.rename(new, out)
    shutil.rmtree(old)


def write_new_store(
    out: str | os.PathLike[str],
    attrs: Mapping[str, Any],
    episodes: Iterable[tuple[Mapping[str, np.ndarray], Mapping[str, Any]]],
    overwrite: bool = False,
    progress: Callable[[int], None] | None = None,
) -> EpisodeStore:
    """Write ``episodes`` ((steps, meta) pairs, as ``EpisodeStore.add_episode`` takes them)
    into a new store at ``out`` with the store attributes ``attrs``; returns it, opened.

    Nothing is at ``out`` (or the old store is still there) until every episode is in.
    """
    out_path = Path(out).absolute()
    check_store_target(out_path, overwrite)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    staging = out_path.with_name(f".{out_path.name}.importing-{uuid.uuid4().hex[:8]}")
    try:
        store = EpisodeStore.create(staging, attrs)
        for steps, meta in episodes:
            store.add_episode(steps, meta)
            if progress:
                progress(1)
        if len(store) == 0:
            raise DatasetError(out, "the source holds no episodes")
        _move_into_place(staging, out_path, overwrite)
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
    return EpisodeStore.open(out)


def images_to_uint8(images: np.ndarray, what: str, path: str) -> np.ndarray:
    """Images as uint8: uint8 unchanged; float in [0, 1] -> round(x * 255).

    Floats are rounded half to even (``np.rint``), so a value k / 255 maps back to k
    exactly. Values outside [0, 1] by more than 1e-3, or not finite, are refused: an
    image scaled to [0, 255] or holding NaNs is not silently clipped.
    """
    if images.dtype == np.uint8:
        return np.ascontiguousarray(images)
    if images.dtype.kind != "f":
        raise DatasetError(path, f"{what} is {images.dtype}; expected float in [0, 1] or uint8")
    if images.size:
        low, high = float(np.min(images)), float(np.max(images))
        if not (np.isfinite(low) and np.isfinite(high)):
            raise DatasetError(path, f"{what} holds values that are not finite")
        if low < -1e-3 or high > 1.0 + 1e-3:
            raise DatasetError(
                path, f"{what} holds values in [{low:.4g}, {high:.4g}]; expected [0, 1]"
            )
    return np.rint(np.clip(images, 0.0, 1.0) * 255.0).astype(np.uint8)
