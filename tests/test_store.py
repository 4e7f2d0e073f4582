"""Tests for tacimag.data.store (EpisodeStore) and tacimag.data.info."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zarr
from zarr.core.sync import sync as zarr_sync
from zarr.storage import LocalStore

from tacimag.data import DatasetError, EpisodeStore
from tacimag.data.info import format_info
from tacimag.data.store import SCHEMA_VERSION

ATTRS = {"task": "push_cube", "sensor": {"name": "gelsight_mini", "calib": np.eye(2)}}


def make_episode(seed: int, T: int, action_dim: int = 7) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "rgb_wrist": rng.integers(0, 256, (T, 6, 8, 3), dtype=np.uint8),
        "tactile_rgb": rng.integers(0, 256, (T, 5, 4, 3), dtype=np.uint8),
        "tactile_ff": rng.normal(size=(T, 10, 14, 3)).astype(np.float32),
        "ee_pos": rng.normal(size=(T, 3)).astype(np.float32),
        "ee_quat": rng.normal(size=(T, 4)).astype(np.float32),
        "gripper": rng.uniform(0, 0.04, (T, 1)).astype(np.float32),
        "action": rng.normal(size=(T, action_dim)).astype(np.float32),
        "state": rng.integers(-5, 5, (T, 2), dtype=np.int64),
        "contact": rng.integers(0, 2, (T,)).astype(bool),
    }


def small_episode(seed: int, T: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "rgb_wrist": rng.integers(0, 256, (T, 4, 4, 3), dtype=np.uint8),
        "ee_pos": rng.normal(size=(T, 3)).astype(np.float32),
        "action": rng.normal(size=(T, 6)).astype(np.float32),
    }


def assert_episode_equal(got: dict, want: dict) -> None:
    assert sorted(got) == sorted(want)
    for k in want:
        assert got[k].dtype == want[k].dtype, k
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)


def raw_lengths(path: Path) -> tuple[np.ndarray, dict[str, int]]:
    """What a tool that knows only the replay-buffer layout (Diffusion Policy) sees."""
    g = zarr.open_group(store=LocalStore(path, read_only=True), mode="r")
    ends = g["meta"]["episode_ends"][:]
    return ends, {k: g["data"][k].shape[0] for k in g["data"].array_keys()}


def tree_bytes(path: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()
    }


def write_store(path: Path, episodes: list[dict], attrs=ATTRS, mode="x") -> EpisodeStore:
    store = EpisodeStore.create(path, attrs, mode=mode)
    for i, ep in enumerate(episodes):
        store.add_episode(ep, {"seed": i, "success": i % 2 == 0})
    return store


# ---------------------------------------------------------------- round trip


def test_round_trip_two_episodes(tmp_path):
    path = tmp_path / "demo.zarr"
    eps = [make_episode(0, 5), make_episode(1, 3)]
    writer = EpisodeStore.create(path, ATTRS)
    assert writer.add_episode(eps[0], {"seed": np.int64(10), "success": np.bool_(True)}) == 0
    assert writer.add_episode(eps[1], {"seed": 11, "success": False, "note": "slip"}) == 1
    assert len(writer) == 2  # the writer reads too

    store = EpisodeStore.open(path)
    assert store.is_tacimag
    assert len(store) == 2
    assert store.n_steps == 8
    assert store.episode_ends.dtype == np.int64
    np.testing.assert_array_equal(store.episode_ends, [5, 8])
    assert store.keys() == sorted(eps[0])
    assert_episode_equal(store.episode(0), eps[0])
    assert_episode_equal(store.episode(1), eps[1])
    assert_episode_equal(store.episode(-1), eps[1])
    sub = store.episode(1, keys=["action", "rgb_wrist"])
    assert sorted(sub) == ["action", "rgb_wrist"]
    np.testing.assert_array_equal(sub["action"], eps[1]["action"])

    attrs = store.attrs
    assert attrs["task"] == "push_cube"
    assert attrs["tacimag_schema"] == SCHEMA_VERSION == 2
    assert "tacimag_attrs_sha256" not in attrs  # the seal is checked at open, not returned
    assert attrs["sensor"] == {"name": "gelsight_mini", "calib": [[1.0, 0.0], [0.0, 1.0]]}
    assert attrs["seeds"] == [10, 11]
    assert attrs["episode_success"] == [True, False]
    assert attrs["episodes_meta"][1] == {"seed": 11, "success": False, "note": "slip"}

    # Written as zarr format 2 with one-frame chunks for images and Blosc zstd bitshuffle.
    assert (path / ".zgroup").is_file() and not (path / "zarr.json").exists()
    zarray = json.loads((path / "data" / "rgb_wrist" / ".zarray").read_text())
    assert zarray["zarr_format"] == 2
    assert zarray["chunks"] == [1, 6, 8, 3]
    assert zarray["compressor"]["id"] == "blosc"
    assert zarray["compressor"]["cname"] == "zstd"
    assert zarray["compressor"]["shuffle"] == 2  # BITSHUFFLE
    assert json.loads((path / "data" / "ee_pos" / ".zarray").read_text())["chunks"] == [1024, 3]
    assert json.loads((path / "meta" / "episode_ends" / ".zarray").read_text())["dtype"] == "<i8"


def test_get_is_lazy_and_limited_to_committed_rows(tmp_path):
    path = tmp_path / "s.zarr"
    eps = [make_episode(0, 5), make_episode(1, 3)]
    write_store(path, eps)
    store = EpisodeStore.open(path)
    full = np.concatenate([e["action"] for e in eps])
    a = store.get("action")
    assert a.shape == (8, 7) and len(a) == 8 and a.dtype == np.float32
    np.testing.assert_array_equal(a[:], full)
    np.testing.assert_array_equal(a[-1], full[-1])
    np.testing.assert_array_equal(a[2:7:2], full[2:7:2])
    np.testing.assert_array_equal(a[::-1], full[::-1])
    np.testing.assert_array_equal(a[6:1:-2], full[6:1:-2])
    np.testing.assert_array_equal(a[[7, 0, -2]], full[[7, 0, -2]])
    mask = np.arange(8) % 3 == 0
    np.testing.assert_array_equal(a[mask], full[mask])
    np.testing.assert_array_equal(a[..., 2], full[..., 2])
    np.testing.assert_array_equal(a[3, 1:4], full[3, 1:4])
    np.testing.assert_array_equal(np.asarray(a), full)
    np.testing.assert_array_equal(a[100:], full[100:])
    with pytest.raises(IndexError):
        a[8]
    with pytest.raises(IndexError):
        a[[0, 8]]
    with pytest.raises(KeyError, match="nope"):
        store.get("nope")


def test_episode_index_errors(tmp_path):
    path = tmp_path / "s.zarr"
    write_store(path, [make_episode(0, 2)])
    store = EpisodeStore.open(path)
    with pytest.raises(IndexError):
        store.episode(1)
    with pytest.raises(IndexError):
        store.episode(-2)
    with pytest.raises(KeyError):
        store.episode(0, keys=["missing"])
    with pytest.raises(DatasetError, match="read-only"):
        store.add_episode(make_episode(1, 2))


def test_info_and_format(tmp_path):
    path = tmp_path / "s.zarr"
    write_store(path, [make_episode(0, 4), make_episode(1, 2), make_episode(2, 3)])
    info = EpisodeStore.open(path).info()
    json.dumps(info)  # JSON-serialisable for `tacimag info --json`
    assert info["path"] == str(path)
    assert info["task"] == "push_cube"
    assert info["episodes"] == 3 and info["steps"] == 9
    assert info["episode_length"] == {"min": 2, "max": 4, "mean": 3.0}
    assert info["success_rate"] == pytest.approx(2 / 3)  # episodes 0 and 2 succeeded
    assert info["seeds"] == [0, 1, 2]
    assert info["keys"]["tactile_ff"] == {
        "shape": [10, 14, 3],
        "dtype": "float32",
        "chunks": [1024, 10, 14, 3],
    }
    assert info["keys"]["contact"]["dtype"] == "bool"
    text = format_info(info)
    assert str(path) in text
    assert "push_cube" in text
    assert "66.7%" in text
    lines = text.splitlines()
    tff = next(line for line in lines if line.strip().startswith("tactile_ff"))
    assert "(10, 14, 3)" in tff and "float32" in tff
    assert any(line.strip().startswith("episodes:") and line.endswith(" 3") for line in lines)


def test_validation_of_steps(tmp_path):
    path = tmp_path / "s.zarr"
    store = EpisodeStore.create(path, ATTRS)
    bad = [
        {},
        {"action": np.zeros((3, 7), np.float32), "ee_pos": np.zeros((2, 3), np.float32)},
        {"action": np.zeros((0, 7), np.float32)},
        {"action": np.zeros((2, 7), np.float64)},  # known key, wrong dtype
        {"action": np.zeros((2, 5), np.float32)},  # known key, wrong width
        {"rgb_front": np.zeros((2, 4, 4), np.uint8)},
        {"thing": np.array([object(), object()])},
        {"bad/name": np.zeros((2, 1))},
        {"x": np.float32(1.0)},
    ]
    for steps in bad:
        with pytest.raises(DatasetError):
            store.add_episode(steps)
    with pytest.raises(DatasetError, match="success"):
        store.add_episode(small_episode(0, 2), {"success": "yes"})
    assert len(EpisodeStore.open(path)) == 0
    store.add_episode(small_episode(0, 2))  # nothing half-made by the failures
    assert len(EpisodeStore.open(path)) == 1


def test_later_episodes_must_match(tmp_path):
    store = EpisodeStore.create(tmp_path / "s.zarr", ATTRS)
    store.add_episode(small_episode(0, 3))
    ep = small_episode(1, 2)
    with pytest.raises(DatasetError, match="missing"):
        store.add_episode({k: v for k, v in ep.items() if k != "ee_pos"})
    with pytest.raises(DatasetError, match="unexpected"):
        store.add_episode({**ep, "extra": np.zeros((2, 1), np.float32)})
    with pytest.raises(DatasetError, match="rgb_wrist"):
        store.add_episode({**ep, "rgb_wrist": np.zeros((2, 5, 4, 3), np.uint8)})
    with pytest.raises(DatasetError, match="rgb_wrist"):
        store.add_episode({**ep, "rgb_wrist": np.zeros((2, 4, 4, 3), np.uint16)})
    assert len(store) == 1


# ---------------------------------------------------------------- modes


def test_mode_x_refuses_existing_path_and_leaves_it(tmp_path):
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "notes.txt").write_text("keep me")
    with pytest.raises(DatasetError, match="exists") as err:
        EpisodeStore.create(folder, ATTRS)
    assert str(folder) in str(err.value)
    assert os.listdir(folder) == ["notes.txt"]
    assert (folder / "notes.txt").read_text() == "keep me"

    path = tmp_path / "s.zarr"
    write_store(path, [small_episode(0, 2)])
    before = tree_bytes(path)
    with pytest.raises(DatasetError):
        EpisodeStore.create(path, ATTRS, mode="x")
    assert tree_bytes(path) == before

    afile = tmp_path / "file.zarr"
    afile.write_text("x")
    with pytest.raises(DatasetError):
        EpisodeStore.create(afile, ATTRS)
    assert afile.read_text() == "x"


def test_overwrite_replaces_only_tacimag_stores(tmp_path):
    folder = tmp_path / "mine"
    (folder / "sub").mkdir(parents=True)
    (folder / "a.txt").write_text("a")
    (folder / "sub" / "b.txt").write_text("b")
    with pytest.raises(DatasetError, match="not a tacimag store") as err:
        EpisodeStore.create(folder, ATTRS, mode="overwrite")
    assert str(folder) in str(err.value)
    assert (folder / "a.txt").read_text() == "a" and (folder / "sub" / "b.txt").read_text() == "b"

    # A zarr store that tacimag did not write is refused too.
    foreign = tmp_path / "foreign.zarr"
    g = zarr.open_group(str(foreign), mode="w", zarr_format=2)
    g.create_array("x", shape=(3,), dtype="f4")[:] = 1
    before = tree_bytes(foreign)
    with pytest.raises(DatasetError, match="not a tacimag store"):
        EpisodeStore.create(foreign, ATTRS, mode="overwrite")
    assert tree_bytes(foreign) == before

    afile = tmp_path / "f"
    afile.write_text("x")
    with pytest.raises(DatasetError):
        EpisodeStore.create(afile, ATTRS, mode="overwrite")
    assert afile.read_text() == "x"

    # A tacimag store is replaced.
    path = tmp_path / "s.zarr"
    write_store(path, [small_episode(0, 3), small_episode(1, 2)])
    (path / "stray.partial").write_text("junk")
    store = EpisodeStore.create(path, {"task": "other"}, mode="overwrite")
    store.add_episode(make_episode(5, 2))
    reopened = EpisodeStore.open(path)
    assert len(reopened) == 1 and reopened.attrs["task"] == "other"
    assert "sensor" not in reopened.attrs
    assert not (path / "stray.partial").exists()
    assert_episode_equal(reopened.episode(0), make_episode(5, 2))

    # A symlink is never deleted through; appending through one is fine.
    link = tmp_path / "link.zarr"
    link.symlink_to(path, target_is_directory=True)
    with pytest.raises(DatasetError, match="symlink"):
        EpisodeStore.create(link, {"task": "other"}, mode="overwrite")
    assert len(EpisodeStore.open(path)) == 1
    EpisodeStore.create(link, {"task": "other"}, mode="append").add_episode(make_episode(6, 2))
    assert len(EpisodeStore.open(path)) == 2

    # overwrite of a missing path simply creates.
    EpisodeStore.create(tmp_path / "new.zarr", ATTRS, mode="overwrite")
    assert len(EpisodeStore.open(tmp_path / "new.zarr")) == 0


def test_append_continues_and_checks(tmp_path):
    path = tmp_path / "s.zarr"
    eps = [small_episode(i, 2 + i) for i in range(3)]
    write_store(path, eps[:2])

    store = EpisodeStore.create(path, ATTRS, mode="append")
    assert len(store) == 2
    store.add_episode(eps[2], {"seed": 2, "success": True})
    reopened = EpisodeStore.open(path)
    assert len(reopened) == 3
    for i in range(3):
        assert_episode_equal(reopened.episode(i), eps[i])
    assert reopened.attrs["seeds"] == [0, 1, 2]
    assert reopened.attrs["episode_success"] == [True, False, True]

    store = EpisodeStore.create(path, ATTRS, mode="append")
    with pytest.raises(DatasetError, match="missing"):
        store.add_episode({"rgb_wrist": eps[0]["rgb_wrist"], "action": eps[0]["action"]})
    with pytest.raises(DatasetError, match="action"):
        store.add_episode({**eps[0], "action": eps[0]["action"].astype(np.float64)})
    assert len(EpisodeStore.open(path)) == 3

    before = tree_bytes(path)
    with pytest.raises(DatasetError, match="task"):
        EpisodeStore.create(path, {**ATTRS, "task": "lift"}, mode="append")
    with pytest.raises(DatasetError, match="sensor"):
        EpisodeStore.create(path, {**ATTRS, "sensor": {"name": "digit"}}, mode="append")
    with pytest.raises(DatasetError, match="tacimag_schema"):
        EpisodeStore.create(path, {**ATTRS, "tacimag_schema": SCHEMA_VERSION + 1}, mode="append")
    assert tree_bytes(path) == before

    # New attributes are added; nothing existing is touched.
    EpisodeStore.create(path, {**ATTRS, "operator": "sim"}, mode="append")
    assert EpisodeStore.open(path).attrs["operator"] == "sim"

    # Appending to a store of another tool, or to a user's folder, is refused.
    foreign = tmp_path / "foreign.zarr"
    write_foreign_replay_buffer(foreign)
    with pytest.raises(DatasetError, match="not a tacimag store"):
        EpisodeStore.create(foreign, ATTRS, mode="append")

    # Appending where nothing exists starts a new store.
    fresh = EpisodeStore.create(tmp_path / "fresh.zarr", ATTRS, mode="append")
    fresh.add_episode(eps[0])
    assert len(EpisodeStore.open(tmp_path / "fresh.zarr")) == 1


def test_managed_attrs_and_task_are_checked(tmp_path):
    with pytest.raises(DatasetError, match="task"):
        EpisodeStore.create(tmp_path / "a.zarr", {"sensor": {}})
    with pytest.raises(DatasetError, match="seeds"):
        EpisodeStore.create(tmp_path / "b.zarr", {"task": "t", "seeds": [1]})
    with pytest.raises(DatasetError, match="JSON"):
        EpisodeStore.create(tmp_path / "c.zarr", {"task": "t", "f": object()})
    with pytest.raises(ValueError):
        EpisodeStore.create(tmp_path / "d.zarr", ATTRS, mode="w")
    assert not any(tmp_path.iterdir())


# ---------------------------------------------------------------- atomic commit

CHILD = textwrap.dedent(
    """
    import os, signal, sys
    import numpy as np
    from tacimag.data import EpisodeStore

    path, stage = sys.argv[1], sys.argv[2]
    eps = [dict(np.load(f)) for f in sys.argv[3:]]
    store = EpisodeStore.create(path, {"task": "push_cube"})
    for i, ep in enumerate(eps[:-1]):
        store.add_episode(ep, {"seed": i})

    def die(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGKILL)

    if stage == "mid_rows":
        orig = EpisodeStore._write_rows
        def rows_then_die(self, arrays, start, stop):
            first = sorted(arrays)[0]
            orig(self, {first: arrays[first]}, start, stop)
            die()
        EpisodeStore._write_rows = rows_then_die
    elif stage == "after_rows":
        EpisodeStore._write_index = die
    elif stage == "after_index":
        EpisodeStore._write_commit_record = die
    store.add_episode(eps[-1], {"seed": len(eps) - 1})
    print("not killed")
    """
)


@pytest.mark.parametrize("stage", ["mid_rows", "after_rows", "after_index"])
def test_sigkill_mid_episode_keeps_previous_episodes(tmp_path, stage):
    path = tmp_path / "s.zarr"
    eps = [small_episode(0, 3), small_episode(1, 4), small_episode(2, 5)]
    files = []
    for i, ep in enumerate(eps):
        np.savez(tmp_path / f"ep{i}.npz", **ep)
        files.append(str(tmp_path / f"ep{i}.npz"))
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, str(path), stage, *files],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stdout + proc.stderr

    # The kill really left uncommitted rows on disk ...
    ends, lengths = raw_lengths(path)
    assert max(lengths.values()) > 7
    if stage == "after_index":
        np.testing.assert_array_equal(ends, [3, 7, 12])
    # ... yet the store shows exactly the two finished episodes.
    store = EpisodeStore.open(path)
    assert len(store) == 2 and store.n_steps == 7
    assert store.get("rgb_wrist").shape[0] == 7
    assert_episode_equal(store.episode(0), eps[0])
    assert_episode_equal(store.episode(1), eps[1])
    assert store.attrs["seeds"] == [0, 1]

    # Appending afterwards removes the leftovers and continues.
    store = EpisodeStore.create(path, {"task": "push_cube"}, mode="append")
    new = small_episode(7, 2)
    store.add_episode(new, {"seed": 7})
    store = EpisodeStore.open(path)
    assert len(store) == 3
    assert_episode_equal(store.episode(2), new)
    ends, lengths = raw_lengths(path)
    np.testing.assert_array_equal(ends, [3, 7, 9])
    assert set(lengths.values()) == {9}  # Diffusion-Policy view is consistent again
    assert store.attrs["seeds"] == [0, 1, 7]


class _Crash(Exception):
    pass


async def _settle() -> None:
    """Wait until every other task on zarr's event loop has finished."""
    me = asyncio.current_task()
    while others := [t for t in asyncio.all_tasks() if t is not me and not t.done()]:
        await asyncio.gather(*others, return_exceptions=True)


