"""LPIPS with the real weights: it behaves as LPIPS does and equals the lpips package's value.

The tests marked ``needs_weights`` run where ``tacimag fetch-weights lpips --net all`` has
put the converted weights in the weights folder (scripts/setup.sh does it once); the
others need no weights and no network.
"""

from __future__ import annotations

import functools
import importlib.util
import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from tacimag.cli import main
from tacimag.imagination import lpips_weights as W
from tacimag.imagination import metrics as M
from tacimag.models.errors import CheckpointError

REPO = Path(__file__).resolve().parents[1]
REFERENCE = json.loads((REPO / "tests" / "data" / "lpips_reference.json").read_text())


@functools.cache
def _reference_script():
    spec = importlib.util.spec_from_file_location("lpips_reference",
                                                  REPO / "scripts" / "lpips_reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def needs_weights(net: str):
    return pytest.mark.skipif(not M.lpips_available(net)[0],
                              reason=f"no LPIPS {net} weights (tacimag fetch-weights lpips "
                                     "--net all)")


NETS = [pytest.param(net, marks=needs_weights(net)) for net in W.LPIPS_NETS]


def _tactile_image(h=120, w=160) -> np.ndarray:
    """A TacRGB frame (uint8, H x W x 3): a sphere pressed 0.8 mm into the gel, shaded."""
    from tacimag.sensors import shade_height_map

    yy, xx = np.mgrid[0:h, 0:w]
    r2 = ((yy - h / 2) ** 2 + (xx - w / 2) ** 2) / (0.25 * h) ** 2
    return shade_height_map(-0.8 * np.sqrt(np.clip(1 - r2, 0, None)))


# --- with the weights -------------------------------------------------------------------
@pytest.mark.parametrize("net", NETS)
def test_equals_the_lpips_packages_own_value_to_1e4_and_behaves_as_lpips(net):
    """Reference: scripts/lpips_reference.py, lpips.LPIPS's forward on these weights."""
    script = _reference_script()
    pairs = script.reference_pairs()
    assert script.pairs_sha256(pairs) == REFERENCE["pairs_sha256"], (
        "the reference images changed (a NumPy RNG change?): rerun scripts/lpips_reference.py")
    assert REFERENCE["weights_tensors_sha256"][net] == W.CONVERTED_SHA256[net]
    names = list(script.PAIR_NAMES)
    ours = M.lpips_per_image(np.stack([pairs[n][0] for n in names]),
                             np.stack([pairs[n][1] for n in names]), net=net, batch_size=3)
    np.testing.assert_allclose(ours, [REFERENCE["values"][net][n] for n in names],
                               rtol=0, atol=1e-4)
    d = dict(zip(names, ours))
    assert d["identical"] == 0.0
    assert 0 < d["shift2"] < 0.2 and 0 < d["blur"] < 0.2
    assert d["noise"] > 0.5 and d["different"] > 0.5


@needs_weights("alex")
def test_on_a_tactile_image_blur_and_a_2px_shift_are_small_noise_is_large():
    script = _reference_script()
    img = _tactile_image()
    noisy = np.clip(img + np.random.default_rng(0).normal(0, 40, img.shape), 0, 255)
    same, blur, shift, noise = M.lpips_per_image(
        np.stack([img] * 4), np.stack([img, script._blur(img), script._shift(img, 2),
                                       noisy.astype(np.uint8)]))
    assert same == 0.0
    assert 0 < blur < 0.05 and 0 < shift < 0.05, (blur, shift)
    assert noise > 0.5, noise


@needs_weights("alex")
def test_fidelity_report_has_lpips_for_tacrgb_and_none_for_tacff():
    img = _tactile_image(48, 64)
    bg = _tactile_image(48, 64) * 0 + img[0, 0]  # a flat no-contact frame
    real = np.stack([img, bg, img])
    imagined = real.copy()
    imagined[0] = np.roll(img, 3, axis=1)
    rep = M.fidelity_report("tacrgb", real, imagined, background=bg)
    assert rep["lpips"]["computed"] is True and rep["lpips"]["net"] == "alex"
    assert rep["model"]["lpips"] == pytest.approx(M.lpips(real, imagined), abs=1e-9)
    assert rep["model"]["lpips"] > 0
    assert rep["contact"]["model"]["lpips"] == pytest.approx(
        M.lpips(real[[0, 2]], imagined[[0, 2]]), abs=1e-9)
    table = M.format_markdown_table(rep)
    assert "not computed" not in table and f"{rep['model']['lpips']:.4f}" in table
    small = M.fidelity_report("tacrgb", real[:, :24, :30], imagined[:, :24, :30],
                              background=bg[:24, :30])
    assert small["lpips"]["computed"] is False and "31 px" in small["lpips"]["reason"]
    ff = M.fidelity_report("tacff", np.ones((2, 10, 14, 3), np.float32),
                           np.ones((2, 10, 14, 3), np.float32))
    assert ff["lpips"] == {"computed": False, "reason": "not applicable to TacFF force fields"}


@needs_weights("alex")
def test_the_report_shows_the_computed_lpips(tmp_path):
    from tacimag.evaluation import report as R

    img = _tactile_image(48, 64)
    bg = np.zeros_like(img) + img[0, 0]
    real = np.stack([img, bg])
    rep = M.fidelity_report("tacrgb", real, np.stack([np.roll(img, 3, axis=1), bg]),
                            background=bg)
    study = R.Study(root=tmp_path, meta={}, tasks=["pih"], configs=[], seeds=[], cells={},
                    fidelity={("pih", "tacrgb"): rep}, models={}, units=[])
    summary = R.table_markdown(R.fidelity_summary_table(study), "1")
    detail = R.table_markdown(R.fidelity_detail_table(study, "tacrgb"), "2")
    value = f"{rep['model']['lpips']:.3f}"
    assert value in [c.strip() for c in summary.splitlines()[4].split("|")]
    assert "not computed" not in summary + detail and value in detail
    assert "LPIPS v0.1 with AlexNet" in summary


@needs_weights("alex")
def test_fetch_weights_keeps_the_files_already_there(capsys):
    path = W.lpips_weights_path("alex")
    before = path.stat().st_mtime_ns
    assert main(["fetch-weights", "lpips"]) == 0
    assert "already there" in capsys.readouterr().out
    assert path.stat().st_mtime_ns == before


# --- without the weights ----------------------------------------------------------------
def test_without_weights_lpips_is_not_computed_and_says_why(no_lpips_weights):
    ok, reason = M.lpips_available()
    assert not ok
    where = no_lpips_weights / "home" / ".cache" / "tacimag" / "lpips_alex.safetensors"
    assert str(where) in reason and "fetch-weights lpips" in reason
    assert "nothing is downloaded at run time" in reason
    img = _tactile_image(48, 64)
    with pytest.raises(RuntimeError, match="fetch-weights"):
        M.lpips(img, img)
    rep = M.fidelity_report("tacrgb", img[None], img[None], background=img)
    assert rep["lpips"] == {"computed": False, "reason": reason}
    assert "not computed" in M.format_markdown_table(rep)


def test_weights_folder_follows_tacimag_weights(monkeypatch, tmp_path):
    monkeypatch.setenv("TACIMAG_WEIGHTS", str(tmp_path / "w"))
    assert W.lpips_weights_path("vgg") == tmp_path / "w" / "lpips_vgg.safetensors"
    monkeypatch.delenv("TACIMAG_WEIGHTS")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert W.lpips_weights_path() == tmp_path / "xdg" / "tacimag" / "lpips_alex.safetensors"
    with pytest.raises(ValueError, match="squeeze"):
        W.lpips_weights_path("squeeze")


def test_other_weights_under_the_name_are_refused(monkeypatch, tmp_path, capsys):
    """A file that is not the pinned LPIPS weights never gives a number called LPIPS."""
    import torch

    from tacimag.models.checkpoint import write_tensors

    monkeypatch.setenv("TACIMAG_WEIGHTS", str(tmp_path))
    trunk = M._build_trunk("alex")
    tensors = {f"features.{k}": v for k, v in trunk.features.state_dict().items()}
    tensors.update({f"lin{k}.weight": torch.rand(c)
                    for k, c in enumerate(W.LPIPS_CHANNELS["alex"])})
    path = W.lpips_weights_path("alex")
    write_tensors(tensors, path)
    assert M.lpips_available()[0]  # present; its content is checked on load
    img = _tactile_image(48, 64)
    with pytest.raises(CheckpointError, match="not the pinned LPIPS alex weights"):
        M.lpips(img, img)
    before = path.read_bytes()
    assert main(["fetch-weights", "lpips"]) == 2  # refused before any download
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("tacimag: error:") and "--overwrite" in err[0]
    assert path.read_bytes() == before


def test_the_network_code_with_random_weights(monkeypatch, tmp_path):
    """Random weights (the pin patched to them) only exercise the code; not LPIPS."""
    import torch

    from tacimag.models.checkpoint import tensors_sha256, write_tensors

    torch.manual_seed(0)
    trunk = M._build_trunk("alex")
    tensors = {f"features.{k}": v for k, v in trunk.features.state_dict().items()}
    tensors.update({f"lin{k}.weight": torch.rand(c)
                    for k, c in enumerate(W.LPIPS_CHANNELS["alex"])})
    path = tmp_path / "alex.safetensors"
    write_tensors(tensors, path)
    monkeypatch.setitem(W.CONVERTED_SHA256, "alex", tensors_sha256(tensors))
    rng = np.random.default_rng(1)
    a = rng.integers(0, 256, (3, 32, 40, 3), dtype=np.uint8)
    b = rng.integers(0, 256, (3, 32, 40, 3), dtype=np.uint8)
    d = M.lpips_per_image(np.concatenate([a, a]), np.concatenate([a, b]), weights=path,
                          batch_size=2)
    assert d.shape == (6,) and np.all(d[:3] == 0.0) and np.all(d[3:] > 0)
    np.testing.assert_allclose(d[3:], M.lpips_per_image(a, b, weights=path), atol=1e-6)
    with pytest.raises(ValueError, match="31 px"):
        M.lpips(a[:, :30], b[:, :30], weights=path)


def test_the_pickle_reader_builds_arrays_and_nothing_else(tmp_path):
    tree = {"Net_0": {"Conv_0": {"kernel": np.arange(6, dtype=np.float32).reshape(1, 2, 3),
                                 "bias": np.zeros(3, np.float32)}}}
    flat = W.safe_load_numpy_pickle(pickle.dumps(tree, protocol=4))
    assert set(flat) == {"Net_0/Conv_0/kernel", "Net_0/Conv_0/bias"}
    np.testing.assert_array_equal(flat["Net_0/Conv_0/kernel"], tree["Net_0"]["Conv_0"]["kernel"])

    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    with pytest.raises(CheckpointError, match="refused to load"):
        W.safe_load_numpy_pickle(pickle.dumps({"a": Payload()}, protocol=4))
    assert not marker.exists()
    with pytest.raises(CheckpointError, match="numeric array"):
        W.safe_load_numpy_pickle(pickle.dumps({"a": [1.0, 2.0]}, protocol=4))
