"""LeRobot dataset v3.0, both ways: ``tacimag export`` and ``tacimag import --format lerobot``.

A LeRobot v3.0 dataset is a folder that LeRobot 0.4's ``LeRobotDataset(repo_id,
root=DIR)`` opens offline::

    meta/info.json                 codebase_version "v3.0", fps, features, paths, totals
    meta/stats.json                per feature: min, max, mean, std, count, q01 ... q99
    meta/tasks.parquet             task strings (pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet
                                   one row per episode: length, where its rows and
                                   videos are (data/*, videos/<key>/*, dataset_from_index,
                                   dataset_to_index, from/to_timestamp), its stats
    data/chunk-XXX/file-YYY.parquet
                                   one row per frame: every non-video feature plus
                                   timestamp, frame_index, episode_index, index, task_index
    videos/<key>/chunk-XXX/file-YYY.mp4   (video features only) episodes back to back
    meta/tacimag.json              tacimag's own: the store's attributes, the episodes'
                                   meta, each key's exact per-step shape and dtype

It is written here with pyarrow alone (LeRobot pins a torch and torchvision that do not
install beside tacimag's CPU torch). How tacimag keys map onto LeRobot features:

* ``rgb_<cam>`` -> ``observation.images.<cam>``: dtype ``image`` (PNG in the parquet
  rows, lossless) or, with ``videos=True``, ``video`` (H.264 mp4, lossy);
* ``tactile_rgb`` (``_right``, ``_left``) -> ``observation.images.tactile_rgb`` (...):
  always ``image``, lossless;
* ``tactile_ff`` (``_right``, ``_left``) -> ``observation.tactile_ff`` (...): float32
  (10, 14, 3), channels [normal, shear_x, shear_y], newtons;
* ``ee_pos ++ ee_quat ++ gripper`` -> ``observation.state`` (names x, y, z, qw, qx, qy,
  qz, gripper; the parts the store has);
* ``action`` -> ``action`` (names dx, dy, dz, rx, ry, rz[, gripper]);
* any other key ``k`` -> ``tacimag.k``, its dtype and shape kept.

Export, then import, gives back every array bit for bit (cameras too, unless exported
as videos) and the same store attributes and episode meta. Importing a LeRobot dataset
that tacimag did not write uses the same table backwards; ``observation.state`` must
then be named as above (a robot's joint angles are not an end-effector pose).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from tacimag.data.convert import check_store_target, write_new_store
from tacimag.data.store import DatasetError, EpisodeStore

__all__ = ["CODEBASE_VERSION", "export_lerobot", "import_lerobot"]

CODEBASE_VERSION = "v3.0"
# LeRobot's defaults: files per chunk folder, and the size at which a file is closed
CHUNKS_SIZE = 1000
DATA_FILE_SIZE_MB = 100
VIDEO_FILE_SIZE_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_FILE = "meta/episodes/chunk-000/file-000.parquet"
TACIMAG_FILE = "meta/tacimag.json"
TACIMAG_FORMAT = 1
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
# the columns LeRobot adds to every frame, in its order
STANDARD_FEATURES = {
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}
STATE_FEATURE, ACTION_FEATURE = "observation.state", "action"
STATE_PARTS = (("ee_pos", ("x", "y", "z")), ("ee_quat", ("qw", "qx", "qy", "qz")),
               ("gripper", ("gripper",)))
ACTION_NAMES = ("dx", "dy", "dz", "rx", "ry", "rz", "gripper")
IMAGE_NAMES = ["height", "width", "channels"]
# the H.264 settings of exported videos: a keyframe every 2 frames keeps random access
# (LeRobot decodes single frames at a timestamp) cheap, as LeRobot's own encoder does
VIDEO_CODEC = "h264"
VIDEO_PIX_FMT = "yuv420p"
VIDEO_CRF = 18
VIDEO_GOP = 2


@dataclass
class _Feature:
    """One LeRobot feature and the tacimag key(s) it holds.

    ``kind``: ``image`` | ``video`` (H x W x 3 uint8 frames), ``scalar`` (shape (1,)),
    ``vector`` (shape (D,)), ``array`` (two or more dimensions). ``parts`` lists
    (tacimag key, number of columns) in the order they are concatenated (several only
    for ``observation.state``).
    """

    name: str
    kind: str
    dtype: str
    shape: tuple[int, ...]
    parts: list[tuple[str, int]]
    names: list[str] | None = None
    info: dict[str, Any] | None = None  # a video's "info" in meta/info.json
    # on import: the per-step shape and dtype meta/tacimag.json recorded for the key
    exact: dict[str, Any] | None = None

    def info_entry(self) -> dict[str, Any]:
        entry: dict[str, Any] = {"dtype": self.dtype, "shape": list(self.shape),
                                 "names": self.names}
        if self.info is not None:
            entry["info"] = self.info
        return entry

    def hf_feature(self) -> dict[str, Any]:
        """The feature as the ``datasets`` library (4.x) describes it in parquet metadata."""
        if self.kind == "image":
            return {"_type": "Image"}
        value = {"dtype": self.dtype, "_type": "Value"}
        if self.kind == "scalar":
            return value
        if self.kind == "vector":
            return {"feature": value, "length": self.shape[0], "_type": "List"}
        return {"shape": list(self.shape), "dtype": self.dtype, "_type": f"Array{len(self.shape)}D"}

    def arrow_type(self) -> pa.DataType:
        if self.kind == "image":
            return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
        value = pa.from_numpy_dtype(np.dtype(self.dtype))
        if self.kind == "scalar":
            return value
        if self.kind == "vector":
            return pa.list_(value, self.shape[0])
        for _ in self.shape:  # datasets' ArrayND storage: nested variable-size lists
            value = pa.list_(value)
        return value


# ---------------------------------------------------------------------------- export


def _vector_kind(shape: tuple[int, ...]) -> str:
    if shape == (1,):
        return "scalar"
    return "vector" if len(shape) == 1 else "array"


def _plan_export(keys: dict[str, dict], videos: bool, path: str) -> list[_Feature]:
    """The LeRobot features of a store with ``keys`` (``EpisodeStore.info()["keys"]``)."""
    features: list[_Feature] = []
    used: set[str] = set()

    def add(feature: _Feature) -> None:
        features.append(feature)
        used.update(key for key, _ in feature.parts)

    for key in sorted(k for k in keys if k.startswith("rgb_")):
        shape = tuple(keys[key]["shape"])
        kind = "video" if videos else "image"
        if videos and (shape[0] % 2 or shape[1] % 2):
            raise DatasetError(path, f"{key} is {shape[0]} x {shape[1]} px: H.264 video needs "
                                     "even sizes; export it without --videos")
        add(_Feature(f"observation.images.{key[4:]}", kind, kind, shape, [(key, 0)],
                     list(IMAGE_NAMES)))
    for key in sorted(keys):  # tactile_rgb, tactile_rgb_right (or _left: a ManiFeel import)
        shape, dtype = tuple(keys[key]["shape"]), keys[key]["dtype"]
        if key.startswith("tactile_rgb") and dtype == "uint8" and len(shape) == 3 \
                and shape[2] == 3:
            add(_Feature(f"observation.images.{key}", "image", "image", shape, [(key, 0)],
                         list(IMAGE_NAMES)))
        elif key.startswith("tactile_ff") and dtype == "float32" and len(shape) == 3:
            add(_Feature(f"observation.{key}", "array", "float32", shape, [(key, 0)],
                         ["rows", "columns", "normal_shear_x_shear_y"]))
    state_parts = [(key, len(names)) for key, names in STATE_PARTS if key in keys]
    if state_parts:
        names = [n for key, names in STATE_PARTS if key in keys for n in names]
        for key, width in state_parts:
            if keys[key]["dtype"] != "float32" or tuple(keys[key]["shape"]) != (width,):
                raise DatasetError(path, f"{key} is {keys[key]['shape']} {keys[key]['dtype']}, "
                                         f"expected ({width},) float32")
        add(_Feature(STATE_FEATURE, _vector_kind((len(names),)), "float32", (len(names),),
                     state_parts, names))
    if "action" in keys:
        width = int(keys["action"]["shape"][0])
        add(_Feature(ACTION_FEATURE, "vector", "float32", (width,), [("action", width)],
                     list(ACTION_NAMES[:width])))
    for key in sorted(set(keys) - used):
        shape = tuple(keys[key]["shape"]) or (1,)
        if len(shape) > 5:
            raise DatasetError(path, f"{key} has {len(shape)} dimensions per step; LeRobot "
                                     "features have at most 5")
        add(_Feature(f"tacimag.{key}", _vector_kind(shape), keys[key]["dtype"], shape,
                     [(key, 0)]))
    return features


def _png(frame: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise DatasetError("", "PNG encoding failed")
    return buf.tobytes()


def _nested_lists(values: np.ndarray) -> pa.Array:
    """(T, d1, ..., dk) -> T nested variable-size lists (the storage of datasets' ArrayND)."""
    arr: pa.Array = pa.array(np.ascontiguousarray(values).reshape(-1))
    for size in reversed(values.shape[1:]):
        n = len(arr) // size
        arr = pa.ListArray.from_arrays(pa.array(np.arange(0, n * size + 1, size, np.int32)), arr)
    return arr


def _column(feature: _Feature, values: np.ndarray) -> pa.Array:
    if feature.kind == "image":
        data = pa.array([_png(f) for f in values], pa.binary())
        return pa.StructArray.from_arrays([data, pa.nulls(len(values), pa.string())],
                                          names=["bytes", "path"])
    flat = values.reshape(len(values), -1)
    if feature.kind == "scalar":
        return pa.array(flat[:, 0])
    if feature.kind == "vector":
        return pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1)), feature.shape[0])
    return _nested_lists(values.reshape(len(values), *feature.shape))