def test_interrupt_at_every_file_write(tmp_path, monkeypatch):
    """Stop the writer at each file write of add_episode in turn, as a kill would.

    Every file write (zarr's LocalStore and the store's own) is a temporary file followed by
    os.replace; failing the n-th os.replace and every later one leaves the files exactly as
    a process killed just before that rename would.
    """
    base = tmp_path / "base.zarr"
    eps = [small_episode(0, 3), small_episode(1, 2)]
    write_store(base, eps)
    new = small_episode(9, 2)
    orig_replace = os.replace
    state = {"count": 0, "fail_at": None, "inflight": 0}

    lock = threading.Lock()  # zarr writes from several threads at once

    def flaky_replace(src, dst, *args, **kwargs):
        with lock:
            state["count"] += 1
            if state["fail_at"] is not None and state["count"] >= state["fail_at"]:
                raise _Crash(str(dst))  # this and every later write fail: the process is "dead"
            state["inflight"] += 1
        try:
            return orig_replace(src, dst, *args, **kwargs)
        finally:
            with lock:
                state["inflight"] -= 1

    def attempt(path: Path, fail_at: int | None) -> bool:
        store = EpisodeStore.create(path, ATTRS, mode="append")
        state.update(count=0, fail_at=fail_at)
        monkeypatch.setattr(os, "replace", flaky_replace)
        try:
            store.add_episode(new, {"seed": 9})
            return False
        except _Crash:
            # The first failed write aborts add_episode, but sibling writes zarr started in
            # the same gather are still pending on its event loop. Let them run (and fail)
            # while the failing os.replace is still installed, as if the process were dead.
            zarr_sync(_settle())
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline:
                with lock:
                    if not state["inflight"]:
                        break
                time.sleep(0.001)  # let a rename already under way finish
            else:
                raise AssertionError("a file write did not finish")
            return True
        finally:
            monkeypatch.setattr(os, "replace", orig_replace)

    counting = tmp_path / "count.zarr"
    shutil.copytree(base, counting)
    assert not attempt(counting, None)
    n_writes = state["count"]
    assert n_writes >= 8

    outcomes = []
    for fail_at in range(1, n_writes + 1):
        path = tmp_path / f"cut{fail_at}.zarr"
        shutil.copytree(base, path)
        assert attempt(path, fail_at)
        store = EpisodeStore.open(path)
        assert len(store) in (2, 3), fail_at
        assert_episode_equal(store.episode(0), eps[0])
        assert_episode_equal(store.episode(1), eps[1])
        if len(store) == 3:
            assert_episode_equal(store.episode(2), new)
        outcomes.append(len(store))
        # A reader that knows only episode_ends (Diffusion Policy) never sees a torn index:
        # it sees the two old episodes, or the new one complete as well.
        ends, lengths = raw_lengths(path)
        assert list(ends) in ([3, 5], [3, 5, 7]), (fail_at, ends)
        assert min(lengths.values()) >= ends[-1]
        # Recovery: the next writer continues from the committed state.
        EpisodeStore.create(path, ATTRS, mode="append").add_episode(eps[0], {"seed": 0})
        store = EpisodeStore.open(path)
        assert len(store) == outcomes[-1] + 1
        assert_episode_equal(store.episode(-1), eps[0])
        ends, lengths = raw_lengths(path)
        assert set(lengths.values()) == {int(ends[-1])}
        assert not list(path.rglob("*.partial"))
    # The episode is committed only by (one of) the last writes.
    assert outcomes.count(2) >= n_writes - 2


