"""Contact-frame metrics, the nearest-neighbour baseline and the per-metric verdict of
the fidelity report (synthetic arrays only; no training)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from tacimag.imagination import metrics as M

OLD_TOP_KEYS = {"modality", "n_frames", "settings", "model", "baseline_train_mean", "lpips"}
OLD_FF_ROW = {"force_cosine", "force_cosine_n_cells", "force_cosine_n_frames", "mae_n",
              "total_normal_mae_n", "contact_accuracy"}
OLD_RGB_ROW = {"ssim", "contact_ssim", "contact_ssim_n_frames", "psnr_db", "lpips"}
OLD_FF_SETTINGS = {"force_cosine_threshold_n", "force_cosine_threshold_rule",
                   "contact_threshold_n"}
OLD_RGB_SETTINGS = {"contact_pixel_threshold", "contact_dilate_px", "psnr_cap_db"}


# --- a synthetic task: the tactile signal is a function of the conditioning ------------
def _conditioning(rng, n, h=32, w=40):
    state = rng.uniform(-1.0, 1.0, (n, 7)).astype(np.float32)
    images = np.empty((n, h, w, 3), dtype=np.uint8)
    yy, xx = np.mgrid[:h, :w]
    for i, s in enumerate(state):  # the camera sees a blob where the state says
        blob = np.exp(-((yy - (s[0] + 1) * h / 2) ** 2 + (xx - (s[1] + 1) * w / 2) ** 2) / 20.0)
        images[i] = np.clip(40 + 200 * blob[..., None] * np.array([1.0, 0.6, 0.3]), 0, 255)
    return images, state


def _force_of(state):
    """Contact (normal force) when state[0] > 0, on a patch that moves with state[1]."""
    f = np.zeros((len(state), 10, 14, 3), dtype=np.float32)
    for i, s in enumerate(state):
        if s[0] <= 0:
            continue
        c = int((s[1] + 1) * 5)
        f[i, 3:7, c:c + 4, 0] = 2.0 * s[0]
        f[i, 3:7, c:c + 4, 1] = s[2]
        f[i, 3:7, c:c + 4, 2] = s[3]
    return f


def _background(h=32, w=40):
    rng = np.random.default_rng(1)
    bg = cv2.GaussianBlur(rng.uniform(60, 200, (h, w, 3)), (0, 0), 3.0)
    return np.clip(bg, 0, 255).astype(np.uint8)


def _image_of(state, bg):
    h, w = bg.shape[:2]
    yy, xx = np.mgrid[:h, :w]
    out = np.repeat(bg[None], len(state), axis=0)
    for i, s in enumerate(state):
        if s[0] <= 0:
            continue
        bump = np.exp(-((yy - (s[1] + 1) * h / 2) ** 2 + (xx - (s[2] + 1) * w / 2) ** 2) / 12.0)
        out[i] = np.clip(bg + 80 * s[0] * bump[..., None] * np.array([1.0, -0.5, 0.3]), 0, 255)
    return out


def _task(modality, seed=0, m=300, n=60):
    rng = np.random.default_rng(seed)
    train_img, train_state = _conditioning(rng, m)
    img, state = _conditioning(rng, n)
    if modality == "tacff":
        bg, train_tac, real = None, _force_of(train_state), _force_of(state)
    else:
        bg = _background()
        train_tac, real = _image_of(train_state, bg), _image_of(state, bg)
    nn, info = M.nearest_neighbour_predictions(train_img, train_state, train_tac, img, state)
    mean = M.baseline_predictions(train_tac, n, background=bg, modality=modality)
    return SimpleNamespace(real=real, state=state, bg=bg, train_tac=train_tac, nn=nn,
                           info=info, mean=mean["baseline_train_mean"][0])


# --- contact-frame selection -----------------------------------------------------------
def test_tacff_contact_frames_are_exactly_the_frames_with_normal_force():
    f = np.zeros((6, 10, 14, 3))  # float64: float32(0.05) is a little above 0.05
    f[1, 2, 3, 0] = 0.04  # total normal 0.04 N: below the 0.05 N threshold
    f[2, 2, 3:5, 0] = 0.03  # total 0.06 N, spread over two cells: contact
    f[3, :, :, 1:] = 0.5  # shear only, no normal force: not contact
    f[4, 4:6, 4:6, 0] = 1.0  # pressing
    f[5, 0, 0, 0] = M.DEFAULT_CONTACT_NORMAL_N  # exactly at the threshold: not contact
    expected = np.array([False, False, True, False, True, False])
    np.testing.assert_array_equal(M.contact_frames("tacff", f), expected)
    np.testing.assert_array_equal(M.contact_frames("tacff", f, contact_threshold_n=0.01),
                                  [False, True, True, False, True, True])
    rep = M.fidelity_report("tacff", f, f, train_mean=f.mean(0))
    assert rep["contact"]["n_frames"] == 2
    assert rep["n_frames"] == 6


def test_tacrgb_contact_frames_follow_the_contact_mask():
    bg = _background()
    real = np.repeat(bg[None], 4, axis=0).astype(np.int16)
    real[1] += 3  # uniform shift of 3 levels: under the 5-level pixel threshold
    real[2, 10, 12, 1] += 6  # one pixel off by 6 levels: contact
    real[3] = _image_of(np.array([[0.8, 0.0, 0.0, 0, 0, 0, 0]]), bg)[0]
    real = np.clip(real, 0, 255).astype(np.uint8)
    sel = M.contact_frames("tacrgb", real, bg)
    np.testing.assert_array_equal(sel, [False, False, True, True])
    np.testing.assert_array_equal(sel, M.contact_mask(real, bg).any(axis=(1, 2)))
    with pytest.raises(ValueError, match="background"):
        M.contact_frames("tacrgb", real)


def test_contact_rows_are_the_metrics_of_the_contact_subset():
    t = _task("tacff")
    noisy = t.real + np.random.default_rng(2).normal(0, 0.05, t.real.shape).astype(np.float32)
    rep = M.fidelity_report("tacff", t.real, noisy, train_mean=t.mean, nn_prediction=t.nn,
                            force_threshold=0.1)
    idx = np.flatnonzero(M.contact_frames("tacff", t.real))
    assert 0 < len(idx) < len(t.real) and rep["contact"]["n_frames"] == len(idx)
    sub = M.fidelity_report("tacff", t.real[idx], noisy[idx], train_mean=t.mean,
                            nn_prediction=t.nn[idx], force_threshold=0.1)
    for name in ("model", "baseline_zero", "baseline_train_mean", "baseline_nn"):
        got = rep["contact"]["model"] if name == "model" else rep["contact"]["baselines"][name]
        assert got == pytest.approx(sub[name])
    # on contact frames the zero-force baseline never calls contact
    assert rep["contact"]["baselines"]["baseline_zero"]["contact_accuracy"] == 0.0


# --- nearest neighbour ----------------------------------------------------------------
def test_nn_returns_the_training_target_of_an_identical_conditioning():
    rng = np.random.default_rng(3)
    img, state = _conditioning(rng, 120)
    target = rng.normal(size=(120, 10, 14, 3)).astype(np.float32)
    picks = np.array([7, 3, 119, 0, 64])
    pred, info = M.nearest_neighbour_predictions(img, state, target, img[picks], state[picks])
    np.testing.assert_array_equal(pred, target[picks])
    assert info["n_train_frames"] == 120 and info["state_dim"] == 7
    assert info["median_distance"] == pytest.approx(0.0, abs=1e-6)
    # uint8 TacRGB targets come back as they are
    rgb = rng.integers(0, 256, (120, 16, 20, 3), dtype=np.uint8)
    pred, _ = M.nearest_neighbour_predictions(img, state, rgb, img[picks], state[picks])
    assert pred.dtype == np.uint8
    np.testing.assert_array_equal(pred, rgb[picks])


def test_nn_state_alone_decides_between_identical_images():
    rng = np.random.default_rng(4)
    img, state = _conditioning(rng, 10)
    same = np.repeat(img[:1], 10, axis=0)  # every training frame sees the same image
    index, _ = M.nearest_neighbour_index(same, state, img[:1].repeat(3, 0), state[[4, 8, 2]])
    np.testing.assert_array_equal(index, [4, 8, 2])


def test_nn_is_invariant_to_the_units_of_the_state():
    rng = np.random.default_rng(5)
    img, state = _conditioning(rng, 200)
    q_img, q_state = _conditioning(rng, 50)
    a, _ = M.nearest_neighbour_index(img, state, q_img, q_state)
    scale = np.array([1000.0, 1.0, 0.001, 5.0, 1.0, 1.0, 1.0])
    b, _ = M.nearest_neighbour_index(img, state * scale + 7.0, q_img, q_state * scale + 7.0)
    np.testing.assert_array_equal(a, b)
    # a state feature constant over the training frames cannot change which is nearest,
    # whatever the query's value of it
    state_c = np.concatenate([state, np.full((200, 1), 0.3)], axis=1)
    q_same = np.concatenate([q_state, np.full((50, 1), 0.3)], axis=1)
    q_other = np.concatenate([q_state, rng.normal(0, 100, size=(50, 1))], axis=1)
    c, info = M.nearest_neighbour_index(img, state_c, q_img, q_same)
    d, _ = M.nearest_neighbour_index(img, state_c, q_img, q_other)
    np.testing.assert_array_equal(c, d)
    assert info["state_dim"] == 8


def test_nn_subsamples_the_training_frames():
    rng = np.random.default_rng(6)
    img, state = _conditioning(rng, 500)
    index, info = M.nearest_neighbour_index(img, state, img, state, max_train=50)
    used = np.unique(np.linspace(0, 499, 50).round().astype(int))
    assert info["n_train_frames"] == 50 and info["n_train_frames_given"] == 500
    assert set(index.tolist()) <= set(used.tolist())
    np.testing.assert_array_equal(index[used], used)  # the used frames find themselves


def test_downsample_grey():
    rng = np.random.default_rng(7)
    img = rng.integers(0, 256, (3, 64, 48, 3), dtype=np.uint8)
    g = M.downsample_grey(img)
    assert g.shape == (3, 16, 16) and g.dtype == np.float32
    assert 0.0 <= g.min() and g.max() <= 1.0
    np.testing.assert_array_equal(M.downsample_grey(g), g)  # idempotent
    flat = np.full((1, 32, 32, 3), 128, dtype=np.uint8)
    np.testing.assert_allclose(M.downsample_grey(flat, 4), 128 / 255, atol=1e-6)


def test_load_frames_reads_a_key_named_twice_once(tmp_path):
    from tacimag.data.frames import load_frames
    from tacimag.data.store import EpisodeStore

    store = EpisodeStore.create(str(tmp_path / "d.zarr"), {"task": "x", "action_dim": 6})
    for length in (3, 4):
        store.add_episode({"ee_pos": np.full((length, 3), length, np.float32),
                           "action": np.zeros((length, 6), np.float32)})
    frames = load_frames(store, ["ee_pos", "action", "ee_pos"], [0, 1])
    assert len(frames["ee_pos"]) == len(frames["episode"]) == 7
    np.testing.assert_array_equal(frames["ee_pos"][:, 0], [3, 3, 3, 4, 4, 4, 4])


def test_fidelity_nn_baseline_reads_the_training_episodes(tmp_path):
    from tacimag.data.frames import load_frames
    from tacimag.data.store import EpisodeStore
    from tacimag.evaluation.fidelity import nearest_neighbour_baseline

    rng = np.random.default_rng(8)
    store = EpisodeStore.create(str(tmp_path / "d.zarr"), {"task": "x", "action_dim": 6})
    for length in (7, 5, 9):
        img, state = _conditioning(rng, length)
        store.add_episode({"rgb_wrist": img, "ee_pos": state[:, :3],
                           "ee_quat": state[:, 3:], "tactile_ff": _force_of(state),
                           "action": np.zeros((length, 6), np.float32)})
    keys = ["rgb_wrist", "ee_pos", "ee_quat", "tactile_ff"]
    train = load_frames(store, ["tactile_ff"], [0, 2])
    frames = load_frames(store, keys, [2, 0])  # evaluated on training frames: exact copies
    pred, info = nearest_neighbour_baseline(store, "rgb_wrist", ("ee_pos", "ee_quat"), train,
                                            frames, "tactile_ff")
    np.testing.assert_array_equal(pred, frames["tactile_ff"])
    assert info["n_train_frames"] == 16 and info["n_train_episodes"] == 2
    pred, info = nearest_neighbour_baseline(store, "rgb_wrist", ("ee_pos", "ee_quat"), train,
                                            frames, "tactile_ff", max_train=6)
    assert info["n_train_frames"] == 6 and pred.shape == frames["tactile_ff"].shape


# --- the verdict -----------------------------------------------------------------------
def test_a_perfect_tacff_model_beats_both_baselines_on_contact_frames():
    t = _task("tacff")
    rep = M.fidelity_report("tacff", t.real, t.real.copy(), train_mean=t.mean,
                            nn_prediction=t.nn, nn_info=t.info)
    json.dumps(rep, allow_nan=False)
    assert rep["contact"]["compared_with"] == ["baseline_train_mean", "baseline_nn"]
    assert rep["beats_baselines_on_contact"] == {
        "force_cosine": True, "mae_n": True, "total_normal_mae_n": True,
        "roughness_mae": True, "contact_accuracy": True}
    # the NN baseline is a real (imperfect) predictor, better than the mean
    c = rep["contact"]["baselines"]
    assert 0.0 < c["baseline_nn"]["force_cosine"] < 1.0
    assert c["baseline_nn"]["mae_n"] < c["baseline_train_mean"]["mae_n"]
    # a "model" that predicts the training mean does not beat it
    rep = M.fidelity_report("tacff", t.real, np.repeat(t.mean[None], len(t.real), 0),
                            train_mean=t.mean, nn_prediction=t.nn)
    assert rep["beats_baselines_on_contact"]["force_cosine"] is False
    assert rep["beats_baselines_on_contact"]["mae_n"] is False


def test_a_perfect_tacrgb_model_beats_both_baselines_on_contact_frames(no_lpips_weights):
    t = _task("tacrgb", m=200, n=40)
    rep = M.fidelity_report("tacrgb", t.real, t.real.copy(), background=t.bg,
                            train_mean=t.mean, nn_prediction=t.nn, nn_info=t.info)
    json.dumps(rep, allow_nan=False)
    assert 0 < rep["contact"]["n_frames"] < len(t.real)
    assert rep["contact"]["model"]["contact_ssim_n_frames"] == rep["contact"]["n_frames"]
    assert rep["beats_baselines_on_contact"] == {
        "ssim": True, "contact_ssim": True, "psnr_db": True, "lpips": None}  # not computed
    table = M.format_markdown_table(rep)
    assert "| baseline: nearest neighbour (contact frames) |" in table
    assert "SSIM yes" in table and "LPIPS n/a" in table


def test_beats_baselines_directions_ties_and_missing_values():
    model = {"force_cosine": 0.9, "mae_n": 0.1, "contact_accuracy": 1.0, "lpips": None,
             "force_cosine_n_cells": 5}
    a = {"force_cosine": 0.8, "mae_n": 0.2, "contact_accuracy": 1.0, "lpips": 0.1}
    b = {"force_cosine": 0.95, "mae_n": 0.05, "contact_accuracy": 0.5, "lpips": 0.1}
    assert M.beats_baselines(model, [a]) == {"force_cosine": True, "mae_n": True,
                                             "contact_accuracy": True, "lpips": None}
    assert M.beats_baselines(model, {"a": a, "b": b}) == {
        "force_cosine": False, "mae_n": False, "contact_accuracy": True, "lpips": None}
    # a tie below the best attainable value is not better
    assert M.beats_baselines({"ssim": 0.7}, [{"ssim": 0.7}]) == {"ssim": False}
    assert M.beats_baselines({"ssim": 0.7}, []) == {"ssim": None}
    assert M.beats_baselines({"ssim": float("nan")}, [{"ssim": 0.1}]) == {"ssim": None}


# --- metrics.json: the old keys stay as they were -------------------------------------------
def test_metrics_json_keeps_its_old_keys_and_values_tacff():
    t = _task("tacff", seed=9)
    imagined = t.real + np.random.default_rng(10).normal(0, 0.05, t.real.shape)
    imagined = imagined.astype(np.float32)
    rep = M.fidelity_report("tacff", t.real, imagined, train_mean=t.mean, nn_prediction=t.nn,
                            nn_info=t.info)
    rep = json.loads(json.dumps(rep, allow_nan=False))  # as written to metrics.json
    assert OLD_TOP_KEYS | {"baseline_zero"} <= set(rep)
    assert {"baseline_nn", "contact", "beats_baselines_on_contact"} <= set(rep)
    assert OLD_FF_SETTINGS <= set(rep["settings"])
    assert rep["settings"]["nearest_neighbour"]["n_train_frames"] == 300
    for name in ("model", "baseline_zero", "baseline_train_mean", "baseline_nn"):
        assert set(rep[name]) == OLD_FF_ROW | {"roughness_mae"}  # the texture error added
        contact = rep["contact"]["model"] if name == "model" else rep["contact"]["baselines"][name]
        assert set(contact) == set(rep[name])  # the contact rows have the same fields
    cos = M.force_direction_cosine(t.real, imagined)
    err = M.force_field_errors(t.real, imagined)
    assert rep["model"]["force_cosine"] == pytest.approx(cos["cosine"])
    assert rep["model"]["force_cosine_n_cells"] == cos["n_cells"]
    assert rep["model"]["mae_n"] == pytest.approx(err["mae_n"])
    assert rep["model"]["contact_accuracy"] == pytest.approx(err["contact_accuracy"])
    assert rep["lpips"]["computed"] is False


def test_metrics_json_keeps_its_old_keys_and_values_tacrgb(no_lpips_weights):
    t = _task("tacrgb", seed=11, m=100, n=20)
    noise = np.random.default_rng(12).integers(-20, 21, t.real.shape)
    imagined = np.clip(t.real.astype(np.int16) + noise, 0, 255).astype(np.uint8)
    rep = M.fidelity_report("tacrgb", t.real, imagined, background=t.bg, train_mean=t.mean,
                            nn_prediction=t.nn)
    rep = json.loads(json.dumps(rep, allow_nan=False))
    assert OLD_TOP_KEYS | {"baseline_background"} <= set(rep)
    assert OLD_RGB_SETTINGS <= set(rep["settings"])
    for name in ("model", "baseline_background", "baseline_train_mean", "baseline_nn"):
        assert set(rep[name]) == OLD_RGB_ROW
    assert rep["model"]["ssim"] == pytest.approx(M.ssim(t.real, imagined), abs=1e-9)
    assert rep["model"]["psnr_db"] == pytest.approx(M.psnr(t.real, imagined), abs=1e-9)
    c, n = M.contact_region_ssim(t.real, imagined, t.bg, return_count=True)
    assert rep["model"]["contact_ssim"] == pytest.approx(c, abs=1e-9)
    assert rep["model"]["contact_ssim_n_frames"] == n == rep["contact"]["n_frames"]
    assert rep["model"]["lpips"] is None


def test_study_report_still_reads_the_new_metrics_json():
    from tacimag.evaluation import report as R

    t = _task("tacff", seed=13)
    rep = M.fidelity_report("tacff", t.real, t.real.copy(), train_mean=t.mean,
                            nn_prediction=t.nn, nn_info=t.info)
    rep = json.loads(json.dumps(rep))
    study = SimpleNamespace(tasks=["pih"], fidelity={("pih", "tacff"): rep}, models={},
                            student_fidelity={})
    detail = R.fidelity_detail_table(study, "tacff")
    labels = [r[0].text for r in detail.rows]
    assert "pih / TacImag model (ours)" in labels and "pih / baseline: training mean" in labels
    summary = R.fidelity_summary_table(study)
    assert summary.rows[0][1].text == f"{rep['model']['force_cosine']:.3f}"


def test_markdown_table_has_contact_and_nn_rows_and_notes():
    t = _task("tacff", seed=14)
    imagined = (t.real * 0.8).astype(np.float32)
    rep = M.fidelity_report("tacff", t.real, imagined, train_mean=t.mean, nn_prediction=t.nn,
                            nn_info=t.info)
    table = M.format_markdown_table(rep)
    body = [ln for ln in table.splitlines() if ln.startswith("|")][2:]
    assert [ln.split("|")[1].strip() for ln in body] == [
        "model", "baseline: zero force", "baseline: training mean", "baseline: nearest neighbour",
        "model (contact frames)", "baseline: zero force (contact frames)",
        "baseline: training mean (contact frames)",
        "baseline: nearest neighbour (contact frames)"]
    n_c = rep["contact"]["n_frames"]
    assert f"over the {n_c} of {len(t.real)} frames whose real signal shows contact" in table
    assert "Nearest neighbour: the real tactile of the training frame" in table
    assert "among 300 training frames" in table
    assert "Model better than the training mean and nearest neighbour on contact frames:" in table
    # a report without the new keys (an old metrics.json) still formats
    old = {k: v for k, v in rep.items() if k not in ("contact", "beats_baselines_on_contact",
                                                     "baseline_nn")}
    assert "(contact frames)" not in M.format_markdown_table(old)


# --- texture -----------------------------------------------------------------------------
def _pressed_sphere(dimpled: bool) -> np.ndarray:
    """(10, 14, 3) newtons: a smooth pressure bump, optionally with a dimple pattern."""
    i, j = np.meshgrid(np.arange(10), np.arange(14), indexing="ij")
    normal = np.exp(-((i - 4.5) ** 2 + (j - 6.5) ** 2) / 12.0)
    if dimpled:
        normal = normal * (1.0 + 0.4 * ((i + j) % 2))  # a checkerboard of dimples
    field = np.zeros((10, 14, 3))
    field[..., 0] = 2.0 * normal / normal.sum()
    return field


def test_roughness_tells_a_textured_field_from_a_smooth_one_at_the_same_force():
    smooth, dimpled = _pressed_sphere(False), _pressed_sphere(True)
    assert smooth[..., 0].sum() == pytest.approx(dimpled[..., 0].sum())
    rough = M.normal_roughness(np.stack([smooth, dimpled, np.zeros_like(smooth)]))
    assert rough[1] > 3 * rough[0] > 0
    assert rough[2] == 0.0  # no contact, no texture
    # scale-free: the same texture pressed twice as hard is as rough
    assert M.normal_roughness(2 * dimpled[None])[0] == pytest.approx(rough[1])
    # per-cell errors barely see the texture, the roughness error does
    errors = M.force_field_errors(dimpled[None], smooth[None])
    assert errors["total_normal_mae_n"] == pytest.approx(0.0, abs=1e-12)
    assert errors["roughness_mae"] == pytest.approx(rough[1] - rough[0])
    assert M.force_field_errors(dimpled[None], dimpled[None])["roughness_mae"] == 0.0


def test_the_nn_baseline_reads_the_tracking_error_when_the_model_does(tmp_path):
    """A query pressed by 3 mm, nearer in position to an unpressed training frame: the
    neighbour is the pressed frame with the tracking error, the unpressed one without."""
    from tacimag.data.frames import load_frames
    from tacimag.data.store import EpisodeStore
    from tacimag.evaluation.fidelity import nearest_neighbour_baseline

    store = EpisodeStore.create(str(tmp_path / "d.zarr"), {"task": "x", "action_dim": 6})
    image = np.full((2, 16, 16, 3), 90, np.uint8)
    quat = np.tile(np.array([1, 0, 0, 0], np.float32), (2, 1))
    for y, press, force in ((0.0, 0.0, 0.0), (0.010, 0.003, 0.1)):  # unpressed, pressed
        pos = np.tile(np.array([0.0, y, 0.0], np.float32), (2, 1))
        store.add_episode({"rgb_wrist": image, "ee_pos": pos, "ee_quat": quat,
                           "ee_target_pos": pos + np.array([0.0, press, 0.0], np.float32),
                           "tactile_ff": np.full((2, 10, 14, 3), force, np.float32),
                           "action": np.zeros((2, 6), np.float32)})
    keys = ("ee_pos", "ee_quat", "ee_target_pos")
    train = load_frames(store, ["tactile_ff"], [0, 1])
    query = {"rgb_wrist": image[:1], "ee_quat": quat[:1],
             "ee_pos": np.array([[0.0, 0.003, 0.0]], np.float32),
             "ee_target_pos": np.array([[0.0, 0.006, 0.0]], np.float32)}
    pressed, _ = nearest_neighbour_baseline(store, "rgb_wrist", keys, train, query,
                                            "tactile_ff", with_tracking_error=True)
    unpressed, _ = nearest_neighbour_baseline(store, "rgb_wrist", keys, train, query,
                                              "tactile_ff")
    assert float(pressed.max()) == pytest.approx(0.1) and float(unpressed.max()) == 0.0
