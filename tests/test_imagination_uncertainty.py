"""Issue 13: K imagined samples per frame (mean, spread, contact probability), their
calibration metrics, and the number of DDIM steps."""

import json
import math

import numpy as np
import pytest
import torch

from tacimag.cli import main
from tacimag.data import EpisodeStore
from tacimag.imagination import metrics
from tacimag.imagination.config import ImaginationConfig
from tacimag.imagination.model import ImaginationSpec, TactileImagination
from tacimag.imagination.train import train_imagination

CAM = 32
TINY = dict(block_channels=(8, 16), tacrgb_size=(16, 20), tacrgb_unshuffle=2)


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Tiny models gain nothing from a second thread, and lose much on a busy machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def tiny_model(modality: str) -> TactileImagination:
    """An untrained model with small shapes: sampling only needs its structure."""
    tactile = (10, 14, 3) if modality == "tacff" else (30, 40, 3)
    spec = ImaginationSpec(
        task="tiny", modality=modality, camera_key="rgb_wrist", camera_shape=(CAM, CAM),
        state_keys=("ee_pos", "ee_quat"), state_min=(-1.0,) * 7, state_max=(1.0,) * 7,
        tactile_shape=tactile, tactile_scale=(0.5, 0.1, 0.1) if modality == "tacff" else (40.0,))
    background = np.full((30, 40, 3), 120, np.uint8) if modality == "tacrgb" else None
    torch.manual_seed(0)
    return TactileImagination(ImaginationConfig.quick(modality, **TINY), spec, background)