def test_interrupted_first_episode_leaves_empty_store(tmp_path, monkeypatch):
    path = tmp_path / "s.zarr"
    store = EpisodeStore.create(path, ATTRS)

    def crash(self, *args):
        raise _Crash()

    monkeypatch.setattr(EpisodeStore, "_write_index", crash)
    with pytest.raises(_Crash):
        store.add_episode(small_episode(0, 3))
    monkeypatch.undo()
    assert len(EpisodeStore.open(path)) == 0
    # The same writer, and a new appending one, may start with other keys.
    store.add_episode({"action": np.ones((2, 7), np.float32)})
    assert EpisodeStore.open(path).keys() == ["action"]


def test_repair_truncates_uncommitted_rows(tmp_path, monkeypatch):
    path = tmp_path / "s.zarr"
    store = write_store(path, [small_episode(0, 3)])

    def crash(self, *args):
        raise _Crash()

    monkeypatch.setattr(EpisodeStore, "_write_commit_record", crash)
    with pytest.raises(_Crash):
        store.add_episode(small_episode(1, 4))
    monkeypatch.undo()
    ends, lengths = raw_lengths(path)
    assert list(ends) == [3, 7] and set(lengths.values()) == {7}
    assert EpisodeStore.repair(path) == 3 * 4
    ends, lengths = raw_lengths(path)
    assert list(ends) == [3] and set(lengths.values()) == {3}
    assert EpisodeStore.repair(path) == 0


