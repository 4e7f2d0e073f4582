"""Episode store: visuotactile demonstrations in a zarr (format 2) replay buffer.

Layout
------
The layout is the one Diffusion Policy's ``ReplayBuffer`` uses, so its zarr-2 tools can
read a tacimag store unchanged::

    <path>/
      .zgroup, .zattrs          root group; .zattrs holds the store attributes (below)
      data/<key>                every step of every episode, concatenated along axis 0
      meta/episode_ends         int64, cumulative episode lengths: episode i is rows
                                episode_ends[i-1]:episode_ends[i] (from 0 for i = 0)

Per-step keys are channel-last, e.g. ``rgb_wrist``/``rgb_front``/``tactile_rgb`` (HxWx3 uint8),
``tactile_ff`` (HxWx3 float32 newtons, 10x14x3 for the default sensor), ``ee_pos`` (3 float32),
``ee_quat`` (4 float32, wxyz), ``gripper`` (1 float32), ``action`` (6 or 7 float32). A store may
hold any subset of them plus other keys. The known keys are checked against ``KNOWN_KEYS``
when the first episode is written. Image-like keys (uint8 with two or more per-step dimensions)
get chunks of one frame; other keys get chunks of up to 1024 rows (at most about 2 MiB each).
Everything is compressed with Blosc zstd, bit-shuffled.

Root attributes (``store.attrs``)
---------------------------------
* the free dict passed to ``EpisodeStore.create`` (``task`` is required, a str; ``sensor``,
  etc. are up to the writer; values must be JSON-serialisable, numpy values are converted);
* ``tacimag_schema``: int, ``SCHEMA_VERSION``;
* ``tacimag_commit``: ``{"episodes": n, "steps": N, "ends_crc32": C}``, the commit record
  (see below); C is the CRC-32 of ``episode_ends[:n]`` as stored (little-endian int64),
  checked at open;
* ``episodes_meta``: one dict per committed episode, the ``meta`` given to ``add_episode``;
* ``seeds`` and ``episode_success``: one entry per committed episode, copied from
  ``meta["seed"]`` and ``meta["success"]`` (``None`` where an episode did not give one);
* ``tacimag_chunks``: the chunk record (see "Completeness" below);
* ``tacimag_attrs_sha256``: the seal, the sha256 of the canonical JSON of all the other
  root attributes (``tacimag.checksum``). ``open`` refuses a store whose attributes do not
  match it, so an edited value (a camera name, a seed, the chunk record) is never read.
  It is not part of ``store.attrs``.

Schema 1 stores (written before the seal and ``ends_crc32``) open unchecked on those two
points, silently: their chunk record is still checked. The first write of its attributes
after ``create(..., mode="append")`` (a new attribute, or the next episode's commit)
rewrites them as schema 2, sealed. A schema 2 store without a seal is refused, so damage
cannot pass it off as an old store.

Completeness
------------
A deleted chunk file reads back as zarr's fill value (zeros), so a store must know which
chunk files it needs. Each commit records, for every ``data/<key>``, one entry per chunk
along axis 0 (tacimag arrays are chunked along axis 0 only)::

    "tacimag_chunks": {"version": 1, "arrays": {key: {"rows": R, "sizes": B64, "crc32": B64}}}

``sizes`` and ``crc32`` are base64 strings of little-endian uint32, one per chunk of the
committed rows (ceil(steps / R) of them): the chunk file's size in bytes (0: no file, because
zarr does not write a chunk that is all fill value), and the CRC-32 of the chunk's
*decoded* committed rows (C order, the array's dtype). The record is part of the root
``.zattrs`` and so is written in the same atomic replace as the commit record.

``open`` (and ``create(..., mode="append")``) lists each array's folder (``os.scandir``,
one ``stat`` per chunk, no data read) and raises DatasetError, naming the array, the chunk
and its episodes, when a recorded chunk file is missing or its size differs. The last
chunk of an array, when it is only partly filled with committed rows, is checked for
presence only: a killed writer may have rewritten it with uncommitted rows. Stores without
a record (written before it existed, or by other tools) get a listing-only check that every
chunk the array's shape and chunk grid call for exists; note that zarr 3 skips all-fill
chunks, so such a store with an all-zero chunk is refused too. ``verify()`` (``tacimag info
--verify``) decodes every chunk of the committed rows and compares it with the recorded
CRC-32 where there is one. Appending to a store without a record first builds one from
the data on disk (read once).

Every read (``episode``, ``get(key)[...]``, ``verify``) goes through one reader that decodes
whole chunks and compares each with its recorded CRC-32 before any of its rows is returned,
so a damaged chunk that still decodes (Blosc copies an incompressible block as is) is
refused with a DatasetError naming the array, the chunk and its episodes, never returned.
The CRC is of the decoded rows, not of the file's bytes: the last, partly filled chunk is
rewritten by each append, and a reader running beside a writer must still check the rows
it has. The check costs one zlib.crc32 pass over the decoded chunks (GB/s), no second read
of the files; a chunk's size is checked at open only (a changed file that still decodes
to the recorded rows is harmless, one that does not fails the CRC).

Atomic commit
-------------
A process killed at any moment in ``add_episode`` must leave every finished episode readable
and no partial episode visible. zarr's LocalStore writes each file to ``<name>.<uuid>.partial``
and ``os.replace``-s it into place, so a single file is never torn. A zarr operation that
touches several files (a resize rewrites ``.zarray`` and ``.zattrs``, a write touches one
file per chunk) can still be cut between files. ``add_episode`` therefore writes in this
order:

1. the data rows: each ``data/<key>`` is resized to N + T and rows N:N+T are written;
2. ``meta/episode_ends``: the chunk holding the new entry is written first, past the array's
   shape, so nothing can see it. Then ``.zarray`` is grown by one entry. That is a single
   atomic file replace, and it commits the episode for tools that know only the replay-buffer
   layout (Diffusion Policy). zarr's own ``resize`` followed by a write would leave a
   trailing 0 if killed in between; see ``_write_index``;
3. the root ``.zattrs``, holding the new ``tacimag_commit`` record and the episode's meta.
   This is again one atomic file replace. **This write is the commit for tacimag readers.**

Readers of a tacimag store trust the commit record: ``len(store)`` is
``tacimag_commit["episodes"]``, only ``episode_ends[:n]`` is used, and only data rows below
``episode_ends[n-1]`` are visible. Anything a killed writer left beyond that is ignored by
``open``: longer data arrays, an extra ``episode_ends`` entry written in the instant between
steps 2 and 3, or ``*.partial`` files. ``create(..., mode="append")`` and ``repair`` remove
all of it. The next ``add_episode`` of a writer also drops stale rows and index entries
before it writes anything new.

Why committed data survive: step 1 only appends rows. A chunk file shared between the old
and new rows is replaced whole, atomically, by a version holding the same committed rows.
Truncation only drops chunk files that lie wholly past the committed rows (zarr's shrinking
``resize``). Every chunk row the growing arrays expose is then written before the commit.
The commit files (``episode_ends/.zarray``, root ``.zattrs``) are each replaced in one
rename, so a reader sees either the old or the new state, never a mixture.
Stores from other tools (no tacimag attrs) have no commit record. For them ``episode_ends``
is the commit and extra data rows are ignored the same way.

The guarantee covers the process being killed (SIGKILL, crash, exception). zarr does not
fsync, so after a power loss or OS crash the file system decides what survived.
A single writer per store is assumed; readers may run alongside it.

Determinism: the same inputs give byte-identical files (no timestamps, fixed codec settings).
"""

from __future__ import annotations

import base64
import copy
import functools
import itertools
import json
import math
import os
import re
import shutil
import uuid
import zlib
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any, NoReturn

import numcodecs
import numpy as np
import zarr
from zarr.storage import LocalStore

from tacimag.checksum import seal_problem, sealed
from tacimag.testing_hooks import kill_point

__all__ = ["DatasetError", "EpisodeStore", "LazyArray", "KNOWN_KEYS", "SCHEMA_VERSION"]

# 2: the root attributes are sealed (``tacimag_attrs_sha256``) and the commit record holds
# the CRC-32 of meta/episode_ends. Schema 1 stores (written before) are read unchecked.
SCHEMA_VERSION = 2

# Attribute names that the store manages itself; a writer's attrs may not set them
# (``tacimag_schema`` may be given if it equals SCHEMA_VERSION).
_SCHEMA_ATTR = "tacimag_schema"
_COMMIT_ATTR = "tacimag_commit"
_EPISODES_META_ATTR = "episodes_meta"
_SEEDS_ATTR = "seeds"
_SUCCESS_ATTR = "episode_success"
_CHUNKS_ATTR = "tacimag_chunks"
_ATTRS_SHA_ATTR = "tacimag_attrs_sha256"
_MANAGED_ATTRS = (
    _SCHEMA_ATTR,
    _COMMIT_ATTR,
    _EPISODES_META_ATTR,
    _SEEDS_ATTR,
    _SUCCESS_ATTR,
    _CHUNKS_ATTR,
    _ATTRS_SHA_ATTR,
)
_CHUNKS_VERSION = 1
# verify() reads this many bytes of decoded data at a time (a whole number of chunks)
_VERIFY_SLAB_BYTES = 64 << 20