def _feature_values(feature: _Feature, episode: dict[str, np.ndarray]) -> np.ndarray:
    if len(feature.parts) == 1 and feature.kind in ("image", "video", "array"):
        return episode[feature.parts[0][0]]
    rows = len(episode[feature.parts[0][0]])
    return np.concatenate([episode[key].reshape(rows, -1) for key, _ in feature.parts], axis=1)


def _stats(values: np.ndarray, kind: str) -> dict[str, np.ndarray]:
    """LeRobot's per-episode statistics of one feature (float64).

    Images: per channel, scaled to [0, 1], shape (3, 1, 1), over up to ~100 evenly spaced
    frames (as LeRobot samples them); everything else: per entry of the last axis
    (LeRobot flattens the other axes), ``count`` = the frames used.
    """
    if kind in ("image", "video"):
        n = len(values)
        samples = min(n, max(100, min(10_000, int(n**0.75))))
        index = np.unique(np.round(np.linspace(0, n - 1, samples)))
        flat = values[index.astype(np.int64)].reshape(-1, 3).astype(np.float64) / 255.0
        count = len(index)
    else:
        flat = values.reshape(len(values), -1) if values.ndim <= 2 else values.reshape(
            -1, values.shape[-1])
        flat = flat.astype(np.float64)
        count = len(values)
    out = {"min": flat.min(0), "max": flat.max(0), "mean": flat.mean(0), "std": flat.std(0)}
    for name, q in QUANTILES.items():
        out[name] = np.quantile(flat, q, axis=0)
    if kind in ("image", "video"):
        out = {k: v.reshape(3, 1, 1) for k, v in out.items()}
    out["count"] = np.array([count], dtype=np.int64)
    return out


