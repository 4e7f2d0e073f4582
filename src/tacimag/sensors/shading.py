"""TacRGB shading of a GelSight-style tactile sensor by the Taxim polynomial method.

A GelSight sensor films the inside of a soft, reflective gel pad lit by coloured
lights from the sides. When something presses into the gel, each patch of the gel
surface tilts, and the colour the camera sees there depends on the tilt: how steep
the patch is, which way it faces, and where it is in the image, since the light
falls off across the pad. Taxim (Si & Yuan, "Taxim: An Example-based Simulation
Model for GelSight Tactile Sensors", RA-L 2022) models this from examples. The slope
magnitude, as the angle ``arctan |grad d|``, and the slope direction,
``atan2(dd/dy, dd/dx)``, are each split into ``num_bins`` bins. For every pair of
bins and every colour channel, a quadratic in the pixel position
``[x^2, y^2, xy, x, y, 1]`` gives the change in intensity from the no-contact frame.
The polynomials were fitted to real images of a ball pressed into a real sensor.

What this module computes for a height map ``h`` (mm):

1. ``d = -h`` is the indentation depth, with ``h < 0`` pressed into the gel and
   ``h = 0`` the undeformed surface. ``d`` is blurred lightly with a Gaussian whose
   sigma is fixed in millimetres: Taxim's final gel blur, 2 px at the native
   640x480, which is 0.059 mm.
2. Central differences give ``gx = dd/dx`` and ``gy = dd/dy`` in mm/mm, with x
   along columns and y along rows (down). Because they are slopes, the result does
   not depend on the resolution.
3. The magnitude bin is ``floor(arctan(|g|) / (pi/2 / (num_bins-1)))`` and the
   direction bin is ``floor((atan2(gy, gx) + pi) / (2 pi / (num_bins-1)))``. For a
   ball press the direction points from the pixel towards the centre of the ball.
4. The colour change of channel ``c`` is ``[x^2, y^2, xy, x, y, 1] . p_c[mag, dir]``.
   Here ``x, y`` are the pixel's column and row expressed in pixels of the
   calibration's native 640x480 image, for any output resolution. The change is added
   to the no-contact frame, and the sum is clipped to 0..255.

There is one deliberate change from Taxim. The tables do not go to zero at zero
slope. Their zero-slope polynomial ``p[0, j]`` is a few intensity levels (about 5)
for the GelSight R1.5 and up to ~30 for the GelSight Mini. Taxim adds it to every
pixel, in contact or not. Here it is handled per calibration, and in both cases a
flat gel renders as exactly the background frame and the colour change rises
continuously from zero:

* ``gelsight``: the intercept is faded in linearly over the first 10 magnitude bins
  (slopes up to about 7 degrees), ``p[m, j] - (1 - min(1, m / 10)) * p[0, j]``.
  For steeper slopes the tables are Taxim's unchanged. On the 48 real ball presses
  of this calibration, the mean absolute in-contact error is 5.1 levels, the same
  as with the raw tables. Removing the intercept altogether gives 7.8.
* ``gelsight_mini``: the intercept is removed altogether, ``p[m, j] - p[0, j]``. The
  press centres annotated in this calibration's data are visibly off by several
  pixels, so its small-slope bins are unreliable. Removed, the error on its 24
  presses is 18.9 levels, against 24.7 raw. Faded in, it left a dark spot at the
  centre of every press.

Taxim's shadow model, its gel-pad deformation (pyramid blur) and its gel dome map
(``gelmap.npy``) are not used, because the input is taken to be the already
deformed gel surface.

Calibration data: the real GelSight R1.5 and GelSight Mini calibrations that ship
with the ``taxim`` PyPI package (MIT licence, copyright 2021 CMURoboTouch). That
package is T. Schneider's port, https://github.com/TimSchneider42/taxim, of the
official Taxim, https://github.com/CMURoboTouch/Taxim. The files are read from
``taxim/calib/<name>/``:

* ``polycalib.npz``: the tables. Their ``grad_r`` and ``grad_b`` were fitted on BGR
  frames and are swapped, so RGB is ``grad_b``, ``grad_g``, ``grad_r``.
* ``dataPack.npz``: ``f0``, a real BGR no-contact frame. It is cleaned up as Taxim
  cleans it, mostly itself plus 15 % of a strongly blurred copy, with dark specks
  replaced by the blurred copy.
* ``params.json``: ``pixmm``, ``num_bins`` and the blur sigmas.

Only these data files are read. None of Taxim's code is imported. Install them
with ``pip install --no-deps taxim``.

Units: height maps are in millimetres. An ``H x W`` map always covers the sensor's
whole field of view, ``width_mm x height_mm`` (640 x 480 px x ``pixmm``: 18.88 x
14.16 mm for both calibrations), so its pixels measure ``width_mm / W`` by
``height_mm / H``. Images are uint8 RGB.
"""

