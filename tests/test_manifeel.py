"""ManiFeel import: a small zarr-2 replay buffer at ManiFeel's keys, dtypes and shapes."""

from __future__ import annotations

import json
from pathlib import Path

import numcodecs
import numpy as np
import pytest
import zarr
from test_cli_refusals import refused
from zarr.storage import LocalStore

from tacimag.cli import main
from tacimag.data import EpisodeStore
from tacimag.data.manifeel import FORCE_FIELD_UNIT, MANIFEEL_HZ, import_manifeel

LENGTHS = (4, 3, 5)
N = sum(LENGTHS)


def manifeel_data(seed: int = 0) -> dict[str, np.ndarray]:
    """Every key as ManiFeel stores it: images float32 in [0, 1] at multiples of 1/255."""
    rng = np.random.default_rng(seed)
    n = N

    def image(h: int, w: int) -> np.ndarray:
        yy, xx = np.mgrid[0:h, 0:w]
        levels = (xx[None] + 2 * yy[None] + 7 * np.arange(n)[:, None, None]) % 256
        rgb = np.stack([levels, 255 - levels, (3 * levels + seed) % 256], axis=-1)
        return (rgb / 255.0).astype(np.float32)

    quat_xyzw = rng.normal(size=(n, 4))
    quat_xyzw /= np.linalg.norm(quat_xyzw, axis=1, keepdims=True)
    return {
        "wrist": image(256, 256),
        "front": image(256, 256),
        "side": image(256, 256),
        "left_tactile_camera_taxim": image(320, 240),
        "right_tactile_camera_taxim": image(320, 240),
        "tactile_force_field_left": rng.normal(size=(n, 10, 14, 3)).astype(np.float32),
        "tactile_force_field_right": rng.normal(size=(n, 10, 14, 3)).astype(np.float32),
        "tactile_depth_right": rng.uniform(0, 1e-3, (n, 10, 14)).astype(np.float32),
        "state": np.concatenate([rng.normal(size=(n, 3)), quat_xyzw], 1).astype(np.float32),
        "action": rng.uniform(-1, 1, (n, 6)).astype(np.float32),
    }


def write_replay_buffer(path: Path, data: dict[str, np.ndarray],
                        ends: np.ndarray | None = None) -> Path:
    """A zarr-2 store in Diffusion Policy's layout, chunked and compressed as its
    ReplayBuffer does (one frame per image chunk, Blosc lz4)."""
    # zarr 2 wrote every chunk; zarr 3 skips all-zero ones unless told
    with zarr.config.set({"array.write_empty_chunks": True}):
        root = zarr.open_group(store=LocalStore(path), mode="w-", zarr_format=2)
        group = root.create_group("data")
        for key, values in data.items():
            chunks = (1, *values.shape[1:]) if values.ndim >= 3 else values.shape
            arr = group.create_array(key, shape=values.shape, dtype=values.dtype, chunks=chunks,
                                     compressors=numcodecs.Blosc("lz4", 5, numcodecs.Blosc.SHUFFLE))
            arr[:] = values
        ends = np.cumsum(LENGTHS).astype(np.int64) if ends is None else ends
        meta = root.create_group("meta")
        meta.create_array("episode_ends", shape=ends.shape, dtype=ends.dtype)[:] = ends
    return path


@pytest.fixture(scope="module")
def data() -> dict[str, np.ndarray]:
    return manifeel_data()


@pytest.fixture(scope="module")
def source(tmp_path_factory, data) -> Path:
    return write_replay_buffer(tmp_path_factory.mktemp("manifeel") / "usb_insertion.zarr", data)


@pytest.fixture(scope="module")
def imported(source) -> Path:
    out = source.parent / "usb.zarr"
    import_manifeel(source, out)
    return out