def _aggregate_stats(per_episode: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Dataset statistics from per-episode ones, as LeRobot aggregates them: count-weighted
    mean, the pooled variance, min of mins, max of maxes, count-weighted quantiles."""
    counts = np.array([float(s["count"][0]) for s in per_episode])
    total = counts.sum()
    shape = (-1,) + (1,) * per_episode[0]["mean"].ndim
    w = counts.reshape(shape)
    means = np.stack([s["mean"] for s in per_episode])
    mean = (means * w).sum(0) / total
    variance = ((np.stack([s["std"] for s in per_episode]) ** 2 + (means - mean) ** 2) * w
                ).sum(0) / total
    out = {
        "min": np.min(np.stack([s["min"] for s in per_episode]), 0),
        "max": np.max(np.stack([s["max"] for s in per_episode]), 0),
        "mean": mean,
        "std": np.sqrt(variance),
        "count": np.array([int(total)], dtype=np.int64),
    }
    for name in QUANTILES:
        out[name] = (np.stack([s[name] for s in per_episode]) * w).sum(0) / total
    return out


class _RollingFiles:
    """chunk/file indices of LeRobot's size-limited files: a new file once one holds
    ``limit_mb`` or more, a new chunk folder every ``CHUNKS_SIZE`` files."""

    def __init__(self, limit_mb: int) -> None:
        self.limit = limit_mb * (1 << 20)
        self.chunk = self.file = 0
        self.bytes = 0
        self.frames = 0

    def next_episode(self, started: bool) -> bool:
        """Whether the next episode starts a new file (then the indices have moved on)."""
        if not started or self.bytes < self.limit:
            return not started
        self.file += 1
        if self.file == CHUNKS_SIZE:
            self.chunk, self.file = self.chunk + 1, 0
        self.bytes = self.frames = 0
        return True


class _VideoWriter:
    """One camera's mp4 files: episodes appended frame by frame, files rolled on size."""

    def __init__(self, root: Path, feature: _Feature, fps: int) -> None:
        self.root, self.feature, self.fps = root, feature, fps
        self.files = _RollingFiles(VIDEO_FILE_SIZE_MB)
        self.writer = None
        self.path: Path | None = None

    def _open(self) -> None:
        import imageio.v2 as iio2

        self.path = self.root / VIDEO_PATH.format(video_key=self.feature.name,
                                                  chunk_index=self.files.chunk,
                                                  file_index=self.files.file)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.writer = iio2.get_writer(
            self.path, format="FFMPEG", mode="I", fps=self.fps, codec="libx264",
            pixelformat=VIDEO_PIX_FMT, macro_block_size=2, ffmpeg_log_level="error",
            output_params=["-crf", str(VIDEO_CRF), "-g", str(VIDEO_GOP), "-bf", "0",
                           "-movflags", "+faststart"])

    def add_episode(self, frames: np.ndarray) -> dict[str, Any]:
        started = self.writer is not None
        if started:  # ffmpeg writes the file as it goes (and creates it late)
            self.files.bytes = self.path.stat().st_size if self.path.exists() else 0
        if self.files.next_episode(started):
            self.close()
            self._open()
        first = self.files.frames
        for frame in frames:
            self.writer.append_data(np.ascontiguousarray(frame))
        self.files.frames += len(frames)
        key = f"videos/{self.feature.name}"
        return {f"{key}/chunk_index": self.files.chunk, f"{key}/file_index": self.files.file,
                f"{key}/from_timestamp": first / self.fps,
                f"{key}/to_timestamp": self.files.frames / self.fps}

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def _tasks_table(task: str) -> pa.Table:
    """meta/tasks.parquet as pandas writes ``DataFrame({"task_index": [0]}, index=[task])``:
    the task strings are the (unnamed) index, which LeRobot reads back with pandas."""
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    schema = pa.schema([("task_index", pa.int64()), ("__index_level_0__", pa.string())],
                       metadata={b"pandas": json.dumps(pandas_meta).encode()})
    return pa.table({"task_index": [0], "__index_level_0__": [task]}, schema=schema)


def _json_ready(stats: dict[str, np.ndarray]) -> dict[str, Any]:
    return {k: v.tolist() for k, v in stats.items()}


def _write_json(data: Any, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=4, ensure_ascii=False) + "\n", encoding="utf-8")


