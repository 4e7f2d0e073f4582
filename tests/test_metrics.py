"""Fidelity metrics: SSIM vs scikit-image, contact-region SSIM, PSNR, force cosine,
force errors, baselines and the report table (LPIPS: tests/test_lpips.py)."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from tacimag.imagination import metrics as M

SK_ARGS = dict(channel_axis=-1, data_range=1.0, gaussian_weights=True, sigma=1.5,
               use_sample_covariance=False)


def _sk_ssim(a, b):
    skm = pytest.importorskip("skimage.metrics")
    return skm.structural_similarity(a, b, **SK_ARGS)


def _disc_image(h, w, radius, centre=None, value=0.8, base=0.2, blur=3.0):
    yy, xx = np.mgrid[:h, :w]
    cy, cx = centre if centre is not None else (h / 2, w / 2)
    img = np.full((h, w), base, dtype=np.float64)
    img[(yy - cy) ** 2 + (xx - cx) ** 2 <= radius ** 2] = value
    img = cv2.GaussianBlur(img, (0, 0), blur)
    return np.stack([img, 0.5 * img + 0.2, 1.0 - img], axis=-1)


def _force_fields(rng, n=6):
    f = np.zeros((n, 10, 14, 3), dtype=np.float32)
    f[:, 3:7, 4:9, 0] = rng.uniform(0.5, 2.0, (n, 4, 5))
    f[:, 3:7, 4:9, 1:] = rng.normal(0.0, 0.5, (n, 4, 5, 2))
    return f


# --- SSIM ---------------------------------------------------------------------------
def test_identical_images_ssim_one():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (3, 40, 50, 3), dtype=np.uint8)
    assert M.ssim(a, a) == pytest.approx(1.0, abs=1e-6)
    assert np.allclose(M.ssim_map(a, a), 1.0, atol=1e-5)


@pytest.mark.parametrize("shape", [(11, 11), (33, 47), (120, 160), (240, 320)])
def test_ssim_matches_skimage_random(shape):
    rng = np.random.default_rng(sum(shape))
    a = rng.random(shape + (3,))
    b = np.clip(a + rng.normal(0.0, 0.15, a.shape), 0.0, 1.0)
    ours = M.ssim_per_image(a, b)[0]
    assert ours == pytest.approx(_sk_ssim(a, b), abs=1e-3)
    c = rng.random(shape + (3,))  # unrelated image: SSIM near 0
    assert M.ssim(a, c) == pytest.approx(_sk_ssim(a, c), abs=1e-3)


def test_ssim_matches_skimage_structured_and_batch():
    a = _disc_image(120, 160, 30)
    b = _disc_image(120, 160, 26, centre=(64, 84))
    c = _disc_image(120, 160, 30, blur=6.0)
    ref = [_sk_ssim(a, b), _sk_ssim(a, c)]
    ours = M.ssim_per_image(np.stack([a, a]), np.stack([b, c]))
    np.testing.assert_allclose(ours, ref, atol=1e-3)
    assert ref[0] < 0.99  # the test images differ noticeably
    assert M.ssim(np.stack([a, a]), np.stack([b, c])) == pytest.approx(np.mean(ref), abs=1e-3)


def test_ssim_map_matches_skimage_full_map():
    skm = pytest.importorskip("skimage.metrics")
    rng = np.random.default_rng(3)
    a = rng.random((30, 40, 3))
    b = np.clip(a + rng.normal(0.0, 0.1, a.shape), 0, 1)
    _, s = skm.structural_similarity(a, b, full=True, **SK_ARGS)
    np.testing.assert_allclose(M.ssim_map(a, b)[0], s.mean(axis=-1), atol=1e-4)


def test_ssim_uint8_is_divided_by_255():
    rng = np.random.default_rng(4)
    a = rng.integers(0, 256, (2, 24, 30, 3), dtype=np.uint8)
    b = rng.integers(0, 256, (2, 24, 30, 3), dtype=np.uint8)
    assert M.ssim(a, b) == pytest.approx(M.ssim(a / 255.0, b / 255.0), abs=1e-6)


# --- contact-region SSIM -------------------------------------------------------------
def _contact_scene(h=120, w=160):
    rng = np.random.default_rng(5)
    bg = cv2.GaussianBlur(rng.uniform(60, 200, (h, w, 3)), (0, 0), 4.0)
    real = bg.copy()
    yy, xx = np.mgrid[:h, :w]
    bump = np.exp(-((yy - 40) ** 2 + (xx - 50) ** 2) / (2 * 8.0 ** 2))
    real += 60 * bump[..., None] * np.array([1.0, -0.5, 0.3])
    return (np.clip(bg, 0, 255).astype(np.uint8),
            np.clip(real, 0, 255).astype(np.uint8), rng)


def test_contact_region_ssim_ignores_background_only_errors():
    bg, real, rng = _contact_scene()
    imagined = real.copy()
    corner = imagined[80:, 110:].astype(np.int16) + rng.integers(-60, 61, (40, 50, 3))
    imagined[80:, 110:] = np.clip(corner, 0, 255).astype(np.uint8)
    mask = M.contact_mask(real[None], bg)[0]
    assert mask.any() and not mask[70:, 100:].any()  # contact far from the noisy corner
    c, n = M.contact_region_ssim(real[None], imagined[None], bg, return_count=True)
    assert n == 1
    assert c == pytest.approx(1.0, abs=1e-6)
    assert M.ssim(real[None], imagined[None]) < 0.95
    # an error inside the contact region does lower it
    wrong = real.copy()
    wrong[30:50, 40:60] = bg[30:50, 40:60]
    assert M.contact_region_ssim(real[None], wrong[None], bg) < 0.9


def test_contact_region_ssim_skips_no_contact_frames():
    bg, real, _ = _contact_scene()
    batch = np.stack([bg, real, bg])
    imagined = np.stack([real, real, real])  # frames 0, 2 (no real contact) are badly wrong
    c, n = M.contact_region_ssim(batch, imagined, bg, return_count=True)
    assert n == 1 and c == pytest.approx(1.0, abs=1e-6)
    c, n = M.contact_region_ssim(np.stack([bg, bg]), np.stack([real, real]), bg,
                                 return_count=True)
    assert n == 0 and math.isnan(c)


def test_contact_mask_threshold_and_dilation():
    bg = np.full((30, 30, 3), 100, dtype=np.uint8)
    real = bg.copy()
    real[15, 15, 1] = 100 + 6  # above threshold 5
    real[5, 5, 0] = 100 + 5  # not above threshold 5
    m0 = M.contact_mask(real, bg, threshold=5, dilate_px=0)[0]
    assert m0.sum() == 1 and m0[15, 15]
    m3 = M.contact_mask(real, bg, threshold=5, dilate_px=3)[0]
    assert m3[15, 18] and m3[12, 15] and not m3[15, 19] and not m3[5, 5]


# --- PSNR ---------------------------------------------------------------------------
def test_psnr_known_noise_and_identical_cap():
    rng = np.random.default_rng(6)
    a = np.full((2, 32, 32, 3), 0.5)
    noise = rng.choice([-0.05, 0.05], size=a.shape)  # exact MSE 0.0025
    assert M.psnr(a, a + noise) == pytest.approx(10 * math.log10(1 / 0.0025), abs=1e-9)
    assert M.psnr(a, a) == M.PSNR_CAP_DB
    assert math.isfinite(M.psnr(a, a))
    u = np.zeros((1, 16, 16, 3), dtype=np.uint8)
    v = u.copy()
    v[..., 0] = 51  # MSE = (0.2^2) / 3 on [0, 1]
    assert M.psnr(u, v) == pytest.approx(10 * math.log10(3 / 0.04), abs=1e-6)


# --- TacFF ----------------------------------------------------------------------------
def test_force_cosine_identical_and_negated():
    f = _force_fields(np.random.default_rng(7))
    same = M.force_direction_cosine(f, f)
    assert same["cosine"] == pytest.approx(1.0, abs=1e-9)
    assert same["n_frames"] == len(f) and same["n_cells"] > 0
    assert M.force_direction_cosine(f, -f)["cosine"] == pytest.approx(-1.0, abs=1e-9)
    assert M.force_direction_cosine(f, 3.0 * f)["cosine"] == pytest.approx(1.0, abs=1e-9)


def test_force_cosine_threshold_ignores_weak_cells():
    real = np.zeros((3, 10, 14, 3), dtype=np.float32)
    real[0, 2, 2] = [1.0, 0.0, 0.0]  # strong
    real[0, 5, 5] = [0.02, 0.0, 0.0]  # weak: below 5 % of 1.0
    real[1, 5, 5] = [0.02, 0.0, 0.0]  # frame 1 only weak: not in contact
    imagined = np.zeros_like(real)
    imagined[0, 2, 2] = [2.0, 0.0, 0.0]  # right direction
    imagined[0, 5, 5] = [-1.0, 0.0, 0.0]  # wrong, but ignored
    imagined[1, 5, 5] = [-1.0, 0.0, 0.0]  # wrong, but ignored
    out = M.force_direction_cosine(real, imagined)
    assert out == {"cosine": pytest.approx(1.0), "n_cells": 1, "n_frames": 1,
                   "threshold_n": pytest.approx(0.05)}
    # an absolute threshold below the weak cells brings them in
    out = M.force_direction_cosine(real, imagined, threshold=0.01)
    assert out["n_cells"] == 3 and out["n_frames"] == 2
    assert out["cosine"] == pytest.approx((1.0 - 1.0 - 1.0) / 3)
    # the threshold is strict
    assert M.force_direction_cosine(real, imagined, threshold=1.0)["n_cells"] == 0


def test_force_cosine_zero_imagined_counts_zero_and_empty_is_nan():
    f = _force_fields(np.random.default_rng(8))
    out = M.force_direction_cosine(f, np.zeros_like(f))
    assert out["cosine"] == 0.0 and out["n_cells"] > 0
    empty = M.force_direction_cosine(np.zeros_like(f), f)
    assert math.isnan(empty["cosine"]) and empty["n_cells"] == 0 and empty["n_frames"] == 0


def test_force_field_errors():
    real = np.zeros((4, 10, 14, 3), dtype=np.float32)
    real[0, 0, 0, 0] = 1.0
    real[1, 1, 1, 0] = 0.04  # below 0.05 N: no contact
    imagined = np.zeros_like(real)
    imagined[0, 0, 1, 0] = 1.0  # same total, other cell
    imagined[2, 0, 0, 0] = 0.5  # false contact
    out = M.force_field_errors(real, imagined, 0.05)
    assert out["mae_n"] == pytest.approx((1.0 + 1.0 + 0.04 + 0.5) / real.size)
    assert out["total_normal_mae_n"] == pytest.approx((0.0 + 0.04 + 0.5 + 0.0) / 4)
    assert out["contact_accuracy"] == pytest.approx(3 / 4)
    assert out["n_contact_frames_real"] == 1 and out["n_contact_frames_imagined"] == 2


# --- baselines ------------------------------------------------------------------------
def test_baseline_shapes():
    rng = np.random.default_rng(9)
    train_ff = rng.normal(size=(20, 10, 14, 3)).astype(np.float32)
    b = M.baseline_predictions(train_ff, 7, modality="tacff")
    assert set(b) == {"baseline_zero", "baseline_train_mean"}
    assert all(v.shape == (7, 10, 14, 3) for v in b.values())
    assert not b["baseline_zero"].any()
    np.testing.assert_allclose(b["baseline_train_mean"][3], train_ff.mean(0), atol=1e-6)

    train_rgb = rng.integers(0, 256, (5, 24, 32, 3), dtype=np.uint8)
    bg = train_rgb[0]
    b = M.baseline_predictions(train_rgb, 4, background=bg, modality="tacrgb")
    assert set(b) == {"baseline_background", "baseline_train_mean"}
    assert all(v.shape == (4, 24, 32, 3) and v.dtype == np.uint8 for v in b.values())
    np.testing.assert_array_equal(b["baseline_background"][2], bg)
    with pytest.raises(ValueError):
        M.baseline_predictions(train_rgb, 4, modality="tacrgb")


# --- report ---------------------------------------------------------------------------
def test_fidelity_report_tacrgb_and_table_without_lpips(no_lpips_weights):
    bg, real1, _ = _contact_scene(48, 64)
    real = np.stack([real1, bg, real1])
    imagined = real.copy()
    imagined[0, :4, :4] = 0
    train_mean = ((real.astype(np.float64).mean(0) + bg) / 2).astype(np.uint8)
    rep = M.fidelity_report("tacrgb", real, imagined, background=bg, train_mean=train_mean)
    json.dumps(rep, allow_nan=False)
    assert {"model", "baseline_background", "baseline_train_mean", "lpips"} <= set(rep)
    assert rep["lpips"]["computed"] is False
    assert "lpips_alex.safetensors" in rep["lpips"]["reason"]
    assert "fetch-weights" in rep["lpips"]["reason"]
    assert rep["model"]["lpips"] is None
    assert rep["model"]["contact_ssim_n_frames"] == 2
    assert rep["model"]["ssim"] > rep["baseline_background"]["ssim"]
    table = M.format_markdown_table(rep)
    for label in ("model", "baseline: background image", "baseline: training mean"):
        assert f"| {label} |" in table
    lines = [ln for ln in table.splitlines() if ln.startswith("|")]
    col = [c.strip() for c in lines[0].strip("|").split("|")].index("LPIPS")
    for ln in lines[2:]:
        cell = [c.strip() for c in ln.strip("|").split("|")][col]
        assert cell.startswith("not computed")
        with pytest.raises(ValueError):
            float(cell)
    assert "[^lpips]: LPIPS not computed:" in table


def test_fidelity_report_tacff():
    rng = np.random.default_rng(11)
    real = _force_fields(rng, 8)
    real[:2] = 0.0  # two no-contact frames
    imagined = real + rng.normal(0, 0.01, real.shape).astype(np.float32)
    rep = M.fidelity_report("TacFF", real, imagined, train_mean=real.mean(0))
    json.dumps(rep, allow_nan=False)
    assert rep["model"]["force_cosine"] > 0.95
    assert rep["baseline_zero"]["force_cosine"] == 0.0
    assert rep["baseline_zero"]["contact_accuracy"] == pytest.approx(2 / 8)
    assert rep["model"]["force_cosine_n_frames"] == 6
    table = M.format_markdown_table(rep)
    for label in ("model", "baseline: zero force", "baseline: training mean"):
        assert f"| {label} |" in table
    assert "LPIPS" not in table
