"""``tacimag view``: one episode on rerun's timeline, with its touch.

An episode of a dataset (or of the dataset a policy run or an imagination
model was trained on) goes into one rerun recording: every step at sequence
``step`` and at ``time`` (seconds, from the store's ``control_hz``; absent
when a store does not record its rate). Entities::

    camera/front, camera/wrist      Image       the cameras (uint8 RGB)
    tactile/rgb                     Image       TacRGB (uint8 RGB)
    tactile/ff/normal               DepthImage  TacFF normal force [N], one pixel per
                                                taxel (10 x 14), inferno, 0 .. the episode's
                                                largest normal force
    tactile/ff/shear                Arrows2D    TacFF shear, one arrow per loaded taxel from
                                                its centre; a shear of the episode's largest
                                                normal force is 2 taxels long, clipped at 3
                                                (as in ``tacimag render``)
    tactile_right/...               the same for a second finger's sensor, if any
    imagined/rgb, imagined/ff/...   an imagination model's tactile, the same way
    force/real, force/imagined      Scalars     net TacFF force [N]: normal, shear x, shear y
    proprio/ee_pos [m], proprio/ee_quat (w, x, y, z), proprio/gripper [m]   Scalars
    action                          Scalars     the expert's action, [-1, 1]

Real and imagined force fields share one scale. A blueprint lays the images
out in a row above the time series. Where there is a display the viewer is
spawned; otherwise, or with ``save``, the recording goes to an ``.rrd`` file
(``rerun FILE.rrd`` opens it), written under a temporary name and moved into
place, so an existing file is never lost half-way.

``rerun-sdk`` is the optional extra ``view`` (``pip install tacimag[view]``).
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tacimag.evaluation.video import ARROW_COLOR, COLORMAP, episode_force_scale, shear_arrows

APPLICATION_ID = "tacimag"

#: Radius of a shear arrow, in taxels.
ARROW_RADIUS = 0.06
#: Shorter arrows (in taxels) are left out: their heads would cover the taxel as dots.
MIN_ARROW_TAXELS = 0.15

# dataset key -> entity path of an image or a force field
_CAMERAS = {"rgb_front": "camera/front", "rgb_wrist": "camera/wrist"}
_TACTILE = {"tactile_rgb": "tactile/rgb", "tactile_ff": "tactile/ff",
            "tactile_rgb_right": "tactile_right/rgb", "tactile_ff_right": "tactile_right/ff"}
_IMAGINED = {"tactile_rgb": "imagined/rgb", "tactile_ff": "imagined/ff"}
# dataset key -> (entity path, names of its components)
_SERIES = {
    "ee_pos": ("proprio/ee_pos", ["x (m)", "y (m)", "z (m)"]),
    "ee_quat": ("proprio/ee_quat", ["w", "x", "y", "z"]),
    "ee_target_pos": ("proprio/ee_target_pos", ["x (m)", "y (m)", "z (m)"]),
    "gripper": ("proprio/gripper", ["opening (m)"]),
    "action": ("action", ["dx", "dy", "dz", "rx", "ry", "rz", "gripper"]),
}
_FORCE_NAMES = ["normal (N)", "shear x (N)", "shear y (N)"]


@dataclass(frozen=True)
class ViewSource:
    """What ``tacimag view PATH`` shows: a dataset, and optionally an imagination model.

    ``run`` is the policy run or imagination model folder PATH named, if it
    was one; ``notes`` say where the dataset and the model came from.
    """

    data: Path
    imagination: Path | None = None
    run: Path | None = None
    notes: list[str] = field(default_factory=list)


def resolve_source(path: str | os.PathLike, imagination: str | os.PathLike | None = None
                   ) -> ViewSource:
    """The dataset and imagination model that ``tacimag view PATH`` shows.

    PATH is a dataset (a zarr store), a policy run (``train-policy --out``: its
    dataset; an ``*_imag`` run also brings the imagination model it was trained
    with, checked unchanged) or an imagination model (``train-imagination
    --out``: its dataset and itself). An ``imagination`` given wins over the
    run's. A run's evaluation (``eval.json``, rollout videos) records outcomes
    and composed frames, no observation arrays, so it is not shown.
    """
    from tacimag.data.store import DatasetError
    from tacimag.models.checkpoint import CheckpointError, read_json

    folder = Path(path)
    chosen = Path(imagination) if imagination is not None else None
    if not os.path.lexists(folder):
        raise DatasetError(os.fspath(path), "no such dataset or run folder")
    config = folder / "config.json"
    if not (folder.is_dir() and config.is_file()):
        return ViewSource(data=folder, imagination=chosen)
    kind = read_json(config).get("kind")
    if kind == "tacimag.policy":
        from tacimag.policy.pretrained import read_policy_config, run_imagination

        meta = read_policy_config(folder)
        notes = [f"policy run {folder} ({meta.get('tactile')})"]
        if chosen is None:
            chosen = run_imagination(folder, meta)
            if chosen is not None:
                notes.append(f"imagined tactile from the run's model {chosen}")
    elif kind == "tacimag.imagination":
        from tacimag.imagination.pretrained import read_model_config

        meta = read_model_config(folder)
        notes = [f"imagination model {folder}"]
        chosen = chosen if chosen is not None else folder
    else:
        raise CheckpointError(f"{folder}: neither a dataset, a policy run nor an imagination "
                              f"model (config.json kind={kind!r})")
    try:
        data = Path(meta["data"]["path"])
    except (KeyError, TypeError):
        raise CheckpointError(f"{config}: names no dataset") from None
    if not data.exists():
        raise DatasetError(str(data), f"the dataset of {folder} is missing")
    notes.append(f"its dataset {data}")
    return ViewSource(data=data, imagination=chosen, run=folder, notes=notes)


def has_display() -> bool:
    """Whether a viewer window can open here (macOS and Windows: yes; else DISPLAY/WAYLAND)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def viewer_executable() -> str | None:
    """The ``rerun`` command installed beside this Python (rerun-sdk's viewer), so that
    ``.venv/bin/tacimag`` finds it without an activated environment; None: search PATH."""
    name = "rerun.exe" if sys.platform == "win32" else "rerun"
    found = Path(sys.executable).parent / name
    return str(found) if found.is_file() else None


