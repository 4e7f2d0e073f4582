"""Tests for tacimag.evaluation.video (synthetic data only, no simulator)."""

from __future__ import annotations

import os

import imageio.v3 as iio
import numpy as np
import pytest

from tacimag.evaluation.video import (
    compose_frame,
    force_field_image,
    render_episode,
    write_frames,
)

ROWS, COLS = 10, 14
# 20 px per cell in both directions: cell (r, c) covers rows 20r..20r+19, cols 20c..20c+19.
H, W = 200, 280
CELL = 20


def _ff(cells: dict[tuple[int, int], tuple[float, float, float]]) -> np.ndarray:
    ff = np.zeros((ROWS, COLS, 3), np.float32)
    for (r, c), v in cells.items():
        ff[r, c] = v
    return ff


def _changed_centroid(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(x, y) centroid of the pixels that differ between two images."""
    ys, xs = np.nonzero(np.any(a != b, axis=-1))
    assert len(xs) > 10, "expected an arrow to change some pixels"
    return float(xs.mean()), float(ys.mean())


def _random_step(rng: np.random.Generator, **shapes) -> dict[str, np.ndarray]:
    step = {}
    for key, shape in shapes.items():
        if key == "tactile_ff":
            ff = rng.random(shape).astype(np.float32)
            ff[..., 1:] -= 0.5
            step[key] = ff
        else:
            step[key] = rng.integers(0, 256, shape, dtype=np.uint8)
    return step


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


# --------------------------------------------------------------------------- #
# force_field_image
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("max_force", [None, 5.0])
def test_zero_field_is_uniform_and_dark(max_force):
    img = force_field_image(np.zeros((ROWS, COLS, 3), np.float32), H, W, max_force)
    assert img.shape == (H, W, 3) and img.dtype == np.uint8
    assert np.all(img == img[0, 0]), "zero field must be one flat colour (no arrows)"
    assert img[0, 0].astype(int).sum() < 60, "zero force must be dark"


def test_single_cell_block_at_row_col():
    r, c = 2, 10  # asymmetric: a row flip, col flip or transpose lands elsewhere
    img = force_field_image(_ff({(r, c): (1.0, 0.0, 0.0)}), H, W)
    bg = img[0, 0].astype(int)
    block = img[r * CELL : (r + 1) * CELL, c * CELL : (c + 1) * CELL].astype(int)
    assert np.all(block == block[0, 0]), "no shear: the loaded cell is one flat block"
    assert block[0, 0].sum() > bg.sum() + 300, "loaded cell must be bright"
    outside = img.astype(int).copy()
    outside[r * CELL : (r + 1) * CELL, c * CELL : (c + 1) * CELL] = bg
    assert np.all(outside == bg), "only the loaded cell may differ from the background"


def test_brightness_follows_max_force():
    ff = _ff({(4, 4): (1.0, 0.0, 0.0)})
    auto = force_field_image(ff, H, W)[90, 90].astype(int).sum()
    dim = force_field_image(ff, H, W, max_force=4.0)[90, 90].astype(int).sum()
    assert dim < auto - 100


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_shear_x_arrow_direction(sign):
    r, c = 3, 6
    cx, cy = (c + 0.5) * CELL - 0.5, (r + 0.5) * CELL - 0.5
    base = force_field_image(_ff({(r, c): (1.0, 0.0, 0.0)}), H, W)
    sheared = force_field_image(_ff({(r, c): (1.0, 0.5 * sign, 0.0)}), H, W)
    x, y = _changed_centroid(base, sheared)
    assert sign * (x - cx) > 3, f"arrow mass at x={x:.1f}, cell centre {cx}"
    assert abs(y - cy) < 2


@pytest.mark.parametrize("y_down", [True, False])
def test_shear_y_arrow_direction(y_down):
    r, c = 5, 3
    cy = (r + 0.5) * CELL - 0.5
    base = force_field_image(_ff({(r, c): (1.0, 0.0, 0.0)}), H, W, y_down=y_down)
    sheared = force_field_image(_ff({(r, c): (1.0, 0.0, 0.5)}), H, W, y_down=y_down)
    _, y = _changed_centroid(base, sheared)
    assert (y - cy > 3) if y_down else (cy - y > 3)


def test_arrow_length_follows_max_force():
    def extent(max_force):
        img = force_field_image(_ff({(5, 7): (1.0, 0.8, 0.0)}), H, W, max_force)
        base = force_field_image(_ff({(5, 7): (1.0, 0.0, 0.0)}), H, W, max_force)
        return np.nonzero(np.any(img != base, axis=-1))[1].max()

    assert extent(1.0) > extent(3.0) + 5


def test_shear_only_cell_gets_arrow():
    base = force_field_image(np.zeros((ROWS, COLS, 3), np.float32), H, W, max_force=1.0)
    img = force_field_image(_ff({(1, 1): (0.0, 0.0, -0.6)}), H, W, max_force=1.0)
    _, y = _changed_centroid(base, img)
    assert y < 1.5 * CELL - 3  # points up (negative y, y_down)


def test_force_field_bilinear_and_bad_shape():
    img = force_field_image(_ff({(5, 7): (1.0, 0.2, 0.1)}), 120, 168, interpolation="bilinear")
    assert img.shape == (120, 168, 3) and img.dtype == np.uint8
    with pytest.raises(ValueError):
        force_field_image(np.zeros((10, 14), np.float32), H, W)


# --------------------------------------------------------------------------- #
# compose_frame
# --------------------------------------------------------------------------- #
FULL = dict(
    rgb_front=(96, 96, 3), rgb_wrist=(96, 96, 3), tactile_rgb=(120, 160, 3), tactile_ff=(10, 14, 3)
)


@pytest.mark.parametrize("panel_height", [192, 101])
def test_compose_frame_shape_even(rng, panel_height):
    step = _random_step(rng, **FULL)
    frame = compose_frame(step, panel_height=panel_height)
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.shape[0] % 2 == 0 and frame.shape[1] % 2 == 0
    assert frame.shape[0] == panel_height + panel_height % 2
    with_footer = compose_frame(step, panel_height=panel_height, footer="t=3  gripper=0.031 m")
    assert with_footer.shape[1] == frame.shape[1]
    assert with_footer.shape[0] > frame.shape[0] and with_footer.shape[0] % 2 == 0


def test_compose_frame_widths_and_missing_keys(rng):
    ph = 192
    one = compose_frame(_random_step(rng, rgb_wrist=(96, 96, 3)), ph)
    assert one.shape == (ph, ph, 3)  # square camera -> square panel
    two = compose_frame(_random_step(rng, rgb_wrist=(96, 96, 3), tactile_ff=(10, 14, 3)), ph)
    ff_w = round(14 * ph / 10)
    expected = ph + 2 + ff_w  # 2 px separator
    assert two.shape == (ph, expected + expected % 2, 3)
    step = _random_step(rng, **FULL)
    step["rgb_front"] = None  # None counts as missing
    step["ee_pos"] = np.zeros(3)  # non-image keys are ignored
    three = compose_frame(step, ph)
    assert three.shape[1] < compose_frame(_random_step(rng, **FULL), ph).shape[1]
    with pytest.raises(ValueError):
        compose_frame({"ee_pos": np.zeros(3)}, ph)


def test_compose_frame_order_and_extra_panels(rng):
    ph = 96
    front = np.full((48, 48, 3), 200, np.uint8)
    step = {"rgb_front": front, "tactile_ff": np.zeros((10, 14, 3), np.float32)}
    base = compose_frame(step, ph, labels=False)
    extra = {"imagined": np.zeros((10, 14, 3), np.float32), "mask": np.zeros((24, 48, 3), np.uint8)}
    frame = compose_frame(step, ph, labels=False, extra_panels=extra)
    ff_w = round(14 * ph / 10)
    assert frame.shape[1] == ph + 2 + ff_w + 2 + ff_w + 2 + 2 * ph
    assert np.all(frame[:, :ph] == 200), "rgb_front comes first, unlabelled"
    n = ph + 2 + ff_w  # unpadded width of the step panels
    assert np.array_equal(frame[:, :n], base[:, :n]), "step panels come before extras"
    assert np.all(front == 200), "labels must not be drawn into the caller's arrays"


def test_compose_frame_labels_do_not_touch_input(rng):
    step = _random_step(rng, rgb_front=(192, 192, 3))
    before = step["rgb_front"].copy()
    labelled = compose_frame(step, 192, labels=True)
    assert np.array_equal(step["rgb_front"], before)
    assert not np.array_equal(labelled[:192, :192], before), "label should be drawn"


# --------------------------------------------------------------------------- #
# write_frames
# --------------------------------------------------------------------------- #
def _frames(rng, n=6, h=50, w=66):
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)]


def _no_temp_files(folder):
    return [p for p in os.listdir(folder) if ".partial" in p or p.endswith(".old")] == []


def test_write_mp4(rng, tmp_path):
    frames = _frames(rng)  # 50x66: even, but not a multiple of 16
    out = write_frames(iter(frames), tmp_path / "ep.mp4", fps=20)
    assert out == tmp_path / "ep.mp4" and out.is_file()
    back = iio.imread(out, plugin="FFMPEG", index=None)
    assert back.shape == (6, 50, 66, 3), "no frames lost, no macro-block rescaling"
    assert iio.immeta(out, plugin="FFMPEG")["fps"] == pytest.approx(20)
    assert _no_temp_files(tmp_path)


def test_write_mp4_pads_odd_frames(rng, tmp_path):
    out = write_frames(_frames(rng, n=3, h=51, w=67), tmp_path / "odd.mp4")
    assert iio.imread(out, plugin="FFMPEG", index=None).shape == (3, 52, 68, 3)


def test_write_gif(rng, tmp_path):
    frames = _frames(rng, n=5)
    out = write_frames(frames, tmp_path / "ep.gif", fps=20)
    back = iio.imread(out, index=None)
    assert back.shape == (5, 50, 66, 3)
    err = np.abs(back.astype(int) - np.stack(frames)).mean()
    assert err < 25, f"256-colour quantisation error too large: {err:.1f}"
    assert [iio.immeta(out, index=i)["duration"] for i in range(5)] == [50] * 5  # ms
    assert iio.immeta(out, index=0)["loop"] == 0
    assert _no_temp_files(tmp_path)


def test_write_gif_identical_frames_keep_duration(tmp_path):
    # Pillow merges identical consecutive frames; the total play time must survive.
    f = np.zeros((20, 20, 3), np.uint8)
    out = write_frames([f] * 4 + [f + 100] * 2, tmp_path / "static.gif", fps=10)
    n = iio.imread(out, index=None).shape[0]
    assert sum(iio.immeta(out, index=i)["duration"] for i in range(n)) == 600


@pytest.mark.parametrize("name", ["frames", "frames/", "frames.d/"])
def test_write_png_folder(rng, tmp_path, name):
    frames = _frames(rng, n=4)
    out = write_frames(frames, f"{tmp_path}/{name}")  # keep the trailing slash
    assert out.is_dir()
    files = sorted(os.listdir(out))
    assert files == [f"frame_{i:05d}.png" for i in range(4)]
    for i, fname in enumerate(files):
        assert np.array_equal(iio.imread(out / fname), frames[i])
    assert _no_temp_files(tmp_path)


@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_refuse_overwrite_file(rng, tmp_path, suffix):
    out = tmp_path / f"ep{suffix}"
    write_frames(_frames(rng, n=3), out)
    before = out.read_bytes()
    with pytest.raises(FileExistsError, match="overwrite=True"):
        write_frames(_frames(rng, n=3), out)
    assert out.read_bytes() == before
    write_frames(_frames(rng, n=2), out, overwrite=True)
    assert out.read_bytes() != before
    assert _no_temp_files(tmp_path)


def test_refuse_overwrite_folder(rng, tmp_path):
    out = tmp_path / "frames"
    write_frames(_frames(rng, n=3), out)
    before = {p: (out / p).read_bytes() for p in os.listdir(out)}
    with pytest.raises(FileExistsError):
        write_frames(_frames(rng, n=2), out)
    assert {p: (out / p).read_bytes() for p in os.listdir(out)} == before
    write_frames(_frames(rng, n=2), out, overwrite=True)
    assert sorted(os.listdir(out)) == ["frame_00000.png", "frame_00001.png"]
    (out / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="notes.txt"):
        write_frames(_frames(rng, n=2), out, overwrite=True)
    assert (out / "notes.txt").read_text() == "keep me"
    assert _no_temp_files(tmp_path)


def test_empty_existing_folder_is_fine(rng, tmp_path):
    (tmp_path / "frames").mkdir()
    write_frames(_frames(rng, n=2), tmp_path / "frames")
    assert len(os.listdir(tmp_path / "frames")) == 2


def test_failed_render_leaves_nothing(rng, tmp_path):
    def bad_frames():
        yield from _frames(rng, n=3)
        raise RuntimeError("simulator crashed")

    for name in ["ep.mp4", "ep.gif", "frames"]:
        with pytest.raises(RuntimeError):
            write_frames(bad_frames(), tmp_path / name)
    assert os.listdir(tmp_path) == []


def test_mismatched_or_no_frames(rng, tmp_path):
    with pytest.raises(ValueError, match="differs"):
        write_frames(_frames(rng, n=2) + _frames(rng, n=1, h=40), tmp_path / "x.mp4")
    with pytest.raises(ValueError, match="no frames"):
        write_frames([], tmp_path / "y.gif")
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("name", ["ep.avi", "ep.webm", "ep.png"])
def test_unknown_suffix(rng, tmp_path, name):
    with pytest.raises(ValueError, match=r"\.mp4.*\.gif"):
        write_frames(_frames(rng, n=2), tmp_path / name)
    assert os.listdir(tmp_path) == []


# --------------------------------------------------------------------------- #
# render_episode
# --------------------------------------------------------------------------- #
def _episode(rng, T=5):
    ep = {
        "rgb_front": rng.integers(0, 256, (T, 96, 96, 3), dtype=np.uint8),
        "rgb_wrist": rng.integers(0, 256, (T, 96, 96, 3), dtype=np.uint8),
        "tactile_rgb": rng.integers(0, 256, (T, 120, 160, 3), dtype=np.uint8),
        "tactile_ff": rng.random((T, 10, 14, 3)).astype(np.float32) * 2.0,
        "ee_pos": rng.random((T, 3)),
        "gripper": np.linspace(0.04, 0.0, T)[:, None],
        "action": rng.random((T, 7)),
    }
    ep["tactile_ff"][..., 1:] -= 1.0
    return ep


def test_render_episode_mp4(rng, tmp_path):
    ep = _episode(rng, T=5)
    imagined = ep["tactile_ff"] * 0.5
    out = render_episode(ep, tmp_path / "ep.mp4", panel_height=96, extra={"imagined": imagined})
    back = iio.imread(out, plugin="FFMPEG", index=None)
    first = compose_frame(
        {k: v[0] for k, v in ep.items()},
        96,
        float(ep["tactile_ff"][..., 0].max()),
        extra_panels={"imagined": imagined[0]},
        footer="t=0",
    )
    assert back.shape == (5, *first.shape)


def test_render_episode_png_and_errors(rng, tmp_path):
    ep = _episode(rng, T=3)
    del ep["rgb_wrist"], ep["tactile_ff"]
    out = render_episode(ep, tmp_path / "frames/", panel_height=64)
    assert len(os.listdir(out)) == 3
    with pytest.raises(FileExistsError):
        render_episode(ep, out, panel_height=64)
    ep["gripper"] = ep["gripper"][:2]
    with pytest.raises(ValueError, match="length"):
        render_episode(ep, tmp_path / "bad.mp4")
    assert not (tmp_path / "bad.mp4").exists()


def test_render_episode_all_zero_forces(rng, tmp_path):
    ep = {"tactile_ff": np.zeros((3, 10, 14, 3), np.float32)}
    out = render_episode(ep, tmp_path / "z", panel_height=40)
    img = iio.imread(out / "frame_00000.png")
    ff_panel = img[:40, : round(14 * 40 / 10)]
    assert img.shape[0] > 40  # footer
    assert ff_panel[20:, :].astype(int).sum(axis=-1).max() < 60, "dark, no arrows"


def test_compose_frame_second_sensor(rng):
    ph = 60
    ff = np.zeros((10, 14, 3), np.float32)
    ff[3, 3, 0] = 1.0
    step = {"tactile_ff": ff, "tactile_ff_right": np.zeros_like(ff), "action": np.zeros(7)}
    frame = compose_frame(step, ph, labels=False)
    ff_w = round(14 * ph / 10)
    assert frame.shape == (ph, 2 * ff_w + 2, 3)
    # shared scale: the right pad is unloaded, so it stays dark; the left one has a bright cell
    assert frame[:, :ff_w].max() > 200 and frame[:, ff_w + 2 :].max() < 30
