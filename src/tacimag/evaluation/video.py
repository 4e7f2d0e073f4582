"""Render episodes (cameras, tactile image, tactile force field) to videos.

A *step* is a dict of numpy arrays holding a subset of::

    rgb_front, rgb_wrist   (H, W, 3) uint8   camera images
    tactile_rgb            (H, W, 3) uint8   GelSight-style tactile image
    tactile_ff             (10, 14, 3) float force field in newtons, per taxel:
                           [..., 0] normal force (>= 0),
                           [..., 1] signed shear x, [..., 2] signed shear y
                           (sensor frame); rows run along the sensor height
                           (row 0 drawn at the top), columns along its width
                           (column 0 drawn at the left)
    ee_pos (3,), gripper (1,) [m], action (6,) or (7,)
    tactile_rgb_right, tactile_ff_right   the second finger's sensor, if any

An *episode* is the same dict with a leading time axis ``T`` on every array.

Shear is drawn in the sensor frame of :mod:`tacimag.sensors.gel`: +x points
right (towards increasing column), +y down (towards increasing row); pass
``y_down=False`` to :func:`force_field_image` for a y-up convention.

Public API
----------
force_field_image(tactile_ff, height, width, max_force=None) -> (height, width, 3) uint8
shear_arrows(tactile_ff, max_force) -> (row, col, vectors)   arrows in cell pitches
compose_frame(step, panel_height=192, ...) -> (H, W, 3) uint8, H and W even
write_frames(frames, out, fps=20, overwrite=False) -> Path   (.mp4, .gif, PNG folder)
render_episode(episode, out, fps=20, ...) -> Path
episode_force_scale(fields) -> float   the shared scale [N] of an episode's force fields
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
import warnings
from collections.abc import Iterable, Iterator, Mapping
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "SUPPORTED_OUTPUTS",
    "compose_frame",
    "episode_force_scale",
    "force_field_image",
    "render_episode",
    "shear_arrows",
    "write_frames",
]

SUPPORTED_OUTPUTS = (".mp4", ".gif", "<folder>/ (PNG frames)")

#: Colormap used for the normal-force heat map (perceptually uniform, black at 0).
COLORMAP = "inferno"
#: Arrow colour (RGB); cyan contrasts with every colour of ``inferno``.
ARROW_COLOR = (0, 255, 255)
#: Cells whose normal force or shear magnitude is below this fraction of the
#: scale are treated as unloaded (no arrow).
REL_NEGLIGIBLE = 0.02
#: Forces below this many newtons are always treated as zero.
ABS_NEGLIGIBLE = 1e-6
#: Arrows shorter than this many pixels are not drawn.
MIN_ARROW_PX = 2.5

# Panels drawn from a step, in this order, with their labels. The ``_right``
# keys are the second finger's sensor (``SimConfig`` with both sensors on).
_STEP_PANELS = (
    ("rgb_front", "front"),
    ("rgb_wrist", "wrist"),
    ("tactile_rgb", "tactile"),
    ("tactile_ff", "force"),
    ("tactile_rgb_right", "tactile R"),
    ("tactile_ff_right", "force R"),
)
_SEPARATOR_PX = 2
_SEPARATOR_RGB = (40, 40, 40)
_PNG_NAME = "frame_{:05d}.png"
_PNG_RE = re.compile(r"frame_\d{5,}\.png")


# --------------------------------------------------------------------------- #
# Force field
# --------------------------------------------------------------------------- #
@lru_cache(maxsize=4)
def _colormap_lut(name: str = COLORMAP) -> np.ndarray:
    """256x3 uint8 RGB lookup table sampled from a matplotlib colormap."""
    import matplotlib

    rgba = matplotlib.colormaps[name](np.linspace(0.0, 1.0, 256))
    lut = np.round(rgba[:, :3] * 255.0).astype(np.uint8)
    lut.setflags(write=False)
    return lut


@lru_cache(maxsize=32)
def _block_index(rows: int, cols: int, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Source row/col of every output pixel for block (nearest) upsampling.

    Cell ``(r, c)`` covers output rows ``[r*H/R, (r+1)*H/R)`` and columns
    ``[c*W/C, (c+1)*W/C)``, so its centre is at ``((c+0.5)*W/C, (r+0.5)*H/R)``.
    """
    ri = (np.arange(height) * rows) // height
    ci = (np.arange(width) * cols) // width
    return ri, ci