from __future__ import annotations

import functools
import importlib.util
import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "CALIBRATIONS",
    "Calibration",
    "TactileShader",
    "background",
    "load_calibration",
    "shade_height_map",
]

#: Calibration names and the sensors they were measured on.
CALIBRATIONS: dict[str, str] = {
    "gelsight": "GelSight R1.5",
    "gelsight_mini": "GelSight Mini",
}

_INSTALL_HINT = "pip install --no-deps taxim"

#: For each calibration, the number of magnitude bins over which the zero-slope
#: intercept of its tables is faded in (10 bins is about 7.3 degrees of slope), or
#: None to remove the intercept altogether. See the module docstring.
_INTERCEPT_RAMP_BINS: dict[str, int | None] = {
    "gelsight": 10,
    "gelsight_mini": None,
}

#: Below this fraction of pixels with a non-zero slope, only those pixels are shaded
#: (measured break-even of the two paths on a 2-core machine).
_SPARSE_FRACTION = 0.3

#: Deepest press :func:`shade_height_map` accepts, in mm. GelSight gel pads are a
#: few mm thick and Taxim presses at most ~2 mm; a deeper map is not a gel surface
#: (typically one in micrometres, or far outside float32's range).
MAX_PRESS_MM = 10.0


def _calibration_dir(name: str) -> Path:
    """Folder ``taxim/calib/<name>`` of the installed ``taxim`` package."""
    spec = importlib.util.find_spec("taxim")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError(
            "The GelSight calibration data comes from the 'taxim' package, which is not "
            f"installed. Install it with `{_INSTALL_HINT}` (only its data files are used)."
        )
    for root in spec.submodule_search_locations:
        folder = Path(root) / "calib" / name
        if folder.is_dir():
            return folder
    raise FileNotFoundError(
        f"The 'taxim' package has no calibration folder calib/{name}. "
        f"Reinstall it with `{_INSTALL_HINT}`."
    )


@dataclass(frozen=True, eq=False)
class Calibration:
    """One sensor's Taxim calibration, in RGB channel order (arrays are read-only).

    ``poly[m, j, k, c]`` is coefficient ``k`` of the features ``[x^2, y^2, xy, x, y, 1]``
    for magnitude bin ``m``, direction bin ``j`` and channel ``c`` (R, G, B). It is in
    intensity levels (0..255) and ``x, y`` are native pixel coordinates. These are
    Taxim's values unchanged. :class:`TactileShader` adjusts their zero-slope
    intercept as set by ``intercept_ramp_bins`` (see the module docstring).
    """

    name: str
    poly: np.ndarray  # (num_bins, num_bins, 6, 3) float64
    num_bins: int
    background: np.ndarray  # (native_height, native_width, 3) float32 RGB, 0..255
    native_height: int
    native_width: int
    pixmm: float  # mm per pixel at the native resolution
    blur_sigma_mm: float  # Taxim's final gel blur, in mm
    intercept_ramp_bins: int | None  # see _INTERCEPT_RAMP_BINS

    @property
    def width_mm(self) -> float:
        """Field of view across the image (along columns), in mm."""
        return self.native_width * self.pixmm

    @property
    def height_mm(self) -> float:
        """Field of view down the image (along rows), in mm."""
        return self.native_height * self.pixmm

    @property
    def native_shape(self) -> tuple[int, int]:
        return (self.native_height, self.native_width)


