"""Fuzzing the readers: seeded random truncations and byte flips of the files of
an episode store, of an imagination model folder and of an ``eval.json``.

Every case must end in one of two ways: the reader returns data equal to the
original, or it refuses with one of the project's error types (DatasetError,
CheckpointError, ValueError) and a one-line message. Any other exception, a
hang (per-case timeout) or different data returned without complaint fails.
The tests named ``..._never_read_silently`` / ``..._never_loaded_silently`` were
strict xfails while their format had no integrity check; each now passes
because of one (chunk CRC-32 on every read, sealed store attributes, sealed
config.json, sha256 of the tensors, eval.json cross-checks and seal).
"""

from __future__ import annotations

import json
import signal
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

from tacimag.checksum import sealed
from tacimag.data import EpisodeStore
from tacimag.data.collect import collect
from tacimag.data.store import DatasetError
from tacimag.evaluation.report import read_study
from tacimag.evaluation.rollout import wilson_interval
from tacimag.imagination.config import ImaginationConfig
from tacimag.imagination.pretrained import load_pretrained
from tacimag.imagination.train import train_imagination
from tacimag.models.checkpoint import write_json
from tacimag.models.errors import CheckpointError

REFUSALS = (DatasetError, CheckpointError, ValueError)
CASE_TIMEOUT_S = 5.0
TINY_IMAGINATION = dict(block_channels=(8, 16), steps=4, batch_size=4, val_every=4,
                        checkpoint_every=4, warmup_steps=1)


class CaseTimeout(BaseException):
    """Raised by the per-case alarm; a BaseException so a reader cannot swallow it."""


@contextmanager
def time_limit(seconds: float):
    def on_alarm(signum, frame):
        raise CaseTimeout()

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


DIGITS, LETTERS = b"0123456789", b"abcdefghijklmnopqrstuvwxyz"


def mutations(original: bytes, rng: np.random.Generator,
              text: bool = False) -> tuple[str, bytes]:
    """A seeded truncation or 1-3 byte flips of ``original``; for a JSON file also
    a digit or a lower-case letter replaced by another (still valid JSON, mostly)."""
    n = len(original)
    spots = [i for i, b in enumerate(original) if b in DIGITS or b in LETTERS] if text else []
    if spots and rng.random() < 0.4:
        data = bytearray(original)
        i = spots[int(rng.integers(0, len(spots)))]
        pool = DIGITS if data[i] in DIGITS else LETTERS
        data[i] = pool[(pool.index(data[i]) + int(rng.integers(1, len(pool)))) % len(pool)]
        return f"replace {chr(original[i])!r} at {i} by {chr(data[i])!r}", bytes(data)
    if rng.random() < 0.4:
        cut = int(rng.integers(0, n))
        return f"truncate to {cut}/{n}", original[:cut]
    data = bytearray(original)
    where = sorted(int(i) for i in rng.choice(n, size=min(n, int(rng.integers(1, 4))),
                                              replace=False))
    for i in where:
        data[i] ^= int(rng.integers(1, 256))
    return f"flip bytes {where}/{n}", bytes(data)


def run_case(read, same, path: Path, mutated: bytes, what: str) -> tuple[str, str]:
    """Write ``mutated`` over ``path``, read, restore. Returns (outcome, detail):
    outcome is equal, refused, wrong, crash or hang."""
    original = path.read_bytes()
    path.write_bytes(mutated)
    try:
        with time_limit(CASE_TIMEOUT_S):
            value = read()
    except CaseTimeout:
        return "hang", what
    except REFUSALS as exc:
        message = str(exc)
        if not message.strip() or "\n" in message.strip():
            return "crash", f"{what}: unclear message {message!r}"
        return "refused", f"{what}: {type(exc).__name__}: {message[:120]}"
    except Exception as exc:  # noqa: BLE001 - any other type is the bug looked for
        return "crash", f"{what}: {type(exc).__name__}: {exc}"
    finally:
        path.write_bytes(original)
    return ("equal" if same(value) else "wrong"), what