def _check_ff(tactile_ff: np.ndarray) -> np.ndarray:
    ff = np.asarray(tactile_ff)
    if ff.ndim != 3 or ff.shape[-1] != 3 or ff.shape[0] < 1 or ff.shape[1] < 1:
        raise ValueError(f"tactile_ff must have shape (rows, cols, 3), got {ff.shape}")
    return ff.astype(np.float32, copy=False)


def _ff_scale(ff: np.ndarray) -> float:
    """Default scale of one field: its largest normal force or shear magnitude [N]."""
    normal = float(np.max(ff[..., 0]))
    shear = float(np.sqrt(np.max(ff[..., 1] ** 2 + ff[..., 2] ** 2)))
    return max(normal, shear)


def shear_arrows(
    tactile_ff: np.ndarray,
    max_force: float,
    *,
    arrow_scale: float = 2.0,
    y_down: bool = True,
    min_length: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The shear arrows of a force field, in cell pitches: what every drawing of TacFF shows.

    ``tactile_ff`` is ``(rows, cols, 3)`` newtons (non-finite values read as
    zero). A shear equal to ``max_force`` [N] (> 0) is an arrow of
    ``arrow_scale`` pitches, clipped at 1.5x that. Cells whose normal force and
    shear are both below ``REL_NEGLIGIBLE * max_force`` get none, nor do
    arrows shorter than ``min_length`` pitches. ``y_down``: positive shear y
    points towards increasing row.

    Returns ``(row, col, vectors)``: the cells' indices ``(n,)`` and their
    arrows ``(n, 2)`` as (along columns, along rows), in pitches, starting at
    the cell centre.
    """
    ff = np.nan_to_num(_check_ff(tactile_ff), nan=0.0, posinf=0.0, neginf=0.0)
    scale = float(max_force)
    if not np.isfinite(scale) or scale <= ABS_NEGLIGIBLE:
        empty = np.zeros(0, np.int64)
        return empty, empty, np.zeros((0, 2), np.float32)
    normal = np.clip(ff[..., 0], 0.0, None)
    sx = ff[..., 1]
    sy = ff[..., 2] if y_down else -ff[..., 2]
    mag = np.sqrt(sx * sx + sy * sy)
    thresh = max(REL_NEGLIGIBLE * scale, ABS_NEGLIGIBLE)
    length = np.minimum(mag * (arrow_scale / scale), 1.5 * arrow_scale)
    draw = ((normal > thresh) | (mag > thresh)) & (length >= min_length) & (length > 0)
    r_idx, c_idx = np.nonzero(draw)
    f = length[r_idx, c_idx] / np.maximum(mag[r_idx, c_idx], 1e-30)
    vectors = np.stack([sx[r_idx, c_idx] * f, sy[r_idx, c_idx] * f], axis=1)
    return r_idx, c_idx, vectors.astype(np.float32)


def force_field_image(
    tactile_ff: np.ndarray,
    height: int,
    width: int,
    max_force: float | None = None,
    *,
    interpolation: str = "nearest",
    arrow_scale: float = 2.0,
    y_down: bool = True,
) -> np.ndarray:
    """Draw a tactile force field as a heat map of normal force plus shear arrows.

    Parameters
    ----------
    tactile_ff
        ``(rows, cols, 3)`` float array in newtons (typically ``(10, 14, 3)``):
        channel 0 normal force (>= 0), channels 1, 2 signed shear x, y.
        Row 0 is drawn at the top, column 0 at the left.
    height, width
        Output size in pixels.
    max_force
        Force [N] mapped to the top of the colormap and to an arrow of
        ``arrow_scale`` cell pitches. Pass one value for a whole episode so
        frames are comparable. ``None``: this frame's own maximum (largest
        normal force or shear magnitude).
    interpolation
        ``"nearest"`` (one flat block per taxel) or ``"bilinear"``.
    arrow_scale
        Arrow length, in cell pitches (the smaller of cell height and width),
        of a shear equal to ``max_force``. Arrows are clipped at 1.5x that.
    y_down
        ``True``: positive shear y points down the image (increasing row).

    Returns
    -------
    ``(height, width, 3)`` uint8 RGB image. An all-zero field gives a uniform
    dark image (the colormap's zero colour) without arrows.
    """
    ff = _check_ff(tactile_ff)
    height, width = int(height), int(width)
    if height < 1 or width < 1:
        raise ValueError(f"height and width must be positive, got {height}x{width}")
    if interpolation not in ("nearest", "bilinear"):
        raise ValueError(f"interpolation must be 'nearest' or 'bilinear', got {interpolation!r}")
    rows, cols = ff.shape[:2]
    # Non-finite values (a diverged simulation) are drawn as zero.
    ff = np.nan_to_num(ff, nan=0.0, posinf=0.0, neginf=0.0)
    scale = _ff_scale(ff) if max_force is None else float(max_force)
    if not np.isfinite(scale) or scale < 0:
        raise ValueError(f"max_force must be a finite number >= 0, got {max_force!r}")
    lut = _colormap_lut()

    if scale <= ABS_NEGLIGIBLE:
        return np.broadcast_to(lut[0], (height, width, 3)).copy()

    normal = np.clip(ff[..., 0], 0.0, None)
    inv = 255.0 / scale
    if interpolation == "nearest":
        idx = np.clip(normal * inv + 0.5, 0, 255).astype(np.uint8)
        ri, ci = _block_index(rows, cols, height, width)
        # Two 1-D gathers are ~5x faster than one 2-D fancy index.
        img = np.take(np.take(lut[idx], ri, axis=0), ci, axis=1)
    else:
        up = cv2.resize(normal, (width, height), interpolation=cv2.INTER_LINEAR)
        idx = np.clip(up * inv + 0.5, 0, 255).astype(np.uint8)
        img = cv2.LUT(cv2.merge([idx, idx, idx]), lut.reshape(256, 1, 3))
    img = np.ascontiguousarray(img)

    # Shear arrows from the centre of every non-negligible cell.
    cell_h, cell_w = height / rows, width / cols
    pitch = min(cell_h, cell_w)
    # Shorter arrows would render as dots.
    r_idx, c_idx, vectors = shear_arrows(ff, scale, arrow_scale=arrow_scale, y_down=y_down,
                                         min_length=MIN_ARROW_PX / pitch)
    if len(r_idx):
        shift = 4  # sub-pixel precision: coordinates are in 1/16 px
        one = 1 << shift
        thickness = max(1, round(pitch / 12))
        # Cell centres in cv2 coordinates (integer = pixel centre, hence -0.5).
        x0 = (c_idx + 0.5) * cell_w - 0.5
        y0 = (r_idx + 0.5) * cell_h - 0.5
        x1 = x0 + vectors[:, 0] * pitch
        y1 = y0 + vectors[:, 1] * pitch
        pts = np.round(np.stack([x0, y0, x1, y1], axis=1) * one).astype(np.int64).tolist()
        for ax0, ay0, ax1, ay1 in pts:
            cv2.arrowedLine(
                img,
                (ax0, ay0),
                (ax1, ay1),
                ARROW_COLOR,
                thickness,
                cv2.LINE_AA,
                shift,
                0.35,
            )
    return img


# --------------------------------------------------------------------------- #
# Frame composition
# --------------------------------------------------------------------------- #
def _is_force_field(a: np.ndarray) -> bool:
    return np.issubdtype(a.dtype, np.floating) and a.ndim == 3 and a.shape[-1] == 3


def _as_rgb_u8(a: np.ndarray, name: str) -> np.ndarray:
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=-1)
    if a.ndim != 3 or a.shape[-1] not in (3, 4):
        raise ValueError(f"panel {name!r}: expected (H, W, 3) image, got shape {a.shape}")
    if a.dtype != np.uint8:
        raise ValueError(
            f"panel {name!r}: images must be uint8 (float arrays are read as force fields), "
            f"got {a.dtype}"
        )
    return a[..., :3]


def _resize_to_height(img: np.ndarray, height: int) -> np.ndarray:
    h, w = img.shape[:2]
    if h == height:
        return img.copy()  # never draw labels into the caller's array
    width = max(1, round(w * height / h))
    if height < h:
        interp = cv2.INTER_AREA
    elif height % h == 0 and width == w * (height // h):
        interp = cv2.INTER_NEAREST  # integer upscaling: keep pixels crisp
    else:
        interp = cv2.INTER_LINEAR
    return cv2.resize(np.ascontiguousarray(img), (width, height), interpolation=interp)


def _font_scale(panel_height: int) -> float:
    return max(0.3, panel_height / 480.0)


def _put_label(img: np.ndarray, text: str, font_scale: float) -> None:
    """Write ``text`` at the top-left corner of ``img`` on a dark box (in place)."""
    font = cv2.FONT_HERSHEY_SIMPLEX
    (tw, th), base = cv2.getTextSize(text, font, font_scale, 1)
    pad = max(2, round(th * 0.3))
    x1 = min(img.shape[1], tw + 2 * pad)
    y1 = min(img.shape[0], th + base + 2 * pad)
    roi = img[:y1, :x1]
    roi[:] = roi // 3  # darken instead of covering, so the image stays visible
    cv2.putText(img, text, (pad, pad + th), font, font_scale, (255, 255, 255), 1, cv2.LINE_AA)


def _footer_height(panel_height: int) -> int:
    h = max(14, round(panel_height * 0.1))
    return h + (h % 2)


def compose_frame(
    step: Mapping[str, np.ndarray],
    panel_height: int = 192,
    max_force: float | None = None,
    labels: bool = True,
    extra_panels: Mapping[str, np.ndarray] | None = None,
    *,
    footer: str | None = None,
) -> np.ndarray:
    """Place the step's images side by side in one RGB frame.

    Panels, in this order where present (missing or ``None`` keys are
    skipped): ``rgb_front``, ``rgb_wrist``, ``tactile_rgb``, ``tactile_ff``
    (drawn by :func:`force_field_image`), ``tactile_rgb_right``,
    ``tactile_ff_right`` (second sensor), then ``extra_panels`` in their
    insertion order. An extra panel is either an ``(H, W, 3)`` uint8 image or
    a float ``(rows, cols, 3)`` force field in newtons (e.g. an "imagined"
    tactile reading). Each panel is resized to ``panel_height`` keeping its
    aspect ratio; panels are separated by 2 px dark bars.

    ``max_force`` [N] is the scale of every force-field panel; ``None`` uses
    the largest value over this frame's force fields, so real and imagined
    fields share one scale. ``footer`` is an optional text line under the
    panels (e.g. ``"t=12  gripper=0.031 m"``).

    Returns an ``(H, W, 3)`` uint8 RGB image with H and W even (H.264 needs
    it): ``H = panel_height (+ footer strip)``, rounded up to even; W the sum
    of the panel widths and separators, rounded up to even (padding is black).
    """
    panel_height = int(panel_height)
    if panel_height < 2:
        raise ValueError(f"panel_height must be >= 2, got {panel_height}")

    entries: list[tuple[str, np.ndarray]] = []
    for key, label in _STEP_PANELS:
        a = step.get(key)
        if a is not None:
            entries.append((label, np.asarray(a)))
    for name, a in (extra_panels or {}).items():
        if a is not None:
            entries.append((str(name), np.asarray(a)))
    if not entries:
        raise ValueError(
            "nothing to draw: the step has none of "
            f"{[k for k, _ in _STEP_PANELS]} and no extra panels"
        )

    fields = [_check_ff(a) for _, a in entries if _is_force_field(a)]
    if max_force is None and fields:
        scale = max(_ff_scale(np.nan_to_num(f)) for f in fields)
    else:
        scale = max_force

    font_scale = _font_scale(panel_height)
    panels = []
    for label, a in entries:
        if _is_force_field(a):
            rows, cols = a.shape[:2]
            width = max(1, round(cols * panel_height / rows))
            p = force_field_image(a, panel_height, width, scale)
            text = f"{label} ({scale:.3g} N)" if scale is not None else label
        else:
            p = _resize_to_height(_as_rgb_u8(a, label), panel_height)
            text = label
        if labels:
            _put_label(p, text, font_scale)
        panels.append(p)

    total_w = sum(p.shape[1] for p in panels) + _SEPARATOR_PX * (len(panels) - 1)
    foot_h = _footer_height(panel_height) if footer else 0
    out_h = panel_height + foot_h
    out_h += out_h % 2
    out_w = total_w + total_w % 2
    frame = np.zeros((out_h, out_w, 3), np.uint8)
    x = 0
    for i, p in enumerate(panels):
        if i:
            frame[:panel_height, x : x + _SEPARATOR_PX] = _SEPARATOR_RGB
            x += _SEPARATOR_PX
        frame[:panel_height, x : x + p.shape[1]] = p
        x += p.shape[1]
    if footer:
        fs = font_scale
        (_, th), _ = cv2.getTextSize(footer, cv2.FONT_HERSHEY_SIMPLEX, fs, 1)
        y = panel_height + (foot_h + th) // 2
        cv2.putText(
            frame, footer, (4, y), cv2.FONT_HERSHEY_SIMPLEX, fs, (230, 230, 230), 1, cv2.LINE_AA
        )
    return frame


# --------------------------------------------------------------------------- #
# Writing
# --------------------------------------------------------------------------- #
def _output_kind(out: str | os.PathLike) -> tuple[str, Path]:
    s = os.fspath(out)
    path = Path(s)
    if s.endswith(("/", os.sep)) or path.suffix == "":
        return "png", path
    suffix = path.suffix.lower()
    if suffix in (".mp4", ".gif"):
        return suffix[1:], path
    raise ValueError(
        f"unsupported output {s!r} (suffix {path.suffix!r}); supported: "
        f"{', '.join(SUPPORTED_OUTPUTS)}; end a folder name with '/' to write PNG frames"
    )


def _frame_stream(frames: Iterable[np.ndarray], pad_even: bool) -> Iterator[np.ndarray]:
    shape = None
    for i, f in enumerate(frames):
        f = np.asarray(f)
        if f.dtype != np.uint8 or f.ndim != 3 or f.shape[-1] != 3:
            raise ValueError(f"frame {i}: expected (H, W, 3) uint8, got {f.shape} {f.dtype}")
        if shape is None:
            shape = f.shape
        elif f.shape != shape:
            raise ValueError(f"frame {i}: shape {f.shape} differs from the first frame's {shape}")
        if pad_even and (f.shape[0] % 2 or f.shape[1] % 2):
            f = np.pad(f, ((0, f.shape[0] % 2), (0, f.shape[1] % 2), (0, 0)))
        yield np.ascontiguousarray(f)
    if shape is None:
        raise ValueError("no frames to write")


def _write_mp4(frames: Iterator[np.ndarray], path: Path, fps: float) -> None:
    import imageio.v2 as iio2

    writer = iio2.get_writer(
        path,
        format="FFMPEG",
        mode="I",
        fps=fps,
        codec="libx264",
        pixelformat="yuv420p",
        macro_block_size=2,  # frames are padded to even sizes; never let imageio rescale
        ffmpeg_log_level="error",
        output_params=["-movflags", "+faststart"],
    )
    try:
        for f in frames:
            writer.append_data(f)
    finally:
        writer.close()


def _write_gif(frames: Iterator[np.ndarray], path: Path, fps: float) -> None:
    import imageio.v3 as iio
    from PIL import Image

    # Pillow's default RGB -> palette conversion (median cut) takes ~200 ms for a
    # 1186x212 frame; fast-octree quantisation first (<= 256 colours) makes the
    # final conversion lossless and the whole write ~7x faster.
    octree = Image.Quantize.FASTOCTREE
    stack = np.stack(
        [np.asarray(Image.fromarray(f).quantize(256, method=octree).convert("RGB")) for f in frames]
    )
    # imageio >= 2.28 (pillow plugin): `duration` is per frame in milliseconds
    # (`fps` is deprecated); GIF stores centiseconds, so it is rounded to 10 ms.
    iio.imwrite(path, stack, extension=".gif", duration=1000.0 / fps, loop=0)


def _write_pngs(frames: Iterator[np.ndarray], folder: Path) -> None:
    for i, f in enumerate(frames):
        name = folder / _PNG_NAME.format(i)
        bgr = cv2.cvtColor(f, cv2.COLOR_RGB2BGR)
        if not cv2.imwrite(str(name), bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3]):
            raise OSError(f"could not write {name}")


def write_frames(
    frames: Iterable[np.ndarray],
    out: str | os.PathLike,
    fps: int = 20,
    *,
    overwrite: bool = False,
) -> Path:
    """Write ``(H, W, 3)`` uint8 RGB frames (all the same shape) to ``out``.

    The output type follows ``out``:

    * ``*.mp4``: H.264 (libx264, yuv420p) via imageio's ffmpeg plugin; odd
      frame sizes are padded by one black row/column.
    * ``*.gif``: via imageio's pillow plugin, looping forever, each frame
      quantised to its own 256-colour palette (fast octree). GIF delays are
      whole centiseconds, so e.g. 30 fps plays at 1/0.03 s. Pillow merges
      consecutive identical frames into one longer frame, so a reader may see
      fewer frames than were written (the total duration is kept).
    * no suffix, or a trailing ``/``: a folder of ``frame_00000.png``, ...

    Frames are streamed (except for GIF, which pillow encodes at the end) to a
    temporary name in the destination folder and moved into place with
    :func:`os.replace` once complete, so an interrupted render never leaves a
    partial file under ``out``.

    Raises ``FileExistsError`` if ``out`` is an existing file or a non-empty
    folder and ``overwrite`` is false (with ``overwrite=True`` a folder is
    only replaced if it holds nothing but ``frame_*.png`` files), and
    ``ValueError`` for an unsupported suffix, no frames or mismatched frames.
    Returns the output path.
    """
    kind, path = _output_kind(out)
    if not fps or fps <= 0:
        raise ValueError(f"fps must be positive, got {fps!r}")
    if kind == "gif" and fps > 50:
        warnings.warn(
            f"GIF at {fps} fps: many viewers slow frames shorter than 20 ms down to 100 ms",
            stacklevel=2,
        )
    _check_target(path, kind, overwrite)
    parent = path.parent
    parent.mkdir(parents=True, exist_ok=True)
    stream = _frame_stream(frames, pad_even=(kind == "mp4"))

    if kind == "png":
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=parent))
        try:
            _write_pngs(stream, tmp)
            _check_target(path, kind, overwrite)  # re-check: the render may take a while
            old = None
            if path.exists():
                # os.replace can only replace an empty folder: move the old one aside.
                old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=parent))
                os.replace(path, old / "frames")
            os.replace(tmp, path)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return path

    fd, tmp_name = tempfile.mkstemp(
        prefix=f".{path.stem}.", suffix=f".partial{path.suffix}", dir=parent
    )
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        if kind == "mp4":
            _write_mp4(stream, tmp, float(fps))
        else:
            _write_gif(stream, tmp, float(fps))
        _check_target(path, kind, overwrite)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    return path


def _check_target(path: Path, kind: str, overwrite: bool) -> None:
    if kind == "png":
        if path.is_dir():
            entries = list(path.iterdir())
            if not entries:
                return
            if not overwrite:
                raise FileExistsError(
                    f"{path}/ is not empty ({len(entries)} entries); "
                    "pass overwrite=True to replace it, or choose another folder"
                )
            foreign = [e.name for e in entries if not (_PNG_RE.fullmatch(e.name) and e.is_file())]
            if foreign:
                raise FileExistsError(
                    f"refusing to replace {path}/: it holds more than frame_*.png files "
                    f"(e.g. {foreign[0]!r})"
                )
        elif path.exists():
            raise FileExistsError(f"{path} exists and is not a folder; cannot write PNG frames")
        return
    if path.is_dir():
        raise FileExistsError(f"{path} is a folder; cannot write a {kind} file there")
    if path.exists() and not overwrite:
        raise FileExistsError(
            f"{path} already exists; pass overwrite=True to replace it, or choose another name"
        )


# --------------------------------------------------------------------------- #
# Episodes
# --------------------------------------------------------------------------- #
def _episode_length(episode: Mapping[str, np.ndarray], extra: Mapping[str, np.ndarray]) -> int:
    keys = [k for k, _ in _STEP_PANELS if episode.get(k) is not None]
    lengths = {k: len(episode[k]) for k in keys}
    lengths.update({f"extra[{k!r}]": len(v) for k, v in extra.items() if v is not None})
    if episode.get("gripper") is not None:
        lengths["gripper"] = len(episode["gripper"])
    if not keys and not any(v is not None for v in extra.values()):
        raise ValueError(f"episode has none of {[k for k, _ in _STEP_PANELS]} and no extra panels")
    if len(set(lengths.values())) != 1:
        raise ValueError(f"episode arrays differ in length T: {lengths}")
    return next(iter(lengths.values()))


def episode_force_scale(fields: Iterable[np.ndarray]) -> float:
    """The one scale [N] of an episode's force fields ``(T, rows, cols, 3)`` (real and
    imagined): their largest normal force, floored at 1e-6 N; non-finite values are
    ignored."""
    normals = [np.nanmax(np.asarray(a)[..., 0]) for a in fields if len(a)]
    return max([1e-6, *(float(n) for n in normals if np.isfinite(n))])


def render_episode(
    episode: Mapping[str, np.ndarray],
    out: str | os.PathLike,
    fps: int = 20,
    panel_height: int = 192,
    overwrite: bool = False,
    extra: Mapping[str, np.ndarray] | None = None,
) -> Path:
    """Render an episode to ``out`` (see :func:`write_frames` for formats).

    ``episode`` holds step arrays with a leading time axis ``T`` (e.g.
    ``rgb_front`` ``(T, H, W, 3)`` uint8, ``tactile_ff`` ``(T, 10, 14, 3)``
    float newtons, ``gripper`` ``(T, 1)`` metres); ``extra`` maps panel names
    to ``(T, ...)`` arrays drawn after the step's panels (images or force
    fields, e.g. an imagined ``tactile_ff``). One frame per time step. All
    force-field panels share one scale: the largest normal force over the
    episode (real and extra fields), floored at 1e-6 N. The footer shows the
    step index, time and, if present, the gripper opening.
    """
    extra = dict(extra or {})
    T = _episode_length(episode, extra)

    ff_arrays = [episode.get("tactile_ff"), episode.get("tactile_ff_right")] + [
        v for v in extra.values() if v is not None and len(v) and _is_force_field(np.asarray(v[0]))
    ]
    max_force = episode_force_scale([a for a in ff_arrays if a is not None])
    gripper = episode.get("gripper")

    def frames() -> Iterator[np.ndarray]:
        for t in range(T):
            step = {k: episode[k][t] for k, _ in _STEP_PANELS if episode.get(k) is not None}
            footer = f"t={t}  ({t / fps:.2f} s)"
            if gripper is not None:
                footer += f"  gripper={float(np.ravel(gripper[t])[0]):.3f} m"
            panels = {k: v[t] for k, v in extra.items() if v is not None}
            yield compose_frame(step, panel_height, max_force, extra_panels=panels, footer=footer)

    return write_frames(frames(), out, fps, overwrite=overwrite)
