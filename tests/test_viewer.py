"""``tacimag view``: the rerun recording of an episode, read back, and its refusals."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

rr = pytest.importorskip("rerun")  # the extra "view"; scripts/setup.sh installs it

from rerun.chunk import RrdReader  # noqa: E402

from tacimag.cli import main  # noqa: E402
from tacimag.data import EpisodeStore  # noqa: E402
from tacimag.evaluation.viewer import has_display  # noqa: E402
from tacimag.imagination.config import ImaginationConfig  # noqa: E402
from tacimag.imagination.train import train_imagination  # noqa: E402
from tacimag.models.checkpoint import write_folder_config  # noqa: E402
from tacimag.policy.pretrained import FORMAT_VERSION, KIND, file_sha256  # noqa: E402

T = 7
CONTROL_HZ = 20.0
PER_STEP = ["action", "camera/front", "camera/wrist", "force/real", "proprio/gripper",
            "proprio/ee_pos", "proprio/ee_quat", "tactile/ff/normal", "tactile/ff/shear",
            "tactile/rgb"]


def tiny_episode(rng: np.random.Generator, tactile: bool = True) -> dict[str, np.ndarray]:
    """One episode of the contract's keys; TacFF with one loaded taxel whose force grows."""
    ff = np.zeros((T, 10, 14, 3), np.float32)
    ff[:, 4, 9] = np.linspace(0.1, 1.0, T)[:, None] * np.array([2.0, 0.6, -0.4], np.float32)
    episode = {
        "rgb_front": rng.integers(0, 256, (T, 16, 16, 3), dtype=np.uint8),
        "rgb_wrist": rng.integers(0, 256, (T, 16, 16, 3), dtype=np.uint8),
        "tactile_rgb": rng.integers(0, 256, (T, 12, 16, 3), dtype=np.uint8),
        "tactile_ff": ff,
        "ee_pos": rng.normal(size=(T, 3)).astype(np.float32),
        "ee_quat": rng.normal(size=(T, 4)).astype(np.float32),
        "gripper": rng.uniform(0, 0.05, (T, 1)).astype(np.float32),
        "action": rng.uniform(-1, 1, (T, 7)).astype(np.float32),
    }
    if not tactile:
        del episode["tactile_rgb"], episode["tactile_ff"]
    return episode


def tiny_store(path: Path, episodes: int = 4, tactile: bool = True) -> Path:
    rng = np.random.default_rng(0)
    store = EpisodeStore.create(path, {"task": "synthetic", "action_dim": 7, "camera": "wrist",
                                       "control_hz": CONTROL_HZ})
    for _ in range(episodes):
        store.add_episode(tiny_episode(rng, tactile))
    return path


def read_recording(path: Path) -> dict[str, dict[str, list]]:
    """entity path -> column -> values, over the file's temporal chunks, ordered by step."""
    out: dict[str, dict[str, list]] = {}
    for chunk in RrdReader(path).stream().collect().stream():
        if chunk.is_static:
            continue
        columns = out.setdefault(chunk.entity_path.lstrip("/"), {})
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            columns.setdefault(name, []).extend(batch.column(name).to_pylist())
    for columns in out.values():
        order = np.argsort(columns["step"], kind="stable")
        for name in columns:
            columns[name] = [columns[name][i] for i in order]
    return out


def static_entities(path: Path) -> set[str]:
    chunks = RrdReader(path).stream().collect().stream()
    return {c.entity_path.lstrip("/") for c in chunks if c.is_static}


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return tiny_store(tmp_path_factory.mktemp("view") / "tiny.zarr")


@pytest.fixture(scope="module")
def model(data, tmp_path_factory) -> Path:
    """A tiny TacFF imagination model of ``data`` (20 training steps)."""
    config = ImaginationConfig.quick("tacff", block_channels=(16, 32), steps=20, batch_size=8,
                                     val_every=10, checkpoint_every=10, warmup_steps=2)
    out = tmp_path_factory.mktemp("view-model") / "imag-tacff"
    return Path(train_imagination(str(data), str(out), config, progress=False))