# ---------------------------------------------------------------- broken and foreign stores


def write_foreign_replay_buffer(path: Path, zarr_format: int = 2, ends=(4, 6), n_rows=None):
    n = ends[-1] if n_rows is None else n_rows
    g = zarr.open_group(str(path), mode="w", zarr_format=zarr_format)
    data = g.create_group("data")
    data.create_array("wrist", shape=(n, 4, 4, 3), dtype="u1", chunks=(2, 4, 4, 3))[:] = np.arange(
        n * 48, dtype=np.uint8
    ).reshape(n, 4, 4, 3)
    data.create_array("action", shape=(n, 2), dtype="f4")[:] = np.arange(2 * n).reshape(n, 2)
    g.create_group("meta").create_array("episode_ends", shape=(len(ends),), dtype="i8")[:] = ends
    return g


@pytest.mark.parametrize("zarr_format", [2, 3])
def test_foreign_replay_buffer_opens(tmp_path, zarr_format):
    path = tmp_path / "dp.zarr"
    write_foreign_replay_buffer(path, zarr_format)
    store = EpisodeStore.open(path)
    assert store.is_tacimag is False
    assert len(store) == 2 and store.n_steps == 6
    assert store.keys() == ["action", "wrist"]
    ep = store.episode(1)
    np.testing.assert_array_equal(ep["action"], np.arange(8, 12).reshape(2, 2))
    assert ep["wrist"].shape == (2, 4, 4, 3)
    info = store.info()
    assert info["is_tacimag"] is False and info["task"] is None and info["success_rate"] is None
    assert "without tacimag" in format_info(info)


