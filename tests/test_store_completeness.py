"""A store knows its own completeness.

Every commit records each chunk file's size and the CRC-32 of its decoded rows in the root
attributes (``tacimag_chunks``). ``EpisodeStore.open`` compares the sizes with a listing of
the array folders, so a missing or truncated chunk is refused in one line naming the array
and the episodes instead of reading back as zeros. ``verify()`` (``tacimag info --verify``)
decodes every chunk and compares its checksum.
"""

from __future__ import annotations

import base64
import json
import math
from pathlib import Path

import numpy as np
import pytest
import zarr

from tacimag.cli import main
from tacimag.data import DatasetError, EpisodeStore

ATTRS = {"task": "push_cube"}
LENGTHS = (3, 2, 4)  # episode 0: rows 0-2, episode 1: rows 3-4, episode 2: rows 5-8


def episode(seed: int, T: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "rgb_wrist": rng.integers(0, 256, (T, 6, 8, 3), dtype=np.uint8),  # 1-frame chunks
        "ee_pos": rng.normal(size=(T, 3)).astype(np.float32),  # 1024-row chunks
        "action": rng.normal(size=(T, 6)).astype(np.float32),
        "contact": rng.integers(0, 2, (T,)).astype(bool),
    }


def write_store(path: Path, lengths=LENGTHS, first_seed: int = 0, mode: str = "x"):
    store = EpisodeStore.create(path, ATTRS, mode=mode)
    for i, T in enumerate(lengths):
        store.add_episode(episode(first_seed + i, T), {"seed": first_seed + i, "success": True})
    return store


def tree_bytes(path: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()
    }


def strip_record(path: Path) -> None:
    """Make the store look like one written before chunk records existed (schema 1: no
    seal of the attributes, no checksum of episode_ends)."""
    attrs = json.loads((path / ".zattrs").read_text())
    del attrs["tacimag_chunks"], attrs["tacimag_attrs_sha256"]
    del attrs["tacimag_commit"]["ends_crc32"]
    (path / ".zattrs").write_text(json.dumps({**attrs, "tacimag_schema": 1}))


def truncate(p: Path) -> None:
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])