def run_view(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(["view", *map(str, argv)])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_view_writes_an_rrd_with_every_stream_on_one_timeline(data, tmp_path, capsys):
    out = tmp_path / "ep2.rrd"
    code, stdout, err = run_view(capsys, data, "--episode", "2", "--save", out)
    assert code == 0, err
    assert f"wrote {out} ({T} steps)" in stdout
    recording = read_recording(out)
    assert sorted(recording) == sorted(PER_STEP)
    for entity, columns in recording.items():
        assert columns["step"] == list(range(T)), entity
        seconds = [t.total_seconds() for t in columns["time"]]
        np.testing.assert_allclose(seconds, np.arange(T) / CONTROL_HZ, err_msg=entity)
    assert {"about", "proprio/ee_pos", "action"} <= static_entities(out)  # names, description
    assert RrdReader(out).blueprints(), "the layout travels with the recording"

    episode = EpisodeStore.open(data).episode(2)
    np.testing.assert_allclose(recording["proprio/ee_pos"]["Scalars:scalars"], episode["ee_pos"],
                               rtol=1e-6)
    np.testing.assert_allclose(recording["action"]["Scalars:scalars"], episode["action"],
                               rtol=1e-6)
    net = episode["tactile_ff"].sum(axis=(1, 2))
    np.testing.assert_allclose(recording["force/real"]["Scalars:scalars"], net, rtol=1e-5)
    # the camera frames, byte for byte
    front = np.asarray(recording["camera/front"]["Image:buffer"][3][0], np.uint8)
    np.testing.assert_array_equal(front.reshape(16, 16, 3), episode["rgb_front"][3])
    # TacFF normal: the force in newtons per taxel, one scale (the episode's largest force)
    normal = recording["tactile/ff/normal"]
    depth = np.frombuffer(bytes(normal["DepthImage:buffer"][T - 1][0]), np.float32)
    depth = depth.reshape(10, 14)
    np.testing.assert_allclose(depth, episode["tactile_ff"][T - 1, ..., 0])
    assert normal["DepthImage:depth_range"][0] == [[0.0, pytest.approx(2.0)]]
    # shear: one arrow, from the loaded taxel's centre, along its shear (y down the rows)
    shear = recording["tactile/ff/shear"]
    assert shear["Arrows2D:origins"][T - 1] == [[9.5, 4.5]]
    vector = np.asarray(shear["Arrows2D:vectors"][T - 1][0])
    np.testing.assert_allclose(vector / np.linalg.norm(vector), np.array([0.6, -0.4])
                               / np.hypot(0.6, -0.4), rtol=1e-5)
    assert vector[0] > 0 > vector[1]


def test_without_a_display_it_saves_beside_the_working_folder(data, tmp_path, capsys,
                                                              monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.chdir(tmp_path)
    if has_display():
        pytest.skip("this platform always has a display")
    code, stdout, err = run_view(capsys, data)
    assert code == 0, err
    assert "no display" in stdout
    out = tmp_path / "tiny_episode0.rrd"
    assert read_recording(out)["camera/wrist"]["step"] == list(range(T))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny_episode0.rrd"]  # no leftovers
    # a second run leaves the file alone
    before = out.read_bytes()
    code, _, err = run_view(capsys, data)
    assert code == 2 and "already exists" in err
    assert out.read_bytes() == before


def test_with_a_display_it_spawns_the_viewer(data, tmp_path, capsys, monkeypatch):
    """The spawn branch, with rerun's spawn replaced by a file sink (no window in CI)."""
    spawned = tmp_path / "spawned.rrd"

    def spawn(*, recording, default_blueprint=None, executable_path=None, **_):
        assert executable_path is None or Path(executable_path).is_file()
        recording.save(spawned, default_blueprint=default_blueprint)

    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(rr, "spawn", spawn)
    monkeypatch.chdir(tmp_path)
    code, stdout, err = run_view(capsys, data, "--episode", "3")
    assert code == 0, err
    assert f"sent {T} steps to the rerun viewer" in stdout
    assert read_recording(spawned)["tactile/rgb"]["step"] == list(range(T))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["spawned.rrd"]  # nothing saved


def test_view_with_imagination_shows_the_imagined_field_beside_the_real(data, model, tmp_path,
                                                                        capsys):
    out = tmp_path / "imag.rrd"
    code, _, err = run_view(capsys, data, "--episode", "1", "--imagination", model, "--save", out)
    assert code == 0, err
    recording = read_recording(out)
    for entity in ("imagined/ff/normal", "imagined/ff/shear", "force/imagined"):
        assert recording[entity]["step"] == list(range(T)), entity
    # real and imagined share one colour scale
    assert (recording["imagined/ff/normal"]["DepthImage:depth_range"]
            == recording["tactile/ff/normal"]["DepthImage:depth_range"])


def test_view_run_shows_its_dataset_and_its_imagination_model(data, model, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    meta = {"kind": KIND, "format_version": FORMAT_VERSION, "tactile": "ff_imag",
            "config": {"tactile": "ff_imag"}, "data": {"path": str(data.resolve())},
            "imagination": {"path": str(model),
                            "sha256": file_sha256(model / "model.safetensors")}}
    write_folder_config(meta, run / "config.json")
    out = tmp_path / "run.rrd"
    code, stdout, err = run_view(capsys, run, "--save", out)
    assert code == 0, err
    assert f"its dataset {data.resolve()}" in stdout and str(model) in stdout
    assert "imagined/ff/normal" in read_recording(out)

    # a model changed since the run trained is refused, and nothing is written
    write_folder_config({**meta, "imagination": {"path": str(model), "sha256": "0" * 64}},
                        run / "config.json")
    code, _, err = run_view(capsys, run, "--save", tmp_path / "changed.rrd")
    assert code == 2 and "changed since this policy was trained" in err
    assert not (tmp_path / "changed.rrd").exists()


def refused(capsys, argv: list, expected: str, folder: Path) -> None:
    """Exit 2, one ``tacimag: error:`` line naming the problem, ``folder`` unchanged."""
    before = sorted((p, p.stat().st_mtime_ns) for p in folder.rglob("*"))
    code, _, err = run_view(capsys, *argv)
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("tacimag: error: "), err
    assert expected in lines[0], lines[0]
    assert sorted((p, p.stat().st_mtime_ns) for p in folder.rglob("*")) == before


def test_bad_input_is_refused_in_one_line(data, model, tmp_path, capsys):
    out = tmp_path / "x.rrd"
    refused(capsys, [tmp_path / "missing.zarr", "--save", out], "missing.zarr", tmp_path)
    refused(capsys, [data, "--episode", "4", "--save", out],
            "has episodes 0..3; got --episode 4", tmp_path)
    refused(capsys, [data, "--episode", "-1", "--save", out], "got --episode -1", tmp_path)
    refused(capsys, [data, "--save", tmp_path / "x.mp4"], "a .rrd file", tmp_path)
    no_touch = tiny_store(tmp_path / "no_touch.zarr", episodes=1, tactile=False)
    refused(capsys, [no_touch, "--imagination", model, "--save", out],
            "has no 'tactile_ff', which the model needs", tmp_path)
    refused(capsys, [data, "--imagination", tmp_path / "nope", "--save", out], "nope", tmp_path)
    out.write_bytes(b"mine")
    refused(capsys, [data, "--save", out], "already exists; pass --overwrite", tmp_path)
    assert out.read_bytes() == b"mine"
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".partial.rrd")]


def test_render_draws_the_same_imagined_tactile_as_a_panel(data, model, tmp_path, capsys):
    """``render --imagination`` goes through the same imagine_episode as the viewer."""
    import cv2

    widths = {}
    for name, extra in (("real", []), ("imagined", ["--imagination", str(model)])):
        folder = tmp_path / name
        assert main(["render", str(data), "--episode", "1", "--out", f"{folder}/", *extra]) == 0
        frames = sorted(folder.glob("frame_*.png"))
        assert len(frames) == T
        widths[name] = cv2.imread(str(frames[0])).shape[1]
    capsys.readouterr()
    assert widths["imagined"] > widths["real"]  # one more force-field panel