def test_missing_path_names_the_path(tmp_path):
    path = tmp_path / "nowhere" / "demo.zarr"
    with pytest.raises(DatasetError) as err:
        EpisodeStore.open(path)
    assert str(path) in str(err.value)
    assert "\n" not in str(err.value)


def _garbage(rel: str, content: str = "{not json"):
    def f(path: Path) -> None:
        (path / rel).write_text(content)

    return f


def _truncate(rel: str):
    def f(path: Path) -> None:
        p = path / rel
        p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2])

    return f


def _delete(rel: str):
    def f(path: Path) -> None:
        p = path / rel
        shutil.rmtree(p) if p.is_dir() else p.unlink()

    return f


def _shorten_data(path: Path) -> None:
    g = zarr.open_group(store=LocalStore(path), mode="r+")
    g["data"]["action"].resize((4, 6))


def _commit_past_episode_ends(path: Path) -> None:
    g = zarr.open_group(store=LocalStore(path), mode="r+")
    g.attrs["tacimag_commit"] = {"episodes": 3, "steps": 9}


def _garbage_ends_chunk(path: Path) -> None:
    (path / "meta" / "episode_ends" / "0").write_bytes(b"abc")


CORRUPTIONS = {
    "garbage root .zgroup": _garbage(".zgroup"),
    "truncated root .zattrs": _truncate(".zattrs"),
    "no root .zgroup": _delete(".zgroup"),
    "garbage episode_ends .zarray": _garbage("meta/episode_ends/.zarray"),
    "truncated data .zarray": _truncate("data/action/.zarray"),
    "data .zarray without zarr_format": _garbage("data/action/.zarray", '{"shape": [5, 6]}'),
    "deleted episode_ends": _delete("meta/episode_ends"),
    "deleted meta": _delete("meta"),
    "deleted data": _delete("data"),
    "garbage episode_ends chunk": _garbage_ends_chunk,
    "data shorter than episode_ends": _shorten_data,
    "commit record past episode_ends": _commit_past_episode_ends,
}