def obs(n: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {"rgb_wrist": rng.integers(0, 255, (n, CAM, CAM, 3), dtype=np.uint8),
            "ee_pos": rng.uniform(-1, 1, (n, 3)).astype(np.float32),
            "ee_quat": rng.uniform(-1, 1, (n, 4)).astype(np.float32)}


# --------------------------------------------------------------- the sampling API
@pytest.mark.parametrize("modality", ["tacff", "tacrgb"])
def test_samples_k_shapes_mean_spread_and_contact_probability(modality):
    model = tiny_model(modality)
    out = model.imagine(obs(3), num_steps=2, generator=torch.Generator().manual_seed(1),
                        samples=5, contact_threshold_n=0.05)
    shape = (10, 14, 3) if modality == "tacff" else (30, 40, 3)
    assert out.samples.shape == (3, 5, *shape)
    assert out.mean.shape == out.spread.shape == (3, *shape)
    assert out.mean.dtype == out.spread.dtype == np.float32
    assert out.frame_spread.shape == (3,)
    values = out.samples.astype(np.float64)
    # TacRGB samples are rounded to uint8; the summary is of the unrounded values
    tolerance = 1e-5 if modality == "tacff" else 0.5
    np.testing.assert_allclose(out.mean, values.mean(axis=1), atol=tolerance)
    np.testing.assert_allclose(out.spread, values.std(axis=1), atol=tolerance)
    assert (out.spread > 0).any()  # the samples differ: their noise does
    np.testing.assert_allclose(out.frame_spread, out.spread.reshape(3, -1).mean(axis=1),
                               rtol=1e-6)
    if modality == "tacff":
        assert out.samples.dtype == np.float32
        totals = out.samples[..., 0].sum(axis=(2, 3))  # (3, 5)
        np.testing.assert_allclose(out.contact_probability, (totals > 0.05).mean(axis=1))
    else:
        assert out.samples.dtype == np.uint8 and out.contact_probability is None


def test_k_samples_are_one_batch_of_the_repeated_frames_and_k1_is_the_old_call():
    model = tiny_model("tacff")
    batch = obs(3)
    k = model.imagine(batch, 2, torch.Generator().manual_seed(7), samples=4).samples
    repeated = {key: np.repeat(v, 4, axis=0) for key, v in batch.items()}
    old = model.imagine(repeated, 2, torch.Generator().manual_seed(7))
    np.testing.assert_allclose(k.reshape(old.shape), old, atol=1e-5)
    one = model.imagine(batch, 2, torch.Generator().manual_seed(7), samples=1)
    plain = model.imagine(batch, 2, torch.Generator().manual_seed(7))
    np.testing.assert_allclose(one.samples[:, 0], plain, atol=1e-6)
    # the dataset path is the same draw, batch by batch
    frames = obs(5)
    whole = model.imagine(frames, 2, torch.Generator().manual_seed(3), samples=2)
    chunked = model.imagine_dataset(frames, 2, seed=3, num_steps=2, batch_size=5, summary=True)
    np.testing.assert_allclose(chunked.samples, whole.samples, atol=1e-6)
    np.testing.assert_allclose(chunked.contact_probability, whole.contact_probability)
    small = model.imagine_dataset(frames, 2, seed=3, num_steps=2, batch_size=2)
    assert small.shape == (5, 2, 10, 14, 3)


@pytest.mark.parametrize("bad", [0, -1, 101, 2.5])
def test_num_steps_out_of_range_is_one_line_value_error(bad):
    model = tiny_model("tacff")
    with pytest.raises(ValueError, match="num_steps") as info:
        model.imagine(obs(1), num_steps=bad)
    assert "\n" not in str(info.value)
    with pytest.raises(ValueError, match="samples must be >= 1"):
        model.imagine(obs(1), samples=0)


# --------------------------------------------------------------- calibration metrics
def test_ece_of_a_perfectly_calibrated_predictor_is_zero():
    # in each bin the observed frequency equals the predicted probability
    p = np.array([0.0] * 4 + [0.25] * 4 + [0.75] * 4 + [1.0] * 4)
    y = np.array([0] * 4 + [1, 0, 0, 0] + [1, 1, 1, 0] + [1] * 4)
    out = metrics.expected_calibration_error(p, y, n_bins=10)
    assert out["ece"] == pytest.approx(0.0, abs=1e-12)
    assert out["n_bins"] == 10 and len(out["bins"]) == 10
    assert sum(b["count"] for b in out["bins"]) == 16
    assert out["bins"][-1]["count"] == 4  # p = 1 belongs to the last bin
    assert out["bins"][1]["count"] == 0 and out["bins"][1]["mean_probability"] is None


def test_ece_of_a_known_miscalibration():
    # always 90 % sure, right half the time: ECE = |0.5 - 0.9| = 0.4
    out = metrics.expected_calibration_error(np.full(10, 0.9), np.array([1, 0] * 5))
    assert out["ece"] == pytest.approx(0.4)
    assert out["brier"] == pytest.approx((5 * 0.1 ** 2 + 5 * 0.9 ** 2) / 10)
    # two bins, each 0.2 off, weighted by their share of the frames (3/4 and 1/4)
    p = np.array([0.2] * 6 + [0.8] * 2)
    y = np.array([0] * 6 + [1] * 2)
    assert metrics.expected_calibration_error(p, y)["ece"] == pytest.approx(0.2)
    # one bin only: the gap of the overall means
    one = metrics.expected_calibration_error(np.array([0.1, 0.3]), np.array([1, 1]), n_bins=1)
    assert one["ece"] == pytest.approx(0.8)
    with pytest.raises(ValueError, match="in \\[0, 1\\]"):
        metrics.expected_calibration_error(np.array([1.5]), np.array([1]))
    with pytest.raises(ValueError, match="0/1"):
        metrics.expected_calibration_error(np.array([0.5]), np.array([2]))


def test_rank_correlation_on_hand_made_inputs():
    x = np.arange(10.0)
    assert metrics.rank_correlation(x, np.exp(x)) == pytest.approx(1.0)  # monotone, not linear
    assert metrics.rank_correlation(x, -x ** 3) == pytest.approx(-1.0)
    # ties share their mean rank: ranks [1, 2.5, 2.5, 4] against [1, 3, 2, 4]
    assert metrics.rank_correlation([1, 2, 2, 3], [1, 3, 2, 4]) == pytest.approx(math.sqrt(0.9))
    assert math.isnan(metrics.rank_correlation([1, 1, 1], [1, 2, 3]))
    assert math.isnan(metrics.rank_correlation([1], [2]))


def test_uncertainty_report_of_hand_made_samples():
    n = 6
    real = np.zeros((n, 10, 14, 3), np.float32)
    real[3:, 4, 5, 0] = 1.0  # frames 3..5 in contact
    error = np.array([0.0, 0.01, 0.02, 0.03, 0.04, 0.05], np.float32)
    mean = real + error[:, None, None, None]  # per-frame MAE = error
    spread = np.broadcast_to(2 * error[:, None, None, None], real.shape)  # ranks like the error
    samples = np.repeat(real[:, None], 4, axis=1)  # every sample's contact = the real one
    probability = metrics.contact_probability(samples, 0.05)
    np.testing.assert_array_equal(probability, [0, 0, 0, 1, 1, 1])
    out = metrics.uncertainty_report("tacff", real, mean, spread, probability, samples=4)
    assert out["contact"]["ece"] == pytest.approx(0.0)
    assert out["contact"]["n_contact_frames"] == 3 and out["contact"]["threshold_n"] == 0.05
    assert out["spread_error"]["spearman"] == pytest.approx(1.0)
    assert out["spread_error"]["mean_error"] == pytest.approx(error.mean(), rel=1e-5)
    assert out["spread_error"]["spearman_contact_frames"] == pytest.approx(1.0)
    text = metrics.format_uncertainty_markdown(out)
    assert "contact ECE (10 equal-width bins) | 0.000 | <= 0.05: met" in text
    rgb = metrics.uncertainty_report("tacrgb", np.zeros((3, 4, 4, 3), np.uint8),
                                     np.ones((3, 4, 4, 3)), np.ones((3, 4, 4, 3)), samples=2)
    assert rgb["contact"]["computed"] is False and "spearman" in rgb["spread_error"]


# --------------------------------------------------------------- eval-imagination
def tiny_store(path):
    """Force fields whose contact (a blob) follows the sign of ee_pos[0]."""
    rng = np.random.default_rng(0)
    store = EpisodeStore.create(str(path), {"task": "synthetic", "action_dim": 6,
                                            "camera": "wrist"})
    for _ in range(5):
        x = rng.uniform(-1, 1, 8).astype(np.float32)
        ff = np.zeros((8, 10, 14, 3), np.float32)
        ff[x > 0, 3:7, 4:8, 0] = 0.5
        store.add_episode({
            "rgb_wrist": rng.integers(0, 255, (8, CAM, CAM, 3), dtype=np.uint8),
            "ee_pos": np.stack([x, 0 * x, 0 * x], 1), "ee_quat": np.tile(
                np.array([1, 0, 0, 0], np.float32), (8, 1)),
            "tactile_ff": ff, "action": np.zeros((8, 6), np.float32)})
    return str(path)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("unc")
    data = tiny_store(root / "syn.zarr")
    config = ImaginationConfig.quick("tacff", **TINY, steps=4, batch_size=4, val_every=4,
                                     checkpoint_every=4, warmup_steps=1, val_fraction=0.4)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return str(train_imagination(data, str(root / "m"), config, progress=False)), data
    finally:
        torch.set_num_threads(threads)


def test_metrics_json_has_the_uncertainty_and_few_step_fields(trained, tmp_path, capsys):
    model, data = trained
    out = tmp_path / "eval"
    code = main(["eval-imagination", "--model", model, "--data", data, "--out", str(out),
                 "--samples", "4", "--compare-steps", "2,1", "--json"])
    assert code == 0
    report = json.loads((out / "metrics.json").read_text())
    assert report["samples_per_frame"] == 4 and report["num_inference_steps"] == 10
    unc = report["uncertainty"]
    assert unc["samples"] == 4 and unc["n_frames"] == report["n_frames"]
    assert 0.0 <= unc["contact"]["ece"] <= 1.0 and unc["contact"]["n_bins"] == 10
    assert set(unc["spread_error"]) >= {"spearman", "mean_spread", "mean_error"}
    few = report["few_step"]
    assert few["steps"] == [1, 2] and few["reference_steps"] == 2
    for row in few["rows"]:
        assert row["latency_ms_b1_1thread"] > 0 and "force_cosine" in row
    assert few["rows"][1]["latency_ratio_to_reference"] == pytest.approx(1.0)
    assert (out / "reliability.png").stat().st_size > 0
    text = (out / "metrics.md").read_text()
    assert "## Uncertainty (4 samples per frame)" in text and "## Few-step imagination" in text
    assert json.loads(capsys.readouterr().out)["uncertainty"]["samples"] == 4
    # one sample per frame: no uncertainty section; --num-steps is what the rows used
    code = main(["eval-imagination", "--model", model, "--data", data, "--out",
                 str(tmp_path / "one"), "--samples", "1", "--num-steps", "3"])
    assert code == 0
    report = json.loads((tmp_path / "one" / "metrics.json").read_text())
    assert "uncertainty" not in report and report["num_inference_steps"] == 3


@pytest.mark.parametrize("option", [["--num-steps", "0"], ["--num-steps", "-2"],
                                    ["--compare-steps", "1,0"], ["--compare-steps", "1,x"],
                                    ["--samples", "0"]])
def test_bad_step_and_sample_options_are_refused_in_one_line(trained, tmp_path, capsys, option):
    model, data = trained
    out = tmp_path / "never"
    code = main(["eval-imagination", "--model", model, "--data", data, "--out", str(out),
                 *option])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("tacimag: error: ")
    assert not out.exists()


def test_study_report_shows_the_uncertainty_fields(tmp_path):
    from tacimag.evaluation.report import Study, table_markdown, uncertainty_table

    real = np.zeros((4, 10, 14, 3), np.float32)
    real[2:, 5, 5, 0] = 1.0
    error = np.array([0.0, 0.1, 0.2, 0.3], np.float32)[:, None, None, None]
    unc = metrics.uncertainty_report("tacff", real, real + error, real + error,
                                     np.array([0.0, 0.0, 1.0, 0.5]), samples=8)
    study = Study(root=tmp_path, meta={}, tasks=["sorting", "pih"], configs=[], seeds=[],
                  cells={}, fidelity={("sorting", "tacff"): {"uncertainty": unc},
                                      ("pih", "tacff"): {}}, models={}, units=[])
    md = table_markdown(uncertainty_table(study), "2.3")
    row = next(line for line in md.splitlines() if line.startswith("| sorting / TacFF"))
    assert f"{unc['contact']['ece']:.3f}" in row and "| 8 |" in row
    assert f"{unc['spread_error']['spearman']:.3f}" in row
    assert "pih" not in md.split("Targets")[0].split("|---")[-1]  # no uncertainty: no row
    no_unc = Study(root=tmp_path, meta={}, tasks=["pih"], configs=[], seeds=[], cells={},
                   fidelity={("pih", "tacff"): {}}, models={}, units=[])
    assert uncertainty_table(no_unc) is None
