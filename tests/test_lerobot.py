"""LeRobot v3.0 export and import: the layout LeRobot reads, the round trip, refusals."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import imageio_ffmpeg
import numpy as np
import pyarrow.parquet as pq
import pytest
from test_cli_refusals import refused

from tacimag.cli import main
from tacimag.data import EpisodeStore
from tacimag.data.lerobot import export_lerobot, import_lerobot

ATTRS = {"task": "pih", "camera": "wrist", "action_dim": 7, "control_hz": 20,
         "source": "tacimag.sim", "sensor": {"calibration": "gelsight", "side": "both"}}


def episode(seed: int, length: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "rgb_wrist": rng.integers(0, 256, (length, 6, 8, 3), dtype=np.uint8),
        "rgb_front": rng.integers(0, 256, (length, 6, 8, 3), dtype=np.uint8),
        "tactile_rgb": rng.integers(0, 256, (length, 5, 4, 3), dtype=np.uint8),
        "tactile_rgb_right": rng.integers(0, 256, (length, 5, 4, 3), dtype=np.uint8),
        "tactile_ff": rng.normal(size=(length, 10, 14, 3)).astype(np.float32),
        "tactile_ff_right": rng.normal(size=(length, 10, 14, 3)).astype(np.float32),
        "ee_pos": rng.normal(size=(length, 3)).astype(np.float32),
        "ee_quat": rng.normal(size=(length, 4)).astype(np.float32),
        "gripper": rng.uniform(0, 0.05, (length, 1)).astype(np.float32),
        "action": rng.uniform(-1, 1, (length, 7)).astype(np.float32),
        # keys outside the contract travel too, their dtype and per-step shape kept
        "contact": rng.integers(0, 2, (length,)).astype(bool),
        "phase": rng.integers(-5, 5, (length, 2)).astype(np.int64),
    }


EPISODES = [episode(i, 4 + i) for i in range(3)]


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("lerobot") / "pih.zarr"
    s = EpisodeStore.create(path, ATTRS)
    for i, ep in enumerate(EPISODES):
        s.add_episode(ep, {"seed": i, "success": i != 1})
    return path


@pytest.fixture(scope="module")
def exported(store) -> Path:
    out = store.parent / "pih-lerobot"
    export_lerobot(store, out)
    return out


def test_export_has_the_layout_lerobot_reads(exported):
    info = json.loads((exported / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert (info["fps"], info["total_episodes"], info["total_frames"], info["total_tasks"]) == (
        20, 3, 4 + 5 + 6, 1)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] is None and info["splits"] == {"train": "0:3"}
    features = info["features"]
    assert features["observation.images.wrist"] == {
        "dtype": "image", "shape": [6, 8, 3], "names": ["height", "width", "channels"]}
    assert features["observation.images.tactile_rgb"]["dtype"] == "image"
    assert features["observation.tactile_ff"]["dtype"] == "float32"
    assert features["observation.tactile_ff"]["shape"] == [10, 14, 3]
    assert features["observation.state"]["names"] == ["x", "y", "z", "qw", "qx", "qy", "qz",
                                                      "gripper"]
    assert features["action"]["shape"] == [7]
    for name in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert features[name]["shape"] == [1]

    data = pq.read_table(exported / "data/chunk-000/file-000.parquet")
    assert data.column_names == [n for n, f in features.items() if f["dtype"] != "video"]
    assert data.column("index").to_pylist() == list(range(15))
    assert data.column("frame_index").to_pylist()[4:9] == list(range(5))
    assert data.column("timestamp").to_pylist()[5] == pytest.approx(1 / 20)
    png = data.column("observation.images.wrist")[0].as_py()
    assert png["bytes"][:8] == b"\x89PNG\r\n\x1a\n" and png["path"] is None
    frame = cv2.cvtColor(cv2.imdecode(np.frombuffer(png["bytes"], np.uint8), 1), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(frame, EPISODES[0]["rgb_wrist"][0])

    episodes = pq.read_table(exported / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [(e["episode_index"], e["length"], e["dataset_from_index"], e["dataset_to_index"])
            for e in episodes] == [(0, 4, 0, 4), (1, 5, 4, 9), (2, 6, 9, 15)]
    assert episodes[1]["tasks"] == ["pih"] and episodes[1]["data/file_index"] == 0
    assert np.asarray(episodes[0]["stats/action/mean"]) == pytest.approx(
        EPISODES[0]["action"].mean(0), abs=1e-6)

    tasks = pq.read_table(exported / "meta/tasks.parquet")
    assert tasks.column("task_index").to_pylist() == [0]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]
    assert tasks.column("__index_level_0__").to_pylist() == ["pih"]

    stats = json.loads((exported / "meta/stats.json").read_text())
    assert set(stats) == set(features)
    assert np.shape(stats["observation.images.wrist"]["mean"]) == (3, 1, 1)
    assert np.shape(stats["observation.tactile_ff"]["std"]) == (3,)
    everything = np.concatenate([ep["action"] for ep in EPISODES])
    assert stats["action"]["count"] == [15]
    np.testing.assert_allclose(stats["action"]["mean"], everything.mean(0), atol=1e-6)
    np.testing.assert_allclose(stats["action"]["std"], everything.std(0), atol=1e-6)
    np.testing.assert_allclose(stats["action"]["min"], everything.min(0))


def test_round_trip_gives_every_array_back(store, exported, tmp_path):
    back = import_lerobot(exported, tmp_path / "back.zarr")
    original = EpisodeStore.open(store)
    assert back.keys() == original.keys() and len(back) == len(original)
    np.testing.assert_array_equal(back.episode_ends, original.episode_ends)
    for i, want in enumerate(EPISODES):
        got = back.episode(i)
        for key, values in want.items():
            assert got[key].dtype == values.dtype and got[key].shape == values.shape, key
            np.testing.assert_array_equal(got[key], values, err_msg=key)
    managed = {"tacimag_schema", "tacimag_commit", "tacimag_chunks"}
    assert {k: v for k, v in back.attrs.items() if k not in managed} == {
        k: v for k, v in original.attrs.items() if k not in managed}


def test_videos_export_mp4s_that_import_close(store, tmp_path, capsys):
    out = tmp_path / "videos"
    assert main(["export", str(store), "--format", "lerobot", "--out", str(out), "--videos"]) == 0
    assert "wrote 3 episodes, 15 frames" in capsys.readouterr().out
    info = json.loads((out / "meta/info.json").read_text())
    assert info["features"]["observation.images.wrist"]["dtype"] == "video"
    assert info["features"]["observation.images.wrist"]["info"]["video.codec"] == "h264"
    assert info["features"]["observation.images.tactile_rgb"]["dtype"] == "image"  # lossless
    mp4 = out / "videos/observation.images.wrist/chunk-000/file-000.mp4"
    frames, seconds = imageio_ffmpeg.count_frames_and_secs(str(mp4))
    assert frames == 15 and seconds == pytest.approx(15 / 20)
    episodes = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    key = "videos/observation.images.wrist"
    assert [(e[f"{key}/from_timestamp"], e[f"{key}/to_timestamp"]) for e in episodes] == [
        pytest.approx((0.0, 0.2)), pytest.approx((0.2, 0.45)), pytest.approx((0.45, 0.75))]
    assert "observation.images.wrist" not in pq.read_schema(
        out / "data/chunk-000/file-000.parquet").names

    back = import_lerobot(out, tmp_path / "back.zarr")
    for i, want in enumerate(EPISODES):
        got = back.episode(i)
        assert got["rgb_wrist"].shape == want["rgb_wrist"].shape
        np.testing.assert_array_equal(got["tactile_rgb"], want["tactile_rgb"])
        np.testing.assert_array_equal(got["tactile_ff"], want["tactile_ff"])


def test_a_dataset_without_tacimag_meta_imports_by_its_feature_names(exported, tmp_path):
    plain = tmp_path / "plain"
    shutil.copytree(exported, plain)
    (plain / "meta/tacimag.json").unlink()
    back = import_lerobot(plain, tmp_path / "plain.zarr", camera="front")
    attrs = back.attrs
    assert (attrs["task"], attrs["source"], attrs["camera"]) == ("pih", "lerobot", "front")
    assert (attrs["action_dim"], attrs["control_hz"]) == (7, 20)
    np.testing.assert_array_equal(back.episode(2)["ee_quat"], EPISODES[2]["ee_quat"])
    np.testing.assert_array_equal(back.episode(2)["rgb_front"], EPISODES[2]["rgb_front"])
    assert back.episode(0)["contact"].shape == (4, 1)  # LeRobot's shape (1,), as recorded


def test_a_failed_export_leaves_nothing(store, tmp_path, monkeypatch):
    import tacimag.data.lerobot as lerobot

    calls = []

    def failing_png(frame):
        calls.append(1)
        if len(calls) > 5:
            raise OSError("disk full")
        return cv2.imencode(".png", frame)[1].tobytes()

    monkeypatch.setattr(lerobot, "_png", failing_png)
    with pytest.raises(OSError, match="disk full"):
        export_lerobot(store, tmp_path / "out")
    assert list(tmp_path.iterdir()) == []


def test_export_refuses_an_existing_folder(store, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    refused(capsys, ["export", str(store), "--format", "lerobot", "--out", str(out)],
            "already exists", tmp_path, store)


def test_import_refuses_an_existing_store_unless_told(exported, tmp_path, capsys):
    out = tmp_path / "d.zarr"
    assert main(["import", str(exported), "--format", "lerobot", "--out", str(out)]) == 0
    assert "wrote 3 episodes, 15 steps" in capsys.readouterr().out
    refused(capsys, ["import", str(exported), "--format", "lerobot", "--out", str(out)],
            "already exists; pass --overwrite", tmp_path, exported)
    assert main(["import", str(exported), "--format", "lerobot", "--out", str(out),
                 "--overwrite", "--task", "renamed"]) == 0
    assert EpisodeStore.open(out).attrs["task"] == "renamed"
    capsys.readouterr()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.zarr"]  # no staging left
    folder = tmp_path / "notes"
    folder.mkdir()
    (folder / "a.txt").write_text("mine")
    refused(capsys, ["import", str(exported), "--format", "lerobot", "--out", str(folder),
                     "--overwrite"], "not a tacimag store", tmp_path, exported)


def _edited(exported: Path, tmp_path: Path, edit) -> Path:
    copy = tmp_path / "edited"
    shutil.copytree(exported, copy)
    edit(copy)
    return copy


def _edit_info(change):
    def edit(root: Path) -> None:
        info = json.loads((root / "meta/info.json").read_text())
        change(info)
        (root / "meta/info.json").write_text(json.dumps(info))
    return edit


@pytest.mark.parametrize("edit, expected", [
    (lambda r: (r / "meta/info.json").unlink(), "not a LeRobot dataset: meta/info.json is missing"),
    (_edit_info(lambda i: i.update(codebase_version="v2.1")), "codebase_version is 'v2.1'"),
    (_edit_info(lambda i: i.pop("fps")), "meta/info.json has no fps"),
    (_edit_info(lambda i: i["features"]["observation.tactile_ff"].update(shape=[10, 14, 2])),
     "holds 420 values per frame, info.json says shape [10, 14, 2]"),
    (_edit_info(lambda i: i["features"].update(
        {"observation.extra": {"dtype": "float32", "shape": [2], "names": None}})),
     "data files have no column 'observation.extra'"),
    (_edit_info(lambda i: i["features"]["observation.state"].update(
        names=[f"joint{k}" for k in range(8)])), "observation.state is named"),
    (lambda r: shutil.rmtree(r / "meta/episodes"), "meta/episodes/ has no parquet file"),
    (lambda r: (r / "data/chunk-000/file-000.parquet").unlink(),
     "data/chunk-000/file-000.parquet is missing"),
])
def test_import_refuses_bad_input_in_one_line(exported, tmp_path, capsys, edit, expected):
    source = _edited(exported, tmp_path, edit)
    out = tmp_path / "d.zarr"
    refused(capsys, ["import", str(source), "--format", "lerobot", "--out", str(out)],
            expected, tmp_path)
    assert not out.exists()