@pytest.mark.parametrize("name", sorted(CORRUPTIONS))
def test_corrupt_store_raises_dataset_error(tmp_path, name):
    path = tmp_path / "s.zarr"
    write_store(path, [small_episode(0, 3), small_episode(1, 2)])
    EpisodeStore.open(path)  # fine before
    CORRUPTIONS[name](path)
    with pytest.raises(DatasetError) as err:
        EpisodeStore.open(path)
    msg = str(err.value)
    assert str(path) in msg and "\n" not in msg


@pytest.mark.parametrize(
    "make",
    [
        lambda p: p.write_text("hello"),  # a plain file
        lambda p: p.mkdir(),  # an empty folder
        lambda p: (p.mkdir(), (p / "x.txt").write_text("x")),  # a user's folder
        lambda p: zarr.open_group(str(p), mode="w", zarr_format=2),  # plain zarr group
        lambda p: write_foreign_replay_buffer(p, ends=(4, 3)),  # not increasing
        lambda p: write_foreign_replay_buffer(p, ends=(4, 6), n_rows=5),  # too few rows
        lambda p: (write_foreign_replay_buffer(p, 3), (p / "zarr.json").write_text("[1,")),
    ],
    ids=["file", "empty", "folder", "group", "unsorted", "short", "v3-garbage"],
)
def test_not_a_replay_buffer_raises_dataset_error(tmp_path, make):
    path = tmp_path / "thing"
    make(path)
    with pytest.raises(DatasetError) as err:
        EpisodeStore.open(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_corrupt_chunk_raises_dataset_error_on_read(tmp_path):
    path = tmp_path / "s.zarr"
    write_store(path, [small_episode(0, 3)])
    chunk = path / "data" / "rgb_wrist" / "1.0.0.0"
    # garbage of the recorded size: open checks sizes only, so it opens
    chunk.write_bytes((b"garbage!" * 100)[: chunk.stat().st_size])
    store = EpisodeStore.open(path)  # chunks are read lazily
    store.episode(0, keys=["action"])
    with pytest.raises(DatasetError, match="rgb_wrist"):
        store.episode(0)


# ---------------------------------------------------------------- sealed attributes


def _edit_zattrs(path: Path, edit) -> None:
    attrs = json.loads((path / ".zattrs").read_text())
    edit(attrs)
    (path / ".zattrs").write_text(json.dumps(attrs, indent=2))


def _as_schema_1(path: Path) -> None:
    """What a store written before the seal looks like."""

    def edit(attrs: dict) -> None:
        del attrs["tacimag_attrs_sha256"], attrs["tacimag_commit"]["ends_crc32"]
        attrs["tacimag_schema"] = 1

    _edit_zattrs(path, edit)


@pytest.mark.parametrize(
    "edit, what",
    [
        (lambda a: a["sensor"].update(name="digit"), "does not match its tacimag_attrs_sha256"),
        (lambda a: a["seeds"].reverse(), "does not match its tacimag_attrs_sha256"),
        (lambda a: a.update(tacimag_schema=1), "does not match its tacimag_attrs_sha256"),
        (lambda a: a.pop("tacimag_attrs_sha256"), "have no tacimag_attrs_sha256"),
        (lambda a: a.update(tacimag_attrs_sha256="0" * 64), "does not match"),
    ],
    ids=["value", "seeds", "schema", "no-seal", "seal"],
)
def test_edited_root_attributes_are_refused_at_open(tmp_path, edit, what):
    path = tmp_path / "s.zarr"
    write_store(path, [small_episode(0, 3), small_episode(1, 2)])
    _edit_zattrs(path, edit)
    for read in (EpisodeStore.open, EpisodeStore.repair,
                 lambda p: EpisodeStore.create(p, ATTRS, mode="append")):
        with pytest.raises(DatasetError) as err:
            read(path)
        msg = str(err.value)
        assert "\n" not in msg and "damaged store: the root attributes" in msg and what in msg


def test_changed_episode_end_is_refused_at_open(tmp_path):
    path = tmp_path / "s.zarr"
    write_store(path, [small_episode(0, 3), small_episode(1, 2), small_episode(2, 4)])
    chunk = path / "meta" / "episode_ends" / "0"
    ends = np.frombuffer(chunk.read_bytes(), "<i8").copy()
    ends[0] = 2  # still increasing, the last end unchanged: only the checksum tells
    chunk.write_bytes(ends.tobytes())
    with pytest.raises(DatasetError, match=r"meta/episode_ends \(episodes 0-2\) does not match"):
        EpisodeStore.open(path)


def test_schema_1_stores_open_unchecked_and_are_sealed_by_the_next_write(tmp_path):
    path = tmp_path / "s.zarr"
    eps = [small_episode(0, 3), small_episode(1, 2)]
    write_store(path, eps)
    _as_schema_1(path)
    store = EpisodeStore.open(path)
    assert store.attrs["tacimag_schema"] == 1 and len(store) == 2
    assert_episode_equal(store.episode(1), eps[1])
    store.verify()  # the chunk record is still checked
    # an append rewrites the attributes as this schema, sealed
    EpisodeStore.create(path, ATTRS, mode="append").add_episode(small_episode(2, 4), {"seed": 2})
    attrs = json.loads((path / ".zattrs").read_text())
    assert attrs["tacimag_schema"] == SCHEMA_VERSION and "tacimag_attrs_sha256" in attrs
    assert "ends_crc32" in attrs["tacimag_commit"]
    store = EpisodeStore.open(path)
    assert len(store) == 3 and store.verify()["arrays"] == 4
    assert_episode_equal(store.episode(0), eps[0])


# ---------------------------------------------------------------- determinism


def test_same_inputs_give_identical_bytes(tmp_path):
    eps = [make_episode(0, 4), make_episode(1, 3)]
    a, b = tmp_path / "a.zarr", tmp_path / "b.zarr"
    write_store(a, eps)
    write_store(b, eps)
    files_a, files_b = tree_bytes(a), tree_bytes(b)
    assert sorted(files_a) == sorted(files_b)
    for name in files_a:
        assert files_a[name] == files_b[name], name
    sa, sb = EpisodeStore.open(a), EpisodeStore.open(b)
    for k in sa.keys():
        assert sa.get(k)[:].tobytes() == sb.get(k)[:].tobytes()
    # A store written in two sessions (append) is byte-identical too.
    c = tmp_path / "c.zarr"
    write_store(c, eps[:1])
    EpisodeStore.create(c, ATTRS, mode="append").add_episode(eps[1], {"seed": 1, "success": False})
    assert tree_bytes(c) == files_a