def test_import_maps_manifeel_conventions_onto_the_contract(imported, data):
    store = EpisodeStore.open(imported)
    np.testing.assert_array_equal(store.episode_ends, np.cumsum(LENGTHS))
    assert store.keys() == sorted(["rgb_wrist", "rgb_front", "rgb_side", "tactile_rgb",
                                   "tactile_rgb_right", "tactile_ff", "tactile_ff_right",
                                   "ee_pos", "ee_quat", "action"])
    state = data["state"]
    np.testing.assert_array_equal(store.get("ee_pos")[:], state[:, 0:3])
    # ManiFeel (IsaacGym) stores (x, y, z, w); tacimag's quaternion is (w, x, y, z)
    quat = store.get("ee_quat")[:]
    np.testing.assert_array_equal(quat[:, 0], state[:, 6])
    np.testing.assert_array_equal(quat[:, 1:], state[:, 3:6])
    np.testing.assert_array_equal(store.get("action")[:], data["action"])
    # images: float k / 255 -> uint8 k exactly
    wrist = store.get("rgb_wrist")[:]
    assert wrist.dtype == np.uint8 and wrist.shape == (N, 256, 256, 3)
    np.testing.assert_array_equal(wrist, np.rint(data["wrist"] * 255).astype(np.uint8))
    # TacRGB: 320 x 240 portrait, transposed to the contract's 240 x 320
    tactile = store.get("tactile_rgb")[:]
    assert tactile.shape == (N, 240, 320, 3)
    left = np.rint(data["left_tactile_camera_taxim"] * 255).astype(np.uint8)
    np.testing.assert_array_equal(tactile, left.transpose(0, 2, 1, 3))
    assert tactile[3, 10, 200].tolist() == left[3, 200, 10].tolist()
    right = np.rint(data["right_tactile_camera_taxim"] * 255).astype(np.uint8)
    np.testing.assert_array_equal(store.get("tactile_rgb_right")[:], right.transpose(0, 2, 1, 3))
    # force fields kept as they are, the unit recorded
    np.testing.assert_array_equal(store.get("tactile_ff")[:], data["tactile_force_field_left"])
    np.testing.assert_array_equal(store.get("tactile_ff_right")[:],
                                  data["tactile_force_field_right"])
    attrs = store.attrs
    assert attrs["tactile_ff_unit"] == FORCE_FIELD_UNIT == "tacsl_penalty_kn1"
    assert attrs["control_hz"] == MANIFEEL_HZ == 15
    assert (attrs["task"], attrs["source"], attrs["camera"], attrs["action_dim"]) == (
        "usb_insertion", "manifeel", "wrist", 6)
    assert attrs["sensor"]["side"] == "both" and "calibration" not in attrs["sensor"]
    assert attrs["sensor"]["tactile_resolution"] == [240, 320]
    assert attrs["manifeel"]["skipped_keys"] == ["tactile_depth_right"]


