"""Fidelity metrics: imagined vs real tactile observations on held-out episodes.

Two representations are scored:

* **TacFF**, ``N x 10 x 14 x 3`` float32 newtons, channels ``[normal, shear_x,
  shear_y]``: :func:`force_direction_cosine` (direction of the per-cell force
  vector) and :func:`force_field_errors` (per-cell MAE, per-frame total normal
  force MAE, contact/no-contact accuracy).
* **TacRGB**, ``N x H x W x 3`` images (uint8, or float in [0, 1]): :func:`ssim`,
  :func:`contact_region_ssim`, :func:`psnr` and, when its weights are on this
  machine (``tacimag fetch-weights lpips``), :func:`lpips` (v0.1, AlexNet).

:func:`baseline_predictions` gives the trivial floors ("zero force" or
"background image", and "training mean"); :func:`nearest_neighbour_predictions`
a fair non-learned predictor from the model's own inputs (the real tactile of the
training frame whose conditioning is nearest). :func:`fidelity_report` scores a
model and the baselines into one JSON-ready dict, over all frames and again over
the contact frames only (:func:`contact_frames`: frames whose REAL signal shows
contact), with a per-metric verdict (:func:`beats_baselines`), and
:func:`format_markdown_table` prints it. :func:`uncertainty_report` scores the
spread of K samples per frame: how well calibrated the contact probability is
(:func:`expected_calibration_error`) and whether the spread ranks the frames by
their actual error (:func:`rank_correlation`). Everything is NumPy / OpenCV except
LPIPS, which imports torch lazily and never downloads anything.

Images: uint8 arrays are divided by 255; floating-point arrays are taken to be in
[0, 1] already. A single ``H x W x 3`` image counts as a batch of one.
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "DEFAULT_CONTACT_NORMAL_N",
    "DEFAULT_PIXEL_THRESHOLD",
    "DEFAULT_MASK_DILATE_PX",
    "DEFAULT_RELATIVE_FORCE_THRESHOLD",
    "DEFAULT_NN_IMAGE_SIZE",
    "DEFAULT_NN_MAX_TRAIN",
    "PSNR_CAP_DB",
    "force_direction_cosine",
    "force_field_errors",
    "ssim_map",
    "ssim_per_image",
    "ssim",
    "contact_mask",
    "contact_region_ssim",
    "psnr_per_image",
    "psnr",
    "DEFAULT_LPIPS_NET",
    "LPIPS_MIN_SIDE",
    "lpips_available",
    "lpips_size_problem",
    "lpips_per_image",
    "lpips",
    "baseline_predictions",
    "contact_frames",
    "downsample_grey",
    "nearest_neighbour_predictions",
    "METRIC_DIRECTIONS",
    "beats_baselines",
    "fidelity_report",
    "format_markdown_table",
    "DEFAULT_CALIBRATION_BINS",
    "CONTACT_ECE_TARGET",
    "SPREAD_ERROR_RHO_TARGET",
    "contact_probability",
    "expected_calibration_error",
    "rank_correlation",
    "uncertainty_report",
    "format_uncertainty_markdown",
    "FEW_STEP_METRICS",
    "format_few_step_markdown",
]

# --- defaults (quoted in the docs; change them here only) -------------------------
DEFAULT_RELATIVE_FORCE_THRESHOLD = 0.05  # fraction of the max real cell magnitude
FORCE_ZERO_EPS_N = 1e-6  # an imagined cell vector this short counts as cosine 0
DEFAULT_CONTACT_NORMAL_N = 0.05  # total normal force (N) above which a frame is in contact
DEFAULT_PIXEL_THRESHOLD = 5.0  # 0..255; real-vs-background difference for contact pixels
DEFAULT_MASK_DILATE_PX = 3  # radius (px) of the elliptical dilation of the contact mask
PSNR_CAP_DB = 100.0  # PSNR of identical images (and the cap for all images)
DEFAULT_NN_IMAGE_SIZE = 16  # nearest-neighbour baseline: camera image as size x size grey
DEFAULT_NN_MAX_TRAIN = 3000  # nearest-neighbour baseline: at most this many training frames
DEFAULT_CALIBRATION_BINS = 10  # equal-width probability bins of the reliability diagram / ECE
CONTACT_ECE_TARGET = 0.05  # issue 13: contact ECE at most this on held-out episodes
SPREAD_ERROR_RHO_TARGET = 0.5  # issue 13: spread-error Spearman correlation at least this
# columns of the few-step table (fidelity per number of DDIM steps), the headline metric first
FEW_STEP_METRICS = {"tacff": ("force_cosine", "mae_n", "total_normal_mae_n", "contact_accuracy"),
                    "tacrgb": ("ssim", "contact_ssim", "psnr_db")}

SSIM_SIGMA = 1.5
SSIM_WIN = 11  # 2 * int(3.5 * sigma + 0.5) + 1, the window scikit-image uses for sigma 1.5
SSIM_K1 = 0.01
SSIM_K2 = 0.03
_SSIM_PAD = (SSIM_WIN - 1) // 2
_SSIM_CHUNK = 32  # images per vectorised step (bounds the float32 temporaries)


# =================================================================================
# TacFF
# =================================================================================
def _force_pair(real, imagined) -> tuple[np.ndarray, np.ndarray]:
    r = np.asarray(real, dtype=np.float64)
    i = np.asarray(imagined, dtype=np.float64)
    if r.shape != i.shape:
        raise ValueError(f"real {r.shape} and imagined {i.shape} differ in shape")
    if r.ndim < 2 or r.shape[-1] != 3:
        raise ValueError(f"force fields must be (..., 3) [normal, shear_x, shear_y], got {r.shape}")
    if r.ndim == 3:  # one frame
        r, i = r[None], i[None]
    return r.reshape(len(r), -1, 3), i.reshape(len(i), -1, 3)


def force_direction_cosine(real, imagined, threshold: float | None = None, *,
                           relative: float = DEFAULT_RELATIVE_FORCE_THRESHOLD) -> dict:
    """Mean cosine similarity of the per-cell force vectors, over real contact cells.

    Definition. For every frame ``t`` and taxel cell ``c`` let ``r = real[t, c]`` and
    ``m = imagined[t, c]`` be the 3-vectors ``[normal, shear_x, shear_y]`` in newtons.
    A cell is *evaluated* when its REAL magnitude ``|r|`` (Euclidean norm of the
    3-vector) is strictly greater than the threshold ``tau``:

    * ``threshold=None`` (default): ``tau = relative * max |r|`` over all cells of all
      frames of the evaluated set (``relative`` = 0.05, i.e. 5 % of the largest real
      cell force);
    * ``threshold=x``: ``tau = x`` newtons (absolute).

    The cell's score is ``cos = (r . m) / (|r| |m|)``, clipped to [-1, 1]; a cell
    whose imagined vector is (numerically) zero, ``|m| <= 1e-6`` N, scores 0 (no
    direction predicted counts as uncorrelated, not as undefined). The metric is
    the plain mean of the cell scores pooled over all evaluated cells of all
    frames, so every evaluated cell weighs the same. A frame is *in contact* when
    at least one of its cells is evaluated; frames not in contact contribute
    nothing. If no cell passes (e.g. an all-zero real set) the cosine is NaN.

    Args:
        real, imagined: ``(N, 10, 14, 3)`` (or any ``(N, ..., 3)``; one frame
            ``(10, 14, 3)`` is a batch of one), newtons.
        threshold: absolute threshold in newtons, or None for the relative rule.
        relative: fraction of the max real magnitude used when ``threshold`` is None.

    Returns:
        ``{"cosine": mean cell score (float, NaN if no cell), "n_cells": number of
        evaluated cells, "n_frames": frames in contact, "threshold_n": tau}``.
    """
    r, m = _force_pair(real, imagined)
    r_mag = np.linalg.norm(r, axis=-1)
    m_mag = np.linalg.norm(m, axis=-1)
    if threshold is None:
        tau = float(relative) * float(r_mag.max()) if r_mag.size else 0.0
    else:
        tau = float(threshold)
        if tau < 0:
            raise ValueError(f"threshold must be >= 0 newtons, got {threshold}")
    sel = r_mag > tau
    n_cells = int(sel.sum())
    n_frames = int(sel.any(axis=1).sum())
    if n_cells == 0:
        return {"cosine": float("nan"), "n_cells": 0, "n_frames": 0, "threshold_n": tau}
    dot = np.einsum("ij,ij->i", r[sel], m[sel])
    rm, mm = r_mag[sel], m_mag[sel]
    nonzero = mm > FORCE_ZERO_EPS_N
    cos = np.zeros(n_cells)
    cos[nonzero] = np.clip(dot[nonzero] / (rm[nonzero] * mm[nonzero]), -1.0, 1.0)
    return {"cosine": float(cos.mean()), "n_cells": n_cells, "n_frames": n_frames,
            "threshold_n": tau}


def force_field_errors(real, imagined, threshold: float = DEFAULT_CONTACT_NORMAL_N) -> dict:
    """Magnitude errors of an imagined force field and its contact/no-contact call.

    Definitions (``real``, ``imagined``: ``(N, 10, 14, 3)`` newtons):

    * ``mae_n``: mean absolute error over all frames, cells and the three channels
      ``[normal, shear_x, shear_y]``, in newtons (per-cell, per-channel).
    * ``total_normal_mae_n``: the total normal force of a frame is the sum of the
      normal channel over its 140 cells; this is the mean over frames of
      ``|total_real - total_imagined|``, in newtons.
    * ``contact_accuracy``: a frame is *in contact* when its total normal force is
      strictly greater than ``threshold`` newtons (default 0.05 N); the fraction of
      frames where the imagined contact state equals the real one.
    * ``roughness_mae``: the mean over frames of ``|roughness_real -
      roughness_imagined|`` (:func:`normal_roughness`, dimensionless): whether the
      imagined field has the real one's texture.

    Returns:
        ``{"mae_n", "total_normal_mae_n", "contact_accuracy", "roughness_mae",
        "contact_threshold_n", "n_frames", "n_contact_frames_real",
        "n_contact_frames_imagined"}``.
    """
    r, m = _force_pair(real, imagined)

    def grid(frames) -> np.ndarray:  # (N, rows, cols, 3): roughness needs the cells' layout
        frames = np.asarray(frames)
        return frames[None] if frames.ndim == 3 else frames

    tr = r[..., 0].sum(axis=1)
    tm = m[..., 0].sum(axis=1)
    cr = tr > float(threshold)
    cm = tm > float(threshold)
    return {
        "mae_n": float(np.abs(r - m).mean()),
        "total_normal_mae_n": float(np.abs(tr - tm).mean()),
        "contact_accuracy": float((cr == cm).mean()),
        "roughness_mae": float(np.abs(normal_roughness(grid(real), threshold)
                                      - normal_roughness(grid(imagined), threshold)).mean()),
        "contact_threshold_n": float(threshold),
        "n_frames": len(r),
        "n_contact_frames_real": int(cr.sum()),
        "n_contact_frames_imagined": int(cm.sum()),
    }


def normal_roughness(frames, threshold: float = DEFAULT_CONTACT_NORMAL_N) -> np.ndarray:
    """(N, 10, 14, 3) newtons -> (N,) dimensionless: how textured each pressure field is.

    The sum over interior cells of |discrete Laplacian| of the normal channel,
    divided by the frame's total normal force; 0 for frames without contact
    (total <= ``threshold``). A smooth pressed sphere scores ~0.43 on the sorting
    pad and the dimpled golf ball ~0.70: it is the ball's texture, which total
    force and per-cell errors average away.
    """
    normal = np.asarray(frames, dtype=np.float64)[..., 0]
    laplacian = (4 * normal[:, 1:-1, 1:-1] - normal[:, :-2, 1:-1] - normal[:, 2:, 1:-1]
                 - normal[:, 1:-1, :-2] - normal[:, 1:-1, 2:])
    total = normal.reshape(len(normal), -1).sum(1)
    rough = np.abs(laplacian).reshape(len(normal), -1).sum(1) / np.maximum(total, 1e-12)
    return np.where(total > float(threshold), rough, 0.0)


# =================================================================================
# TacRGB
# =================================================================================
def _as_batch(x) -> np.ndarray:
    """(N, H, W, C) array; a single (H, W, C) image becomes a batch of one."""
    x = np.asarray(x)
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4:
        raise ValueError(f"images must be (N, H, W, C) or (H, W, C), got shape {x.shape}")
    if x.dtype != np.uint8 and not np.issubdtype(x.dtype, np.floating):
        raise TypeError(f"images must be uint8 (0..255) or float (0..1), got {x.dtype}")
    return x


def _unit(x: np.ndarray) -> np.ndarray:
    """float32 in [0, 1]: uint8 / 255, floats as they are."""
    if x.dtype == np.uint8:
        return x.astype(np.float32) * np.float32(1.0 / 255.0)
    return x.astype(np.float32, copy=False)


def _unit64(x: np.ndarray) -> np.ndarray:
    """float64 in [0, 1] (for exact error sums)."""
    return x / 255.0 if x.dtype == np.uint8 else x.astype(np.float64, copy=False)


def _image_pair(a, b) -> tuple[np.ndarray, np.ndarray]:
    a, b = _as_batch(a), _as_batch(b)
    if a.shape != b.shape:
        raise ValueError(f"image batches differ in shape: {a.shape} vs {b.shape}")
    return a, b


def _gauss(img: np.ndarray) -> np.ndarray:
    # BORDER_REFLECT (abc|cba) is scipy.ndimage's mode "reflect", as scikit-image uses;
    # the 11-tap kernel is exp(-x^2 / 2 sigma^2) normalised, as scipy's with truncate 3.5.
    return cv2.GaussianBlur(img, (SSIM_WIN, SSIM_WIN), SSIM_SIGMA, sigmaY=SSIM_SIGMA,
                            borderType=cv2.BORDER_REFLECT)


def _ssim_map_one(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(H, W) channel-mean SSIM map of two float32 (H, W, C) images in [0, 1]."""
    c1 = np.float32((SSIM_K1 * 1.0) ** 2)
    c2 = np.float32((SSIM_K2 * 1.0) ** 2)
    ux, uy = _gauss(x), _gauss(y)
    uxuy = ux * uy
    uu = ux * ux
    uu += uy * uy  # ux^2 + uy^2
    vxy = _gauss(x * y)
    vxy -= uxuy
    vv = _gauss(x * x)
    vv += _gauss(y * y)
    vv -= uu  # vx + vy
    num = (2 * uxuy + c1) * (2 * vxy + c2)
    den = (uu + c1) * (vv + c2)
    num /= den
    out = num[..., 0].copy()
    for k in range(1, num.shape[-1]):  # faster than mean(axis=-1) over a short last axis
        out += num[..., k]
    out *= np.float32(1.0 / num.shape[-1])
    return out


