"""Import ManiFeel's replay buffers: ``tacimag import DIR --format manifeel --out D.zarr``.

ManiFeel (and the TacImag authors' code built on it) stores demonstrations as zarr-2
replay buffers in Diffusion Policy's layout, with its own key names, dtypes and
conventions. The importer reads one and writes a normal tacimag store (the contract of
DESIGN.md), so that ``tacimag info``, ``train-imagination`` and ``train-policy`` take it
unchanged. The mapping (docs/datasets.md has it as a table):

=================================  =============================  ==========================
ManiFeel ``data/<key>``            tacimag ``data/<key>``         conversion
=================================  =============================  ==========================
``wrist``, ``front``, ``side``     ``rgb_wrist`` ...              (N, H, W, 3) float32 in
  (N, 256, 256, 3)                                                [0, 1] -> uint8,
                                                                  round(x * 255)
``left_tactile_camera_taxim``      ``tactile_rgb``                (N, 320, 240, 3) -> uint8,
  (N, 320, 240, 3)                                                transposed to (240, 320)
``tactile_force_field_left``       ``tactile_ff``                 kept as float32; TacSL
  (N, 10, 14, 3)                                                  penalty units, not newtons
``state`` (N, 7)                   ``ee_pos`` = state[:, 0:3]     quaternion (x, y, z, w)
                                   ``ee_quat`` = state[:, 3:7]    -> (w, x, y, z)
``action`` (N, 6)                  ``action``                     unchanged (same meaning)
``meta/episode_ends``              ``meta/episode_ends``          unchanged (cumulative)
=================================  =============================  ==========================

The right finger's keys (``right_tactile_camera_taxim``, ``tactile_force_field_right``)
map the same way. The unsuffixed tacimag keys are the *primary* finger's: the side with
more tactile keys, left on a tie (so the default, left, when both fingers have both).
The other finger's keys get the suffix ``_right`` (as the simulator's ``sensor_side =
"both"`` names them) or ``_left``.

Why a transpose, not a rotation, for the tactile images: ManiFeel's force field is
(10, 14), its long axis along columns, while its TacRGB is stored portrait (320 rows x
240 columns); tacimag's TacRGB is landscape (240 x 320) with the long axis along the
force field's columns. Swapping the two pixel axes puts the image's long axis along the
force field's long axis and reverses neither axis (a 90-degree rotation would reverse
one); it is also its own inverse. The data do not record the camera's orientation on
the pad, so no flip is invented.

The force field is TacSL's penalty model, ``f_n = k_n * depth`` with ``k_n = 1``: it is
not in newtons. Its values are kept, and the store's attribute ``tactile_ff_unit`` says
so (``"tacsl_penalty_kn1"``; the simulator's stores leave it out: newtons). ManiFeel
records at 15 Hz (``control_hz``: 15; the simulator runs at 20 Hz).

Keys other than those above (e.g. ``tactile_depth_right``) are not imported; the store's
attribute ``manifeel["skipped_keys"]`` lists them. Not supported (refused in one line):
a 7-D ``action`` (ManiFeel's 7th entry is a finger target in metres, tacimag's a -1/+1
command), channel-first images, images scaled to [0, 255] as floats.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from tacimag.data.convert import check_store_target, images_to_uint8, write_new_store
from tacimag.data.store import DatasetError, EpisodeStore

__all__ = ["MANIFEEL_HZ", "FORCE_FIELD_UNIT", "import_manifeel"]

MANIFEEL_HZ = 15
FORCE_FIELD_UNIT = "tacsl_penalty_kn1"
CAMERAS = ("wrist", "front", "side")
SIDES = ("left", "right")
# ManiFeel key -> (modality, finger)
TACTILE_KEYS = {
    "left_tactile_camera_taxim": ("tactile_rgb", "left"),
    "right_tactile_camera_taxim": ("tactile_rgb", "right"),
    "tactile_force_field_left": ("tactile_ff", "left"),
    "tactile_force_field_right": ("tactile_ff", "right"),
}
# state = [x, y, z, qx, qy, qz, qw]: columns of (w, x, y, z)
_QUAT_WXYZ_COLUMNS = [6, 3, 4, 5]


def _shape_text(arr: Any) -> str:
    return f"{tuple(int(s) for s in arr.shape)} {np.dtype(arr.dtype)}"


def _check_layout(store: EpisodeStore, path: str) -> dict[str, str]:
    """Check keys, shapes and dtypes; returns {ManiFeel key: tacimag key} of what imports."""
    keys = set(store.keys())
    tactile = [k for k in TACTILE_KEYS if k in keys]
    cameras = [c for c in CAMERAS if c in keys]
    missing = [f"data/{k}" for k in ("state", "action") if k not in keys]
    if not cameras:
        missing.append("a camera (data/wrist, data/front or data/side)")
    if not tactile:
        missing.append("a tactile key (data/left_tactile_camera_taxim, "
                       "data/right_tactile_camera_taxim, data/tactile_force_field_left "
                       "or data/tactile_force_field_right)")
    if missing:
        raise DatasetError(path, f"not a ManiFeel replay buffer: no {', no '.join(missing)}")

    state, action = store.get("state"), store.get("action")
    if state.ndim != 2 or state.shape[1] != 7 or np.dtype(state.dtype).kind != "f":
        raise DatasetError(path, "data/state must be (N, 7) float: x, y, z, qx, qy, qz, qw; "
                                 f"got {_shape_text(state)}")
    if action.ndim == 2 and action.shape[1] == 7:
        raise DatasetError(path, "data/action has 7 columns: ManiFeel's 7th (a finger target "
                                 "in metres) has no tacimag counterpart; only 6-D tasks import")
    if action.ndim != 2 or action.shape[1] != 6 or np.dtype(action.dtype).kind != "f":
        raise DatasetError(path, f"data/action must be (N, 6) float, got {_shape_text(action)}")
    for key in [*cameras, *tactile]:
        arr = store.get(key)
        kind = np.dtype(arr.dtype).kind
        is_ff = TACTILE_KEYS.get(key, ("",))[0] == "tactile_ff"
        ok_dtype = kind == "f" if is_ff else (kind == "f" or np.dtype(arr.dtype) == np.uint8)
        if arr.ndim != 4 or arr.shape[3] != 3 or not ok_dtype:
            want = "float32" if is_ff else "float32 in [0, 1] (or uint8)"
            raise DatasetError(path, f"data/{key} must be (N, H, W, 3) channel-last {want}, "
                                     f"got {_shape_text(arr)}")

    # the primary finger: the one with more tactile keys, left on a tie
    count = {side: sum(TACTILE_KEYS[k][1] == side for k in tactile) for side in SIDES}
    primary = "left" if count["left"] >= count["right"] else "right"
    mapping = {c: f"rgb_{c}" for c in cameras}
    for key in tactile:
        modality, side = TACTILE_KEYS[key]
        mapping[key] = modality if side == primary else f"{modality}_{side}"
    return mapping


def _sensor_attrs(store: EpisodeStore, mapping: dict[str, str]) -> dict[str, Any]:
    sides = sorted({TACTILE_KEYS[k][1] for k in mapping if k in TACTILE_KEYS})
    primary = next(TACTILE_KEYS[k][1] for k, v in mapping.items()
                   if k in TACTILE_KEYS and v in ("tactile_rgb", "tactile_ff"))
    sensor: dict[str, Any] = {
        "model": "TacSL Taxim (ManiFeel)",
        # the simulator's convention: "both" = left unsuffixed, right as *_right
        "side": "both" if sides == ["left", "right"] and primary == "left" else primary,
        "fingers": sides,
    }
    for key, target in mapping.items():
        if target == "tactile_rgb":
            h, w = store.get(key).shape[1:3]
            sensor["tactile_resolution"] = [int(w), int(h)]  # after the transpose
    # no "calibration": the TacRGB background is the data's, not a tacimag calibration
    return sensor


def _episodes(store: EpisodeStore, mapping: dict[str, str], path: str
              ) -> Iterator[tuple[dict[str, np.ndarray], dict[str, Any]]]:
    for i in range(len(store)):
        rows = store.episode_slice(i)
        state = np.asarray(store.get("state")[rows], dtype=np.float32)
        steps = {
            "ee_pos": np.ascontiguousarray(state[:, 0:3]),
            "ee_quat": np.ascontiguousarray(state[:, _QUAT_WXYZ_COLUMNS]),
            "action": np.asarray(store.get("action")[rows], dtype=np.float32),
        }
        for key, target in mapping.items():
            values = store.get(key)[rows]
            what = f"data/{key} (episode {i})"
            if target.startswith("tactile_ff"):
                steps[target] = np.asarray(values, dtype=np.float32)
            elif target.startswith("tactile_rgb"):
                steps[target] = np.ascontiguousarray(
                    images_to_uint8(values, what, path).transpose(0, 2, 1, 3))
            else:
                steps[target] = images_to_uint8(values, what, path)
        yield steps, {"source_episode": i}


def import_manifeel(src: str | os.PathLike[str], out: str | os.PathLike[str],
                    task: str | None = None, camera: str | None = None,
                    overwrite: bool = False, progress: Callable[[int], None] | None = None
                    ) -> EpisodeStore:
    """Import the ManiFeel replay buffer at ``src`` into a new tacimag store at ``out``.

    Args:
        task: the store's task name; default: ``src``'s folder name without ``.zarr``.
        camera: the camera stages 1 and 2 condition on by default (``wrist``, ``front``
            or ``side``; the paper uses front for sorting, wrist otherwise); default:
            the first of wrist, front, side that the data hold.
        overwrite: replace an existing tacimag store at ``out`` (only once the new one
            is complete); anything else at ``out`` is refused.
        progress: called with 1 after each imported episode.
    """
    spath = os.fspath(src)
    check_store_target(out, overwrite)
    store = EpisodeStore.open(spath)
    if store.is_tacimag:
        raise DatasetError(spath, "is a tacimag store already; nothing to import")
    mapping = _check_layout(store, spath)
    cameras = [c for c in CAMERAS if c in mapping]
    if camera is None:
        camera = cameras[0]
    elif camera not in cameras:
        raise ValueError(f"--camera {camera!r}: {spath} has cameras {', '.join(cameras)}")
    if len(store) == 0:
        raise DatasetError(spath, "meta/episode_ends is empty: no episodes to import")
    name = task or Path(spath.rstrip("/")).name.removesuffix(".zarr") or "manifeel"
    skipped = sorted(set(store.keys()) - set(mapping) - {"state", "action"})
    attrs = {
        "task": name,
        "source": "manifeel",
        "source_path": str(Path(spath).resolve()),
        "robot_type": "franka",
        "camera": camera,
        "action_dim": 6,
        "control_hz": MANIFEEL_HZ,
        "tactile_ff_unit": FORCE_FIELD_UNIT,
        "sensor": _sensor_attrs(store, mapping),
        "manifeel": {
            "keys": {k: mapping[k] for k in sorted(mapping)},
            "skipped_keys": skipped,
            "state": "x, y, z, qx, qy, qz, qw -> ee_pos, ee_quat (w, x, y, z)",
            "tactile_rgb": "(H, W) transposed to (W, H): 320 x 240 -> 240 x 320",
            "images": "float in [0, 1] -> uint8 round(x * 255)",
        },
    }
    return write_new_store(out, attrs, _episodes(store, mapping, spath), overwrite=overwrite,
                           progress=progress)