_MODES = ("x", "overwrite", "append")
_KEY_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
# zarr's LocalStore writes <file>.<uuid4 hex>.partial and then renames it into place.
_PARTIAL_RE = re.compile(r"\.[0-9a-f]{32}\.partial$")

_VECTOR_CHUNK_ROWS = 1024
_VECTOR_CHUNK_BYTES = 2 << 20
_EPISODE_ENDS_CHUNK = 1024


def _compressor() -> numcodecs.Blosc:
    return numcodecs.Blosc(cname="zstd", clevel=3, shuffle=numcodecs.Blosc.BITSHUFFLE)


# Known per-step keys: name -> (dtype, allowed per-step shapes or a check, description).
def _image_shape(shape: tuple[int, ...]) -> bool:
    return len(shape) == 3 and shape[2] == 3 and shape[0] > 0 and shape[1] > 0


KNOWN_KEYS: dict[str, tuple[np.dtype, Any, str]] = {
    "rgb_wrist": (np.dtype(np.uint8), _image_shape, "HxWx3 uint8"),
    "rgb_front": (np.dtype(np.uint8), _image_shape, "HxWx3 uint8"),
    "tactile_rgb": (np.dtype(np.uint8), _image_shape, "HxWx3 uint8"),
    "tactile_ff": (np.dtype(np.float32), _image_shape, "HxWx3 float32 (10x14x3 by default)"),
    "ee_pos": (np.dtype(np.float32), {(3,)}, "(3,) float32"),
    "ee_quat": (np.dtype(np.float32), {(4,)}, "(4,) float32 wxyz"),
    "ee_target_pos": (np.dtype(np.float32), {(3,)}, "(3,) float32 metres"),
    "gripper": (np.dtype(np.float32), {(1,)}, "(1,) float32"),
    "action": (np.dtype(np.float32), {(6,), (7,)}, "(6,) or (7,) float32"),
}


def _known_key_problem(key: str, trailing: tuple[int, ...], dtype: np.dtype) -> str | None:
    spec = KNOWN_KEYS.get(key)
    if spec is None and key.startswith("rgb_"):
        spec = KNOWN_KEYS["rgb_wrist"]
    if spec is None:
        return None
    want_dtype, shapes, desc = spec
    ok_shape = shapes(trailing) if callable(shapes) else trailing in shapes
    if dtype != want_dtype or not ok_shape:
        return f"key {key!r} must be {desc} per step, got {trailing} {dtype}"
    return None


class DatasetError(Exception):
    """A dataset cannot be opened, created or written. ``str()`` is one line: path and problem."""

    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        self.path = os.fspath(path)
        self.problem = " ".join(str(problem).split())
        super().__init__(f"{self.path}: {self.problem}")