def ssim_map(a, b) -> np.ndarray:
    """Per-pixel SSIM, averaged over the colour channels: ``(N, H, W)`` float32.

    Each channel's map is Wang et al.'s (2004) SSIM with a Gaussian window
    (sigma 1.5, 11 x 11, weights normalised), K1 = 0.01, K2 = 0.03, data range 1
    (images in [0, 1]), population (not sample) covariances; the window is
    reflected at the image border (``abc|cba``). This is scikit-image's
    ``structural_similarity(..., gaussian_weights=True, sigma=1.5,
    use_sample_covariance=False, data_range=1.0, full=True)`` map, channel-averaged.
    """
    a, b = _image_pair(a, b)
    n, h, w, c = a.shape
    if min(h, w) < SSIM_WIN:
        raise ValueError(f"images must be at least {SSIM_WIN} x {SSIM_WIN} for SSIM, got {h} x {w}")
    if c > 128:
        raise ValueError(f"at most 128 channels are supported, got {c}")
    out = np.empty((n, h, w), dtype=np.float32)
    for s in range(0, n, _SSIM_CHUNK):
        xa, xb = _unit(a[s:s + _SSIM_CHUNK]), _unit(b[s:s + _SSIM_CHUNK])
        for k in range(len(xa)):
            out[s + k] = _ssim_map_one(xa[k], xb[k])
    return out


def ssim_per_image(a, b) -> np.ndarray:
    """SSIM of each image pair, ``(N,)`` float64 (see :func:`ssim`)."""
    m = ssim_map(a, b)
    p = _SSIM_PAD
    return m[:, p:-p, p:-p].mean(axis=(1, 2), dtype=np.float64)


def ssim(a, b) -> float:
    """Mean SSIM over a batch of image pairs (uint8 / 255 or float in [0, 1]).

    Definition: per image and colour channel, the Gaussian-window SSIM map of
    :func:`ssim_map` is averaged over the pixels at least 5 px (the window radius)
    from the border; the image's SSIM is the mean over its channels; the result is
    the mean over the batch. Matches ``skimage.metrics.structural_similarity(a, b,
    channel_axis=-1, data_range=1.0, gaussian_weights=True, sigma=1.5,
    use_sample_covariance=False)`` per image (to float32 rounding, ~1e-6).
    """
    return float(ssim_per_image(a, b).mean())


