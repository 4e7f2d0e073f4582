"""Collection, info and render through the command line, and its bad-input errors."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from tacimag.cli import main
from tacimag.data import EpisodeStore
from tacimag.data.collect import collect, expert_success_rate
from tacimag.sim import make


def run_cli(capsys, *argv):
    code = main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def one_error_line(err):
    """The whole of stderr must be the one error line: no progress bar, no blank
    line, no traceback."""
    assert err.startswith("tacimag: error: ") and err.endswith("\n"), repr(err)
    assert err.count("\n") == 1, repr(err)
    return err[:-1]


def test_collect_is_deterministic_also_with_workers(tmp_path):
    a = collect("pih", 3, str(tmp_path / "a.zarr"), seed=4, workers=1, render_cameras=False)
    b = collect("pih", 3, str(tmp_path / "b.zarr"), seed=4, workers=2, render_cameras=False)
    assert len(a) == len(b) == 3
    assert set(a.keys()) == set(b.keys())
    for key in a.keys():
        np.testing.assert_array_equal(a.get(key)[:], b.get(key)[:], err_msg=key)
    assert a.attrs["seeds"] == b.attrs["seeds"]


def test_collect_info_render_roundtrip(tmp_path, capsys):
    out = tmp_path / "pih.zarr"
    code, stdout, _ = run_cli(capsys, "collect", "--task", "pih", "--episodes", "2",
                              "--out", str(out), "--seed", "1")
    assert code == 0 and "wrote 2 episodes" in stdout
    code, stdout, _ = run_cli(capsys, "info", str(out), "--json")
    assert code == 0
    import json

    info = json.loads(stdout)
    assert info["task"] == "pih" and info["episodes"] == 2
    assert info["expert_success_rate"] == 1.0
    keys = {k["key"] if isinstance(k, dict) else k: k for k in info["keys"]}
    for key in ("rgb_wrist", "rgb_front", "tactile_rgb", "tactile_ff", "ee_pos", "ee_quat",
                "gripper", "action"):
        assert key in keys, key
    video = tmp_path / "ep0.gif"
    code, _, _ = run_cli(capsys, "render", str(out), "--episode", "1", "--out", str(video))
    assert code == 0 and video.stat().st_size > 0
    import imageio.v3 as iio

    frames = iio.imread(video)
    assert frames.ndim == 4 and frames.shape[-1] == 3


def test_stored_episode_matches_a_replay_of_its_seed(tmp_path):
    store = collect("sorting", 1, str(tmp_path / "s.zarr"), seed=2)
    episode = store.episode(0)
    env = make("sorting")
    obs, _ = env.reset(seed=store.attrs["seeds"][0])
    for key in obs:
        np.testing.assert_array_equal(obs[key], episode[key][0], err_msg=key)
    assert episode["action"].shape[1] == 7
    assert episode["tactile_ff"].dtype == np.float32


def _target_steps(episode) -> np.ndarray:
    """(T - 1, 3) m: how far the commanded TCP position moved at each stored step."""
    return np.diff(episode["ee_target_pos"], axis=0)


def test_action_noise_disturbs_the_executed_action_and_records_the_experts(tmp_path):
    plain = collect("pih", 1, str(tmp_path / "plain.zarr"), seed=3, render_cameras=False)
    noisy = collect("pih", 1, str(tmp_path / "noisy.zarr"), seed=3, render_cameras=False,
                    action_noise=0.15)
    assert "action_noise" not in plain.attrs and noisy.attrs["action_noise"] == 0.15
    for store, noise in ((plain, 0.0), (noisy, 0.15)):
        episode = store.episode(0)
        recorded = 0.01 * episode["action"][:-1, :3]  # m: the position part of each action
        # an action moves the commanded position by 0.01 m per unit (the target never
        # runs more than 20 mm ahead of the TCP, far beyond what the expert asks)
        error = _target_steps(episode) - recorded
        if noise == 0.0:
            assert np.abs(error).max() < 1e-6  # what was executed is what was recorded
        else:
            # executed = recorded + N(0, 0.15 units = 1.5 mm): the difference has that spread
            assert abs(error.mean()) < 0.0005 and 0.0012 < error.std() < 0.0018


def test_policies_of_simulator_stores_read_the_commanded_position(tmp_path):
    from tacimag.data.frames import state_keys

    store = collect("pih", 1, str(tmp_path / "s.zarr"), seed=0, render_cameras=False)
    assert state_keys(store) == ("ee_pos", "ee_quat", "ee_target_pos")


def test_bad_action_noise_is_refused(tmp_path, capsys):
    code, _, err = run_cli(capsys, "collect", "--task", "pih", "--episodes", "1",
                           "--out", str(tmp_path / "x.zarr"), "--action-noise", "nan")
    assert code == 2 and "action_noise" in one_error_line(err)
    assert not (tmp_path / "x.zarr").exists()


@pytest.mark.parametrize(
    "argv, expected",
    [
        (["collect", "--task", "nope", "--episodes", "1", "--out", "{tmp}/x.zarr"], "unknown task"),
        (["collect", "--task", "pih", "--episodes", "1", "--out", "{tmp}/x.zarr",
          "--tactile-size", "0", "160"], "impossible resolution"),
        (["collect", "--task", "pih", "--episodes", "1", "--out", "{tmp}/x.zarr",
          "--camera-size", "96", "100000"], "impossible resolution"),
        (["info", "{tmp}/missing.zarr"], "missing.zarr"),
        (["render", "{tmp}/missing.zarr", "--out", "{tmp}/v.mp4"], "missing.zarr"),
    ],
)
def test_bad_input_gives_one_error_line(tmp_path, capsys, argv, expected):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    code, _, err = run_cli(capsys, *argv)
    assert code == 2
    assert expected in one_error_line(err)
    assert not (tmp_path / "x.zarr").exists()


def test_corrupt_and_foreign_stores_are_refused(tmp_path, capsys):
    junk = tmp_path / "junk.zarr"
    junk.mkdir()
    (junk / ".zgroup").write_text("{not json")
    code, _, err = run_cli(capsys, "info", str(junk))
    assert code == 2 and "junk.zarr" in one_error_line(err)


def overwrite_a_foreign_folder(tmp_path, capsys):
    plain = tmp_path / "notes"
    plain.mkdir()
    (plain / "keep.txt").write_text("mine")
    code, _, err = run_cli(capsys, "collect", "--task", "pih", "--episodes", "1",
                           "--out", str(plain), "--overwrite")
    return plain, code, err


def test_foreign_folder_is_not_overwritten(tmp_path, capsys):
    plain, code, err = overwrite_a_foreign_folder(tmp_path, capsys)
    assert code == 2
    assert err.splitlines()[-1] == (f"tacimag: error: {plain}: refusing to overwrite: "
                                    "existing folder is not a tacimag store")
    assert [p.name for p in plain.iterdir()] == ["keep.txt"]
    assert (plain / "keep.txt").read_text() == "mine"


def test_foreign_folder_refusal_is_one_clean_line(tmp_path, capsys):
    plain, code, err = overwrite_a_foreign_folder(tmp_path, capsys)
    assert code == 2 and str(plain) in one_error_line(err)


def test_existing_store_is_not_touched_without_a_flag(tmp_path, capsys):
    out = tmp_path / "pih.zarr"
    collect("pih", 1, str(out), render_cameras=False)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    code, _, err = run_cli(capsys, "collect", "--task", "pih", "--episodes", "1", "--out", str(out))
    assert code == 2 and "exists" in one_error_line(err)
    after = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert before == after


def test_bad_actions_are_refused():
    env = make("pih", render_cameras=False)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(6,\)"):
        env.step(np.zeros(7))
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.array([0, 0, np.nan, 0, 0, 0]))
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.array([0, 0, np.inf, 0, 0, 0]))
    env.close()


def test_killed_collection_keeps_finished_episodes_and_append_finishes(tmp_path):
    out = tmp_path / "pih.zarr"
    cmd = [sys.executable, "-m", "tacimag.cli", "collect", "--task", "pih", "--episodes", "40",
           "--out", str(out), "--seed", "0"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=dict(os.environ))
    deadline = time.time() + 120
    committed = 0
    while time.time() < deadline and proc.poll() is None:
        try:
            committed = len(EpisodeStore.open(out))
        except Exception:
            committed = 0
        if committed >= 2:
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert committed >= 2, "collection did not commit episodes in time"
    store = EpisodeStore.open(out)
    killed_at = len(store)
    assert killed_at >= 2
    for i in range(killed_at):
        assert len(store.episode(i)["action"]) > 0
    target = killed_at + 2
    resumed = collect("pih", target, str(out), mode="append")
    assert len(resumed) == target
    seeds = resumed.attrs["seeds"]
    assert seeds == sorted(seeds) and len(set(seeds)) == len(seeds)
    # the resumed store equals an uninterrupted collection of the same size
    fresh = collect("pih", target, str(tmp_path / "fresh.zarr"))
    np.testing.assert_array_equal(resumed.get("action")[:], fresh.get("action")[:])
    assert expert_success_rate(resumed) == expert_success_rate(fresh)


def test_module_runs_as_command():
    out = subprocess.run([sys.executable, "-m", "tacimag.cli", "--version"],
                         capture_output=True, text=True)
    assert out.returncode == 0 and "tacimag" in out.stdout