def export_lerobot(data: str | os.PathLike[str], out: str | os.PathLike[str],
                   videos: bool = False, progress: Callable[[int], None] | None = None
                   ) -> dict[str, Any]:
    """Write the tacimag store ``data`` as a new LeRobot v3.0 dataset folder ``out``.

    ``out`` must not exist; the dataset is written into a hidden sibling folder and
    renamed to ``out`` when complete. ``videos``: cameras as H.264 mp4 (``video``
    features, lossy) instead of PNG frames. Returns meta/info.json's content.
    """
    spath, out_path = os.fspath(data), Path(out).absolute()
    if os.path.lexists(out_path):
        raise DatasetError(out, "already exists; export writes a new folder")
    store = EpisodeStore.open(spath)
    if len(store) == 0:
        raise DatasetError(spath, "has no episodes to export")
    info_keys = store.info()
    attrs = store.attrs
    user_attrs = {k: attrs[k] for k in info_keys["attrs"]}
    rate = attrs.get("control_hz", 20)  # the simulator's rate where a store has none
    if not isinstance(rate, (int, float)) or rate < 1 or rate != int(rate):
        raise DatasetError(spath, f"control_hz is {rate!r}; LeRobot's fps is a whole number")
    fps = int(rate)
    features = _plan_export(info_keys["keys"], videos, spath)
    task = str(attrs.get("task"))

    out_path.parent.mkdir(parents=True, exist_ok=True)
    staging = out_path.with_name(f".{out_path.name}.exporting-{uuid.uuid4().hex[:8]}")
    try:
        info = _write_dataset(store, staging, features, fps, task, progress)
        meta = {
            "format": TACIMAG_FORMAT,
            "total_episodes": len(store),
            "total_frames": store.n_steps,
            "attrs": user_attrs,
            "episodes_meta": attrs.get("episodes_meta") or [{}] * len(store),
            "keys": {k: {"shape": v["shape"], "dtype": v["dtype"]}
                     for k, v in info_keys["keys"].items()},
        }
        _write_json(meta, staging / TACIMAG_FILE)
        if os.path.lexists(out_path):
            raise DatasetError(out, "appeared while the export ran; not replaced")
        os.rename(staging, out_path)
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
    return info