def contact_mask(real, background, threshold: float = DEFAULT_PIXEL_THRESHOLD,
                 dilate_px: int = DEFAULT_MASK_DILATE_PX) -> np.ndarray:
    """Contact region of each real frame: ``(N, H, W)`` bool.

    A pixel is in contact when the REAL image departs from the no-contact
    background, ``max over channels |real - background| > threshold`` with both on
    the 0..255 scale (float images are multiplied by 255 first), and the mask is
    then dilated by an elliptical structuring element of radius ``dilate_px``
    (``(2 r + 1) x (2 r + 1)``) so the region's rim, where the SSIM window straddles
    the contact edge, is included. ``background`` is one ``(H, W, 3)`` frame or one
    per real frame.
    """
    real = _as_batch(real)
    bg = np.asarray(background)
    if bg.ndim == 3:
        bg = bg[None]
    if bg.shape[1:] != real.shape[1:] or bg.shape[0] not in (1, real.shape[0]):
        raise ValueError(f"background {np.asarray(background).shape} does not fit "
                         f"real {real.shape}")
    kernel = None
    if dilate_px > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1,) * 2)
    thr = np.float32(threshold / 255.0)
    bgu = _unit(_as_batch(bg))
    out = np.empty(real.shape[:3], dtype=bool)
    for t in range(len(real)):
        d = np.abs(_unit(real[t]) - bgu[t if len(bgu) > 1 else 0]).max(axis=-1) > thr
        if kernel is not None and d.any():
            d = cv2.dilate(d.astype(np.uint8), kernel).astype(bool)
        out[t] = d
    return out


def contact_region_ssim(real, imagined, background, threshold: float = DEFAULT_PIXEL_THRESHOLD,
                        *, dilate_px: int = DEFAULT_MASK_DILATE_PX, return_count: bool = False):
    """SSIM restricted to the contact region of the REAL frame.

    Definition: for each frame, the channel-averaged per-pixel SSIM map of
    :func:`ssim_map` (reflected at the border, so contact at the edge counts) is
    averaged over the pixels of :func:`contact_mask` (real vs background: max
    channel difference > ``threshold`` on 0..255, default 5, dilated by an ellipse
    of radius ``dilate_px``, default 3 px). Frames whose mask is empty are skipped;
    the result is the mean over the remaining frames (each frame weighs the same),
    NaN if there is none.

    Returns:
        the mean (float), or ``(mean, n_frames_used)`` with ``return_count=True``.
    """
    real, imagined = _image_pair(real, imagined)
    mask = contact_mask(real, background, threshold, dilate_px)
    vals = _ssim_values(real, imagined, mask, whole=False)["contact_ssim"]
    vals = vals[np.isfinite(vals)]
    if len(vals) == 0:
        return (float("nan"), 0) if return_count else float("nan")
    value = float(np.mean(vals))
    return (value, len(vals)) if return_count else value


def _ssim_values(real: np.ndarray, imagined: np.ndarray, mask: np.ndarray | None,
                 whole: bool = True) -> dict[str, np.ndarray]:
    """Per-frame SSIM values from one SSIM map per frame: ``"ssim"`` (the border-cropped
    mean of :func:`ssim_per_image`, when ``whole``) and ``"contact_ssim"`` (the mean
    over ``mask[t]``, NaN where the mask is empty; when ``mask`` is given)."""
    n = len(real)
    out = {}
    if whole:
        out["ssim"] = np.empty(n)
        frames = np.arange(n)
    if mask is not None:
        out["contact_ssim"] = np.full(n, np.nan)
        if not whole:
            frames = np.flatnonzero(mask.any(axis=(1, 2)))
    p = _SSIM_PAD
    for s in range(0, len(frames), _SSIM_CHUNK):
        idx = frames[s:s + _SSIM_CHUNK]
        m = ssim_map(real[idx], imagined[idx])
        if whole:
            out["ssim"][idx] = m[:, p:-p, p:-p].mean(axis=(1, 2), dtype=np.float64)
        if mask is not None:
            for k, i in enumerate(idx):
                if mask[i].any():
                    out["contact_ssim"][i] = float(m[k][mask[i]].mean(dtype=np.float64))
    return out


def psnr_per_image(a, b) -> np.ndarray:
    """PSNR (dB) of each image pair, ``(N,)`` (see :func:`psnr`)."""
    a, b = _image_pair(a, b)
    out = np.empty(len(a))
    for t in range(len(a)):
        mse = float(np.mean((_unit64(a[t]) - _unit64(b[t])) ** 2))
        out[t] = PSNR_CAP_DB if mse <= 0.0 else min(PSNR_CAP_DB, -10.0 * math.log10(mse))
    return out


def psnr(a, b) -> float:
    """Mean PSNR in dB over a batch of image pairs on [0, 1] (uint8 / 255).

    Definition: per image, ``PSNR = 10 log10(1 / MSE)`` with MSE the mean squared
    difference over all pixels and channels; each value is capped at 100 dB
    (identical images give exactly 100 dB, never infinity); the result is the mean
    of the per-image values over the batch (not the PSNR of the pooled MSE).
    """
    return float(psnr_per_image(a, b).mean())


# =================================================================================
# LPIPS (v0.1, AlexNet or VGG-16; the converted weights of lpips_weights only)
# =================================================================================
DEFAULT_LPIPS_NET = "alex"
# LPIPS re-normalises its [-1, 1] input with the ImageNet statistics mapped to that
# range: shift = 2 * mean - 1, scale = 2 * std.
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)
# Smallest image side each trunk accepts: AlexNet's stride-4 conv and two 3/2 max-pools
# leave nothing below 31 px; VGG-16's four 2x2 pools, below 16 px.
LPIPS_MIN_SIDE = {"alex": 31, "vgg": 16}
_LPIPS_CACHE: dict = {}


def lpips_available(net: str = DEFAULT_LPIPS_NET, weights=None) -> tuple[bool, str]:
    """Whether LPIPS can be computed here, and why not (or which file it would use).

    Looks only at the local file (:func:`tacimag.imagination.lpips_weights.lpips_weights_path`,
    or ``weights``); never downloads. The file's content is checked when :func:`lpips`
    loads it.
    """
    from tacimag.imagination.lpips_weights import lpips_weights_path, lpips_weights_problem

    path = Path(weights) if weights is not None else lpips_weights_path(net)
    problem = lpips_weights_problem(net, path)
    if problem is None and importlib.util.find_spec("torch") is None:
        problem = "torch is not installed"
    if problem:
        return False, problem
    return True, f"LPIPS v0.1 ({net}) weights {path}"


def _trunk_layers(net: str) -> list:
    """torchvision's ``features`` of AlexNet / VGG-16 up to the last compared ReLU."""
    import torch.nn as nn

    if net == "alex":
        return [nn.Conv2d(3, 64, 11, stride=4, padding=2), nn.ReLU(), nn.MaxPool2d(3, 2),
                nn.Conv2d(64, 192, 5, padding=2), nn.ReLU(), nn.MaxPool2d(3, 2),
                nn.Conv2d(192, 384, 3, padding=1), nn.ReLU(),
                nn.Conv2d(384, 256, 3, padding=1), nn.ReLU(),
                nn.Conv2d(256, 256, 3, padding=1), nn.ReLU()]
    layers: list = []
    c_in = 3
    for v in (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M",
              512, 512, 512):
        if v == "M":
            layers.append(nn.MaxPool2d(2, 2))
        else:
            layers += [nn.Conv2d(c_in, v, 3, padding=1), nn.ReLU()]
            c_in = v
    return layers


# features index of the ReLU after each compared layer (torchvision numbering)
_LPIPS_TAPS = {"alex": (1, 4, 7, 9, 11), "vgg": (3, 8, 15, 22, 29)}


def _build_trunk(net: str):
    import torch.nn as nn

    class Trunk(nn.Module):
        """The convolutional trunk; returns the five compared ReLU outputs."""

        def __init__(self):
            super().__init__()
            self.features = nn.Sequential(*_trunk_layers(net))
            self.taps = _LPIPS_TAPS[net]

        def forward(self, x):
            outs = []
            for i, layer in enumerate(self.features):
                x = layer(x)
                if i in self.taps:
                    outs.append(x)
            return outs

    return Trunk()


def _lpips_net(net: str, path: Path):
    from tacimag.imagination.lpips_weights import load_lpips_weights
    from tacimag.models.checkpoint import load_module_state

    key = (net, str(path), path.stat().st_mtime_ns)
    if key not in _LPIPS_CACHE:
        tensors = load_lpips_weights(net, path)
        trunk = _build_trunk(net)
        load_module_state(trunk, {k: v for k, v in tensors.items() if k.startswith("features.")},
                          "", str(path))
        trunk.eval().requires_grad_(False)
        lin = [tensors[f"lin{k}.weight"] for k in range(5)]
        for old in [k for k in _LPIPS_CACHE if k[0] == net]:  # one network per backbone
            del _LPIPS_CACHE[old]
        _LPIPS_CACHE[key] = (trunk, lin)
    return _LPIPS_CACHE[key]