def default_save_path(data: str | os.PathLike, episode: int) -> Path:
    """``<dataset name>_episode<N>.rrd`` in the working folder."""
    return Path(f"{Path(data).stem}_episode{episode}.rrd")


def check_save_path(path: str | os.PathLike, overwrite: bool) -> Path:
    """An ``.rrd`` file path that may be written (ValueError / FileExistsError if not)."""
    out = Path(path)
    if out.suffix != ".rrd":
        raise ValueError(f"--save {path}: a rerun recording is a .rrd file")
    if out.is_dir():
        raise FileExistsError(f"{out} is a folder; cannot write a recording there")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} already exists; pass --overwrite to replace it, "
                              "or --save another name")
    return out


def _import_rerun():
    try:
        import rerun
    except ImportError:
        raise RuntimeError("tacimag view needs rerun-sdk: pip install 'tacimag[view]'") from None
    return rerun


def _episode_length(episode: Mapping[str, np.ndarray]) -> int:
    lengths = {k: len(v) for k, v in episode.items()}
    if not lengths or len(set(lengths.values())) != 1:
        raise ValueError(f"episode arrays differ in length T: {lengths}")
    return next(iter(lengths.values()))


def _log_force_field(rec, rr, entity: str, ff: np.ndarray, scale: float) -> None:
    """One TacFF ``(rows, cols, 3)`` [N]: normal as a colormapped depth image, shear arrows."""
    ff = np.nan_to_num(np.asarray(ff, np.float32))
    normal = np.clip(ff[..., 0], 0.0, None)
    rec.log(f"{entity}/normal", rr.DepthImage(normal, meter=1.0, colormap=COLORMAP,
                                              depth_range=(0.0, scale),
                                              magnification_filter="Nearest"))
    rows, cols, vectors = shear_arrows(ff, scale, min_length=MIN_ARROW_TAXELS)
    # image coordinates: pixel (c, r) covers [c, c+1] x [r, r+1]
    origins = np.stack([cols + 0.5, rows + 0.5], axis=1).astype(np.float32)
    # an empty batch clears the previous step's arrows
    rec.log(f"{entity}/shear", rr.Arrows2D(origins=origins, vectors=vectors, colors=ARROW_COLOR,
                                           radii=ARROW_RADIUS))