def _write_dataset(store: EpisodeStore, root: Path, features: list[_Feature], fps: int,
                   task: str, progress: Callable[[int], None] | None) -> dict[str, Any]:
    table_features = [f for f in features if f.kind != "video"]
    fields = [pa.field(f.name, f.arrow_type()) for f in table_features]
    fields += [pa.field(name, pa.from_numpy_dtype(np.dtype(dtype)))
               for name, dtype in STANDARD_FEATURES.items()]
    hf = {f.name: f.hf_feature() for f in table_features}
    hf.update({name: {"dtype": dtype, "_type": "Value"}
               for name, dtype in STANDARD_FEATURES.items()})
    schema = pa.schema(fields, metadata={
        b"huggingface": json.dumps({"info": {"features": hf}}).encode()})

    video_writers = {f.name: _VideoWriter(root, f, fps) for f in features if f.kind == "video"}
    data_files = _RollingFiles(DATA_FILE_SIZE_MB)
    writer: pq.ParquetWriter | None = None
    episode_rows: list[dict[str, Any]] = []
    episode_stats: dict[str, list[dict[str, np.ndarray]]] = {}
    try:
        for i in range(len(store)):
            episode = store.episode(i)
            rows = store.episode_slice(i)
            length = rows.stop - rows.start
            if data_files.next_episode(writer is not None):
                if writer is not None:
                    writer.close()
                path = root / DATA_PATH.format(chunk_index=data_files.chunk,
                                               file_index=data_files.file)
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(path, schema, compression="snappy")
            columns: dict[str, pa.Array] = {}
            stats: dict[str, dict[str, np.ndarray]] = {}
            row: dict[str, Any] = {}
            for feature in features:
                values = _feature_values(feature, episode)
                stats[feature.name] = _stats(values, feature.kind)
                if feature.kind == "video":
                    row.update(video_writers[feature.name].add_episode(values))
                else:
                    columns[feature.name] = _column(feature, values)
            standard = {
                "timestamp": (np.arange(length) / fps).astype(np.float32),
                "frame_index": np.arange(length, dtype=np.int64),
                "episode_index": np.full(length, i, dtype=np.int64),
                "index": np.arange(rows.start, rows.stop, dtype=np.int64),
                "task_index": np.zeros(length, dtype=np.int64),
            }
            for name, values in standard.items():
                columns[name] = pa.array(values)
                stats[name] = _stats(values, "scalar")
            table = pa.Table.from_arrays([columns[f.name] for f in schema], schema=schema)
            writer.write_table(table)
            data_files.bytes += table.nbytes
            row = {
                "episode_index": i, "tasks": [task], "length": length,
                "data/chunk_index": data_files.chunk, "data/file_index": data_files.file,
                "dataset_from_index": rows.start, "dataset_to_index": rows.stop,
                **row,
                "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
            }
            for name, s in stats.items():
                episode_stats.setdefault(name, []).append(s)
                row.update({f"stats/{name}/{k}": v.tolist() for k, v in s.items()})
            episode_rows.append(row)
            if progress:
                progress(1)
    finally:
        if writer is not None:
            writer.close()
        for video in video_writers.values():
            video.close()

    episodes_path = root / EPISODES_FILE
    episodes_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episode_rows), episodes_path, compression="snappy")
    pq.write_table(_tasks_table(task), root / "meta" / "tasks.parquet")
    _write_json({name: _json_ready(_aggregate_stats(s)) for name, s in episode_stats.items()},
                root / "meta" / "stats.json")
    for feature in features:
        if feature.kind == "video":
            h, w = feature.shape[:2]
            feature.info = {"video.height": h, "video.width": w, "video.codec": VIDEO_CODEC,
                            "video.pix_fmt": VIDEO_PIX_FMT, "video.is_depth_map": False,
                            "video.fps": fps, "video.channels": 3, "has_audio": False}
    info_features = {f.name: f.info_entry() for f in features}
    info_features.update({name: {"dtype": dtype, "shape": [1], "names": None}
                          for name, dtype in STANDARD_FEATURES.items()})
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": store.attrs.get("robot_type", "tacimag_parallel_gripper"),
        "total_episodes": len(store),
        "total_frames": store.n_steps,
        "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_SIZE_MB,
        "video_files_size_in_mb": VIDEO_FILE_SIZE_MB,
        "fps": fps,
        "splits": {"train": f"0:{len(store)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if any(f.kind == "video" for f in features) else None,
        "features": info_features,
    }
    _write_json(info, root / "meta" / "info.json")
    return info


# ---------------------------------------------------------------------------- import


@dataclass
class _Source:
    """A LeRobot dataset folder as read from its metadata."""

    root: Path
    info: dict[str, Any]
    episodes: list[dict[str, Any]]  # sorted by episode_index
    tasks: list[str]
    tacimag: dict[str, Any] | None
    features: list[_Feature] = field(default_factory=list)


def _load_json(root: Path, rel: str, required: bool = True) -> Any:
    path = root / rel
    if not path.is_file():
        if required:
            raise DatasetError(root, f"not a LeRobot dataset: {rel} is missing")
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise DatasetError(root, f"{rel} is not valid JSON: {e}") from e


def _read_parquet(root: Path, path: Path) -> pa.Table:
    try:
        return pq.read_table(path)
    except (OSError, pa.ArrowException) as e:
        raise DatasetError(root, f"cannot read {path.relative_to(root)}: {e}") from e