def flip_byte(p: Path, offset: int | None = None) -> None:
    data = bytearray(p.read_bytes())
    data[len(data) // 2 if offset is None else offset] ^= 0x10
    p.write_bytes(bytes(data))


def open_error(path: Path) -> str:
    with pytest.raises(DatasetError) as err:
        EpisodeStore.open(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg
    return msg


def verify_error(path: Path) -> str:
    store = EpisodeStore.open(path)
    with pytest.raises(DatasetError) as err:
        store.verify()
    msg = str(err.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg
    return msg


@pytest.fixture
def store_path(tmp_path) -> Path:
    path = tmp_path / "s.zarr"
    write_store(path)
    return path


# ---------------------------------------------------------------- the record


def test_commit_records_chunk_sizes_and_checksums(store_path):
    store = EpisodeStore.open(store_path)
    record = store.attrs["tacimag_chunks"]
    assert record["version"] == 1 and sorted(record["arrays"]) == store.keys()
    n = store.n_steps
    for key, entry in record["arrays"].items():
        sizes = np.frombuffer(base64.b64decode(entry["sizes"]), "<u4")
        crcs = np.frombuffer(base64.b64decode(entry["crc32"]), "<u4")
        assert entry["rows"] == store.get(key).chunks[0]
        assert sizes.shape == crcs.shape == (math.ceil(n / entry["rows"]),)
        folder = store_path / "data" / key
        for c, size in enumerate(sizes):
            name = f"{c}" + ".0" * (store.get(key).ndim - 1)
            assert (folder / name).stat().st_size == size, (key, c)
    assert store.info()["chunk_record"] is True


def test_intact_store_opens_and_verifies(store_path):
    before = tree_bytes(store_path)
    store = EpisodeStore.open(store_path)
    # rgb_wrist: 9 one-frame chunks; ee_pos, action, contact: 1 each; episode_ends: 1
    assert store.verify() == {"chunks": 9 + 3 + 1, "arrays": 5}
    assert tree_bytes(store_path) == before


def test_chunks_that_are_all_fill_value_have_no_file_and_pass(tmp_path):
    path = tmp_path / "z.zarr"
    store = EpisodeStore.create(path, ATTRS)
    for i, T in enumerate((2, 3)):
        ep = episode(i, T)
        ep["action"] = np.zeros_like(ep["action"])  # zarr writes no file for these chunks
        ep["rgb_wrist"][0] = 0
        store.add_episode(ep, {"seed": i})
    assert not (path / "data" / "action" / "0.0").exists()
    assert not (path / "data" / "rgb_wrist" / "0.0.0.0").exists()
    assert EpisodeStore.open(path).verify()["arrays"] == 5


# ---------------------------------------------------------------- refused at open


@pytest.mark.parametrize(
    "key, chunk, where",
    [
        ("rgb_wrist", "4.0.0.0", "(row 4, episode 1)"),
        ("rgb_wrist", "0.0.0.0", "(row 0, episode 0)"),
        ("ee_pos", "0.0", "(rows 0-8, episodes 0-2)"),
    ],
)
def test_deleted_chunk_is_refused_at_open(store_path, key, chunk, where):
    (store_path / "data" / key / chunk).unlink()
    msg = open_error(store_path)
    assert f"data/{key} chunk {chunk} {where} is missing" in msg


def test_several_deleted_chunks_make_one_line(store_path):
    for name in ("4.0.0.0", "8.0.0.0"):
        (store_path / "data" / "rgb_wrist" / name).unlink()
    (store_path / "data" / "action" / "0.0").unlink()
    msg = open_error(store_path)
    assert "data/action chunk 0.0 (rows 0-8, episodes 0-2) is missing" in msg
    assert "3 damaged chunks in all: data/action episodes 0-2; data/rgb_wrist episodes 1-2" in msg


def test_deleted_array_is_refused_at_open(store_path):
    for p in sorted((store_path / "data" / "rgb_wrist").iterdir()):
        p.unlink()
    (store_path / "data" / "rgb_wrist").rmdir()
    assert "data/rgb_wrist is missing (episodes 0-2)" in open_error(store_path)


def test_truncated_chunk_is_refused_at_open(store_path):
    chunk = store_path / "data" / "rgb_wrist" / "6.0.0.0"
    size = chunk.stat().st_size
    truncate(chunk)
    msg = open_error(store_path)
    assert f"data/rgb_wrist chunk 6.0.0.0 (row 6, episode 2) has {size // 2} bytes" in msg


def test_append_refuses_a_damaged_store(store_path):
    (store_path / "data" / "rgb_wrist" / "3.0.0.0").unlink()
    before = tree_bytes(store_path)
    with pytest.raises(DatasetError, match="rgb_wrist chunk 3.0.0.0 .* is missing"):
        EpisodeStore.create(store_path, ATTRS, mode="append")
    assert tree_bytes(store_path) == before


# ---------------------------------------------------------------- refused by verify


def test_truncated_partly_filled_last_chunk_is_found_by_verify(store_path):
    # A killed writer may rewrite the last, partly filled chunk of an array with rows it
    # never committed, so open checks only its presence; verify decodes it.
    truncate(store_path / "data" / "action" / "0.0")
    msg = verify_error(store_path)
    assert "data/action chunk 0.0 (rows 0-8, episodes 0-2) cannot be decoded" in msg
    with pytest.raises(DatasetError, match="data/action"):  # read: an error, not zeros
        EpisodeStore.open(store_path).get("action")[:]


@pytest.mark.parametrize(
    "key, chunk, offset",
    [
        ("rgb_wrist", "5.0.0.0", None),  # raw (incompressible) frame: decodes, wrong bytes
        ("action", "0.0", None),  # in the compressed stream
        ("action", "0.0", 20),  # just past the Blosc header
    ],
)
def test_byte_flip_is_refused_by_verify(store_path, key, chunk, offset):
    flip_byte(store_path / "data" / key / chunk, offset)
    EpisodeStore.open(store_path)  # same size: opens
    msg = verify_error(store_path)
    assert f"data/{key} chunk {chunk} (" in msg
    assert "does not match its recorded checksum" in msg or "cannot be decoded" in msg


@pytest.mark.parametrize(
    "key, chunk, offset, episode_index, where",
    [
        ("rgb_wrist", "5.0.0.0", None, 2, "(row 5, episode 2)"),  # raw frame
        ("ee_pos", "0.0", 40, 1, "(rows 0-8, episodes 0-2)"),  # in the zstd stream
    ],
)
def test_byte_flip_is_refused_by_every_read(store_path, key, chunk, offset, episode_index, where):
    # both flips decode, to other values: reads compare each chunk with its recorded
    # CRC-32 before returning any of its rows
    flip_byte(store_path / "data" / key / chunk, offset)
    store = EpisodeStore.open(store_path)
    rows = store.episode_slice(episode_index)
    reads = [lambda: store.episode(episode_index), lambda: store.get(key)[rows.start],
             lambda: store.get(key)[rows], lambda: store.get(key)[[rows.start, 0]],
             lambda: np.asarray(store.get(key))]
    for read in reads:
        with pytest.raises(DatasetError) as err:
            read()
        msg = str(err.value)
        assert "\n" not in msg and f"data/{key} chunk {chunk} {where} " in msg, msg
        assert "does not match its recorded checksum" in msg
    # the other arrays and the chunks left alone still read
    others = [k for k in store.keys() if k != key]
    assert set(store.episode(episode_index, keys=others)) == set(others)
    if key == "rgb_wrist":
        assert store.get(key)[4].shape == (6, 8, 3)


def test_reads_index_the_other_axes_orthogonally(store_path):
    store = EpisodeStore.open(store_path)
    a, full = store.get("rgb_wrist"), np.concatenate(
        [episode(i, T)["rgb_wrist"] for i, T in enumerate(LENGTHS)])
    np.testing.assert_array_equal(a[[1, 7], [0, 5]], full[[1, 7]][:, [0, 5]])
    np.testing.assert_array_equal(a[2:6, 1, [2, 3], 0], full[2:6, 1][:, [2, 3], 0])
    np.testing.assert_array_equal(a[[8, 0, 3], ..., 1], full[[8, 0, 3], ..., 1])
    np.testing.assert_array_equal(a[::-3, :, np.arange(8) % 2 == 0], full[::-3][:, :, ::2])
    assert a[5, 2, 3, 1] == full[5, 2, 3, 1] and a[3:3].shape == (0, 6, 8, 3)


# ---------------------------------------------------------------- killed writers


def test_killed_writer_leaves_a_store_that_opens_and_verifies(store_path, monkeypatch):
    class Crash(Exception):
        pass

    def crash(self, *args, **kwargs):
        raise Crash()

    store = EpisodeStore.create(store_path, ATTRS, mode="append")
    size_before = (store_path / "data" / "action" / "0.0").stat().st_size
    monkeypatch.setattr(EpisodeStore, "_write_commit_record", crash)
    with pytest.raises(Crash):
        store.add_episode(episode(7, 5), {"seed": 7})
    monkeypatch.undo()
    # the partly filled chunk now also holds the 5 uncommitted rows
    assert (store_path / "data" / "action" / "0.0").stat().st_size != size_before
    assert EpisodeStore.open(store_path).verify()["chunks"] == 13
    EpisodeStore.repair(store_path)
    assert len(EpisodeStore.open(store_path)) == 3
    assert EpisodeStore.open(store_path).verify()["chunks"] == 13
    write_store(store_path, [2], first_seed=3, mode="append")
    assert EpisodeStore.open(store_path).verify()["chunks"] == 11 + 3 + 1


# ---------------------------------------------------------------- stores without a record


def test_store_without_record_gets_a_listing_check(store_path):
    strip_record(store_path)
    store = EpisodeStore.open(store_path)
    assert store.info()["chunk_record"] is False
    assert store.verify() == {"chunks": 13, "arrays": 5}

    (store_path / "data" / "rgb_wrist" / "4.0.0.0").unlink()
    assert "data/rgb_wrist chunk 4.0.0.0 (row 4, episode 1) is missing" in open_error(store_path)


def test_store_without_record_truncation_is_found_by_verify(store_path):
    strip_record(store_path)
    truncate(store_path / "data" / "rgb_wrist" / "2.0.0.0")
    EpisodeStore.open(store_path)  # no sizes recorded: opens
    msg = verify_error(store_path)
    assert "data/rgb_wrist chunk 2.0.0.0 (row 2, episode 0)" in msg


def test_appending_to_a_store_without_record_records_it(tmp_path):
    native = tmp_path / "native.zarr"
    write_store(native)
    old = tmp_path / "old.zarr"
    write_store(old, LENGTHS[:2])
    strip_record(old)
    EpisodeStore.create(old, ATTRS, mode="append").add_episode(
        episode(2, LENGTHS[2]), {"seed": 2, "success": True}
    )
    assert tree_bytes(old) == tree_bytes(native)


@pytest.mark.parametrize("zarr_format, chunk", [(2, ["1.0.0.0"]), (3, ["c", "1", "0", "0", "0"])])
def test_foreign_replay_buffer_missing_chunk_is_refused(tmp_path, zarr_format, chunk):
    path = tmp_path / "dp.zarr"
    g = zarr.open_group(str(path), mode="w", zarr_format=zarr_format)
    wrist = g.create_group("data").create_array(
        "wrist", shape=(6, 4, 4, 3), dtype="u1", chunks=(2, 4, 4, 3)
    )
    wrist[:] = np.arange(6 * 48, dtype=np.uint8).reshape(6, 4, 4, 3) | 1
    g.create_group("meta").create_array("episode_ends", shape=(2,), dtype="i8")[:] = [3, 6]
    assert EpisodeStore.open(path).verify() == {"chunks": 3 + 1, "arrays": 2}
    path.joinpath("data", "wrist", *chunk).unlink()
    name = "/".join(chunk)
    assert f"data/wrist chunk {name} (rows 2-3, episodes 0-1) is missing" in open_error(path)


# ---------------------------------------------------------------- the command line


@pytest.fixture(scope="module")
def collected(tmp_path_factory) -> Path:
    from tacimag.data.collect import collect

    path = tmp_path_factory.mktemp("collected") / "pih.zarr"
    collect("pih", 2, str(path), seed=0)
    return path


def run_cli(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_cli_info_verify_on_an_intact_store(collected, capsys):
    code, out, err = run_cli(capsys, "info", str(collected))
    assert code == 0 and "sizes and CRC-32 recorded" in out and "verified" not in out
    code, out, err = run_cli(capsys, "info", str(collected), "--verify")
    store = EpisodeStore.open(collected)
    n_chunks = sum(math.ceil(store.n_steps / store.get(k).chunks[0]) for k in store.keys())
    assert code == 0
    assert (
        out.splitlines()[-1] == f"verified: {n_chunks + 1} chunks of {len(store.keys()) + 1} arrays"
    )
    code, out, err = run_cli(capsys, "info", str(collected), "--verify", "--json")
    assert code == 0
    assert json.loads(out)["verified"] == {"chunks": n_chunks + 1, "arrays": len(store.keys()) + 1}


def _damaged_copy(collected: Path, tmp_path: Path, damage) -> Path:
    import shutil

    path = tmp_path / "pih.zarr"
    shutil.copytree(collected, path)
    damage(path)
    return path


def one_error_line(code: int, out: str, err: str) -> str:
    assert code == 2 and out == ""
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("tacimag: error: "), err
    return lines[0]


@pytest.mark.parametrize("verify", [False, True])
def test_cli_info_refuses_a_deleted_chunk(collected, tmp_path, capsys, verify):
    path = _damaged_copy(
        collected, tmp_path, lambda p: (p / "data" / "rgb_wrist" / "30.0.0.0").unlink()
    )
    before = tree_bytes(path)
    line = one_error_line(*run_cli(capsys, "info", str(path), *(["--verify"] * verify)))
    n0 = int(EpisodeStore.open(collected).episode_ends[0])
    ep = 0 if 30 < n0 else 1
    assert f"data/rgb_wrist chunk 30.0.0.0 (row 30, episode {ep}) is missing" in line
    assert tree_bytes(path) == before


def test_cli_info_verify_refuses_a_flipped_byte(collected, tmp_path, capsys):
    path = _damaged_copy(
        collected, tmp_path, lambda p: flip_byte(p / "data" / "tactile_rgb" / "3.0.0.0")
    )
    before = tree_bytes(path)
    code, out, err = run_cli(capsys, "info", str(path))
    assert code == 0  # same size: the listing check cannot see it
    line = one_error_line(*run_cli(capsys, "info", str(path), "--verify"))
    assert "data/tactile_rgb chunk 3.0.0.0 (row 3, episode 0)" in line
    assert tree_bytes(path) == before


def test_cli_info_refuses_a_truncated_chunk(collected, tmp_path, capsys):
    path = _damaged_copy(
        collected, tmp_path, lambda p: truncate(p / "data" / "rgb_front" / "1.0.0.0")
    )
    before = tree_bytes(path)
    line = one_error_line(*run_cli(capsys, "info", str(path)))
    assert "data/rgb_front chunk 1.0.0.0 (row 1, episode 0) has" in line
    assert tree_bytes(path) == before