def test_info_describes_the_imported_store(imported, capsys):
    assert main(["info", str(imported), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert (info["task"], info["episodes"], info["steps"]) == ("usb_insertion", 3, N)
    assert info["keys"]["tactile_rgb"]["shape"] == [240, 320, 3]


def test_right_finger_only_data_is_the_primary_sensor(tmp_path, data):
    keys = ("front", "right_tactile_camera_taxim", "tactile_force_field_right",
            "left_tactile_camera_taxim", "state", "action")
    src = write_replay_buffer(tmp_path / "sorting.zarr", {k: data[k] for k in keys})
    store = import_manifeel(src, tmp_path / "out.zarr", task="sorting")
    assert "tactile_rgb_left" in store.keys() and "tactile_ff" in store.keys()
    np.testing.assert_array_equal(store.get("tactile_ff")[:], data["tactile_force_field_right"])
    assert store.attrs["sensor"]["side"] == "right" and store.attrs["camera"] == "front"


def test_stage_1_and_stage_2_train_on_an_imported_store(imported, tmp_path, capsys):
    from tacimag.imagination.config import ImaginationConfig
    from tacimag.imagination.train import train_imagination
    from tacimag.policy.config import PolicyConfig
    from tacimag.policy.pretrained import load_policy
    from tacimag.policy.train import train_policy

    tiny = dict(block_channels=(8, 16), steps=2, batch_size=2, val_every=2, checkpoint_every=2,
                warmup_steps=1, tacrgb_size=(16, 20), tacrgb_unshuffle=2)
    for modality in ("tacff", "tacrgb"):
        model = train_imagination(str(imported), str(tmp_path / modality),
                                  ImaginationConfig.quick(modality, **tiny), progress=False)
        assert (Path(model) / "model.safetensors").is_file()
    # imported: no commanded position, so the policy learns the recorded moves
    config = PolicyConfig.quick("ff_real", position_actions="delta", down_dims=(16, 32),
                                horizon=8, steps=2, batch_size=2,
                                val_every=2, checkpoint_every=2, warmup_steps=1,
                                tactile_image_size=(24, 32))
    run = train_policy(str(imported), str(tmp_path / "policy"), config, progress=False)
    assert load_policy(run).spec.task == "usb_insertion"
    # ManiFeel's scenes are not in the simulator: closed-loop evaluation says so
    refused(capsys, ["evaluate", "--run", str(run), "--inits", "1", "--checkpoints", "1"],
            "closed-loop evaluation runs the simulator's tasks", tmp_path)


def _without(data, *keys):
    return {k: v for k, v in data.items() if k not in keys}


@pytest.mark.parametrize("change, expected", [
    (lambda d: _without(d, "state", "tactile_force_field_left", "tactile_force_field_right",
                        "left_tactile_camera_taxim", "right_tactile_camera_taxim"),
     "not a ManiFeel replay buffer: no data/state, no a tactile key"),
    (lambda d: _without(d, "wrist", "front", "side"), "no a camera (data/wrist"),
    (lambda d: {**d, "action": np.zeros((N, 7), np.float32)}, "data/action has 7 columns"),
    (lambda d: {**d, "state": d["state"][:, :6]}, "data/state must be (N, 7) float"),
    (lambda d: {**d, "wrist": np.ascontiguousarray(d["wrist"].transpose(0, 3, 1, 2))},
     "data/wrist must be (N, H, W, 3) channel-last"),
    (lambda d: {**d, "front": d["front"] * 255}, "data/front (episode 0) holds values in [0, 255]"),
])
def test_a_partial_or_foreign_store_is_refused_in_one_line(tmp_path, capsys, data, change,
                                                           expected):
    src = write_replay_buffer(tmp_path / "bad.zarr", change(data))
    out = tmp_path / "out.zarr"
    refused(capsys, ["import", str(src), "--format", "manifeel", "--out", str(out)], expected,
            tmp_path)
    assert not out.exists()


def test_not_a_replay_buffer_is_refused(tmp_path, capsys, imported):
    folder = tmp_path / "photos"
    folder.mkdir()
    (folder / "a.jpg").write_bytes(b"\xff\xd8")
    refused(capsys, ["import", str(folder), "--format", "manifeel", "--out",
                     str(tmp_path / "o.zarr")], "not a zarr group", tmp_path)
    refused(capsys, ["import", str(imported), "--format", "manifeel", "--out",
                     str(tmp_path / "o.zarr")], "is a tacimag store already", tmp_path)
    refused(capsys, ["import", str(imported.parent / "usb_insertion.zarr"), "--format",
                     "manifeel", "--out", str(tmp_path / "o.zarr"), "--camera", "top"],
            "--camera 'top'", tmp_path)


def test_an_imported_store_goes_through_lerobot_and_back(tmp_path, data):
    from tacimag.data.lerobot import export_lerobot, import_lerobot

    keys = ("side", "right_tactile_camera_taxim", "tactile_force_field_right",
            "left_tactile_camera_taxim", "state", "action")
    src = write_replay_buffer(tmp_path / "sorting.zarr", {k: data[k] for k in keys})
    store = import_manifeel(src, tmp_path / "sorting-tacimag.zarr")
    info = export_lerobot(store.path, tmp_path / "lerobot")
    assert info["fps"] == 15
    assert info["features"]["observation.images.tactile_rgb_left"]["dtype"] == "image"
    back = import_lerobot(tmp_path / "lerobot", tmp_path / "back.zarr")
    assert back.keys() == store.keys()
    for key in store.keys():
        np.testing.assert_array_equal(back.get(key)[:], store.get(key)[:], err_msg=key)
    assert back.attrs["tactile_ff_unit"] == FORCE_FIELD_UNIT
    assert back.attrs["sensor"] == store.attrs["sensor"]