def _load_source(src: str) -> _Source:
    root = Path(src)
    if not root.is_dir():
        raise DatasetError(src, "not a LeRobot dataset folder (no such folder)")
    info = _load_json(root, "meta/info.json")
    if not isinstance(info, dict):
        raise DatasetError(src, "meta/info.json is not a JSON object")
    version = info.get("codebase_version")
    if version != CODEBASE_VERSION:
        raise DatasetError(src, f"codebase_version is {version!r}; tacimag reads LeRobot "
                                f"{CODEBASE_VERSION} (LeRobot's convert_dataset_v21_to_v30 "
                                "converts older ones)")
    missing = [k for k in ("fps", "features", "data_path", "total_episodes", "total_frames")
               if k not in info]
    if missing:
        raise DatasetError(src, f"meta/info.json has no {', '.join(missing)}")
    if not isinstance(info["features"], dict) or not info["features"]:
        raise DatasetError(src, "meta/info.json's features is empty")
    files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not files:
        raise DatasetError(src, "not a LeRobot v3.0 dataset: meta/episodes/ has no parquet file")
    episodes = []
    for path in files:
        episodes += _read_parquet(root, path).to_pylist()
    need = ["episode_index", "length", "data/chunk_index", "data/file_index"]
    for row in episodes:
        lost = [k for k in need if row.get(k) is None]
        if lost:
            raise DatasetError(src, f"meta/episodes rows lack {', '.join(lost)}")
    episodes.sort(key=lambda r: int(r["episode_index"]))
    indices = [int(r["episode_index"]) for r in episodes]
    if indices != list(range(len(episodes))) or len(episodes) != int(info["total_episodes"]):
        raise DatasetError(src, f"meta/episodes lists episodes {indices[:5]}... "
                                f"({len(episodes)}), info.json says {info['total_episodes']}")
    tasks: list[str] = []
    if (root / "meta" / "tasks.parquet").is_file():
        table = _read_parquet(root, root / "meta" / "tasks.parquet")
        strings = [n for n in table.column_names if pa.types.is_string(table.schema.field(n).type)
                   or pa.types.is_large_string(table.schema.field(n).type)]
        if strings:
            tasks = [str(t) for t in table.column(strings[0]).to_pylist()]
    tacimag = _load_json(root, TACIMAG_FILE, required=False)
    if tacimag is not None:
        if not isinstance(tacimag, dict) or tacimag.get("format") != TACIMAG_FORMAT:
            raise DatasetError(src, f"{TACIMAG_FILE} is not tacimag's format {TACIMAG_FORMAT}")
        if (tacimag.get("total_episodes"), tacimag.get("total_frames")) != (
                info["total_episodes"], info["total_frames"]):
            raise DatasetError(src, f"{TACIMAG_FILE} describes {tacimag.get('total_episodes')} "
                                    f"episodes, the dataset has {info['total_episodes']}: it "
                                    f"was edited after the export; delete {TACIMAG_FILE} to "
                                    "import it as a plain LeRobot dataset")
    return _Source(root, info, episodes, tasks, tacimag)


def _plan_import(source: _Source) -> list[_Feature]:
    """The inverse of ``_plan_export`` for the features in meta/info.json."""
    path = str(source.root)
    exact = (source.tacimag or {}).get("keys", {})
    plan: list[_Feature] = []
    for name, spec in source.info["features"].items():
        if name in STANDARD_FEATURES:
            continue
        if not isinstance(spec, dict) or "dtype" not in spec or "shape" not in spec:
            raise DatasetError(path, f"feature {name!r} has no dtype or shape in info.json")
        dtype, shape = str(spec["dtype"]), tuple(int(s) for s in spec["shape"])
        names = spec.get("names")
        if dtype in ("image", "video"):
            cam = name.removeprefix("observation.images.")
            key = cam if cam.startswith("tactile_rgb") else f"rgb_{cam}"
            if len(shape) != 3 or 3 not in (shape[0], shape[2]):
                raise DatasetError(path, f"feature {name!r} has shape {list(shape)}; "
                                         "expected H x W x 3")
            hwc = shape if shape[2] == 3 else (shape[1], shape[2], shape[0])
            if dtype == "video" and not source.info.get("video_path"):
                raise DatasetError(path, "meta/info.json has video features but no video_path")
            plan.append(_Feature(name, dtype, dtype, hwc, [(key, 0)], names))
            continue
        if dtype == "string":
            continue  # text has no place in a tacimag store
        try:
            np.dtype(dtype)
        except TypeError as e:
            raise DatasetError(path, f"feature {name!r} has unknown dtype {dtype!r}") from e
        kind = _vector_kind(shape)
        if name == STATE_FEATURE:
            plan.append(_Feature(name, kind, dtype, shape, _state_parts(names, shape, path),
                                 names))
        elif name == ACTION_FEATURE:
            if len(shape) != 1 or shape[0] not in (6, 7):
                raise DatasetError(path, f"feature 'action' has shape {list(shape)}; tacimag "
                                         "actions are 6-D or 7-D")
            plan.append(_Feature(name, kind, dtype, shape, [("action", shape[0])], names))
        elif name.startswith("observation.tactile_ff"):
            plan.append(_Feature(name, kind, dtype, shape, [(name.removeprefix("observation."),
                                                             0)], names))
        else:
            key = name.removeprefix("tacimag.")
            plan.append(_Feature(name, kind, dtype, shape, [(key, 0)], names))
    for feature in plan:  # the exact per-step shape and dtype the export recorded
        for key, _ in feature.parts:
            if key in exact and feature.name.startswith("tacimag."):
                feature.exact = {"shape": tuple(exact[key]["shape"]),
                                 "dtype": exact[key]["dtype"]}
    if not plan:
        raise DatasetError(path, "meta/info.json has no feature that maps to a tacimag key")
    return plan