def lpips_size_problem(shape, net: str = DEFAULT_LPIPS_NET) -> str | None:
    """None when images of ``shape`` (``(..., H, W, 3)``) fit ``net``, else why not."""
    h, w = shape[-3], shape[-2]
    low = LPIPS_MIN_SIDE[net]
    if min(h, w) < low:
        return f"images of {h} x {w} px are smaller than LPIPS ({net}) accepts ({low} px a side)"
    return None


def lpips_per_image(a, b, *, net: str = DEFAULT_LPIPS_NET, weights=None,
                    batch_size: int = 16) -> np.ndarray:
    """LPIPS of each image pair, ``(N,)`` (see :func:`lpips`)."""
    from tacimag.imagination.lpips_weights import lpips_weights_path

    ok, reason = lpips_available(net, weights)
    if not ok:
        raise RuntimeError(f"LPIPS unavailable: {reason}")
    import torch

    a, b = _image_pair(a, b)
    if a.shape[-1] != 3:
        raise ValueError(f"LPIPS needs RGB images, got {a.shape[-1]} channels")
    problem = lpips_size_problem(a.shape, net)
    if problem:
        raise ValueError(problem)
    trunk, lin = _lpips_net(net, Path(weights) if weights is not None else lpips_weights_path(net))
    shift = torch.tensor([2 * m - 1 for m in _IMAGENET_MEAN]).view(1, 3, 1, 1)
    scale = torch.tensor([2 * s for s in _IMAGENET_STD]).view(1, 3, 1, 1)

    def prep(x):
        t = torch.from_numpy(np.ascontiguousarray(_unit(x))).permute(0, 3, 1, 2)
        return ((t * 2 - 1) - shift) / scale

    out = []
    with torch.inference_mode():
        for s in range(0, len(a), batch_size):
            fa = trunk(prep(a[s:s + batch_size]))
            fb = trunk(prep(b[s:s + batch_size]))
            total = 0.0
            for xa, xb, w in zip(fa, fb, lin, strict=True):
                na = xa / (xa.pow(2).sum(dim=1, keepdim=True).sqrt() + 1e-10)
                nb = xb / (xb.pow(2).sum(dim=1, keepdim=True).sqrt() + 1e-10)
                d = (na - nb).pow(2) * w.view(1, -1, 1, 1)
                total = total + d.sum(dim=1).mean(dim=(1, 2))
            out.append(total.double().numpy())
    return np.concatenate(out)


def lpips(a, b, *, net: str = DEFAULT_LPIPS_NET, weights=None, batch_size: int = 16) -> float:
    """Mean LPIPS (v0.1: ImageNet trunk, linear-calibrated) over a batch of image pairs.

    Definition (as the ``lpips`` package computes it): images in [0, 1] are mapped to
    [-1, 1] and re-normalised with the ImageNet statistics in that range
    (``(x - (2 mean - 1)) / (2 std)``); the ReLU outputs of five layers of the trunk
    (AlexNet's conv1..conv5, or VGG-16's relu1_2, 2_2, 3_3, 4_3, 5_3) are unit-normalised
    along the channel axis (``f / (||f||_2 + 1e-10)``); per layer, the squared difference
    of the two images' normalised features is weighted per channel by the LPIPS linear
    (1 x 1, no bias) weights and summed over channels, then averaged over the spatial
    positions; the five layer values are summed. The result is the mean over the batch.
    No resizing is done; each side must be at least :data:`LPIPS_MIN_SIDE` px. Weights:
    the converted safetensors file only (``tacimag fetch-weights lpips``; ``weights``
    overrides the path), refused unless it holds the pinned tensors.

    Raises:
        RuntimeError: the weights (or torch) are not available, with the reason.
        CheckpointError: the weights file is damaged or holds other weights.
    """
    return float(lpips_per_image(a, b, net=net, weights=weights, batch_size=batch_size).mean())


# =================================================================================
# Baselines and the report
# =================================================================================
_MODALITIES = {"tacff": "tacff", "ff": "tacff", "tacrgb": "tacrgb", "rgb": "tacrgb"}


def _modality(modality: str) -> str:
    key = str(modality).lower().replace("_", "").replace("-", "")
    if key not in _MODALITIES:
        raise ValueError(f"modality must be 'tacff' or 'tacrgb', got {modality!r}")
    return _MODALITIES[key]


def _frame_mean(frames: np.ndarray) -> np.ndarray:
    frames = np.asarray(frames)
    mean = frames.mean(axis=0, dtype=np.float64)
    if frames.dtype == np.uint8:
        return np.clip(np.rint(mean), 0, 255).astype(np.uint8)
    return mean.astype(frames.dtype if np.issubdtype(frames.dtype, np.floating) else np.float32)


def _tile(frame: np.ndarray, n: int) -> np.ndarray:
    frame = np.asarray(frame)
    return np.broadcast_to(frame, (int(n),) + frame.shape)


def baseline_predictions(train_tactile, n: int, background=None,
                         modality: str = "tacff") -> dict[str, np.ndarray]:
    """Trivial predictions that set the floor a model must beat.

    * TacFF: ``"baseline_zero"`` (all-zero force field) and ``"baseline_train_mean"``
      (the per-cell, per-channel mean over the training frames).
    * TacRGB: ``"baseline_background"`` (the no-contact background frame, required)
      and ``"baseline_train_mean"`` (per-pixel mean over the training frames, rounded
      back to uint8 for uint8 data).

    Args:
        train_tactile: training frames ``(M, ...)`` of the modality.
        n: number of frames in the evaluated set.
        background: ``(H, W, 3)`` no-contact frame (TacRGB only).

    Returns:
        name -> ``(n, ...)`` array shaped like the evaluated set (read-only
        broadcast views of one frame: copy before writing).
    """
    mod = _modality(modality)
    train = np.asarray(train_tactile)
    if train.ndim < 2 or len(train) == 0:
        raise ValueError(f"train_tactile must be a non-empty (M, ...) array, got {train.shape}")
    mean = _frame_mean(train)
    if mod == "tacff":
        return {"baseline_zero": _tile(np.zeros_like(mean), n),
                "baseline_train_mean": _tile(mean, n)}
    if background is None:
        raise ValueError("the TacRGB 'background image' baseline needs the background frame")
    bg = np.asarray(background)
    if bg.shape != mean.shape:
        raise ValueError(f"background {bg.shape} does not match the frames {mean.shape}")
    return {"baseline_background": _tile(bg, n), "baseline_train_mean": _tile(mean, n)}