def fuzz(files: list[Path], root: Path, read, same, n_cases: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    out: dict[str, list[str]] = {"equal": [], "refused": [], "wrong": [], "crash": [],
                                 "hang": []}
    for _ in range(n_cases):
        path = files[int(rng.integers(0, len(files)))]
        text = path.suffix == ".json" or path.name.startswith(".")
        how, mutated = mutations(path.read_bytes(), rng, text)
        outcome, detail = run_case(read, same, path, mutated,
                                   f"{path.relative_to(root)}: {how}")
        out[outcome].append(detail)
    return out


def assert_no_crash_or_hang(result: dict) -> None:
    assert not result["crash"], "\n".join(result["crash"])
    assert not result["hang"], "\n".join(result["hang"])
    assert result["refused"], "no case was refused: the fuzzing does not reach the checks"


# --- the episode store ------------------------------------------------------


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("fuzz") / "pih.zarr"
    collect("pih", 2, str(path), seed=0)
    return path, read_store(path)


def read_store(path, verify=False):
    store = EpisodeStore.open(path)
    if verify:
        store.verify()
    return {"attrs": json.loads(json.dumps(store.attrs)), "keys": store.keys(),
            "episodes": [store.episode(i) for i in range(len(store))]}


def same_episodes(a, b) -> bool:
    if a["keys"] != b["keys"] or len(a["episodes"]) != len(b["episodes"]):
        return False
    for ea, eb in zip(a["episodes"], b["episodes"]):
        for key in a["keys"]:
            x, y = ea[key], eb[key]
            if x.dtype != y.dtype or x.shape != y.shape or not np.array_equal(x, y):
                return False
    return True


def same_store(a, b) -> bool:
    return a["attrs"] == b["attrs"] and same_episodes(a, b)


def store_files(path: Path, chunks: bool) -> list[Path]:
    """Metadata files (.zattrs, .zarray, .zgroup) or chunk files of the store."""
    return sorted(p for p in path.rglob("*") if p.is_file()
                  and p.name.startswith(".") != chunks)


@pytest.fixture(scope="module")
def store_metadata_fuzz(store):
    path, original = store
    return fuzz(store_files(path, chunks=False), path, lambda: read_store(path),
                lambda value: same_store(value, original), n_cases=100, seed=1)


@pytest.fixture(scope="module")
def store_chunk_fuzz(store):
    path, original = store
    return fuzz(store_files(path, chunks=True), path, lambda: read_store(path),
                lambda value: same_store(value, original), n_cases=60, seed=2)


def test_store_metadata_damage_never_crashes_or_hangs(store_metadata_fuzz):
    assert_no_crash_or_hang(store_metadata_fuzz)


def test_store_metadata_damage_never_changes_the_arrays(store, store_metadata_fuzz):
    # not even the attrs: they are sealed (next test)
    path, original = store
    assert not store_metadata_fuzz["wrong"], "\n".join(store_metadata_fuzz["wrong"])
    # and an edited data/<key>/.zarray never yields other arrays without complaint
    rng = np.random.default_rng(8)
    for zarray in sorted(path.glob("data/*/.zarray")):
        for _ in range(4):
            how, mutated = mutations(zarray.read_bytes(), rng, text=True)
            outcome, detail = run_case(lambda: read_store(path),
                                       lambda value: same_episodes(value, original),
                                       zarray, mutated, f"{zarray.relative_to(path)}: {how}")
            assert outcome in ("equal", "refused"), detail


def test_store_attrs_damage_is_never_read_silently(store):
    # the root attributes are sealed (tacimag_attrs_sha256), checked at open
    path, original = store
    zattrs = path / ".zattrs"
    mutated = zattrs.read_bytes().replace(b'"camera": "wrist"', b'"camera": "wrost"')
    assert mutated != zattrs.read_bytes()
    outcome, detail = run_case(lambda: read_store(path),
                               lambda value: same_store(value, original), zattrs, mutated,
                               ".zattrs: camera wrist -> wrost")
    assert outcome in ("equal", "refused"), detail


def test_store_chunk_damage_never_crashes_or_hangs(store_chunk_fuzz):
    assert_no_crash_or_hang(store_chunk_fuzz)


def test_store_chunk_damage_is_never_read_silently(store_chunk_fuzz):
    # every read compares each chunk it decodes with the recorded crc32 (9 of these 60
    # cases decode to other values and were returned silently before)
    assert not store_chunk_fuzz["wrong"], "\n".join(store_chunk_fuzz["wrong"])


def test_store_chunk_damage_is_caught_by_verify(store):
    # the same 60 cases, read after verify(): the chunk record does catch them
    path, original = store
    result = fuzz(store_files(path, chunks=True), path, lambda: read_store(path, verify=True),
                  lambda value: same_store(value, original), n_cases=60, seed=2)
    assert_no_crash_or_hang(result)
    assert not result["wrong"], "\n".join(result["wrong"])


# --- an imagination model ---------------------------------------------------


@pytest.fixture(scope="module")
def model_folder(store, tmp_path_factory):
    path, _ = store
    out = tmp_path_factory.mktemp("fuzz-model") / "imag"
    folder = Path(train_imagination(str(path), str(out),
                                    ImaginationConfig.quick("tacff", **TINY_IMAGINATION),
                                    progress=False))
    model = load_pretrained(folder)
    return folder, model_state(model)


def model_state(model):
    return {"config": model.config.to_dict(), "spec": model.spec.to_dict(),
            "tensors": {k: v.clone() for k, v in model.state_dict().items()}}


def same_model(a, b) -> bool:
    if a["config"] != b["config"] or a["spec"] != b["spec"]:
        return False
    if set(a["tensors"]) != set(b["tensors"]):
        return False
    return all(a["tensors"][k].dtype == b["tensors"][k].dtype
               and a["tensors"][k].shape == b["tensors"][k].shape
               and torch.equal(a["tensors"][k], b["tensors"][k]) for k in a["tensors"])


def load_case(folder, original, path, mutated, what):
    return run_case(lambda: model_state(load_pretrained(folder)),
                    lambda value: same_model(value, original), path, mutated, what)


def fuzz_model(folder, original, name, n_cases, seed):
    return fuzz([folder / name], folder, lambda: model_state(load_pretrained(folder)),
                lambda value: same_model(value, original), n_cases=n_cases, seed=seed)


def test_model_config_damage_never_crashes_or_hangs(model_folder):
    folder, original = model_folder
    assert_no_crash_or_hang(fuzz_model(folder, original, "config.json", 40, seed=3))


def test_model_config_structure_damage_is_refused(model_folder):
    # a renamed or retyped configuration field is refused, never loaded
    folder, original = model_folder
    path = folder / "config.json"
    text = path.read_text()
    edits = [('"kind"', '"kinf"'), ('"format_version"', '"format_versiom"'),
             ('"config"', '"confih"'), ('"spec"', '"spek"'), ('"modality"', '"modalitz"'),
             ('"tacff"', '"tacfg"'), ('"block_channels"', '"block_channelz"'),
             ('"state_max"', '"state_maz"'), ('"tactile_scale"', '"tactile_scald"')]
    for old, new in edits:
        assert old in text, old
        outcome, detail = load_case(folder, original, path, text.replace(old, new, 1).encode(),
                                    f"{old} -> {new}")
        assert outcome == "refused", detail


def test_model_config_digit_edit_is_never_loaded_silently(model_folder):
    # config.json is sealed (json_sha256), checked by load_pretrained
    folder, original = model_folder
    path = folder / "config.json"
    meta = json.loads(path.read_text())
    meta["spec"]["tactile_scale"][0] *= 2
    outcome, detail = load_case(folder, original, path, json.dumps(meta).encode(),
                                "spec.tactile_scale[0] doubled")
    assert outcome in ("equal", "refused"), detail


def test_model_weights_damage_never_crashes_or_hangs(model_folder):
    folder, original = model_folder
    assert_no_crash_or_hang(fuzz_model(folder, original, "model.safetensors", 40, seed=4))


def test_truncated_model_weights_are_refused(model_folder):
    folder, original = model_folder
    path = folder / "model.safetensors"
    data = path.read_bytes()
    rng = np.random.default_rng(5)
    for cut in [0, 7, 8, len(data) - 1, *rng.integers(9, len(data) - 1, 20)]:
        outcome, detail = load_case(folder, original, path, data[: int(cut)],
                                    f"truncate to {cut}")
        assert outcome == "refused", detail


def test_model_header_damage_is_refused_or_harmless(model_folder):
    # the safetensors header (8-byte length + JSON) names every tensor's dtype,
    # shape and offsets: damage there must not load different weights
    folder, original = model_folder
    path = folder / "model.safetensors"
    data = path.read_bytes()
    header_end = 8 + int.from_bytes(data[:8], "little")
    rng = np.random.default_rng(6)
    for _ in range(30):
        i = int(rng.integers(0, header_end))
        mutated = bytearray(data)
        mutated[i] ^= int(rng.integers(1, 256))
        outcome, detail = load_case(folder, original, path, bytes(mutated),
                                    f"flip byte {i} of the header")
        assert outcome in ("equal", "refused"), detail


def test_model_weights_flip_is_never_loaded_silently(model_folder):
    # the safetensors header records the sha256 of the tensors, checked by read_tensors
    folder, original = model_folder
    path = folder / "model.safetensors"
    data = bytearray(path.read_bytes())
    data[len(data) - 2] ^= 0x40  # inside the last tensor's data
    outcome, detail = load_case(folder, original, path, bytes(data),
                                "flip a byte in the tensor data")
    assert outcome in ("equal", "refused"), detail


def test_model_checksum_records_damage_is_refused(model_folder):
    # neither record can be damaged into "an old file without one"
    folder, original = model_folder
    weights, config = folder / "model.safetensors", folder / "config.json"
    header_end = 8 + int.from_bytes(weights.read_bytes()[:8], "little")
    header = weights.read_bytes()[:header_end]
    recorded = json.loads(header[8:])["__metadata__"]["tacimag_sha256"].encode()
    cases = [(weights, b"__metadata__", b"__metadatb__"),
             (weights, b"tacimag_sha256", b"tacimag_sha257"),
             (weights, recorded, recorded[:-1] + (b"0" if recorded[-1:] != b"0" else b"1")),
             (config, b'"json_sha256"', b'"json_sha257"'),
             (config, b'"format_version": 2', b'"format_version": 1')]
    for path, old, new in cases:
        data = path.read_bytes()
        assert data.count(old) == 1, old
        outcome, detail = load_case(folder, original, path, data.replace(old, new),
                                    f"{path.name}: {old!r} -> {new!r}")
        assert outcome == "refused", detail


# --- eval.json through read_study -------------------------------------------


EVAL = {
    "run": "/runs/pih/ff_imag/seed0", "task": "pih", "tactile": "ff_imag",
    "checkpoints": ["step_000300", "step_000400"], "inits": 3,
    "init_seeds": [100000, 100001, 100002], "n_rollouts": 6, "successes": 4,
    "success_rate": 0.6666666666666666, "wilson95": list(wilson_interval(4, 6)),
    "per_checkpoint": {"step_000300": 0.6666666666666666, "step_000400": 0.6666666666666666},
    "milestones": {}, "per_checkpoint_milestones": {"step_000300": {}, "step_000400": {}},
    "rollouts": [{"init_seed": 100000 + i % 3, "success": i % 3 != 2, "steps": 40 + i,
                  "milestones": {}, "checkpoint": f"step_000{300 + 100 * (i // 3)}"}
                 for i in range(6)],
    "videos": [], "duration_s": 12.5,
}


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz-study") / "study"
    write_json({"tasks": ["pih"], "tactile": ["ff_imag"], "seeds": [0]}, root / "study.json")
    write_json(EVAL, root / "pih" / "ff_imag" / "seed0" / "eval.json")
    return root, read_cell(root)


def read_cell(root):
    study = read_study(root)
    cell = study.cells.get(("pih", "ff_imag"))
    if cell is None:
        # read_study's way of refusing: the cell is left out, with a warning
        if not any("eval.json" in w for w in study.warnings):
            raise AssertionError(f"eval.json left out without a warning: {study.warnings}")
        raise ValueError("; ".join(study.warnings))
    return [asdict(s) for s in cell.seeds]


def test_eval_json_damage_never_crashes_or_hangs(study):
    root, original = study
    path = root / "pih" / "ff_imag" / "seed0" / "eval.json"
    result = fuzz([path], root, lambda: read_cell(root), lambda value: value == original,
                  n_cases=60, seed=7)
    assert_no_crash_or_hang(result)


def test_truncated_eval_json_is_refused(study):
    root, original = study
    path = root / "pih" / "ff_imag" / "seed0" / "eval.json"
    data = path.read_bytes().rstrip()
    for cut in range(0, len(data) - 1, 7):
        outcome, detail = run_case(lambda: read_cell(root), lambda value: value == original,
                                   path, data[:cut], f"truncate to {cut}")
        assert outcome == "refused", detail


def test_eval_json_digit_flip_is_never_read_silently(study):
    # read_study checks success_rate against successes / n_rollouts (and every other
    # number that follows from the rollouts) and refuses unknown or missing keys
    root, original = study
    path = root / "pih" / "ff_imag" / "seed0" / "eval.json"
    text = path.read_text()
    i = text.index('"success_rate": 0.6') + len('"success_rate": 0.')
    cases = [(text[:i] + "9" + text[i + 1:], "success_rate 0.66... -> 0.96...")]
    for key in ("checkpoints", "duration_s"):
        cases.append((text.replace(f'"{key}"', f'"{key[:-1]}z"', 1), f"key {key} misspelt"))
    for mutated, what in cases:
        outcome, detail = run_case(lambda: read_cell(root), lambda value: value == original,
                                   path, mutated.encode(), what)
        assert outcome in ("equal", "refused"), detail


def test_sealed_eval_json_damage_is_never_read_silently(tmp_path):
    # as tacimag evaluate writes it now: sealed, so no edited number reads either
    root = tmp_path / "study"
    write_json({"tasks": ["pih"], "tactile": ["ff_imag"], "seeds": [0]}, root / "study.json")
    path = root / "pih" / "ff_imag" / "seed0" / "eval.json"
    write_json(sealed(EVAL), path)
    original = read_cell(root)
    # duration_s follows from nothing else in the file: only the seal tells
    text = path.read_text()
    assert text.count('"duration_s": 12.5') == 1
    outcome, detail = run_case(lambda: read_cell(root), lambda value: value == original, path,
                               text.replace('"duration_s": 12.5', '"duration_s": 13.5').encode(),
                               "duration_s 12.5 -> 13.5")
    assert outcome == "refused", detail
    result = fuzz([path], root, lambda: read_cell(root), lambda value: value == original,
                  n_cases=60, seed=9)
    assert_no_crash_or_hang(result)
    assert not result["wrong"], "\n".join(result["wrong"])


def test_fuzzing_restores_the_files(store, model_folder, study):
    # every case above wrote the original bytes back: the originals still read equal
    path, original = store
    assert same_store(read_store(path), original)
    folder, model = model_folder
    assert same_model(model_state(load_pretrained(folder)), model)
    root, cell = study
    assert read_cell(root) == cell