def _state_parts(names: Any, shape: tuple[int, ...], path: str) -> list[tuple[str, int]]:
    """Split observation.state by its names: x y z | qw qx qy qz | gripper."""
    if not isinstance(names, list) or len(shape) != 1 or len(names) != shape[0]:
        raise DatasetError(path, f"observation.state has shape {list(shape)} and names "
                                 f"{names!r}; tacimag needs them named")
    parts, at = [], 0
    for key, part in STATE_PARTS:
        if tuple(names[at:at + len(part)]) == part:
            parts.append((key, len(part)))
            at += len(part)
    if at != len(names) or not parts:
        wanted = ", ".join(n for _, part in STATE_PARTS for n in part)
        raise DatasetError(path, f"observation.state is named {names}; tacimag reads an "
                                 f"end-effector pose named {wanted} (the parts it has, in "
                                 "that order)")
    return parts


def _to_numpy(column: pa.ChunkedArray | pa.Array, rows: int, shape: tuple[int, ...],
              what: str, path: str) -> np.ndarray:
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    while True:
        if isinstance(arr.type, pa.ExtensionType):
            arr = arr.storage
        if arr.null_count:
            raise DatasetError(path, f"{what} has missing values")
        if pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type) or \
                pa.types.is_fixed_size_list(arr.type):
            arr = arr.flatten()
        else:
            break
    values = arr.to_numpy(zero_copy_only=False)
    if values.size != rows * math.prod(shape):
        raise DatasetError(path, f"{what} holds {values.size // max(rows, 1)} values per frame, "
                                 f"info.json says shape {list(shape)}")
    return values.reshape(rows, *shape)


def _decode_images(column: pa.ChunkedArray, shape: tuple[int, ...], what: str,
                   path: str) -> np.ndarray:
    arr = column.combine_chunks()
    if not pa.types.is_struct(arr.type) or arr.type.get_field_index("bytes") < 0:
        raise DatasetError(path, f"{what} is not an image column (struct of bytes and path)")
    frames = np.empty((len(arr), *shape), np.uint8)
    for i, data in enumerate(arr.field("bytes").to_pylist()):
        if data is None:
            raise DatasetError(path, f"{what} frame {i} has no embedded image bytes")
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            got = None if image is None else f"{image.shape} {image.dtype}"
            raise DatasetError(path, f"{what} frame {i} is not an 8-bit RGB image ({got})")
        if image.shape != shape:
            raise DatasetError(path, f"{what} frame {i} is {image.shape[:2]}, info.json says "
                                     f"{shape[:2]}")
        frames[i] = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return frames


class _VideoReader:
    """Frames of one mp4, read forward once (episodes lie back to back)."""

    def __init__(self, path: Path, root: Path) -> None:
        import imageio_ffmpeg

        self.path, self.root = path, root
        if not path.is_file():
            raise DatasetError(root, f"{path.relative_to(root)} is missing")
        self.frames = imageio_ffmpeg.read_frames(str(path), pix_fmt="rgb24")
        meta = next(self.frames)
        self.width, self.height = meta["size"]
        self.position = 0

    def read(self, start: int, count: int) -> np.ndarray:
        out = np.empty((count, self.height, self.width, 3), np.uint8)
        try:
            while self.position < start:
                next(self.frames)
                self.position += 1
            for i in range(count):
                out[i] = np.frombuffer(next(self.frames), np.uint8).reshape(out.shape[1:])
                self.position += 1
        except StopIteration:
            raise DatasetError(self.root, f"{self.path.relative_to(self.root)} ends at frame "
                                          f"{self.position}; frames {start}..{start + count - 1}"
                                          " are needed") from None
        return out

    def close(self) -> None:
        self.frames.close()