def _net_force(ff: np.ndarray) -> np.ndarray:
    """``(T, rows, cols, 3)`` -> ``(T, 3)``: summed normal, shear x, shear y [N]."""
    return np.nan_to_num(np.asarray(ff, np.float64)).sum(axis=(1, 2))


@dataclass(frozen=True)
class EpisodeLayout:
    """An episode sorted into rerun entities (see the module docstring).

    ``images``: entity -> ``(T, ...)`` images or force fields (paths ending in
    ``/ff``); ``series``: entity -> (``(T, d)`` values, their names);
    ``scale``: the force [N] at the top of every force field's colormap.
    """

    steps: int
    images: dict[str, np.ndarray]
    series: dict[str, tuple[np.ndarray, list[str]]]
    scale: float

    @property
    def entities(self) -> list[str]:
        """Every entity path logged, force fields as their ``normal`` and ``shear``."""
        out = [p for p in self.images if not p.endswith("/ff")]
        out += [f"{p}/{part}" for p in self.images if p.endswith("/ff")
                for part in ("normal", "shear")]
        return sorted(out + list(self.series))


def layout_episode(episode: Mapping[str, np.ndarray],
                   imagined: Mapping[str, np.ndarray] | None = None) -> EpisodeLayout:
    """Sort an episode (dataset keys, leading axis ``T``) and its imagined tactile
    (``tactile_ff`` / ``tactile_rgb`` -> ``(T, ...)``) into entities; other keys are
    left out. Real and imagined force fields share one scale."""
    imagined = {k: np.asarray(v) for k, v in (imagined or {}).items()}
    known = {**_CAMERAS, **_TACTILE, **_SERIES}
    arrays = {k: np.asarray(v) for k, v in episode.items() if k in known}
    steps = _episode_length({**arrays, **{f"imagined {k}": v for k, v in imagined.items()}})
    fields = [arrays[k] for k in ("tactile_ff", "tactile_ff_right") if k in arrays]
    fields += [v for k, v in imagined.items() if k == "tactile_ff"]
    images = {**{_CAMERAS[k]: v for k, v in arrays.items() if k in _CAMERAS},
              **{_TACTILE[k]: v for k, v in arrays.items() if k in _TACTILE},
              **{_IMAGINED[k]: v for k, v in imagined.items()}}
    series = {}
    for key, (path, names) in _SERIES.items():
        if key in arrays:
            values = arrays[key].astype(np.float64).reshape(steps, -1)
            series[path] = (values, names[: values.shape[1]])
    if "tactile_ff" in arrays:
        series["force/real"] = (_net_force(arrays["tactile_ff"]), _FORCE_NAMES)
    if "tactile_ff" in imagined:
        series["force/imagined"] = (_net_force(imagined["tactile_ff"]), _FORCE_NAMES)
    return EpisodeLayout(steps=steps, images=images, series=series,
                         scale=episode_force_scale(fields))


def log_episode(rec, layout: EpisodeLayout, control_hz: float | None = None) -> None:
    """Log an episode into the rerun ``RecordingStream`` ``rec``: the series as columns,
    the images step by step, on the ``step`` timeline (and ``time`` [s] at
    ``control_hz``)."""
    rr = _import_rerun()
    steps = np.arange(layout.steps)
    indexes = [rr.TimeColumn("step", sequence=steps)]
    if control_hz:
        indexes.append(rr.TimeColumn("time", duration=steps / float(control_hz)))
    for path, (values, names) in layout.series.items():
        rec.log(path, rr.SeriesLines(names=names), static=True)
        rec.send_columns(path, indexes=indexes, columns=rr.Scalars.columns(scalars=values))
    for t in range(layout.steps):
        rec.set_time("step", sequence=t)
        if control_hz:
            rec.set_time("time", duration=t / float(control_hz))
        for path, values in layout.images.items():
            if path.endswith("/ff"):
                _log_force_field(rec, rr, path, values[t], layout.scale)
            else:
                rec.log(path, rr.Image(values[t]))