def _json_value(v):
    if isinstance(v, dict):
        return {k: _json_value(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_value(x) for x in v]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return None if not math.isfinite(v) else v
    return v


# --- contact frames -----------------------------------------------------------------
def contact_frames(modality: str, real, background=None, *,
                   contact_threshold_n: float = DEFAULT_CONTACT_NORMAL_N,
                   pixel_threshold: float = DEFAULT_PIXEL_THRESHOLD) -> np.ndarray:
    """Which frames are *contact frames*, judged on the REAL signal: ``(N,)`` bool.

    * TacFF: the frame's total normal force (the normal channel summed over its
      cells) is strictly greater than ``contact_threshold_n`` newtons (default
      0.05 N): the contact state of :func:`force_field_errors`.
    * TacRGB: the frame's :func:`contact_mask` is not empty, i.e. at least one pixel
      departs from the no-contact ``background`` by more than ``pixel_threshold``
      (0..255 scale, default 5) in some channel: exactly the frames that
      :func:`contact_region_ssim` scores.
    """
    mod = _modality(modality)
    if mod == "tacff":
        r, _ = _force_pair(real, real)
        return r[..., 0].sum(axis=1) > float(contact_threshold_n)
    if background is None:
        raise ValueError("TacRGB contact frames need the no-contact background frame")
    return contact_mask(real, background, pixel_threshold, dilate_px=0).any(axis=(1, 2))


# --- nearest-neighbour baseline ------------------------------------------------------
def downsample_grey(images, size: int = DEFAULT_NN_IMAGE_SIZE) -> np.ndarray:
    """Camera images as ``(N, size, size)`` float32 grey in [0, 1].

    ``(N, H, W, 3)`` RGB images become grey with OpenCV's ``RGB2GRAY`` weights
    (0.299 R + 0.587 G + 0.114 B); ``(N, H, W)`` and ``(N, H, W, 1)`` are grey
    already. Each is resized to ``size x size`` with ``cv2.INTER_AREA`` (the mean
    over each output pixel's area). uint8 is divided by 255, floats are taken to be
    in [0, 1]. Applying it to its own output changes nothing.
    """
    x = np.asarray(images)
    if x.ndim == 4 and x.shape[-1] == 1:
        x = x[..., 0]
    if x.ndim not in (3, 4) or (x.ndim == 4 and x.shape[-1] != 3):
        raise ValueError(f"images must be (N, H, W, 3) RGB or (N, H, W) grey, got {x.shape}")
    if x.dtype != np.uint8 and not np.issubdtype(x.dtype, np.floating):
        raise TypeError(f"images must be uint8 (0..255) or float (0..1), got {x.dtype}")
    size = int(size)
    if size < 1:
        raise ValueError(f"size must be >= 1, got {size}")
    out = np.empty((len(x), size, size), dtype=np.float32)
    for t in range(len(x)):
        g = np.ascontiguousarray(_unit(x[t]))
        if g.ndim == 3:
            g = cv2.cvtColor(g, cv2.COLOR_RGB2GRAY)
        out[t] = g if g.shape == (size, size) else cv2.resize(
            g, (size, size), interpolation=cv2.INTER_AREA)
    return out


def _rows(x, n: int, what: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if len(x) != n:
        raise ValueError(f"{what} has {len(x)} rows, expected {n}")
    return x.reshape(n, -1)


def nearest_neighbour_index(train_images, train_state, images, state, *,
                            image_size: int = DEFAULT_NN_IMAGE_SIZE,
                            max_train: int | None = DEFAULT_NN_MAX_TRAIN,
                            chunk: int = 1024) -> tuple[np.ndarray, dict]:
    """For every query frame, the index of the training frame with the nearest conditioning.

    A frame's conditioning has two parts, the model's own inputs: (a) the camera
    image as :func:`downsample_grey` (``image_size x image_size`` grey, flattened)
    and (b) the proprioception state vector. Every feature of a part is
    standardised with its mean and standard deviation over the training frames
    used (a feature constant over them is only centred: it cannot change which
    frame is nearest), and each part is then divided by the square root of its
    number of features, so the image and the state weigh the same in the distance
    whatever their sizes and units. The nearest training frame is the one at the
    smallest Euclidean distance (the first one on ties). With more than
    ``max_train`` training frames, ``max_train`` of them evenly spaced over the
    given order are used (None: all of them).

    Args:
        train_images: ``(M, H, W, 3)`` camera images (uint8 or float in [0, 1]) or
            grey ``(M, h, w)`` ones, e.g. already :func:`downsample_grey`-ed.
        train_state: ``(M, D)`` proprioception (``D`` may be 0; None: no state).
        images, state: the query frames, the same way.

    Returns:
        ``(index, info)``: ``(N,)`` int64 indices into the given training frames and
        ``{"n_train_frames": used, "n_train_frames_given": M, "image_size",
        "state_dim", "median_distance"}``.
    """
    g_train = downsample_grey(train_images, image_size).reshape(len(train_images), -1)
    g_query = downsample_grey(images, image_size).reshape(len(images), -1)
    m, n = len(g_train), len(g_query)
    if m == 0:
        raise ValueError("the nearest-neighbour baseline needs at least one training frame")
    s_train = np.zeros((m, 0)) if train_state is None else _rows(train_state, m, "train_state")
    s_query = np.zeros((n, 0)) if state is None else _rows(state, n, "state")
    if s_train.shape[1] != s_query.shape[1]:
        raise ValueError(f"state vectors differ in length: training {s_train.shape[1]}, "
                         f"query {s_query.shape[1]}")
    used = np.arange(m)
    if max_train is not None and m > int(max_train):
        if int(max_train) < 1:
            raise ValueError(f"max_train must be >= 1, got {max_train}")
        used = np.unique(np.linspace(0, m - 1, int(max_train)).round().astype(np.int64))
    parts_t, parts_q = [], []
    for t, q in ((g_train[used].astype(np.float64), g_query.astype(np.float64)),
                 (s_train[used], s_query)):
        if t.shape[1] == 0:
            continue
        mu, sd = t.mean(axis=0), t.std(axis=0)
        sd = np.where(sd > 1e-9 * (1.0 + np.abs(mu)), sd, 1.0)
        w = 1.0 / math.sqrt(t.shape[1])
        parts_t.append((t - mu) / sd * w)
        parts_q.append((q - mu) / sd * w)
    ft, fq = np.concatenate(parts_t, axis=1), np.concatenate(parts_q, axis=1)
    ft_sq = np.einsum("ij,ij->i", ft, ft)
    index = np.empty(n, dtype=np.int64)
    best = np.empty(n)
    for s in range(0, n, max(1, int(chunk))):
        q = fq[s:s + chunk]
        d2 = np.einsum("ij,ij->i", q, q)[:, None] - 2.0 * (q @ ft.T) + ft_sq[None]
        j = d2.argmin(axis=1)
        index[s:s + chunk] = used[j]
        best[s:s + chunk] = d2[np.arange(len(q)), j]
    info = {"n_train_frames": len(used), "n_train_frames_given": m, "image_size": int(image_size),
            "state_dim": int(s_train.shape[1]),
            "median_distance": float(np.median(np.sqrt(np.maximum(best, 0.0)))) if n else None}
    return index, info


def nearest_neighbour_predictions(train_images, train_state, train_tactile, images, state, *,
                                  image_size: int = DEFAULT_NN_IMAGE_SIZE,
                                  max_train: int | None = DEFAULT_NN_MAX_TRAIN,
                                  chunk: int = 1024) -> tuple[np.ndarray, dict]:
    """Nearest-neighbour baseline: each query frame gets the REAL tactile of the training
    frame whose conditioning (camera + proprioception) is nearest, as
    :func:`nearest_neighbour_index` defines it. A fair non-learned predictor from
    the model's own inputs.

    Returns:
        ``(predictions, info)``: ``(N, ...)`` copies of training frames of
        ``train_tactile`` (its dtype) and the info of :func:`nearest_neighbour_index`.
    """
    train_tactile = np.asarray(train_tactile)
    if len(train_tactile) != len(train_images):
        raise ValueError(f"train_tactile has {len(train_tactile)} frames, train_images "
                         f"{len(train_images)}")
    index, info = nearest_neighbour_index(train_images, train_state, images, state,
                                          image_size=image_size, max_train=max_train,
                                          chunk=chunk)
    return train_tactile[index], info


# --- which is better ------------------------------------------------------------------
# +1: higher is better, -1: lower is better (the metrics of a report row)
METRIC_DIRECTIONS = {"force_cosine": 1, "mae_n": -1, "total_normal_mae_n": -1,
                     "roughness_mae": -1, "contact_accuracy": 1, "ssim": 1, "contact_ssim": 1,
                     "psnr_db": 1, "lpips": -1}
_METRIC_BEST = {"force_cosine": 1.0, "mae_n": 0.0, "total_normal_mae_n": 0.0,
                "roughness_mae": 0.0,
                "contact_accuracy": 1.0, "ssim": 1.0, "contact_ssim": 1.0,
                "psnr_db": PSNR_CAP_DB, "lpips": 0.0}
_BEST_TOL = 1e-6


def _value(v) -> float | None:
    if v is None or isinstance(v, bool):
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def beats_baselines(model_row: dict, baseline_rows) -> dict[str, bool | None]:
    """Per metric of ``model_row``: is the model better than EVERY one of ``baseline_rows``?

    Better is strictly higher for force_cosine, contact_accuracy, ssim, contact_ssim
    and psnr_db, strictly lower for mae_n, total_normal_mae_n and lpips
    (:data:`METRIC_DIRECTIONS`); a tie at the metric's best attainable value (1 for
    cosine, accuracy and SSIM, 0 for the errors and LPIPS, the 100 dB cap for
    PSNR, within 1e-6) counts as better, since nothing can do better (e.g. contact
    accuracy 1 on contact frames, which a constant in-contact prediction also
    reaches). None where the model's or a baseline's value is missing (NaN / None:
    LPIPS not computed, no contact frame...) or there is no baseline row.
    """
    rows = list(baseline_rows.values()) if isinstance(baseline_rows, dict) else list(baseline_rows)
    out: dict[str, bool | None] = {}
    for metric, sign in METRIC_DIRECTIONS.items():
        if metric not in model_row:
            continue
        m = _value(model_row[metric])
        others = [_value(r.get(metric)) for r in rows]
        if m is None or not others or any(b is None for b in others):
            out[metric] = None
            continue
        best = _METRIC_BEST[metric]
        out[metric] = all(sign * (m - b) > 0 or (abs(m - best) <= _BEST_TOL
                                                and abs(b - best) <= _BEST_TOL)
                          for b in others)
    return out


# --- the report -----------------------------------------------------------------------
def _tacff_row(real, pred, cos_threshold, contact_n) -> dict:
    if len(real) == 0:
        return {"force_cosine": float("nan"), "force_cosine_n_cells": 0,
                "force_cosine_n_frames": 0, "mae_n": float("nan"),
                "total_normal_mae_n": float("nan"), "roughness_mae": float("nan"),
                "contact_accuracy": float("nan")}
    cos = force_direction_cosine(real, pred, threshold=cos_threshold)
    err = force_field_errors(real, pred, contact_n)
    return {"force_cosine": cos["cosine"], "force_cosine_n_cells": cos["n_cells"],
            "force_cosine_n_frames": cos["n_frames"], "mae_n": err["mae_n"],
            "total_normal_mae_n": err["total_normal_mae_n"],
            "roughness_mae": err["roughness_mae"], "contact_accuracy": err["contact_accuracy"]}


def _tacrgb_values(real, pred, mask, use_lpips) -> dict:
    """Per-frame SSIM, contact SSIM (NaN without contact), PSNR and LPIPS (or None)."""
    values = _ssim_values(real, pred, mask)
    values["psnr_db"] = psnr_per_image(real, pred)
    values["lpips"] = lpips_per_image(real, pred) if use_lpips else None
    return values


def _mean(x: np.ndarray) -> float:
    return float(x.mean()) if len(x) else float("nan")


def _tacrgb_row(values: dict, idx: np.ndarray | None = None) -> dict:
    """A report row from :func:`_tacrgb_values`, over the frames ``idx`` (None: all)."""
    def take(x):
        return x if idx is None else x[idx]

    cs = take(values["contact_ssim"])
    cs = cs[np.isfinite(cs)]
    return {"ssim": _mean(take(values["ssim"])), "contact_ssim": _mean(cs),
            "contact_ssim_n_frames": len(cs), "psnr_db": _mean(take(values["psnr_db"])),
            "lpips": None if values["lpips"] is None else _mean(take(values["lpips"]))}


def _fit(prediction, real: np.ndarray, n: int, what: str) -> np.ndarray:
    p = np.asarray(prediction)
    if p.shape == real.shape:
        return p
    if p.shape == real.shape[1:]:
        return _tile(p, n)
    raise ValueError(f"{what} {p.shape} fits neither the frames {real.shape[1:]} "
                     f"nor the set {real.shape}")


def fidelity_report(modality: str, real, imagined, background=None, train_mean=None, *,
                    nn_prediction=None, nn_info: dict | None = None,
                    force_threshold: float | None = None,
                    contact_threshold_n: float = DEFAULT_CONTACT_NORMAL_N,
                    pixel_threshold: float = DEFAULT_PIXEL_THRESHOLD,
                    dilate_px: int = DEFAULT_MASK_DILATE_PX,
                    compute_lpips: bool = True) -> dict:
    """Score the model and the baselines on one evaluated set, over all frames and over
    the contact frames only.

    Args:
        modality: ``"tacff"`` or ``"tacrgb"``.
        real, imagined: the evaluated set and the model's imagination of it.
        background: no-contact frame ``(H, W, 3)``; required for TacRGB (contact
            region and the background baseline), ignored for TacFF.
        train_mean: the training-mean frame (one frame, or an array shaped like
            ``real``); when None the ``"baseline_train_mean"`` row is left out.
        nn_prediction: the nearest-neighbour baseline's prediction of every frame,
            shaped like ``real`` (:func:`nearest_neighbour_predictions`); when None
            the ``"baseline_nn"`` row is left out. ``nn_info`` (its info dict) is
            kept under ``settings["nearest_neighbour"]``.
        force_threshold: absolute cell threshold (N) for the cosine, None for the
            relative rule (5 % of the max real cell magnitude); the threshold is
            derived from ALL of ``real`` so it is the same for every row, the
            contact-frame rows included.
        compute_lpips: set False to skip LPIPS even when its weights exist. LPIPS (v0.1,
            AlexNet) is TacRGB's only; for TacFF it is "not applicable" (a 10 x 14 force
            field is not an image an ImageNet network has features for).

    Contact frames are those of :func:`contact_frames` (decided on ``real``); every
    row is computed again over them, with the same definitions (so on them
    ``contact_accuracy`` is the fraction of contact frames predicted in contact).

    Returns:
        JSON-ready dict (NaN becomes None): ``{"modality", "n_frames", "settings",
        "model": {...}, "baseline_zero" (TacFF) or "baseline_background" (TacRGB):
        {...}, "baseline_train_mean": {...}, "baseline_nn": {...}, "lpips":
        {"computed": bool, "reason": str (, "net": "alex" when computed)}, "contact":
        {"n_frames", "rule", "model": {...}, "baselines": {name: {...}}, "compared_with": [names]},
        "beats_baselines_on_contact": {metric: bool or None}}``; the last is
        :func:`beats_baselines` of the contact-frame model row against the
        training-mean and nearest-neighbour rows (those present).
    """
    mod = _modality(modality)
    real = np.asarray(real)
    imagined = np.asarray(imagined)
    if real.shape != imagined.shape:
        raise ValueError(f"real {real.shape} and imagined {imagined.shape} differ in shape")
    n = len(real)
    preds = {"model": imagined}
    if mod == "tacff":
        preds["baseline_zero"] = _tile(np.zeros(real.shape[1:], dtype=real.dtype), n)
    else:
        if background is None:
            raise ValueError("TacRGB metrics need the no-contact background frame")
        background = np.asarray(background)
        if background.shape != real.shape[1:]:
            raise ValueError(f"background {background.shape} does not match "
                             f"frames {real.shape[1:]}")
        preds["baseline_background"] = _tile(background, n)
    if train_mean is not None:
        preds["baseline_train_mean"] = _fit(train_mean, real, n, "train_mean")
    if nn_prediction is not None:
        nn = np.asarray(nn_prediction)
        if nn.shape != real.shape:
            raise ValueError(f"nn_prediction {nn.shape} does not match real {real.shape}")
        preds["baseline_nn"] = nn

    report: dict = {"modality": mod, "n_frames": n}
    if mod == "tacff":
        cos_thr = force_direction_cosine(real, real, threshold=force_threshold)["threshold_n"]
        report["settings"] = {"force_cosine_threshold_n": cos_thr,
                              "force_cosine_threshold_rule": (
                                  f"{DEFAULT_RELATIVE_FORCE_THRESHOLD:g} x max real cell "
                                  "magnitude" if force_threshold is None else "absolute"),
                              "contact_threshold_n": float(contact_threshold_n)}
        idx = np.flatnonzero(contact_frames(mod, real, contact_threshold_n=contact_threshold_n))
        contact_rows = {}
        for name, pred in preds.items():
            report[name] = _tacff_row(real, pred, cos_thr, contact_threshold_n)
            contact_rows[name] = _tacff_row(real[idx], pred[idx], cos_thr, contact_threshold_n)
        report["lpips"] = {"computed": False, "reason": "not applicable to TacFF force fields"}
        rule = (f"real total normal force > {float(contact_threshold_n):g} N "
                "(normal channel summed over the cells)")
    else:
        ok, reason = lpips_available(DEFAULT_LPIPS_NET)
        if ok and lpips_size_problem(real.shape, DEFAULT_LPIPS_NET):
            ok, reason = False, lpips_size_problem(real.shape, DEFAULT_LPIPS_NET)
        use = ok and compute_lpips
        if ok and not compute_lpips:
            reason = "skipped (compute_lpips=False)"
        report["settings"] = {"contact_pixel_threshold": float(pixel_threshold),
                              "contact_dilate_px": int(dilate_px), "psnr_cap_db": PSNR_CAP_DB}
        mask = contact_mask(real, background, pixel_threshold, dilate_px)
        # a dilated mask is empty exactly when the undilated one is: these are contact_frames()
        idx = np.flatnonzero(mask.any(axis=(1, 2)))
        contact_rows = {}
        for name, pred in preds.items():
            values = _tacrgb_values(real, pred, mask, use)
            report[name] = _tacrgb_row(values)
            contact_rows[name] = _tacrgb_row(values, idx)
        report["lpips"] = {"computed": bool(use), "reason": reason}
        if use:
            report["lpips"]["net"] = DEFAULT_LPIPS_NET
        rule = (f"some pixel of the real image departs from the background by > "
                f"{float(pixel_threshold):g}/255 in a channel, as for contact SSIM")
    if nn_info is not None:
        report["settings"]["nearest_neighbour"] = dict(nn_info)
    against = [k for k in ("baseline_train_mean", "baseline_nn") if k in preds]
    report["contact"] = {"n_frames": len(idx), "rule": rule, "model": contact_rows["model"],
                         "baselines": {k: v for k, v in contact_rows.items() if k != "model"},
                         "compared_with": against}
    report["beats_baselines_on_contact"] = beats_baselines(
        contact_rows["model"], [contact_rows[k] for k in against])
    return _json_value(report)


_ROW_ORDER = ("model", "baseline_zero", "baseline_background", "baseline_train_mean",
              "baseline_nn")
_ROW_LABELS = {"model": "model", "baseline_zero": "baseline: zero force",
               "baseline_background": "baseline: background image",
               "baseline_train_mean": "baseline: training mean",
               "baseline_nn": "baseline: nearest neighbour"}
CONTACT_ROW_SUFFIX = " (contact frames)"
_METRIC_LABELS = {"force_cosine": "force cosine", "mae_n": "MAE", "total_normal_mae_n":
                  "total normal MAE", "contact_accuracy": "contact accuracy", "ssim": "SSIM",
                  "contact_ssim": "contact SSIM", "psnr_db": "PSNR", "lpips": "LPIPS"}


def _fmt(v, digits: int) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:.{digits}f}"


def _yes_no(v) -> str:
    return "n/a" if v is None else ("yes" if v else "no")


def format_markdown_table(report: dict) -> str:
    """Markdown table of a :func:`fidelity_report`: one row per model / baseline over
    all frames, then the same rows over the contact frames only (labelled
    "(contact frames)"), and notes saying what those rows and the nearest-neighbour
    baseline are and whether the model beats the baselines on contact frames.

    TacRGB has an LPIPS column; when LPIPS was not computed every cell of it reads
    "not computed" with a footnote giving the reason (never a number).
    """
    mod = report["modality"]
    rows = [(_ROW_LABELS[k], report[k]) for k in _ROW_ORDER if k in report]
    contact = report.get("contact") if isinstance(report.get("contact"), dict) else None
    if contact is not None:
        base = contact.get("baselines") or {}
        rows += [(_ROW_LABELS[k] + CONTACT_ROW_SUFFIX, r)
                 for k, r in [("model", contact["model"])]
                 + [(k, base[k]) for k in _ROW_ORDER if k in base]]
    notes = []
    if mod == "tacff":
        s = report["settings"]
        head = ["", "force cosine", "MAE (N)", "total normal MAE (N)", "roughness MAE",
                "contact accuracy"]
        body = [[label, _fmt(r["force_cosine"], 3), _fmt(r["mae_n"], 4),
                 _fmt(r["total_normal_mae_n"], 4), _fmt(r.get("roughness_mae"), 3),
                 _fmt(r["contact_accuracy"], 3)]
                for label, r in rows]
        r0 = report["model"]
        notes.append(
            f"Force cosine over the {r0['force_cosine_n_cells']} cells (in "
            f"{r0['force_cosine_n_frames']} frames) whose real force exceeds "
            f"{_fmt(s['force_cosine_threshold_n'], 4)} N; contact accuracy: predicted vs real "
            f"contact state, contact = total normal force > {s['contact_threshold_n']:g} N; "
            f"{report['n_frames']} frames. Roughness: |Laplacian| of the normal field over "
            "its total (the texture, e.g. a golf ball's dimples); MAE of it per frame.")
        accuracy = "; there, contact accuracy is the fraction also predicted in contact"
    else:
        lp = report.get("lpips", {})
        lp_cell = "not computed[^lpips]"
        head = ["", "SSIM", "contact SSIM", "contact frames", "PSNR (dB)", "LPIPS"]
        body = []
        for label, r in rows:
            lcell = _fmt(r.get("lpips"), 4) if lp.get("computed") else lp_cell
            body.append([label, _fmt(r["ssim"], 4), _fmt(r["contact_ssim"], 4),
                         str(r["contact_ssim_n_frames"]), _fmt(r["psnr_db"], 2), lcell])
        accuracy = ""
    if contact is not None:
        notes.append(f"Rows marked{CONTACT_ROW_SUFFIX}: the same metrics over the "
                     f"{contact['n_frames']} of {report['n_frames']} frames whose real signal "
                     f"shows contact: {contact.get('rule', 'see metrics.json')}{accuracy}.")
    if "baseline_nn" in report:
        nn = (report.get("settings") or {}).get("nearest_neighbour") or {}
        size = nn.get("image_size", DEFAULT_NN_IMAGE_SIZE)
        used = f" among {nn['n_train_frames']} training frames" if "n_train_frames" in nn else ""
        notes.append("Nearest neighbour: the real tactile of the training frame whose "
                     f"conditioning is nearest{used} (Euclidean; camera image as {size} x "
                     f"{size} grey plus the proprioception, each part standardised on the "
                     "training frames and weighted equally).")
    beats = report.get("beats_baselines_on_contact")
    if isinstance(beats, dict) and beats and contact is not None:
        names = " and ".join(_ROW_LABELS[k].removeprefix("baseline: ")
                             for k in contact.get("compared_with", []))
        verdicts = ", ".join(f"{_METRIC_LABELS.get(k, k)} {_yes_no(v)}"
                             for k, v in beats.items())
        notes.append(f"Model better than the {names or 'baselines'} on contact frames: "
                     f"{verdicts}.")
    if mod != "tacff" and not report.get("lpips", {}).get("computed"):
        reason = str(report.get("lpips", {}).get("reason", "unknown"))
        notes.append("[^lpips]: LPIPS not computed: "
                     + reason.replace("|", "\\|").replace("\n", " "))
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    for note in notes:
        lines += ["", note]
    return "\n".join(lines) + "\n"


# =================================================================================
# Uncertainty: K samples per frame
# =================================================================================
def _total_normal(fields: np.ndarray, lead: int) -> np.ndarray:
    """Total normal force (N): the normal channel summed over the cells of each field.

    ``fields``: (*lead dims, 10, 14, 3) newtons -> (*lead dims,) float64.
    """
    f = np.asarray(fields, dtype=np.float64)
    return f[..., 0].reshape(*f.shape[:lead], -1).sum(axis=-1)


def contact_probability(samples, threshold: float = DEFAULT_CONTACT_NORMAL_N) -> np.ndarray:
    """(B, K, 10, 14, 3) newtons -> (B,) float64: the fraction of each frame's K
    samples whose total normal force is strictly above ``threshold`` newtons (the
    contact rule of :func:`contact_frames`)."""
    s = np.asarray(samples)
    if s.ndim != 5 or s.shape[-1] != 3:
        raise ValueError(f"samples must be (B, K, rows, cols, 3) force fields, got {s.shape}")
    return (_total_normal(s, 2) > float(threshold)).mean(axis=1)


def expected_calibration_error(probability, outcome,
                               n_bins: int = DEFAULT_CALIBRATION_BINS) -> dict:
    """Expected calibration error of predicted probabilities against 0/1 outcomes.

    The probabilities go into ``n_bins`` equal-width bins of [0, 1] (bin b holds
    ``b/M <= p < (b+1)/M``, the last bin also p = 1);
    ``ECE = sum_b (n_b / N) * |observed_b - mean_probability_b|`` with ``observed_b``
    the fraction of the bin's frames whose outcome is 1. A perfectly calibrated
    predictor scores 0, the worst possible 1.

    Args:
        probability: (N,) values in [0, 1] (e.g. :func:`contact_probability`).
        outcome: (N,) bool or 0/1 (e.g. :func:`contact_frames` of the real signal).
    Returns:
        ``{"ece", "n_bins", "n_frames", "brier", "bins": [{"lower", "upper",
        "count", "mean_probability", "observed_frequency"}]}`` (empty bins: count 0
        and None values); ``brier`` is the mean squared difference
        ``(p - outcome)^2``.
    """
    p = np.asarray(probability, dtype=np.float64).reshape(-1)
    y = np.asarray(outcome).reshape(-1)
    if len(p) != len(y):
        raise ValueError(f"{len(p)} probabilities but {len(y)} outcomes")
    if not len(p):
        raise ValueError("no frames to score")
    if n_bins < 1 or int(n_bins) != n_bins:
        raise ValueError(f"n_bins must be an integer >= 1, got {n_bins!r}")
    if not np.all(np.isfinite(p)) or p.min() < 0 or p.max() > 1:
        raise ValueError("probabilities must lie in [0, 1]")
    if not np.isin(y, (0, 1)).all():
        raise ValueError("outcomes must be 0/1 or bool")
    y = y.astype(np.float64)
    n_bins = int(n_bins)
    which = np.minimum((p * n_bins).astype(np.int64), n_bins - 1)
    bins, ece = [], 0.0
    for b in range(n_bins):
        inside = which == b
        count = int(inside.sum())
        row = {"lower": b / n_bins, "upper": (b + 1) / n_bins, "count": count,
               "mean_probability": None, "observed_frequency": None}
        if count:
            conf, freq = float(p[inside].mean()), float(y[inside].mean())
            row.update(mean_probability=conf, observed_frequency=freq)
            ece += count / len(p) * abs(freq - conf)
        bins.append(row)
    return {"ece": ece, "n_bins": n_bins, "n_frames": len(p),
            "brier": float(((p - y) ** 2).mean()), "bins": bins}


def _average_ranks(x: np.ndarray) -> np.ndarray:
    """1-based ranks; tied values share the mean of the ranks they span."""
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    ends = np.cumsum(counts)
    return ((ends - counts + 1 + ends) / 2.0)[inverse.reshape(-1)]


def rank_correlation(x, y) -> float:
    """Spearman's rank correlation of two (N,) arrays: the Pearson correlation of
    their average ranks (ties share a rank). NaN when N < 2 or either is constant."""
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    b = np.asarray(y, dtype=np.float64).reshape(-1)
    if len(a) != len(b):
        raise ValueError(f"{len(a)} values against {len(b)}")
    if len(a) < 2:
        return float("nan")
    ra, rb = _average_ranks(a), _average_ranks(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    denominator = math.sqrt(float((ra ** 2).sum() * (rb ** 2).sum()))
    return float((ra * rb).sum() / denominator) if denominator > 0 else float("nan")


def uncertainty_report(modality: str, real, mean, spread, probability=None, *, samples: int,
                       contact_threshold_n: float = DEFAULT_CONTACT_NORMAL_N,
                       n_bins: int = DEFAULT_CALIBRATION_BINS) -> dict:
    """How well K imagined samples per frame know their own error.

    Args:
        modality: ``"tacff"`` or ``"tacrgb"``.
        real: (N, *tactile_shape), the real signal (TacRGB uint8 0..255).
        mean, spread: (N, *tactile_shape) float, the per-cell mean and standard
            deviation over the K samples, in the units of ``real``.
        probability: (N,) TacFF contact probability (:func:`contact_probability`);
            ignored for TacRGB.
        samples: K.
    Definitions, per frame: *spread* = the per-cell standard deviation averaged
    over cells and channels; *error* = the mean absolute error of the sample mean
    against the real frame over cells and channels (N for TacFF, 0..255 for
    TacRGB). ``spread_error["spearman"]`` is :func:`rank_correlation` of the two
    over all frames (and over the real contact frames). TacFF ``contact`` is the
    :func:`expected_calibration_error` of the contact probability against the
    real contact state (:func:`contact_frames`).

    Returns:
        JSON-ready ``{"samples", "contact": {...} or {"computed": False, "reason"},
        "spread_error": {...}, "targets": {...}}``.
    """
    mod = _modality(modality)
    r = np.asarray(real, dtype=np.float64)
    m = np.asarray(mean, dtype=np.float64)
    sd = np.asarray(spread, dtype=np.float64)
    if not (r.shape == m.shape == sd.shape):
        raise ValueError(f"real {r.shape}, mean {m.shape} and spread {sd.shape} differ in shape")
    n = len(r)
    frame_spread = sd.reshape(n, -1).mean(axis=1)
    frame_error = np.abs(m - r).reshape(n, -1).mean(axis=1)
    unit = "N" if mod == "tacff" else "0..255"
    out: dict = {"samples": int(samples), "n_frames": n}
    if mod == "tacff":
        if probability is None:
            raise ValueError("TacFF uncertainty needs the contact probability of every frame")
        in_contact = contact_frames(mod, r, contact_threshold_n=contact_threshold_n)
        calibration = expected_calibration_error(probability, in_contact, n_bins)
        out["contact"] = {"computed": True, **calibration,
                          "threshold_n": float(contact_threshold_n),
                          "n_contact_frames": int(in_contact.sum()),
                          "mean_probability": float(np.mean(probability)),
                          "rule": (f"probability = fraction of the {samples} samples whose total "
                                   f"normal force > {float(contact_threshold_n):g} N; outcome = "
                                   "the real frame's contact state, same rule"),
                          "binning": f"{calibration['n_bins']} equal-width bins on [0, 1]"}
    else:
        in_contact = None
        out["contact"] = {"computed": False, "reason": "contact probability is defined for "
                          "TacFF only (total normal force); TacRGB has no force to threshold"}
    spread_error = {"spearman": rank_correlation(frame_spread, frame_error),
                    "mean_spread": float(frame_spread.mean()),
                    "mean_error": float(frame_error.mean()), "unit": unit,
                    "spread": f"per-frame std over the {samples} samples, mean over cells and "
                              "channels",
                    "error": "per-frame MAE of the sample mean vs the real frame"}
    if in_contact is not None:
        spread_error["spearman_contact_frames"] = rank_correlation(frame_spread[in_contact],
                                                                   frame_error[in_contact])
        spread_error["n_contact_frames"] = int(in_contact.sum())
    out["spread_error"] = spread_error
    out["targets"] = {"contact_ece_at_most": CONTACT_ECE_TARGET,
                      "spearman_at_least": SPREAD_ERROR_RHO_TARGET}
    return _json_value(out)


def _verdict(value, target: float, at_most: bool) -> str:
    if value is None:
        return "n/a"
    return "met" if (value <= target if at_most else value >= target) else "not met"


def format_uncertainty_markdown(unc: dict) -> str:
    """A short markdown section of an :func:`uncertainty_report`."""
    k = unc["samples"]
    t = unc["targets"]
    se = unc["spread_error"]
    lines = [f"## Uncertainty ({k} samples per frame)", "",
             "| measure | value | target |", "|---|---|---|"]
    c = unc["contact"]
    if c.get("computed"):
        lines.append(f"| contact ECE ({c['n_bins']} equal-width bins) | {_fmt(c['ece'], 3)} | "
                     f"<= {t['contact_ece_at_most']:g}: "
                     f"{_verdict(c['ece'], t['contact_ece_at_most'], True)} |")
        lines.append(f"| contact Brier score | {_fmt(c['brier'], 3)} | |")
    lines.append(f"| spread-error Spearman, all frames | {_fmt(se['spearman'], 3)} | "
                 f">= {t['spearman_at_least']:g}: "
                 f"{_verdict(se['spearman'], t['spearman_at_least'], False)} |")
    if "spearman_contact_frames" in se:
        lines.append(f"| spread-error Spearman, {se['n_contact_frames']} contact frames | "
                     f"{_fmt(se['spearman_contact_frames'], 3)} | |")
    lines.append("")
    if c.get("computed"):
        lines.append(f"Contact probability: {c['rule']}; {c['n_contact_frames']} of "
                     f"{c['n_frames']} frames are in contact. Reliability per bin "
                     "(range: frames, mean probability, observed contact frequency): "
                     + "; ".join(f"[{b['lower']:.1f}, {b['upper']:.1f}"
                                 f"{']' if b['upper'] >= 1 else ')'}: {b['count']}, "
                                 f"{_fmt(b['mean_probability'], 2)}, "
                                 f"{_fmt(b['observed_frequency'], 2)}"
                                 for b in c["bins"] if b["count"]) + ".")
    else:
        lines.append(f"Contact calibration not computed: {c['reason']}.")
    lines += ["", f"Spread: {se['spread']} ({se['unit']}, mean {_fmt(se['mean_spread'], 4)}); "
                  f"error: {se['error']} ({se['unit']}, mean {_fmt(se['mean_error'], 4)})."]
    return "\n".join(lines) + "\n"


def format_few_step_markdown(table: dict) -> str:
    """A short markdown section of the few-step table of ``tacimag eval-imagination``
    (:func:`tacimag.evaluation.fidelity.few_step_table`)."""
    names = FEW_STEP_METRICS[table["modality"]]
    headline = table["headline_metric"]
    head = ["DDIM steps", *names, f"{headline} - {table['reference_steps']} steps",
            "latency b1 (ms)", f"latency / {table['reference_steps']} steps"]
    lines = [f"## Few-step imagination ({table['n_frames']} frames)", "",
             "| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]
    for r in table["rows"]:
        delta = r[f"{headline}_minus_reference"]
        lines.append("| " + " | ".join(
            [str(r["num_steps"]), *[_fmt(r[k], 4) for k in names],
             "n/a" if delta is None else f"{delta:+.4f}",
             _fmt(r["latency_ms_b1_1thread"], 1),
             _fmt(r["latency_ratio_to_reference"], 2)]) + " |")
    lat = table["latency"]
    lines += ["", f"One draw per frame from the same initial noise (seed {table['seed']}); "
                  f"latency: median of {lat['repeats']} batch-1 `imagine` calls per step "
                  f"count, {lat['torch_threads']} torch thread, the step counts interleaved; "
                  "the ratio is the median of the per-round ratios. Of each call, "
                  f"{_fmt(lat.get('conditioning_ms'), 1)} ms is the camera and proprio "
                  "encoding, which no number of steps removes."]
    return "\n".join(lines) + "\n"