def _import_episodes(source: _Source) -> Iterator[tuple[dict[str, np.ndarray], dict[str, Any]]]:
    root, info, path = source.root, source.info, str(source.root)
    fps = float(info["fps"])
    metas = (source.tacimag or {}).get("episodes_meta") or [{}] * len(source.episodes)
    readers: dict[tuple[str, int, int], _VideoReader] = {}
    table, table_at = None, None
    try:
        for ep in source.episodes:
            e, length = int(ep["episode_index"]), int(ep["length"])
            at = (int(ep["data/chunk_index"]), int(ep["data/file_index"]))
            if at != table_at:
                file = root / info["data_path"].format(chunk_index=at[0], file_index=at[1])
                if not file.is_file():
                    raise DatasetError(path, f"{file.relative_to(root)} is missing")
                table, table_at = _read_parquet(root, file), at
            if "episode_index" not in table.column_names:
                raise DatasetError(path, "data files have no episode_index column")
            rows = table.filter(pc.equal(table.column("episode_index"), e))
            if "frame_index" in rows.column_names:
                rows = rows.take(pc.sort_indices(rows.column("frame_index")))
            if rows.num_rows != length:
                raise DatasetError(path, f"episode {e} has {rows.num_rows} rows in its data file,"
                                         f" meta/episodes says {length}")
            steps: dict[str, np.ndarray] = {}
            for feature in source.features:
                what = f"feature {feature.name!r} (episode {e})"
                if feature.kind == "video":
                    key = f"videos/{feature.name}"
                    lost = [f"{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp")
                            if ep.get(f"{key}/{c}") is None]
                    if lost:
                        raise DatasetError(path, f"meta/episodes has no {', '.join(lost)} for "
                                                 f"episode {e}")
                    where = (feature.name, int(ep[f"{key}/chunk_index"]),
                             int(ep[f"{key}/file_index"]))
                    if where not in readers:
                        for old in [k for k in readers if k[0] == feature.name]:
                            readers.pop(old).close()
                        video = root / info["video_path"].format(
                            video_key=feature.name, chunk_index=where[1], file_index=where[2])
                        readers[where] = _VideoReader(video, root)
                    start = int(round(float(ep[f"{key}/from_timestamp"]) * fps))
                    values = readers[where].read(start, length)
                    if values.shape[1:] != feature.shape:
                        raise DatasetError(path, f"{what}: video frames are "
                                                 f"{values.shape[1:3]}, info.json says "
                                                 f"{feature.shape[:2]}")
                    steps[feature.parts[0][0]] = values
                    continue
                if feature.name not in rows.column_names:
                    raise DatasetError(path, f"data files have no column {feature.name!r}")
                column = rows.column(feature.name)
                if feature.kind == "image":
                    steps[feature.parts[0][0]] = _decode_images(column, feature.shape, what,
                                                                path)
                    continue
                values = _to_numpy(column, length, feature.shape, what, path)
                if len(feature.parts) > 1 or feature.name in (STATE_FEATURE, ACTION_FEATURE):
                    at_col = 0
                    for key, width in feature.parts:
                        part = values.reshape(length, -1)[:, at_col:at_col + width]
                        steps[key] = np.ascontiguousarray(part, dtype=np.float32)
                        at_col += width
                elif feature.name.startswith("observation.tactile_ff"):
                    steps[feature.parts[0][0]] = np.ascontiguousarray(values, np.float32)
                else:
                    exact = feature.exact or {}
                    shape = tuple(exact.get("shape", feature.shape))
                    dtype = np.dtype(exact.get("dtype", feature.dtype))
                    steps[feature.parts[0][0]] = np.ascontiguousarray(
                        values.reshape(length, *shape).astype(dtype, copy=False))
            yield steps, metas[e] if e < len(metas) else {}
    finally:
        for reader in readers.values():
            reader.close()


def import_lerobot(src: str | os.PathLike[str], out: str | os.PathLike[str],
                   task: str | None = None, camera: str | None = None,
                   overwrite: bool = False, progress: Callable[[int], None] | None = None
                   ) -> EpisodeStore:
    """Import the LeRobot v3.0 dataset folder ``src`` into a new tacimag store at ``out``.

    A dataset tacimag exported comes back with its store attributes and episode meta
    (meta/tacimag.json). Any other gets ``source: "lerobot"``, ``control_hz`` = its fps,
    ``action_dim`` from ``action``, and ``task``: ``task``, else its first task string.
    ``camera``: the camera (``rgb_<camera>``) training conditions on by default.
    """
    spath = os.fspath(src)
    check_store_target(out, overwrite)
    source = _load_source(spath)
    source.features = _plan_import(source)
    keys = [key for f in source.features for key, _ in f.parts]
    cameras = [k[4:] for k in keys if k.startswith("rgb_")]
    if camera is not None and camera not in cameras:
        raise ValueError(f"--camera {camera!r}: {spath} has cameras "
                         f"{', '.join(cameras) or '(none)'}")
    if source.tacimag is not None:
        attrs = dict(source.tacimag.get("attrs") or {})
    else:
        action = next((f for f in source.features if f.name == ACTION_FEATURE), None)
        attrs = {
            "source": "lerobot",
            "source_path": str(Path(spath).resolve()),
            "robot_type": source.info.get("robot_type"),
            "control_hz": source.info["fps"],
            "lerobot": {"codebase_version": CODEBASE_VERSION, "tasks": source.tasks},
        }
        if action is not None:
            attrs["action_dim"] = int(action.shape[0])
        if cameras:
            attrs["camera"] = cameras[0]
    attrs["task"] = task or attrs.get("task") or (source.tasks[0] if source.tasks else "lerobot")
    if camera is not None:
        attrs["camera"] = camera
    return write_new_store(out, attrs, _import_episodes(source), overwrite=overwrite,
                           progress=progress)