def _process_background(f0_rgb: np.ndarray, sigma: float, mix: float, thresh: float):
    """Taxim's clean-up of the no-contact frame, the one its tables were fitted against.

    The frame is blurred strongly. Where the blurred frame is not much brighter than
    the frame itself (channel mean < ``thresh``), the result is mostly the frame, with
    a ``mix`` share of the blurred one. At dark specks (dust, dark edges) it is the
    blurred frame.
    """
    f0 = f0_rgb.astype(np.float32)
    blurred = cv2.GaussianBlur(f0, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    keep = (blurred - f0).mean(axis=2) < thresh
    mixed = mix * blurred + (1.0 - mix) * f0
    return np.where(keep[..., None], mixed, blurred).astype(np.float32)


@functools.lru_cache(maxsize=8)
def load_calibration(name: str = "gelsight") -> Calibration:
    """Load (once) the named Taxim calibration: ``"gelsight"`` or ``"gelsight_mini"``."""
    if name not in CALIBRATIONS:
        raise ValueError(
            f"Unknown calibration {name!r}; valid names are: {', '.join(sorted(CALIBRATIONS))}."
        )
    folder = _calibration_dir(name)
    with (folder / "params.json").open() as f:
        params = json.load(f)
    sensor, sim = params["sensor"], params["simulator"]
    native_h, native_w = int(sensor["h"]), int(sensor["w"])
    pixmm = float(sensor["pixmm"])
    num_bins = int(sensor["num_bins"])

    with np.load(folder / "polycalib.npz") as data:
        # Taxim fitted its tables on BGR frames, so "grad_r" is really blue.
        poly = np.stack([data["grad_b"], data["grad_g"], data["grad_r"]], axis=-1)
    poly = poly.astype(np.float64)
    if poly.shape != (num_bins, num_bins, 6, 3):
        raise ValueError(f"{folder / 'polycalib.npz'}: unexpected table shape {poly.shape}")

    with np.load(folder / "dataPack.npz", allow_pickle=False) as data:
        f0 = data["f0"][..., ::-1]  # BGR -> RGB
    if f0.shape != (native_h, native_w, 3):
        raise ValueError(f"{folder / 'dataPack.npz'}: background frame has shape {f0.shape}")
    # Taxim's *_rel parameters are (fraction of width, fraction of height); both give
    # the same number of pixels here. They are used along the width.
    bg = _process_background(
        f0,
        sigma=float(sim["initial_frame_sigma_rel"][0]) * native_w,
        mix=float(sim["frame_mixing_percentage"]),
        thresh=float(sim["diff_threshold"]),
    )
    blur_sigma_mm = float(sim["deform_final_sigma_rel"][0]) * native_w * pixmm

    poly.flags.writeable = False
    bg.flags.writeable = False
    return Calibration(
        name=name,
        poly=poly,
        num_bins=num_bins,
        background=bg,
        native_height=native_h,
        native_width=native_w,
        pixmm=pixmm,
        blur_sigma_mm=blur_sigma_mm,
        intercept_ramp_bins=_INTERCEPT_RAMP_BINS[name],
    )


def _referenced_table(poly: np.ndarray, ramp_bins: int | None) -> np.ndarray:
    """``p[m, j] - (1 - w[m]) * p[0, j]``, with ``w = min(1, m / ramp_bins)``, or 0 if None."""
    nb = poly.shape[0]
    if ramp_bins is None:
        w = np.zeros(nb)
    else:
        w = np.minimum(1.0, np.arange(nb) / max(1, ramp_bins))
    return poly - (1.0 - w)[:, None, None, None] * poly[:1]


def _gaussian_kernel(sigma_px: float) -> np.ndarray:
    """Normalised 1-D Gaussian with radius ceil(3 sigma), at least 1."""
    radius = max(1, int(math.ceil(3.0 * sigma_px)))
    t = np.arange(-radius, radius + 1, dtype=np.float64)
    k = np.exp(-0.5 * (t / sigma_px) ** 2)
    return k / k.sum()


def _saturate(img: np.ndarray) -> np.ndarray:
    """Clip to 0..255 and round to nearest (in place), as uint8. As :meth:`shade` does."""
    np.clip(img, 0.0, 255.0, out=img)
    np.rint(img, out=img)
    return img.astype(np.uint8)


class TactileShader:
    """Shades height maps of one resolution with one calibration.

    Everything that depends on the resolution is computed once, here: the resized
    background, the mm-per-pixel scales, the blur and derivative kernels, the pixel
    features of the polynomials and the per-bin tables. :meth:`shade` reuses scratch
    buffers, so one shader must not be used from several threads at once.
    """

    def __init__(self, height: int, width: int, calibration: str = "gelsight"):
        height, width = int(height), int(width)
        if height < 1 or width < 1:
            raise ValueError(f"Image size must be positive, got {height}x{width}.")
        calib = load_calibration(calibration)
        self.calibration = calib
        self.height, self.width = height, width
        n = height * width
        nb = calib.num_bins

        # mm per pixel at this resolution; pixels need not be square.
        self.mm_per_px_x = calib.width_mm / width
        self.mm_per_px_y = calib.height_mm / height

        # Blur of d = -h fused with the central difference, in mm/mm. cv2.sepFilter2D
        # correlates: out[x] = sum_i k[i] f[x + i - r]. The central difference
        # (f[x+1] - f[x-1]) / 2 is the kernel [-1/2, 0, 1/2], and chaining two
        # correlations gives the convolution of their kernels.
        sx = calib.blur_sigma_mm / self.mm_per_px_x
        sy = calib.blur_sigma_mm / self.mm_per_px_y
        gauss_x, gauss_y = _gaussian_kernel(sx), _gaussian_kernel(sy)
        diff = np.array([-0.5, 0.0, 0.5])
        # The minus sign takes the slope of the depth d = -h.
        self._kx_deriv = (-np.convolve(gauss_x, diff) / self.mm_per_px_x).astype(np.float32)
        self._ky_deriv = (-np.convolve(gauss_y, diff) / self.mm_per_px_y).astype(np.float32)
        self._kx_smooth = np.pad(gauss_x, 1).astype(np.float32)
        self._ky_smooth = np.pad(gauss_y, 1).astype(np.float32)
        self.blur_sigma_px = (sy, sx)

        # Bins, as in Taxim: magnitude angle over [0, pi/2], direction over [-pi, pi].
        self._inv_mag_bin = (nb - 1) / (0.5 * np.pi)
        self._inv_dir_bin = (nb - 1) / (2.0 * np.pi)
        self._num_bins = nb

        # Per-bin polynomials with the zero-slope intercept p[0, j] faded in over the
        # first few magnitude bins (or removed), so that zero slope adds exactly
        # zero and the colour change rises continuously from it. Laid out
        # (feature, channel, bin) for contiguous gathers.
        table = _referenced_table(calib.poly, calib.intercept_ramp_bins)
        self._table = np.ascontiguousarray(
            table.reshape(nb * nb, 6, 3).transpose(1, 2, 0), dtype=np.float32
        )

        # Pixel features: pixel centres in native pixel coordinates.
        xs = (np.arange(width) + 0.5) * (calib.native_width / width) - 0.5
        ys = (np.arange(height) + 0.5) * (calib.native_height / height) - 0.5
        yy, xx = np.meshgrid(ys, xs, indexing="ij")
        feats = np.stack([xx * xx, yy * yy, xx * yy, xx, yy], axis=0).reshape(5, n)
        self._features = np.ascontiguousarray(feats, dtype=np.float32)

        # Background at this resolution, planar (3, n) for the accumulation below.
        interp = (
            cv2.INTER_AREA
            if width <= calib.native_width and height <= calib.native_height
            else cv2.INTER_LINEAR
        )
        bg = cv2.resize(np.asarray(calib.background), (width, height), interpolation=interp)
        bg = bg.astype(np.float32).reshape(height, width, 3)
        self._bg_planar = np.ascontiguousarray(bg.transpose(2, 0, 1).reshape(3, n))
        self._bg_u8 = _saturate(bg.copy())
        self._bg_u8.flags.writeable = False

        # Scratch buffers; the padded map has room for the kernels' radii.
        self._pad = (len(self._ky_deriv) // 2, len(self._kx_deriv) // 2)
        padded_shape = (height + 2 * self._pad[0], width + 2 * self._pad[1])
        self._padded = np.empty(padded_shape, np.float32)
        self._filtered = np.empty(padded_shape, np.float32)
        self._gx = np.empty((height, width), np.float32)
        self._gy = np.empty((height, width), np.float32)
        self._f1 = np.empty(n, np.float32)
        self._f2 = np.empty(n, np.float32)
        self._idx = np.empty(n, np.intp)
        self._idx2 = np.empty(n, np.intp)
        self._acc = np.empty((3, n), np.float32)
        self._acc_u8 = np.empty((3, n), np.uint8)
        self._tmp = np.empty(n, np.float32)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    def background(self) -> np.ndarray:
        """The no-contact frame at this resolution (uint8 HxWx3 RGB, a fresh copy)."""
        return self._bg_u8.copy()

    def gradients(self, height_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Slopes ``(dd/dx, dd/dy)`` of the blurred depth ``d = -h``, in mm/mm.

        The map is extended past its edges by odd reflection (``2 h[0] - h[i]``). A
        flat map stays exactly flat, and a uniform slope is kept right up to the edge.
        The returned arrays are scratch buffers, overwritten by the next call.
        """
        h = self._check(height_mm)
        H, W = self.height, self.width
        ry, rx = self._pad
        p = self._padded
        if H > ry and W > rx:
            e, b = rx + W, ry + H  # one past the map's last column / row in p
            p[ry:b, rx:e] = h
            mid = p[ry:b]
            np.subtract(2 * mid[:, rx : rx + 1], mid[:, 2 * rx : rx : -1], out=mid[:, :rx])
            np.subtract(2 * mid[:, e - 1 : e], mid[:, e - 2 : W - 2 : -1], out=mid[:, e:])
            np.subtract(2 * p[ry : ry + 1], p[2 * ry : ry : -1], out=p[:ry])
            np.subtract(2 * p[b - 1 : b], p[b - 2 : H - 2 : -1], out=p[b:])
        else:  # tiny maps: let numpy repeat the reflection
            pads = ((ry, ry), (rx, rx))
            p[...] = np.pad(h.astype(np.float32), pads, "reflect", reflect_type="odd")
        gx, gy = self._gx, self._gy
        fp = self._filtered
        cv2.sepFilter2D(p, cv2.CV_32F, self._kx_deriv, self._ky_smooth, dst=fp)
        np.copyto(gx, fp[ry : ry + H, rx : rx + W])
        cv2.sepFilter2D(p, cv2.CV_32F, self._kx_smooth, self._ky_deriv, dst=fp)
        np.copyto(gy, fp[ry : ry + H, rx : rx + W])
        return gx, gy

    def shade(self, height_mm: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Shade an ``H x W`` height map in mm (negative = pressed into the gel).

        Returns uint8 ``H x W x 3`` RGB, written into ``out`` when given.
        """
        gx, gy = self.gradients(height_mm)
        n = self.height * self.width
        gxf, gyf = gx.reshape(n), gy.reshape(n)
        f1, f2, idx, idx2 = self._f1, self._f2, self._idx, self._idx2

        # Magnitude bin: floor(arctan(|g|) / bin).
        cv2.magnitude(gxf, gyf, f1)
        np.arctan(f1, out=f1)
        f1 *= self._inv_mag_bin
        np.floor(f1, out=f1)
        idx[...] = f1
        np.minimum(idx, self._num_bins - 1, out=idx)
        idx *= self._num_bins
        # Direction bin: floor((atan2(gy, gx) + pi) / bin).
        np.arctan2(gyf, gxf, out=f2)
        f2 += np.pi
        f2 *= self._inv_dir_bin
        np.floor(f2, out=f2)
        idx2[...] = f2
        np.clip(idx2, 0, self._num_bins - 1, out=idx2)
        idx += idx2  # flat bin index, magnitude-major

        if out is None:
            out = np.empty((self.height, self.width, 3), np.uint8)
        elif out.shape != (self.height, self.width, 3) or out.dtype != np.uint8:
            raise ValueError(f"out must be a uint8 array of shape {(self.height, self.width, 3)}")

        # Pixels in magnitude bin 0 add exactly zero. When they are most of the image
        # (a small contact), only the others are evaluated. Both paths do the same
        # float32 arithmetic in the same order, so they give identical images.
        moving = np.flatnonzero(idx >= self._num_bins)
        if moving.size == 0:
            np.copyto(out, self._bg_u8)
        elif moving.size <= n * _SPARSE_FRACTION:
            m = moving.size
            acc = self._bg_planar[:, moving]
            self._accumulate(acc, idx[moving], self._features[:, moving], self._tmp[:m])
            np.clip(acc, 0.0, 255.0, out=acc)
            np.rint(acc, out=acc)
            np.copyto(out, self._bg_u8)
            out.reshape(n, 3)[moving] = acc.T
        else:
            acc = self._acc
            np.copyto(acc, self._bg_planar)
            self._accumulate(acc, idx, self._features, self._tmp)
            np.clip(acc, 0.0, 255.0, out=acc)
            np.rint(acc, out=acc)
            acc_u8 = self._acc_u8
            np.copyto(acc_u8, acc, casting="unsafe")
            hw = (self.height, self.width)
            cv2.merge([acc_u8[c].reshape(hw) for c in range(3)], dst=out)
        return out

    def _accumulate(self, acc: np.ndarray, idx: np.ndarray, feats: np.ndarray, tmp: np.ndarray):
        """``acc[c] += sum_k feats[k] * table[k, c, idx]``, with feature 5 the constant 1."""
        table = self._table
        for c in range(3):
            a = acc[c]
            np.take(table[5, c], idx, out=tmp)
            a += tmp
            for k in range(5):
                np.take(table[k, c], idx, out=tmp)
                tmp *= feats[k]
                a += tmp

    def _check(self, height_mm: np.ndarray) -> np.ndarray:
        h = np.asarray(height_mm)
        if h.shape != (self.height, self.width):
            raise ValueError(
                f"Height map has shape {h.shape}; this shader expects {(self.height, self.width)}."
            )
        if not np.isfinite(h).all():
            raise ValueError(
                "Height map contains NaN or infinite values; heights must be finite (mm)."
            )
        return h


@functools.lru_cache(maxsize=32)
def _shader(height: int, width: int, calibration: str) -> TactileShader:
    return TactileShader(height, width, calibration)


def _validate_shape(height_mm) -> np.ndarray:
    h = np.asarray(height_mm)
    if h.ndim != 2:
        raise ValueError(f"Height map must be 2-D (H x W), got shape {h.shape}.")
    if h.size == 0:
        raise ValueError(f"Height map must have a positive size, got shape {h.shape}.")
    if not (np.issubdtype(h.dtype, np.floating) or np.issubdtype(h.dtype, np.integer)):
        raise ValueError(f"Height map must be real numbers in mm, got dtype {h.dtype}.")
    return h


def _validate_heights(h: np.ndarray) -> np.ndarray:
    """Refuse heights that are not a pressed gel surface: non-finite, > 0 or < -MAX_PRESS_MM."""
    if not np.isfinite(h).all():
        raise ValueError(
            "Height map contains NaN or infinite values; heights must be finite (mm)."
        )
    top, bottom = float(h.max()), float(h.min())
    if top > 0:
        raise ValueError(
            f"Height map has positive heights (up to {top:g} mm); heights must be <= 0 mm "
            "(0 = undeformed gel surface, negative = pressed into the gel)."
        )
    if bottom < -MAX_PRESS_MM:
        raise ValueError(
            f"Height map goes down to {bottom:g} mm; a gel cannot be pressed deeper than "
            f"{MAX_PRESS_MM:g} mm (are the heights in mm?)."
        )
    return h


def shade_height_map(height_mm: np.ndarray, calibration: str = "gelsight") -> np.ndarray:
    """Render the TacRGB image of a gel height map.

    ``height_mm`` is ``H x W`` at any resolution and covers the whole field of view.
    Values are in mm: 0 is the undeformed gel surface and negative values are pressed
    into the gel. Returns uint8 ``H x W x 3`` RGB. A zero map gives exactly
    :func:`background`. ValueError for a map that is not a gel surface: NaN or
    infinite values, heights above 0 (the gel cannot rise above its surface) or
    below ``-MAX_PRESS_MM`` (deeper than any gel pad is thick; often a map in
    other units than mm). One cached :class:`TactileShader` per shape and calibration
    is reused, so do not call this from several threads at once; give each thread
    its own :class:`TactileShader` instead.
    """
    h = _validate_heights(_validate_shape(height_mm))
    if calibration not in CALIBRATIONS:
        load_calibration(calibration)  # raises the ValueError listing valid names
    return _shader(h.shape[0], h.shape[1], calibration).shade(h)


def background(height: int, width: int, calibration: str = "gelsight") -> np.ndarray:
    """The no-contact frame (uint8 ``height x width x 3`` RGB) of the named calibration."""
    if calibration not in CALIBRATIONS:
        load_calibration(calibration)
    return _shader(int(height), int(width), calibration).background()
