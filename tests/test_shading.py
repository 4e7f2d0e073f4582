"""Tests of the Taxim-style TacRGB shading (tacimag.sensors.shading)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tacimag.sensors import TactileShader, background, load_calibration, shade_height_map, shading

CALIBS = ["gelsight", "gelsight_mini"]
SHAPES = [(60, 80), (120, 160), (240, 320), (100, 100), (50, 200)]


def sphere(h, w, calib="gelsight", radius=5.0, depth=0.6, cx=0.5, cy=0.5):
    """Gel height map (mm) of a sphere of ``radius`` mm pressed ``depth`` mm at (cx, cy)."""
    c = load_calibration(calib)
    x = (np.arange(w) + 0.5) * c.width_mm / w - cx * c.width_mm
    y = (np.arange(h) + 0.5) * c.height_mm / h - cy * c.height_mm
    r2 = x[None, :] ** 2 + y[:, None] ** 2
    return -np.maximum(0.0, depth - r2 / (2 * radius)), r2


def mad(a, b, mask=None):
    d = np.abs(a.astype(np.float64) - b.astype(np.float64))
    return float(d.mean() if mask is None else d[mask].mean())


@pytest.mark.parametrize("calib", CALIBS)
@pytest.mark.parametrize("shape", SHAPES)
def test_zero_map_is_background_exactly(calib, shape):
    img = shade_height_map(np.zeros(shape), calib)
    bg = background(*shape, calibration=calib)
    assert np.array_equal(img, bg)
    # and the background is a real frame, not a constant
    assert bg.reshape(-1, 3).std(axis=0).min() > 2.0


@pytest.mark.parametrize("shape", SHAPES)
def test_output_dtype_and_shape(shape):
    h, _ = sphere(*shape)
    img = shade_height_map(h)
    assert img.dtype == np.uint8
    assert img.shape == (*shape, 3)
    bg = background(*shape)
    assert bg.dtype == np.uint8 and bg.shape == (*shape, 3)


@pytest.mark.parametrize("sparse_fraction", [-1.0, 1.1])  # force the dense / sparse path
@pytest.mark.parametrize("calib", CALIBS)
def test_sphere_press_changes_contact_only(calib, sparse_fraction, monkeypatch):
    monkeypatch.setattr(shading, "_SPARSE_FRACTION", sparse_fraction)
    h, r2 = sphere(240, 320, calib, radius=5.0, depth=0.6)
    img = shade_height_map(h, calib)
    bg = background(240, 320, calib)
    rc2 = 2 * 5.0 * 0.6  # contact radius^2 (mm^2)
    inside = r2 < 0.8 * rc2
    far = r2 > (np.sqrt(rc2) + 1.0) ** 2
    assert mad(img, bg, inside) > 8.0
    assert np.array_equal(img[far], bg[far])


@pytest.mark.parametrize("calib", CALIBS)
def test_sphere_colour_varies_around_contact(calib):
    """Directional lighting: opposite sides of the blob have different colours."""
    s = 240, 320
    h, _ = sphere(*s, calib, radius=5.0, depth=0.6)
    img = shade_height_map(h, calib).astype(np.float64)
    diff = img - background(*s, calibration=calib)
    c = load_calibration(calib)
    rc = np.sqrt(2 * 5.0 * 0.6)
    # pixel offsets of 80 % of the contact radius
    dx = int(round(0.8 * rc / (c.width_mm / s[1])))
    dy = int(round(0.8 * rc / (c.height_mm / s[0])))
    cy, cx = s[0] // 2, s[1] // 2

    def patch(y, x):
        return diff[y - 2 : y + 3, x - 2 : x + 3].reshape(-1, 3).mean(axis=0)

    left, right = patch(cy, cx - dx), patch(cy, cx + dx)
    top, bottom = patch(cy - dy, cx), patch(cy + dy, cx)
    assert np.abs(left - right).sum() > 20.0
    assert np.abs(top - bottom).sum() > 20.0


@pytest.mark.parametrize("calib", CALIBS)
def test_resolution_independence(calib):
    lo_h, r2 = sphere(120, 160, calib)
    lo = shade_height_map(lo_h, calib)
    hi = shade_height_map(sphere(240, 320, calib)[0], calib)
    hi_down = cv2.resize(hi, (160, 120), interpolation=cv2.INTER_AREA)
    contact = lo_h < 0
    assert mad(lo, hi_down) < 1.0
    assert mad(lo, hi_down, contact) < 2.0
    # the change itself is much larger than the resolution error
    assert mad(lo, background(120, 160, calib), contact) > 10.0


@pytest.mark.parametrize("shape", [(48, 64), (240, 320), (90, 200)])
def test_gradients_are_slopes_in_mm_per_mm(shape):
    s = TactileShader(*shape)
    x = (np.arange(shape[1]) + 0.5) * s.mm_per_px_x
    y = (np.arange(shape[0]) + 0.5) * s.mm_per_px_y
    h = -(0.1 * x[None, :] + 0.25 * y[:, None])  # depth grows rightwards and down
    gx, gy = s.gradients(h)
    np.testing.assert_allclose(gx, 0.1, rtol=1e-4)
    np.testing.assert_allclose(gy, 0.25, rtol=1e-4)


def test_matches_real_ball_presses():
    """Shading a ball press where the calibration saw one reproduces the real image.

    This checks the channel order, the slope direction convention and the pixel
    coordinates of the polynomials against real sensor images.
    """
    c = load_calibration("gelsight")
    with np.load(shading._calibration_dir("gelsight") / "dataPack.npz") as data:
        imgs = data["imgs"][::6][..., ::-1].astype(np.float64)  # BGR -> RGB
        centres, radii = data["touch_center"][::6], data["touch_radius"][::6]
    s = TactileShader(c.native_height, c.native_width, "gelsight")
    yy, xx = np.mgrid[0 : c.native_height, 0 : c.native_width]
    ball = 2.0  # mm; the radius that fits these presses best
    errors, swapped, bg_only = [], [], []
    for img, (cx, cy), r in zip(imgs, centres, radii, strict=True):
        r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) * c.pixmm**2
        rc2 = (r * c.pixmm) ** 2
        sim = s.shade(-np.maximum(0.0, (rc2 - r2) / (2 * ball)))
        m = r2 < rc2
        errors.append(mad(sim, img, m))
        swapped.append(mad(sim[..., ::-1], img, m))
        bg_only.append(mad(s.background(), img, m))
    err, err_swapped, err_bg = np.mean(errors), np.mean(swapped), np.mean(bg_only)
    assert err < 8.0
    assert err < 0.4 * err_bg
    assert err_swapped > 2 * err


def test_background_is_rgb_of_the_bgr_frame():
    c = load_calibration("gelsight")
    with np.load(shading._calibration_dir("gelsight") / "dataPack.npz") as data:
        f0 = data["f0"].astype(np.float64)
    assert mad(c.background, f0[..., ::-1]) < 3.0
    assert mad(c.background, f0) > 3 * mad(c.background, f0[..., ::-1])


def test_both_calibrations_load_and_differ():
    a, b = load_calibration("gelsight"), load_calibration("gelsight_mini")
    for c in (a, b):
        assert c.poly.shape == (c.num_bins, c.num_bins, 6, 3)
        assert c.background.shape == (c.native_height, c.native_width, 3)
        assert c.width_mm == pytest.approx(c.native_width * c.pixmm)
        assert c.height_mm == pytest.approx(c.native_height * c.pixmm)
        assert 10.0 < c.width_mm < 30.0
    assert not np.allclose(a.poly, b.poly)
    assert mad(a.background, b.background) > 10.0
    h, _ = sphere(120, 160)
    assert mad(shade_height_map(h, "gelsight"), shade_height_map(h, "gelsight_mini")) > 10.0
    assert load_calibration("gelsight") is a  # cached


@pytest.mark.parametrize("calib", CALIBS)
def test_tables_add_zero_at_zero_slope(calib):
    c = load_calibration(calib)
    table = shading._referenced_table(c.poly, c.intercept_ramp_bins)
    assert np.all(table[0] == 0.0)
    assert np.abs(c.poly[0]).max() > 1.0  # Taxim's own tables do not
    if c.intercept_ramp_bins is None:
        np.testing.assert_allclose(table[7], c.poly[7] - c.poly[0])
    else:  # Taxim's tables unchanged above the ramp
        assert np.array_equal(table[c.intercept_ramp_bins :], c.poly[c.intercept_ramp_bins :])


def test_uniform_press_is_background():
    """A uniformly pressed gel (no slope) looks like the untouched one."""
    assert np.array_equal(shade_height_map(np.full((60, 80), -0.3)), background(60, 80))


def test_sparse_and_dense_paths_agree(monkeypatch):
    h, _ = sphere(120, 160, radius=3.0, depth=0.3)
    s = TactileShader(120, 160)
    monkeypatch.setattr(shading, "_SPARSE_FRACTION", 1.1)
    sparse = s.shade(h).copy()
    monkeypatch.setattr(shading, "_SPARSE_FRACTION", -1.0)
    dense = s.shade(h)
    assert (sparse != background(120, 160)).any()
    assert np.array_equal(sparse, dense)


def test_out_argument():
    h, _ = sphere(60, 80)
    s = TactileShader(60, 80)
    out = np.zeros((60, 80, 3), np.uint8)
    assert s.shade(h, out=out) is out
    assert np.array_equal(out, shade_height_map(h))
    with pytest.raises(ValueError):
        s.shade(h, out=np.zeros((60, 80, 3), np.float32))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_input_raises(bad):
    h = np.zeros((60, 80))
    h[10, 20] = bad
    with pytest.raises(ValueError, match="NaN or infinite"):
        shade_height_map(h)
    with pytest.raises(ValueError, match="NaN or infinite"):
        TactileShader(60, 80).shade(h)


@pytest.mark.parametrize("bad", [np.zeros(10), np.zeros((2, 3, 4)), np.zeros((0, 5)), 0.0])
def test_bad_shape_raises(bad):
    with pytest.raises(ValueError):
        shade_height_map(bad)


def test_shader_rejects_other_shape():
    with pytest.raises(ValueError, match="expects"):
        TactileShader(60, 80).shade(np.zeros((80, 60)))
    with pytest.raises(ValueError):
        TactileShader(0, 80)


def test_unknown_calibration_raises():
    with pytest.raises(ValueError, match="gelsight_mini"):
        load_calibration("digit")
    with pytest.raises(ValueError, match="valid names"):
        shade_height_map(np.zeros((60, 80)), calibration="digit")
    with pytest.raises(ValueError):
        TactileShader(60, 80, calibration="digit")
    with pytest.raises(ValueError):
        background(60, 80, calibration="digit")


def test_missing_taxim_names_the_install_command(monkeypatch):
    monkeypatch.setattr(shading.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(FileNotFoundError, match="pip install --no-deps taxim"):
        shading._calibration_dir("gelsight")


@pytest.mark.parametrize("value, expected", [
    (1e300, "positive heights"), (0.5, "positive heights"), (1e-6, "positive heights"),
    (-1e300, "deeper than"), (-50.0, "deeper than"),
])
def test_impossible_heights_raise(value, expected):
    """Heights above the gel surface or absurdly deep are refused, not shaded to garbage."""
    h = np.zeros((60, 80))
    h[10:20, 20:30] = value
    with pytest.raises(ValueError, match=expected):
        shade_height_map(h)


def test_deepest_allowed_press_shades():
    h = np.zeros((60, 80))
    h[20:40, 30:50] = -shading.MAX_PRESS_MM
    img = shade_height_map(h)
    assert img.dtype == np.uint8 and not np.array_equal(img, background(60, 80))