def _to_json(value: Any, what: str, path: str) -> Any:
    """Return ``value`` as plain JSON types (numpy scalars/arrays, tuples converted)."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, float)):
        return value
    if isinstance(value, np.generic):
        return _to_json(value.item(), what, path)
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "biuf":
            raise DatasetError(path, f"{what}: numpy array of dtype {value.dtype} is not JSON")
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return [_to_json(v, what, path) for v in value]
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise DatasetError(path, f"{what}: key {k!r} is not a str")
            out[k] = _to_json(v, f"{what}[{k!r}]", path)
        return out
    raise DatasetError(path, f"{what}: a {type(value).__name__} cannot be stored as JSON")


def _json_equal(a: Any, b: Any) -> bool:
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def _as_written(attrs: Mapping[str, Any]) -> dict[str, Any]:
    """Root attributes as this tacimag writes them: its schema (a store written by an older
    one is upgraded by its first write) and, over everything else, the seal."""
    return sealed({**copy.deepcopy(dict(attrs)), _SCHEMA_ATTR: SCHEMA_VERSION}, _ATTRS_SHA_ATTR)


def _ends_crc32(ends: np.ndarray) -> int:
    """CRC-32 of episode ends as meta/episode_ends stores them (little-endian int64)."""
    return zlib.crc32(np.ascontiguousarray(ends, dtype="<i8"))


def _read_root_attrs_file(path: Path) -> dict | None:
    """The root ``.zattrs`` of a zarr-2 store as a dict, or None if absent/unreadable."""
    try:
        with open(path / ".zattrs", encoding="utf-8") as f:
            attrs = json.load(f)
    except (OSError, ValueError):
        return None
    return attrs if isinstance(attrs, dict) else None


def _is_empty_dir(path: str | Path) -> bool:
    with os.scandir(path) as entries:
        return next(entries, None) is None


def _is_tacimag_dir(path: Path, *, follow_symlink: bool = False) -> bool:
    if (path.is_symlink() and not follow_symlink) or not path.is_dir():
        return False
    attrs = _read_root_attrs_file(path)
    return attrs is not None and isinstance(attrs.get(_SCHEMA_ATTR), int)


def _remove_tacimag_store(path: Path) -> None:
    """Delete a tacimag store, its root ``.zattrs`` last.

    If the deletion is cut short, the path still reads as a tacimag store, so
    "overwrite" can be retried.
    """
    with os.scandir(path) as entries:
        names = sorted(e.name for e in entries)
    for name in names:
        if name in (".zattrs", ".zgroup"):
            continue
        child = path / name
        if child.is_dir() and not child.is_symlink():
            shutil.rmtree(child)
        else:
            child.unlink()
    (path / ".zgroup").unlink(missing_ok=True)
    (path / ".zattrs").unlink(missing_ok=True)
    path.rmdir()


def _u4_to_b64(values: np.ndarray) -> str:
    return base64.b64encode(np.asarray(values, dtype="<u4").tobytes()).decode("ascii")


def _b64_to_u4(text: Any) -> np.ndarray:
    if not isinstance(text, str):
        raise ValueError(f"expected a base64 str, got {type(text).__name__}")
    raw = base64.b64decode(text.encode("ascii"), validate=True)
    if len(raw) % 4:
        raise ValueError("base64 data is not a whole number of uint32")
    return np.frombuffer(raw, dtype="<u4").astype(np.int64)


def _grid_shape(arr: zarr.Array) -> tuple[int, ...]:
    """The shape of one chunk file of ``arr`` (a shard where the array is sharded)."""
    shards = getattr(arr, "shards", None)
    return tuple(int(c) for c in (shards or arr.chunks))


def _row_chunk_names(arr: zarr.Array, rows: list[int]) -> list[str]:
    """Chunk keys of the chunks ``(c, 0, ..., 0)`` for ``c`` in ``rows``."""
    encode = arr.metadata.encode_chunk_key
    tail = (0,) * (len(arr.shape) - 1)
    suffix = encode((0, *tail))[1:]
    if encode((0, *tail)) == "0" + suffix and encode((12, *tail)) == "12" + suffix:
        return [f"{c}{suffix}" for c in rows]  # zarr 2 keys: "<c>.0.0.0"
    return [encode((c, *tail)) for c in rows]


def _array_dir(store_path: str, arr: zarr.Array) -> Path:
    return Path(store_path, *arr.path.split("/"))


def _list_chunk_files(folder: Path, nested: bool) -> dict[str, os.DirEntry]:
    """Chunk files under an array's folder by chunk key (metadata and *.partial left out).

    One ``os.scandir`` per folder; nothing is read or stat-ed. A missing folder lists empty.
    """
    out: dict[str, os.DirEntry] = {}
    todo = [("", os.fspath(folder))]
    while todo:
        prefix, d = todo.pop()
        try:
            with os.scandir(d) as entries:
                for e in entries:
                    name = e.name
                    if name.startswith(".") or name == "zarr.json" or _PARTIAL_RE.search(name):
                        continue
                    if e.is_dir(follow_symlinks=False):
                        if nested:
                            todo.append((f"{prefix}{name}/", e.path))
                    else:
                        out[prefix + name] = e
        except FileNotFoundError:
            continue
    return out


def _entry_size(entry: os.DirEntry | None) -> int:
    if entry is None:
        return -1
    try:
        return entry.stat().st_size
    except OSError:
        return -2


def _int_ranges(values: list[int]) -> str:
    """``[0, 1, 2, 5]`` -> ``"0-2, 5"``."""
    parts = []
    for _, group in itertools.groupby(enumerate(sorted(set(values))), lambda t: t[1] - t[0]):
        run = [v for _, v in group]
        parts.append(str(run[0]) if len(run) == 1 else f"{run[0]}-{run[-1]}")
    return ", ".join(parts)


def _short(e: BaseException, limit: int = 160) -> str:
    text = " ".join(f"{type(e).__name__}: {e}".split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


# reads whole chunk rows [c0, c1) of one array, decoded and checked: (c0, c1) -> rows
ChunkReader = Callable[[int, int], np.ndarray]


def _index_orthogonally(block: np.ndarray, index: tuple) -> np.ndarray:
    """One index per axis, applied in turn (zarr's orthogonal indexing): an int drops its
    axis, a slice or a 1-D int/bool array keeps it."""
    out, axis = block, 0
    for ix in index:
        out = out[(slice(None),) * axis + (ix,)]
        if not isinstance(ix, (int, np.integer)):
            axis += 1
    return out


class LazyArray:
    """Read-only view of one ``data/<key>`` array, limited to the committed rows.

    Indexing reads from disk and returns numpy arrays. Axis 0 accepts an int, a slice (any
    step) or a 1-D int/bool array. The other axes accept ints, slices and 1-D index arrays
    (applied orthogonally). The underlying zarr array (which may hold uncommitted rows) is
    ``.zarr_array``. Every read decodes whole chunks through the store, which compares each
    with its recorded CRC-32 before any of it is returned.
    """

    def __init__(self, array: zarr.Array, n_rows: int, key: str, path: str,
                 read_chunks: ChunkReader) -> None:
        self.zarr_array = array
        self.key = key
        self._n = int(n_rows)
        self._path = path
        self._read_chunks = read_chunks
        self._rows = _grid_shape(array)[0]

    @property
    def shape(self) -> tuple[int, ...]:
        return (self._n, *self.zarr_array.shape[1:])

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(self.zarr_array.dtype)

    @property
    def ndim(self) -> int:
        return len(self.zarr_array.shape)

    @property
    def chunks(self) -> tuple[int, ...]:
        return tuple(self.zarr_array.chunks)

    def __len__(self) -> int:
        return self._n

    def __repr__(self) -> str:
        return f"<LazyArray data/{self.key} shape={self.shape} dtype={self.dtype}>"

    def __array__(self, dtype: Any = None, copy: bool | None = None) -> np.ndarray:
        out = self[:]
        return out if dtype is None else out.astype(dtype)

    def _read(self, first: int | slice | np.ndarray, rest: tuple) -> np.ndarray:
        """``self[(first, *rest)]`` for a normalised axis-0 index (an int in range, a slice
        with step > 0 and bounds from ``slice.indices``, or an int64 array in range)."""
        r = self._rows
        if isinstance(first, slice):
            c0 = first.start // r
            c1 = -(-first.stop // r) if first.stop > first.start else c0
            block = self._read_chunks(c0, c1)
            local: Any = slice(first.start - c0 * r, first.stop - c0 * r, first.step)
        elif isinstance(first, int):
            c0 = first // r
            block = self._read_chunks(c0, c0 + 1)
            local = first - c0 * r
        else:
            # only the chunks holding the rows asked for, one read per run of neighbours
            chunks = np.unique(first // r)
            runs = np.split(chunks, np.flatnonzero(np.diff(chunks) > 1) + 1)
            parts = [self._read_chunks(int(run[0]), int(run[-1]) + 1) for run in runs if run.size]
            block = np.concatenate(parts) if parts else self._read_chunks(0, 0)
            # each chunk but the array's last contributes r rows, and the last comes last
            local = np.searchsorted(chunks, first // r) * r + first % r
        out = np.asarray(_index_orthogonally(block, (local, *rest)))
        # a few rows of a large chunk: do not keep the whole decoded chunk alive
        return out.copy() if out.base is not None and out.size < block.size else out

    def __getitem__(self, index: Any) -> np.ndarray:
        idx = index if isinstance(index, tuple) else (index,)
        if any(i is None for i in idx):
            raise TypeError("LazyArray does not support np.newaxis")
        n_ell = sum(1 for i in idx if i is Ellipsis)
        if n_ell > 1:
            raise IndexError("an index can only have a single ellipsis ('...')")
        if n_ell:
            pos = next(k for k, i in enumerate(idx) if i is Ellipsis)
            fill = (slice(None),) * (self.ndim - len(idx) + 1)
            idx = idx[:pos] + fill + idx[pos + 1 :]
        if not idx:
            idx = (slice(None),)
        first, rest = idx[0], tuple(idx[1:])
        n = self._n
        if isinstance(first, (int, np.integer)) and not isinstance(first, (bool, np.bool_)):
            i = int(first)
            if not -n <= i < n:
                raise IndexError(f"row {i} out of range for data/{self.key} with {n} rows")
            return self._read(i % n, rest)
        if isinstance(first, slice):
            start, stop, step = first.indices(n)
            if step > 0:
                return self._read(slice(start, stop, step), rest)
            rows = range(start, stop, step)
            if len(rows) == 0:
                return self._read(slice(0, 0, 1), rest)
            fwd = self._read(slice(rows[-1], rows[0] + 1, -step), rest)
            return fwd[::-1]
        sel = np.asarray(first)
        if sel.ndim != 1:
            raise IndexError("axis-0 index arrays must be 1-D")
        if sel.dtype == bool:
            if sel.shape[0] != n:
                raise IndexError(f"boolean index of length {sel.shape[0]} for {n} rows")
            sel = np.flatnonzero(sel)
        elif sel.dtype.kind not in "iu":
            raise IndexError(f"unsupported axis-0 index of dtype {sel.dtype}")
        sel = sel.astype(np.int64)
        if sel.size and (sel.min() < -n or sel.max() >= n):
            raise IndexError(f"row index out of range for data/{self.key} with {n} rows")
        sel = np.where(sel < 0, sel + n, sel)
        if sel.size == 0:
            return self._read(slice(0, 0, 1), rest)
        return self._read(sel, rest)


class EpisodeStore:
    """A replay-buffer zarr store of episodes. Build one with ``create`` or ``open``.

    Read API: ``len(store)`` (committed episodes), ``n_steps``, ``keys()``, ``episode_ends``,
    ``episode(i, keys=None)``, ``get(key)``, ``attrs``, ``info()``, ``is_tacimag``, ``path``.
    Write API (stores from ``create``): ``add_episode(steps, meta=None)``.
    ``verify()`` decodes every chunk and checks it against the chunk record.
    """

    def __init__(self, path: str, root: zarr.Group, *, writable: bool) -> None:
        # Private: use EpisodeStore.create / EpisodeStore.open.
        self._path = path
        self._root = root
        self._writable = writable
        self._attrs: dict[str, Any] = {}
        self._is_tacimag = False
        self._n_episodes = 0
        self._ends = np.zeros(0, dtype=np.int64)
        self._ends_array: zarr.Array | None = None
        self._meta_group: zarr.Group | None = None
        self._data_group: zarr.Group | None = None
        self._arrays: dict[str, zarr.Array] = {}
        # key -> {"rows": R, "sizes": int64 array, "crc32": int64 array}; None: no record
        self._chunk_record: dict[str, dict[str, Any]] | None = None

    # ------------------------------------------------------------------ opening

    @classmethod
    def open(cls, path: str | os.PathLike[str]) -> EpisodeStore:
        """Open a store read-only and validate it (DatasetError when it is not usable).

        Stores without tacimag attributes (plain Diffusion-Policy/ManiFeel replay buffers)
        open too, with ``is_tacimag`` False, provided they have ``meta/episode_ends`` and
        ``data/``. zarr format 2 and 3 stores are both read.
        """
        spath = os.fspath(path)
        root = cls._open_root(spath, read_only=True)
        store = cls(spath, root, writable=False)
        store._load(repairing=False)
        store._check_chunks()
        return store

    @classmethod
    def create(
        cls, path: str | os.PathLike[str], attrs: Mapping[str, Any], mode: str = "x"
    ) -> EpisodeStore:
        """Create (or continue) a tacimag store for writing (zarr format 2).

        ``mode``:
          * ``"x"``: create; DatasetError if anything exists at ``path``.
          * ``"overwrite"``: replace an existing *tacimag* store (or empty folder); any other
            file or folder at ``path`` is refused and left untouched.
          * ``"append"``: continue an existing tacimag store. Its ``task`` and schema must
            match, and every attribute given must equal the stored one (new attributes are
            added). Uncommitted rows a killed writer left are removed first. If nothing
            exists at ``path``, a new store is created.

        ``attrs`` is a free dict of JSON-serialisable store attributes and must hold
        ``task`` (a str). The managed names (``tacimag_commit``, ``episodes_meta``,
        ``seeds``, ``episode_success``) are refused.
        """
        if mode not in _MODES:
            raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
        spath = os.fspath(path)
        p = Path(spath)
        user_attrs = cls._check_user_attrs(spath, attrs)

        if os.path.lexists(p):
            if mode == "x":
                raise DatasetError(spath, "already exists (use mode='overwrite' or mode='append')")
            if mode == "append" and _is_tacimag_dir(p, follow_symlink=True):
                root = cls._open_root(spath, read_only=False)
                store = cls(spath, root, writable=True)
                store._load(repairing=True)
                store._check_chunks()
                store._check_compatible(user_attrs)
                store._repair()
                return store
            if p.is_symlink():
                raise DatasetError(spath, f"refusing to {mode}: path is a symlink")
            if p.is_dir() and _is_empty_dir(p):
                p.rmdir()  # an empty folder holds nothing to lose
            elif mode == "overwrite" and _is_tacimag_dir(p):
                _remove_tacimag_store(p)
            else:
                what = "folder" if p.is_dir() else "file"
                raise DatasetError(
                    spath, f"refusing to {mode}: existing {what} is not a tacimag store"
                )
        try:
            os.makedirs(p)
        except FileExistsError as e:
            raise DatasetError(spath, "already exists") from e
        except OSError as e:
            raise DatasetError(spath, f"cannot create store: {e.strerror or e}") from e

        full_attrs = {
            **user_attrs,
            _SCHEMA_ATTR: SCHEMA_VERSION,
            _COMMIT_ATTR: {"episodes": 0, "steps": 0, "ends_crc32": _ends_crc32(np.zeros(0))},
            _EPISODES_META_ATTR: [],
            _SEEDS_ATTR: [],
            _SUCCESS_ATTR: [],
            _CHUNKS_ATTR: {"version": _CHUNKS_VERSION, "arrays": {}},
        }
        # The root attributes go first: a store cut short while being created is still
        # recognisable as tacimag's, so "overwrite" and "append" can deal with it.
        root = zarr.open_group(
            store=LocalStore(p), mode="w-", zarr_format=2, attributes=_as_written(full_attrs)
        )
        kill_point("store.create")
        store = cls(spath, root, writable=True)
        store._attrs = copy.deepcopy(full_attrs)
        store._is_tacimag = True
        store._chunk_record = {}
        store._ensure_layout()
        return store

    @classmethod
    def repair(cls, path: str | os.PathLike[str]) -> int:
        """Remove what a killed writer left past the last commit. Returns the rows dropped.

        Afterwards every ``data/<key>`` has exactly ``episode_ends[-1]`` rows, which
        Diffusion Policy's ReplayBuffer requires. Only tacimag stores are repaired.
        """
        spath = os.fspath(path)
        if not _is_tacimag_dir(Path(spath), follow_symlink=True):
            raise DatasetError(spath, "cannot repair: not a tacimag store")
        store = cls(spath, cls._open_root(spath, read_only=False), writable=True)
        store._load(repairing=True)
        return store._repair()

    @staticmethod
    def _open_root(spath: str, *, read_only: bool) -> zarr.Group:
        p = Path(spath)
        if not os.path.lexists(p):
            raise DatasetError(spath, "no such file or directory")
        if not p.is_dir():
            raise DatasetError(spath, "not a zarr store (not a directory)")
        try:
            return zarr.open_group(
                store=LocalStore(p, read_only=read_only),
                mode="r" if read_only else "r+",
                zarr_format=None if read_only else 2,
                use_consolidated=False,
            )
        except zarr.errors.GroupNotFoundError as e:
            raise DatasetError(spath, "not a zarr group (no .zgroup or zarr.json)") from e
        except Exception as e:
            raise DatasetError(
                spath, f"corrupt zarr metadata at the root: {type(e).__name__}: {e}"
            ) from e

    def _node(self, group: zarr.Group, name: str, rel: str, *, required: bool = True) -> Any:
        """``group[name]`` with a DatasetError saying 'missing' or 'corrupt'."""
        try:
            return group[name]
        except KeyError as e:
            on_disk = (Path(self._path) / rel).exists()
            if not on_disk:
                if not required:
                    return None
                raise DatasetError(
                    self._path, f"not a replay-buffer store: {rel} is missing"
                ) from e
            raise DatasetError(
                self._path, f"corrupt zarr metadata in {rel}: {type(e).__name__}: {e}"
            ) from e
        except Exception as e:
            raise DatasetError(
                self._path, f"corrupt zarr metadata in {rel}: {type(e).__name__}: {e}"
            ) from e

    def _child_dirs(self, rel: str) -> list[str]:
        try:
            with os.scandir(Path(self._path) / rel) as entries:
                dirs = [e for e in entries if e.is_dir() and not e.name.startswith(".")]
                return sorted(e.name for e in dirs if not _is_empty_dir(e.path))
        except OSError as e:
            raise DatasetError(self._path, f"cannot list {rel}/: {e.strerror or e}") from e

    def _load(self, *, repairing: bool) -> None:
        """Read and validate metadata; with ``repairing``, tolerate a store cut short at
        creation (meta/data missing while no episode is committed)."""
        path = self._path
        self._attrs = copy.deepcopy(dict(self._root.attrs))
        # A seal is checked wherever one is found (whatever else the damage hit); schema 2
        # requires one. Schema 1 stores, written before seals, are read as they are.
        has_seal = _ATTRS_SHA_ATTR in self._attrs
        if has_seal:
            problem = seal_problem(self._attrs, _ATTRS_SHA_ATTR)
            if problem:
                raise DatasetError(path, f"damaged store: the root attributes {problem}")
            del self._attrs[_ATTRS_SHA_ATTR]
        self._is_tacimag = _SCHEMA_ATTR in self._attrs
        commit = None
        if self._is_tacimag:
            schema = self._attrs[_SCHEMA_ATTR]
            if not isinstance(schema, int) or schema > SCHEMA_VERSION or schema < 1:
                raise DatasetError(
                    path,
                    f"unsupported tacimag_schema {schema!r} (this tacimag reads {SCHEMA_VERSION})",
                )
            if schema >= 2 and not has_seal:
                raise DatasetError(
                    path,
                    f"damaged store: the root attributes have no {_ATTRS_SHA_ATTR} "
                    f"(schema {schema} stores are sealed)",
                )
            commit = self._attrs.get(_COMMIT_ATTR)
            if not (
                isinstance(commit, dict)
                and isinstance(commit.get("episodes"), int)
                and isinstance(commit.get("steps"), int)
                and commit["episodes"] >= 0
                and commit["steps"] >= 0
                and isinstance(commit.get("ends_crc32", 0), int)
                and (schema < 2 or "ends_crc32" in commit)
            ):
                raise DatasetError(path, f"corrupt {_COMMIT_ATTR} attribute: {commit!r}")
            n_meta = len(self._attrs.get(_EPISODES_META_ATTR) or [])
            if n_meta != commit["episodes"]:
                raise DatasetError(
                    path,
                    f"{_EPISODES_META_ATTR} has {n_meta} entries for "
                    f"{commit['episodes']} committed episodes",
                )
        tolerate_missing = repairing and commit is not None and commit["episodes"] == 0

        meta = self._node(self._root, "meta", "meta", required=not tolerate_missing)
        if meta is not None and not isinstance(meta, zarr.Group):
            raise DatasetError(path, "not a replay-buffer store: meta is not a group")
        ends_arr = None
        if meta is not None:
            ends_arr = self._node(
                meta, "episode_ends", "meta/episode_ends", required=not tolerate_missing
            )
        data = self._node(self._root, "data", "data", required=not tolerate_missing)
        if data is not None and not isinstance(data, zarr.Group):
            raise DatasetError(path, "not a replay-buffer store: data is not a group")
        self._meta_group, self._data_group = meta, data

        if ends_arr is not None:
            if not isinstance(ends_arr, zarr.Array) or len(ends_arr.shape) != 1:
                raise DatasetError(path, "meta/episode_ends is not a 1-D array")
            if np.dtype(ends_arr.dtype).kind not in "iu":
                raise DatasetError(
                    path, f"meta/episode_ends has dtype {ends_arr.dtype}, expected integers"
                )
            try:
                raw_ends = np.asarray(ends_arr[:], dtype=np.int64)
            except Exception as e:
                raise DatasetError(
                    path, f"cannot read meta/episode_ends: {type(e).__name__}: {e}"
                ) from e
        else:
            raw_ends = np.zeros(0, dtype=np.int64)
        self._ends_array = ends_arr

        if commit is not None:
            n = commit["episodes"]
            if raw_ends.shape[0] < n:
                raise DatasetError(
                    path,
                    f"meta/episode_ends has {raw_ends.shape[0]} entries for {n} committed episodes",
                )
            ends = raw_ends[:n].copy()
            if "ends_crc32" in commit and _ends_crc32(ends) != commit["ends_crc32"]:
                raise DatasetError(
                    path,
                    f"damaged store: meta/episode_ends (episodes 0-{n - 1}) does not match its "
                    f"recorded checksum (crc32 {_ends_crc32(ends):08x}, recorded "
                    f"{commit['ends_crc32']:08x})",
                )
            if n and int(ends[-1]) != commit["steps"]:
                raise DatasetError(
                    path,
                    f"meta/episode_ends[{n - 1}] = {int(ends[-1])} but the commit "
                    f"record says {commit['steps']} steps",
                )
            if not n and commit["steps"] != 0:
                raise DatasetError(path, f"corrupt {_COMMIT_ATTR} attribute: {commit!r}")
        else:
            n, ends = raw_ends.shape[0], raw_ends.copy()
        if n and np.any(np.diff(np.concatenate([[0], ends])) <= 0):
            raise DatasetError(path, "meta/episode_ends is not strictly increasing")
        self._n_episodes, self._ends = int(n), ends

        n_steps = self.n_steps
        arrays: dict[str, zarr.Array] = {}
        if data is not None:
            # List the children on disk: zarr's own listing skips (with a warning only) a
            # child whose metadata is corrupt, which would silently hide a key.
            names = self._child_dirs("data")
            for name in names:
                arr = self._node(data, name, f"data/{name}")
                if isinstance(arr, zarr.Group):
                    continue  # not a per-step array (the replay-buffer layout has none)
                if len(arr.shape) < 1:
                    raise DatasetError(path, f"data/{name} is a 0-d array")
                if arr.shape[0] < n_steps:
                    raise DatasetError(
                        path,
                        f"data/{name} has {arr.shape[0]} rows but meta/episode_ends "
                        f"needs {n_steps}",
                    )
                arrays[name] = arr
        self._arrays = arrays
        self._chunk_record = self._parse_chunk_record()

    def _parse_chunk_record(self) -> dict[str, dict[str, Any]] | None:
        raw = self._attrs.get(_CHUNKS_ATTR)
        if raw is None:
            return None
        if isinstance(raw, dict) and raw.get("version") != _CHUNKS_VERSION:
            return None  # a record this tacimag does not know: listing-only checks
        record: dict[str, dict[str, Any]] = {}
        try:
            if not isinstance(raw, dict) or not isinstance(raw.get("arrays"), dict):
                raise ValueError("no 'arrays' dict")
            for key, entry in raw["arrays"].items():
                rows = entry.get("rows") if isinstance(entry, dict) else None
                if not isinstance(rows, int) or isinstance(rows, bool) or rows < 1:
                    raise ValueError(f"{key}: 'rows' must be a positive int")
                sizes, crcs = _b64_to_u4(entry.get("sizes")), _b64_to_u4(entry.get("crc32"))
                if sizes.shape != crcs.shape:
                    raise ValueError(f"{key}: sizes and crc32 differ in length")
                record[key] = {"rows": rows, "sizes": sizes, "crc32": crcs}
        except (ValueError, TypeError, AttributeError) as e:
            raise DatasetError(self._path, f"corrupt {_CHUNKS_ATTR} attribute: {e}") from e
        return record

    # ------------------------------------------------------------------ completeness

    def _chunk_span(self, r0: int, r1: int) -> str:
        """``"rows 10-19, episodes 0-1"`` for the committed rows [r0, r1)."""
        rows = f"row {r0}" if r1 - r0 == 1 else f"rows {r0}-{r1 - 1}"
        first = int(np.searchsorted(self._ends, r0, side="right"))
        last = int(np.searchsorted(self._ends, r1 - 1, side="right"))
        eps = f"episode {first}" if first == last else f"episodes {first}-{last}"
        return f"{rows}, {eps}"

    def _episodes_of_rows(self, r0: int, r1: int) -> range:
        first = int(np.searchsorted(self._ends, r0, side="right"))
        last = int(np.searchsorted(self._ends, r1 - 1, side="right"))
        return range(first, last + 1)

    def _chunk_problem(self, key: str, name: str, r0: int, r1: int, what: str) -> str:
        return f"data/{key} chunk {name} ({self._chunk_span(r0, r1)}) {what}"

    def _record_fits(self, key: str, arr: zarr.Array, entry: dict[str, Any]) -> None:
        """DatasetError unless ``entry`` describes ``arr`` (chunked along axis 0 only)."""
        rows, n = entry["rows"], self.n_steps
        single = all(int(c) >= int(s) for c, s in zip(arr.chunks[1:], arr.shape[1:], strict=True))
        if int(arr.chunks[0]) != rows or not single or getattr(arr, "shards", None):
            raise DatasetError(
                self._path,
                f"{_CHUNKS_ATTR} records chunks of {rows} rows for data/{key}, but its "
                f"chunks are {tuple(int(c) for c in arr.chunks)}",
            )
        want = -(-n // rows)
        if entry["sizes"].shape[0] != want:
            raise DatasetError(
                self._path,
                f"{_CHUNKS_ATTR} lists {entry['sizes'].shape[0]} chunks of data/{key}; "
                f"its {n} committed rows are {want} chunks",
            )

    def _recorded_chunk_problems(
        self, key: str, arr: zarr.Array, entry: dict[str, Any]
    ) -> list[tuple[str, str, int, int, str]]:
        self._record_fits(key, arr, entry)
        rows, n = entry["rows"], self.n_steps
        sizes = entry["sizes"]
        idx = np.flatnonzero(sizes).tolist()  # size 0: zarr wrote no file (all fill value)
        names = _row_chunk_names(arr, idx)
        files = _list_chunk_files(_array_dir(self._path, arr), "/" in names[0] if names else False)
        # The last chunk may hold uncommitted rows a killed writer added: presence only.
        last_partial = sizes.shape[0] - 1 if n % rows else -1
        found = [files.get(name) for name in names]
        got = [_entry_size(e) for e in found]  # -1: missing, -2: cannot stat
        if last_partial >= 0 and idx and idx[-1] == last_partial and got[-1] >= 0:
            got[-1] = int(sizes[last_partial])
        problems = []
        for i in np.flatnonzero(np.asarray(got, dtype=np.int64) != sizes[idx]).tolist():
            c, name, want = idx[i], names[i], int(sizes[idx[i]])
            if got[i] == -1:
                what = "is missing"
            elif got[i] == -2:
                what = "cannot be stat-ed"
            else:
                what = f"has {got[i]} bytes where {want} were written"
            problems.append((key, name, c * rows, min((c + 1) * rows, n), what))
        return problems

    def _listed_chunk_problems(
        self, key: str, arr: zarr.Array
    ) -> list[tuple[str, str, int, int, str]]:
        """Without a record: every chunk the committed rows need must exist."""
        n = self.n_steps
        grid = _grid_shape(arr)
        shape = (n, *(int(s) for s in arr.shape[1:]))
        if any(s == 0 for s in shape):
            return []
        counts = [-(-s // g) for s, g in zip(shape, grid, strict=True)]
        encode = arr.metadata.encode_chunk_key
        files = _list_chunk_files(_array_dir(self._path, arr), "/" in encode((0,) * len(shape)))
        problems = []
        for coords in itertools.product(*(range(k) for k in counts)):
            name = encode(coords)
            if name not in files:
                r0 = coords[0] * grid[0]
                what = "is missing (the store has no chunk record; zarr also omits all-zero chunks)"
                problems.append((key, name, r0, min(r0 + grid[0], n), what))
        return problems

    def _check_chunks(self) -> None:
        """DatasetError (one line) when a chunk file of the committed rows is missing or
        has another size than recorded. Lists folders and stats files; reads no data."""
        if not self.n_steps:
            return
        record = self._chunk_record
        if record is not None:
            gone = sorted(set(record) - set(self._arrays))
            if gone:
                raise DatasetError(
                    self._path,
                    f"damaged store: data/{gone[0]} is missing (episodes 0-{len(self) - 1}); "
                    f"the commit record lists its chunks",
                )
        problems: list[tuple[str, str, int, int, str]] = []
        for key in sorted(self._arrays):
            arr = self._arrays[key]
            entry = record.get(key) if record is not None else None
            if entry is not None:
                problems += self._recorded_chunk_problems(key, arr, entry)
            else:
                problems += self._listed_chunk_problems(key, arr)
        if not problems:
            return
        text = "damaged store: " + self._chunk_problem(*problems[0])
        if len(problems) > 1:
            per_key: dict[str, set[int]] = {}
            for key, _name, r0, r1, _what in problems:
                per_key.setdefault(key, set()).update(self._episodes_of_rows(r0, r1))
            text += f"; {len(problems)} damaged chunks in all: " + "; ".join(
                f"data/{k} episode{'s' if len(v) > 1 else ''} {_int_ranges(sorted(v))}"
                for k, v in sorted(per_key.items())
            )
        raise DatasetError(self._path, text)

    def _chunk_reader(self, key: str) -> ChunkReader:
        """The reader of data/<key>'s committed chunks as they stand now (row count and
        recorded CRC-32s taken now, so later commits do not change what it checks)."""
        entry = (self._chunk_record or {}).get(key)
        crc32 = None if entry is None else entry["crc32"]
        return functools.partial(self._read_chunks, key, self.n_steps, crc32)

    def _read_chunks(
        self, key: str, n: int, crc32: np.ndarray | None, c0: int, c1: int
    ) -> np.ndarray:
        """The committed rows (of ``n``) of chunk rows c0..c1-1 of data/<key>, decoded in
        one zarr read, each chunk compared with its recorded CRC-32 before it is returned
        (``crc32`` None: the store has no record). DatasetError names the chunk and its
        episodes when one cannot be decoded or does not match."""
        arr = self._arrays[key]
        r = _grid_shape(arr)[0]
        lo, hi = c0 * r, min(c1 * r, n)
        if hi <= lo:
            return np.zeros((0, *arr.shape[1:]), dtype=arr.dtype)
        try:
            block = np.asarray(arr[lo:hi])
        except Exception as e:  # corrupt chunk, unreadable file, ...
            self._raise_undecodable(key, arr, lo, hi, e)
        if crc32 is None:
            return block
        for c in range(c0, c1):
            # the record covers whole rows of C-ordered decoded data (see "Completeness")
            got, want = zlib.crc32(block[c * r - lo : min((c + 1) * r, n) - lo]), int(crc32[c])
            if got != want:
                name = _row_chunk_names(arr, [c])[0]
                raise DatasetError(
                    self._path,
                    "damaged store: "
                    + self._chunk_problem(
                        key,
                        name,
                        c * r,
                        min((c + 1) * r, n),
                        f"does not match its recorded checksum "
                        f"(crc32 {got:08x}, recorded {want:08x})",
                    ),
                )
        return block

    def _row_chunks(
        self, key: str, reader: ChunkReader | None = None
    ) -> Iterator[tuple[int, np.ndarray]]:
        """``(c, committed rows of the c-th chunk row along axis 0)`` for every chunk row,
        decoded, through ``reader`` (default: unchecked). Reads several chunks at a time."""
        arr = self._arrays[key]
        n = self.n_steps
        r = _grid_shape(arr)[0]
        read = reader or functools.partial(self._read_chunks, key, n, None)
        row_bytes = np.dtype(arr.dtype).itemsize * math.prod(int(s) for s in arr.shape[1:])
        per_slab = max(1, _VERIFY_SLAB_BYTES // max(1, r * row_bytes))
        n_chunks = -(-n // r)
        for c0 in range(0, n_chunks, per_slab):
            c1 = min(c0 + per_slab, n_chunks)
            slab = read(c0, c1)
            for c in range(c0, c1):
                yield c, slab[(c - c0) * r : min((c + 1) * r, n) - c0 * r]

    def _raise_undecodable(
        self, key: str, arr: zarr.Array, lo: int, hi: int, err: Exception
    ) -> NoReturn:
        """Find and name the first chunk in rows [lo, hi) that cannot be read."""
        n = self.n_steps
        grid = _grid_shape(arr)
        shape = arr.shape[1:]
        tails = [range(-(-int(s) // g)) for s, g in zip(shape, grid[1:], strict=True)]
        for c in range(lo // grid[0], -(-hi // grid[0])):
            r0, r1 = c * grid[0], min((c + 1) * grid[0], n)
            for tail in itertools.product(*tails):
                sel = (slice(r0, r1), *(slice(t * g, (t + 1) * g) for t, g in zip(tail, grid[1:])))
                try:
                    arr[sel]
                except Exception as e:
                    name = arr.metadata.encode_chunk_key((c, *tail))
                    raise DatasetError(
                        self._path,
                        "damaged store: "
                        + self._chunk_problem(key, name, r0, r1, f"cannot be decoded: {_short(e)}"),
                    ) from e
        raise DatasetError(
            self._path, f"damaged store: cannot read data/{key} rows {lo}-{hi - 1}: {_short(err)}"
        ) from err

    def _build_chunk_entry(self, key: str) -> dict[str, Any]:
        """The record of data/<key>'s committed chunks, from the files (read once)."""
        arr = self._arrays[key]
        rows = int(arr.chunks[0])
        entry = {
            "rows": rows,
            "sizes": np.zeros(-(-self.n_steps // rows), np.int64),
            "crc32": np.zeros(-(-self.n_steps // rows), np.int64),
        }
        self._record_fits(key, arr, entry)
        dtype = np.dtype(arr.dtype)
        for c, block in self._row_chunks(key):
            entry["crc32"][c] = zlib.crc32(np.ascontiguousarray(block, dtype=dtype))
            entry["sizes"][c] = self._chunk_file_size(arr, c)
        return entry

    def _chunk_file_size(self, arr: zarr.Array, c: int) -> int:
        name = arr.metadata.encode_chunk_key((c, *(0,) * (len(arr.shape) - 1)))
        try:
            size = os.stat(_array_dir(self._path, arr) / name).st_size
        except FileNotFoundError:
            return 0  # zarr writes no file for a chunk that is all fill value
        if size >= 1 << 32:
            raise DatasetError(self._path, f"chunk {name} of {arr.path} is 4 GiB or more")
        return size

    def _check_blosc_headers(self, key: str, arr: zarr.Array) -> None:
        """Without a record, a truncated chunk may still decode (Blosc copies an
        incompressible block as is). Its header gives the compressed size: compare it
        with the file's (zarr-2 Blosc arrays without filters only)."""
        md = arr.metadata
        comp = getattr(md, "compressor", None)
        if getattr(md, "zarr_format", None) != 2 or getattr(comp, "codec_id", None) != "blosc":
            return
        if md.filters:
            return
        n = self.n_steps
        grid = _grid_shape(arr)
        counts = [-(-s // g) for s, g in zip((n, *arr.shape[1:]), grid, strict=True)]
        folder = _array_dir(self._path, arr)
        for coords in itertools.product(*(range(k) for k in counts)):
            name = md.encode_chunk_key(coords)
            try:
                with open(folder / name, "rb") as f:
                    head = f.read(16)
                    size = os.fstat(f.fileno()).st_size
            except FileNotFoundError:
                continue  # all fill value (zarr wrote no file); open checks presence
            except OSError as e:
                what = f"cannot be read: {e.strerror or e}"
            else:
                cbytes = int.from_bytes(head[12:16], "little") if len(head) == 16 else None
                if cbytes == size:
                    continue
                what = (
                    f"has {size} bytes, too few for a Blosc chunk"
                    if cbytes is None
                    else f"has {size} bytes where its Blosc header says {cbytes}"
                )
            r0 = coords[0] * grid[0]
            raise DatasetError(
                self._path,
                "damaged store: " + self._chunk_problem(key, name, r0, min(r0 + grid[0], n), what),
            )

    def verify(self) -> dict[str, int]:
        """Read and decode every chunk of the committed rows of every array (and of
        ``meta/episode_ends``), comparing each with its recorded CRC-32 where the store has a
        chunk record. Raises DatasetError (one line) at the first problem; returns
        ``{"chunks": N, "arrays": K}``. Reads the whole store: seconds per GiB."""
        self._check_chunks()  # the files may have changed since open
        n_chunks = n_arrays = 0
        for key in self.keys():
            arr = self._arrays[key]
            grid = _grid_shape(arr)
            per_row = math.prod(-(-int(s) // g) for s, g in zip(arr.shape[1:], grid[1:]))
            if key not in (self._chunk_record or {}):
                self._check_blosc_headers(key, arr)
            for _c, _block in self._row_chunks(key, self._chunk_reader(key)):
                n_chunks += per_row
            n_arrays += 1
        ends = self._ends_array
        if ends is not None and len(self):
            try:
                got_ends = np.asarray(ends[: len(self)], dtype=np.int64)
            except Exception as e:
                raise DatasetError(
                    self._path, f"damaged store: cannot read meta/episode_ends: {_short(e)}"
                ) from e
            if not np.array_equal(got_ends, self._ends):
                raise DatasetError(
                    self._path, "meta/episode_ends changed since the store was opened"
                )
            n_chunks += -(-len(self) // int(_grid_shape(ends)[0]))
            n_arrays += 1
        return {"chunks": n_chunks, "arrays": n_arrays}

    # ------------------------------------------------------------------ writing

    @staticmethod
    def _check_user_attrs(spath: str, attrs: Mapping[str, Any]) -> dict[str, Any]:
        if not isinstance(attrs, Mapping):
            raise DatasetError(spath, f"attrs must be a dict, got {type(attrs).__name__}")
        out = _to_json(dict(attrs), "attrs", spath)
        task = out.get("task")
        if not isinstance(task, str) or not task:
            raise DatasetError(spath, "attrs must contain 'task' (a non-empty str)")
        if _SCHEMA_ATTR in out:
            if out[_SCHEMA_ATTR] != SCHEMA_VERSION:
                raise DatasetError(
                    spath,
                    f"attrs give {_SCHEMA_ATTR}={out[_SCHEMA_ATTR]!r}, this tacimag "
                    f"writes {SCHEMA_VERSION}",
                )
            del out[_SCHEMA_ATTR]
        bad = [k for k in _MANAGED_ATTRS if k in out]
        if bad:
            raise DatasetError(spath, f"attrs may not set {bad} (managed by the store)")
        return out

    def _check_compatible(self, user_attrs: dict[str, Any]) -> None:
        stored_task = self._attrs.get("task")
        if stored_task != user_attrs["task"]:
            raise DatasetError(
                self._path,
                f"cannot append: store task is {stored_task!r}, attrs give {user_attrs['task']!r}",
            )
        for key, value in user_attrs.items():
            if key in self._attrs and not _json_equal(self._attrs[key], value):
                raise DatasetError(
                    self._path, f"cannot append: attribute {key!r} differs from the store's"
                )
        new = {k: v for k, v in user_attrs.items() if k not in self._attrs}
        if new:
            self._put_attrs({**self._attrs, **new})

    def _put_attrs(self, attrs: dict[str, Any]) -> None:
        """Write the root attributes, sealed: one atomic file replace."""
        written = _as_written(attrs)
        self._root.attrs.put(written)
        self._attrs = {k: v for k, v in copy.deepcopy(written).items() if k != _ATTRS_SHA_ATTR}

    def _ensure_layout(self) -> None:
        if self._meta_group is None:
            self._meta_group = self._root.create_group("meta")
        if self._ends_array is None:
            self._ends_array = self._meta_group.create_array(
                "episode_ends",
                shape=(0,),
                dtype=np.int64,
                chunks=(_EPISODE_ENDS_CHUNK,),
                compressors=None,
                fill_value=0,
            )
        if self._data_group is None:
            self._data_group = self._root.create_group("data")

    def _repair(self) -> int:
        """Drop everything past the last commit (see the module docstring). Returns rows
        dropped (summed over keys)."""
        self._ensure_layout()
        dropped = self._discard_uncommitted()
        root = Path(self._path)
        for dirpath, _dirs, files in os.walk(root):
            for name in files:
                if _PARTIAL_RE.search(name):
                    (Path(dirpath) / name).unlink(missing_ok=True)
        return dropped

    def _discard_uncommitted(self) -> int:
        assert self._ends_array is not None and self._data_group is not None
        dropped = 0
        if self._ends_array.shape[0] != self._n_episodes:
            self._ends_array.resize((self._n_episodes,))
        n_steps = self.n_steps
        if self._n_episodes == 0:
            # Arrays without a committed row come from a first episode that never finished;
            # drop them so the next first episode defines keys, shapes and dtypes afresh.
            for key in list(self._arrays):
                dropped += self._arrays[key].shape[0]
                del self._data_group[key]
            self._arrays = {}
            self._chunk_record = {}
            return dropped
        for arr in self._arrays.values():
            if arr.shape[0] != n_steps:
                dropped += arr.shape[0] - n_steps
                arr.resize((n_steps, *arr.shape[1:]))
        return dropped

    def _require_writable(self) -> None:
        if not self._writable:
            raise DatasetError(self._path, "store was opened read-only (use EpisodeStore.create)")

    def _check_steps(self, steps: Mapping[str, Any]) -> dict[str, np.ndarray]:
        path = self._path
        if not isinstance(steps, Mapping) or not steps:
            raise DatasetError(path, "add_episode needs a non-empty dict of per-step arrays")
        arrays: dict[str, np.ndarray] = {}
        lengths = {}
        for key, value in steps.items():
            if not isinstance(key, str) or not _KEY_RE.match(key):
                raise DatasetError(path, f"invalid key name {key!r}")
            a = np.asarray(value)
            if a.dtype.kind not in "biufc":
                raise DatasetError(path, f"key {key!r} has unsupported dtype {a.dtype}")
            if a.ndim < 1:
                raise DatasetError(path, f"key {key!r} is a scalar; need one row per step")
            arrays[key] = np.ascontiguousarray(a)
            lengths[key] = a.shape[0]
        if len(set(lengths.values())) != 1:
            raise DatasetError(path, f"keys have different numbers of steps: {lengths}")
        if next(iter(lengths.values())) < 1:
            raise DatasetError(path, "an episode needs at least one step")
        return arrays

    def _check_meta(self, meta: Mapping[str, Any] | None) -> dict[str, Any]:
        if meta is None:
            return {}
        if not isinstance(meta, Mapping):
            raise DatasetError(
                self._path, f"episode meta must be a dict, got {type(meta).__name__}"
            )
        out = _to_json(dict(meta), "episode meta", self._path)
        success = out.get("success")
        if success is not None and not isinstance(success, bool):
            raise DatasetError(self._path, f"episode meta 'success' must be a bool: {success!r}")
        return out

    def _create_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        assert self._data_group is not None
        for key in sorted(arrays):
            a = arrays[key]
            trailing = tuple(a.shape[1:])
            problem = _known_key_problem(key, trailing, a.dtype)
            if problem:
                raise DatasetError(self._path, problem)
        for key in sorted(arrays):
            a = arrays[key]
            trailing = tuple(a.shape[1:])
            if a.ndim >= 3 and a.dtype == np.uint8:
                rows = 1
            else:
                row_bytes = max(1, a.dtype.itemsize * math.prod(trailing))
                rows = max(1, min(_VECTOR_CHUNK_ROWS, _VECTOR_CHUNK_BYTES // row_bytes))
            self._arrays[key] = self._data_group.create_array(
                key,
                shape=(0, *trailing),
                dtype=a.dtype,
                chunks=(rows, *trailing),
                compressors=_compressor(),
                fill_value=False if a.dtype == bool else 0,
            )

    def _check_against_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        have, got = set(self._arrays), set(arrays)
        if have != got:
            parts = []
            if have - got:
                parts.append(f"missing {sorted(have - got)}")
            if got - have:
                parts.append(f"unexpected {sorted(got - have)}")
            raise DatasetError(
                self._path, f"episode keys do not match the store's: {', '.join(parts)}"
            )
        for key, a in arrays.items():
            arr = self._arrays[key]
            want = (tuple(arr.shape[1:]), np.dtype(arr.dtype))
            if (tuple(a.shape[1:]), a.dtype) != want:
                raise DatasetError(
                    self._path,
                    f"key {key!r}: got per-step {tuple(a.shape[1:])} {a.dtype}, "
                    f"the store has {want[0]} {want[1]}",
                )

    def add_episode(
        self, steps: Mapping[str, np.ndarray], meta: Mapping[str, Any] | None = None
    ) -> int:
        """Append one episode atomically and return its index.

        ``steps`` maps key -> array with one row per step (axis-0 length T >= 1, the same for
        every key). The first episode fixes the key set, per-step shapes and dtypes, and
        later episodes must match them exactly. ``meta`` (JSON-serialisable, e.g.
        ``{"seed": 3, "success": True}``) is appended to ``attrs["episodes_meta"]``.
        ``meta["seed"]`` and ``meta["success"]`` are also appended to ``attrs["seeds"]``
        and ``attrs["episode_success"]`` (None when not given).
        """
        self._require_writable()
        arrays = self._check_steps(steps)
        meta_json = self._check_meta(meta)
        self._discard_uncommitted()
        if not self._arrays:
            self._create_arrays(arrays)
        else:
            self._check_against_arrays(arrays)
        if self._chunk_record is None or set(self._chunk_record) != set(self._arrays):
            # a store written before chunk records: record what it holds (read once)
            old = self._chunk_record or {}
            self._chunk_record = {
                k: old[k] if k in old else self._build_chunk_entry(k) for k in self._arrays
            }
        n_steps = self.n_steps
        new_steps = n_steps + next(iter(arrays.values())).shape[0]
        self._write_rows(arrays, n_steps, new_steps)
        chunks = self._next_chunk_record(arrays, n_steps, new_steps)
        self._write_index(new_steps)
        kill_point("store.commit")
        self._write_commit_record(new_steps, meta_json, chunks)
        return self._n_episodes - 1

    def _next_chunk_record(
        self, arrays: dict[str, np.ndarray], start: int, stop: int
    ) -> dict[str, dict[str, Any]]:
        """The chunk record once rows start:stop (just written) are committed.

        Only the chunks holding the new rows change. A chunk's CRC-32 covers its decoded
        committed rows, so the one shared with earlier rows continues their CRC.
        """
        assert self._chunk_record is not None
        record = dict(self._chunk_record)
        for key in sorted(arrays):
            arr = self._arrays[key]
            rows = int(arr.chunks[0])
            old = record.get(key) or {
                "rows": rows,
                "sizes": np.zeros(0, np.int64),
                "crc32": np.zeros(0, np.int64),
            }
            c0, c1 = start // rows, (stop - 1) // rows
            sizes = np.zeros(c1 + 1, np.int64)
            crcs = np.zeros(c1 + 1, np.int64)
            sizes[:c0], crcs[:c0] = old["sizes"][:c0], old["crc32"][:c0]
            data = np.ascontiguousarray(arrays[key], dtype=np.dtype(arr.dtype))
            for c in range(c0, c1 + 1):
                lo, hi = max(c * rows, start), min((c + 1) * rows, stop)
                prev = int(old["crc32"][c]) if c == c0 and start % rows else 0
                crcs[c] = zlib.crc32(data[lo - start : hi - start], prev)
                sizes[c] = self._chunk_file_size(arr, c)
            record[key] = {"rows": rows, "sizes": sizes, "crc32": crcs}
        return record

    # The three steps of add_episode, separate so that tests can interrupt between them.
    def _write_rows(self, arrays: dict[str, np.ndarray], start: int, stop: int) -> None:
        for key in sorted(arrays):
            arr = self._arrays[key]
            arr.resize((stop, *arr.shape[1:]))
            arr[start:stop] = arrays[key]

    def _write_index(self, new_steps: int) -> None:
        """Add ``new_steps`` to ``meta/episode_ends`` without a torn state for any reader.

        zarr would resize (rewrite ``.zarray``) and then write the chunk: a kill in between
        would leave a trailing fill value (0) in episode_ends. Instead the chunk holding the
        new entry is written first, straight to its file and atomically: the array is
        uncompressed and unfiltered, so a zarr-2 chunk is exactly its little-endian int64
        bytes, and the entry is invisible while the shape does not include it. Growing
        ``.zarray`` (one atomic file replace) then exposes it.
        """
        arr = self._ends_array
        assert arr is not None
        k = self._n_episodes
        md = arr.metadata
        raw_ok = (
            getattr(md, "zarr_format", None) == 2
            and md.compressor is None
            and not md.filters
            and md.order == "C"
            and np.dtype(arr.dtype) == np.dtype("<i8")
        )
        if not raw_ok:  # not laid out by this module: let zarr do it
            arr.resize((k + 1,))
            arr[k] = new_steps
            return
        size = arr.chunks[0]
        ci = k // size
        block = np.zeros(size, dtype="<i8")
        prev = self._ends[ci * size : k]
        block[: prev.shape[0]] = prev
        block[k - ci * size] = new_steps
        chunk = Path(self._path, *arr.path.split("/"), md.encode_chunk_key((ci,)))
        tmp = chunk.with_name(f"{chunk.name}.{uuid.uuid4().hex}.partial")
        try:
            tmp.write_bytes(block.tobytes())
            os.replace(tmp, chunk)
        finally:
            tmp.unlink(missing_ok=True)
        arr.resize((k + 1,))

    def _write_commit_record(
        self,
        new_steps: int,
        meta_json: dict[str, Any],
        chunks: dict[str, dict[str, Any]] | None = None,
    ) -> None:
        attrs = copy.deepcopy(self._attrs)
        ends = np.append(self._ends, np.int64(new_steps))
        attrs[_COMMIT_ATTR] = {
            "episodes": self._n_episodes + 1,
            "steps": new_steps,
            "ends_crc32": _ends_crc32(ends),
        }
        if chunks is not None:
            attrs[_CHUNKS_ATTR] = {
                "version": _CHUNKS_VERSION,
                "arrays": {
                    k: {
                        "rows": e["rows"],
                        "sizes": _u4_to_b64(e["sizes"]),
                        "crc32": _u4_to_b64(e["crc32"]),
                    }
                    for k, e in sorted(chunks.items())
                },
            }
        attrs[_EPISODES_META_ATTR] = [*attrs.get(_EPISODES_META_ATTR, []), meta_json]
        attrs[_SEEDS_ATTR] = [*attrs.get(_SEEDS_ATTR, []), meta_json.get("seed")]
        attrs[_SUCCESS_ATTR] = [*attrs.get(_SUCCESS_ATTR, []), meta_json.get("success")]
        self._put_attrs(attrs)  # the commit
        if chunks is not None:
            self._chunk_record = chunks
        self._ends = ends
        self._n_episodes += 1

    # ------------------------------------------------------------------ reading

    @property
    def path(self) -> str:
        return self._path

    @property
    def is_tacimag(self) -> bool:
        """True when the store carries tacimag attributes (was written by tacimag)."""
        return self._is_tacimag

    @property
    def attrs(self) -> dict[str, Any]:
        """A copy of the root attributes."""
        return copy.deepcopy(self._attrs)

    @property
    def episode_ends(self) -> np.ndarray:
        """Cumulative lengths of the committed episodes (int64, a copy)."""
        return self._ends.copy()

    @property
    def n_steps(self) -> int:
        return int(self._ends[-1]) if self._ends.shape[0] else 0

    def __len__(self) -> int:
        return self._n_episodes

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        for i in range(len(self)):
            yield self.episode(i)

    def __repr__(self) -> str:
        kind = "tacimag" if self._is_tacimag else "foreign"
        return f"<EpisodeStore {self._path!r} ({kind}) episodes={len(self)} steps={self.n_steps}>"

    def __enter__(self) -> EpisodeStore:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def keys(self) -> list[str]:
        """The ``data/`` keys, sorted."""
        return sorted(self._arrays)

    def _array(self, key: str) -> zarr.Array:
        try:
            return self._arrays[key]
        except KeyError:
            raise KeyError(f"no key {key!r} in {self._path} (keys: {self.keys()})") from None

    def get(self, key: str) -> LazyArray:
        """Lazy view of ``data/<key>`` over the committed rows (nothing read until indexed)."""
        return LazyArray(self._array(key), self.n_steps, key, self._path, self._chunk_reader(key))

    def episode_slice(self, i: int) -> slice:
        n = len(self)
        if not isinstance(i, (int, np.integer)) or isinstance(i, (bool, np.bool_)):
            raise TypeError(f"episode index must be an int, got {type(i).__name__}")
        if not -n <= int(i) < n:
            raise IndexError(f"episode {i} out of range ({n} episodes in {self._path})")
        i = int(i) % n
        start = int(self._ends[i - 1]) if i > 0 else 0
        return slice(start, int(self._ends[i]))

    def episode(self, i: int, keys: list[str] | None = None) -> dict[str, np.ndarray]:
        """Episode ``i`` (negative counts from the end) as ``{key: array of T rows}``."""
        sl = self.episode_slice(i)
        names = self.keys() if keys is None else list(keys)
        arrays = {k: self._array(k) for k in names}
        return {k: LazyArray(arr, self.n_steps, k, self._path, self._chunk_reader(k))[sl]
                for k, arr in arrays.items()}

    def info(self) -> dict[str, Any]:
        """JSON-serialisable summary: path, task, episodes, steps, keys, success rate, seeds."""
        lengths = np.diff(np.concatenate([[0], self._ends])) if len(self) else None
        success = self._attrs.get(_SUCCESS_ATTR)
        recorded = (
            [bool(s) for s in success if isinstance(s, bool)] if isinstance(success, list) else []
        )
        seeds = self._attrs.get(_SEEDS_ATTR)
        return {
            "path": self._path,
            "is_tacimag": self._is_tacimag,
            "schema": self._attrs.get(_SCHEMA_ATTR),
            "task": self._attrs.get("task"),
            "episodes": len(self),
            "steps": self.n_steps,
            "episode_length": None
            if lengths is None
            else {
                "min": int(lengths.min()),
                "max": int(lengths.max()),
                "mean": float(lengths.mean()),
            },
            "keys": {
                k: {
                    "shape": [int(s) for s in self._arrays[k].shape[1:]],
                    "dtype": str(np.dtype(self._arrays[k].dtype)),
                    "chunks": [int(c) for c in self._arrays[k].chunks],
                }
                for k in self.keys()
            },
            "success_rate": (sum(recorded) / len(recorded)) if recorded else None,
            "n_success": sum(recorded) if recorded else None,
            "n_success_recorded": len(recorded),
            "seeds": list(seeds) if isinstance(seeds, list) else None,
            "attrs": sorted(k for k in self._attrs if k not in _MANAGED_ATTRS),
            "chunk_record": self._chunk_record is not None
            and set(self._chunk_record) >= set(self._arrays),
        }