def blueprint(layout: EpisodeLayout):
    """The images in a row (real beside imagined), the time series and the description in a
    row below."""
    import rerun.blueprint as rrb

    order = ["camera/front", "camera/wrist", "tactile/rgb", "imagined/rgb", "tactile/ff",
             "imagined/ff", "tactile_right/rgb", "tactile_right/ff"]
    images = [rrb.Spatial2DView(origin=p, name=p) for p in order if p in layout.images]
    plots = [rrb.TimeSeriesView(origin=p, name=p) for p in
             ("proprio/ee_pos", "proprio/ee_quat", "proprio/gripper", "action")
             if p in layout.series]
    if any(p.startswith("force/") for p in layout.series):
        plots.append(rrb.TimeSeriesView(origin="force", name="net force (N)"))
    plots.append(rrb.TextDocumentView(origin="about", name="about"))
    rows = [rrb.Horizontal(*views) for views in (images, plots) if views]
    return rrb.Blueprint(rrb.Vertical(*rows, row_shares=[3, 2][: len(rows)]),
                         collapse_panels=False)


def _about(source: ViewSource, store, episode_index: int, control_hz) -> str:
    """The recording's description (markdown)."""
    lines = [f"# {Path(source.data).name}, episode {episode_index}", "",
             f"- dataset: `{source.data}` ({len(store)} episodes), task "
             f"`{store.attrs.get('task', 'unknown')}`",
             f"- control rate: {control_hz} Hz" if control_hz else
             "- the store records no control rate: the `step` timeline only"]
    lines += [f"- {note}" for note in source.notes]
    if source.imagination is not None:
        lines.append(f"- imagined tactile: `{source.imagination}` (one DDIM sample per step)")
    lines += ["", "TacFF: normal force [N] as the colour (inferno, the depth value is the "
              "force in newtons), shear as cyan arrows (a shear of the episode's largest "
              "normal force is 2 taxels long); real and imagined share one scale."]
    return "\n".join(lines)


@dataclass(frozen=True)
class ViewResult:
    """What :func:`view_episode` did: the file it wrote (None: a viewer was spawned)."""

    saved: Path | None
    entities: list[str]
    steps: int


def view_episode(source: ViewSource, episode_index: int, save: str | os.PathLike | None = None,
                 overwrite: bool = False, spawn: bool | None = None) -> ViewResult:
    """Show episode ``episode_index`` of ``source`` in rerun.

    ``spawn`` None: spawn a viewer where :func:`has_display`, else save. Without
    ``save`` a saved recording goes to :func:`default_save_path`. Refuses bad
    input before it writes or spawns anything: a missing dataset, an episode
    out of range, a model the dataset does not fit (its keys or shapes), an
    existing file without ``overwrite``.
    """
    from tacimag.cli import check_episode_index
    from tacimag.data.store import EpisodeStore

    rr = _import_rerun()
    store = EpisodeStore.open(source.data)
    check_episode_index(store, episode_index)
    spawn = has_display() if spawn is None else spawn
    out = None
    if save is not None or not spawn:
        out = check_save_path(save if save is not None else
                              default_save_path(source.data, episode_index), overwrite)
    episode = store.episode(episode_index)
    imagined = {}
    if source.imagination is not None:
        from tacimag.evaluation.fidelity import imagine_episode

        key, values = imagine_episode(source.imagination, store, episode)
        imagined[key] = values
    layout = layout_episode(episode, imagined)
    control_hz = store.attrs.get("control_hz")
    rec = rr.RecordingStream(APPLICATION_ID,
                             recording_id=f"{Path(source.data).stem}-episode{episode_index}")
    rec.set_log_time_enabled(False)  # wall-clock time would make reruns differ

    def record() -> None:
        rec.log("about", rr.TextDocument(_about(source, store, episode_index, control_hz),
                                         media_type=rr.MediaType.MARKDOWN), static=True)
        log_episode(rec, layout, control_hz)
        rec.flush()

    result = ViewResult(saved=out, entities=layout.entities + ["about"], steps=layout.steps)
    if out is None:
        rr.spawn(recording=rec, default_blueprint=blueprint(layout),
                 executable_path=viewer_executable())
        record()
        return result
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{out.stem}.", suffix=".partial.rrd", dir=out.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        rec.save(tmp, default_blueprint=blueprint(layout))
        record()
        rec.disconnect()  # closes the file, with its footer
        check_save_path(out, overwrite)  # re-check: imagining and logging take a while
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's file is private; a saved one is not
        os.replace(tmp, out)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    return result
