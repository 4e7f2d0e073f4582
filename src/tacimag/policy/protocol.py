"""The wire format of the policy server (``tacimag serve``) and its client.

Every message is one binary websocket frame holding one msgpack map. Numpy
arrays travel as msgpack extension type :data:`NDARRAY_EXT`, whose payload is
itself a msgpack array ``[dtype, shape, data]``: the dtype string as numpy
spells it (``"|u1"``, ``"<f4"``), the shape as a list of ints, and the raw
C-order bytes. Only plain numeric dtypes (bool, signed and unsigned integers,
floats of 1-8 bytes) are accepted; object, string, void and structured dtypes
are refused in both directions, and nothing is ever unpickled.

Requests carry ``version`` (:data:`PROTOCOL_VERSION`) and ``kind``:

* ``{"kind": "info"}`` -> the run's observation contract (``observation``: key
  -> shape, dtype, unit), ``action_dim``, ``n_obs_steps``, ``horizon``,
  ``n_action_steps``, ``tactile``, ``task``, ``max_frame_bytes``.
* ``{"kind": "reset", "seed": int (optional)}`` -> a new episode for this
  connection's session: empty history and action queue, the sampler's
  generator reseeded (as ``PolicyRunner.reset``).
* ``{"kind": "act", "obs": {key: array}}`` -> ``action`` (A,) float32 for this
  control step, ``chunk`` (k, A) float32: this action and the ones queued after
  it, ``queried``: whether this step ran the model.

A reply echoes ``version`` and ``kind``; a refused request gets ``error``, one
line naming the problem, and changes nothing in the session.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import msgpack
import numpy as np

PROTOCOL_VERSION = 1
NDARRAY_EXT = 1
MAX_NDIM = 8
REQUEST_KINDS = ("info", "reset", "act")
# dtype strings a peer may send: byte order (or | for single bytes), kind, size
_DTYPE_PATTERN = re.compile(r"[<>|][biuf][1248]")


class ProtocolError(ValueError):
    """A message that cannot be accepted; ``str()`` is one line naming the problem."""


@dataclass(frozen=True)
class ArraySpec:
    """What one observation key must be: shape, numpy dtype name, unit (for people)."""

    shape: tuple[int, ...]
    dtype: str
    unit: str

    def to_dict(self) -> dict:
        return {"shape": list(self.shape), "dtype": self.dtype, "unit": self.unit}


def _encode(obj):
    if isinstance(obj, np.ndarray):
        if not _DTYPE_PATTERN.fullmatch(obj.dtype.str):
            raise TypeError(f"cannot send an array of dtype {obj.dtype} (plain numeric only)")
        data = np.ascontiguousarray(obj).tobytes()
        return msgpack.ExtType(NDARRAY_EXT, msgpack.packb(
            [obj.dtype.str, list(obj.shape), data], use_bin_type=True))
    if isinstance(obj, np.generic) and _DTYPE_PATTERN.fullmatch(obj.dtype.str):
        return obj.item()
    raise TypeError(f"cannot send a {type(obj).__name__}")


def pack(message: dict) -> bytes:
    """A message (dict of msgpack types and numpy arrays) -> one frame."""
    return msgpack.packb(message, default=_encode, use_bin_type=True)


def _decode_array(code: int, payload: bytes) -> np.ndarray:
    if code != NDARRAY_EXT:
        raise ProtocolError(f"unknown msgpack extension type {code}")
    try:
        fields = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # noqa: BLE001 - any decoding failure is the peer's
        raise ProtocolError(f"malformed array payload ({type(exc).__name__})") from None
    if not (isinstance(fields, list) and len(fields) == 3):
        raise ProtocolError("malformed array payload (expected [dtype, shape, data])")
    dtype, shape, data = fields
    if not isinstance(dtype, str) or not _DTYPE_PATTERN.fullmatch(dtype):
        raise ProtocolError(f"array dtype {dtype!r} refused (plain numeric dtypes only, "
                            "e.g. '|u1', '<f4')")
    if (not isinstance(shape, list) or len(shape) > MAX_NDIM
            or not all(type(n) is int and n >= 0 for n in shape)):
        raise ProtocolError(f"array shape {shape!r} refused (up to {MAX_NDIM} "
                            "non-negative ints)")
    if not isinstance(data, bytes):
        raise ProtocolError("array data is not a byte string")
    itemsize = int(dtype[2])
    expected = math.prod(shape) * itemsize
    if expected != len(data):
        raise ProtocolError(f"array of shape {tuple(shape)} and dtype {dtype} needs "
                            f"{expected} bytes, got {len(data)}")
    array = np.frombuffer(data, dtype=np.dtype(dtype)).reshape(shape)
    return array.astype(array.dtype.newbyteorder("="), copy=False)


def unpack(frame: bytes) -> dict:
    """One frame -> its message (a dict); ProtocolError naming what is wrong with it."""
    try:
        message = msgpack.unpackb(frame, ext_hook=_decode_array, raw=False,
                                  strict_map_key=True)
    except ProtocolError:
        raise
    except msgpack.ExtraData:
        raise ProtocolError("trailing bytes after the msgpack message") from None
    except msgpack.StackError:
        raise ProtocolError("msgpack message nested too deeply") from None
    except msgpack.FormatError:
        raise ProtocolError("not msgpack (an invalid type byte)") from None
    except ValueError as exc:
        if "incomplete input" in str(exc):
            raise ProtocolError("truncated msgpack frame (incomplete input)") from None
        raise ProtocolError(f"not a valid msgpack message ({exc})") from None
    except Exception as exc:  # noqa: BLE001 - any decoding failure is the peer's
        raise ProtocolError(f"not a valid msgpack message ({type(exc).__name__})") from None
    if not isinstance(message, dict):
        raise ProtocolError(f"a message must be a msgpack map, got {type(message).__name__}")
    return message


def check_request(message: dict) -> str:
    """The request's kind, after checking its version and fields (ProtocolError if wrong)."""
    version = message.get("version")
    if type(version) is not int or version != PROTOCOL_VERSION:
        raise ProtocolError(f"protocol version {version!r} not supported (this server speaks "
                            f"{PROTOCOL_VERSION})")
    kind = message.get("kind")
    if kind not in REQUEST_KINDS:
        raise ProtocolError(f"unknown request kind {kind!r} (one of {', '.join(REQUEST_KINDS)})")
    allowed = {"version", "kind", *{"reset": ("seed",), "act": ("obs",)}.get(kind, ())}
    extra = sorted(str(k) for k in message if k not in allowed)
    if extra:
        raise ProtocolError(f"{kind}: unexpected field(s) {extra}")
    return kind


def check_seed(value) -> int | None:
    """A ``reset`` seed: None or an int in [0, 2**63)."""
    if value is None:
        return None
    if type(value) is not int or not 0 <= value < 2**63:
        raise ProtocolError(f"reset: seed must be an int in [0, 2**63), got {value!r}")
    return value


def check_observation(obs, spec: dict[str, ArraySpec], ignored_keys: tuple[str, ...] = (),
                      ignored_prefixes: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """``obs`` checked against the run's contract -> the arrays the policy reads.

    Keys in ``spec`` must all be there with exactly that shape and dtype, float
    values finite. Keys the run does not read but the observation contract
    knows (``ignored_keys``, or starting with one of ``ignored_prefixes``) are
    dropped unchecked, as ``PolicyRunner`` drops them; any other key is refused
    (it is most likely a misspelling).
    """
    if not isinstance(obs, dict):
        raise ProtocolError(f"act: obs must be a map of arrays, got {type(obs).__name__}")
    unknown = sorted(str(k) for k in obs
                     if k not in spec and k not in ignored_keys
                     and not any(str(k).startswith(p) for p in ignored_prefixes))
    if unknown:
        raise ProtocolError(f"act: unknown observation key(s) {unknown} (this run reads "
                            f"{sorted(spec)})")
    missing = [k for k in spec if k not in obs]
    if missing:
        raise ProtocolError(f"act: observation lacks {missing} (this run reads {sorted(spec)})")
    out = {}
    for key, want in spec.items():
        value = obs[key]
        if not isinstance(value, np.ndarray):
            raise ProtocolError(f"act: obs[{key!r}] must be an array, got "
                                f"{type(value).__name__}")
        if value.dtype != np.dtype(want.dtype):
            raise ProtocolError(f"act: obs[{key!r}] has dtype {value.dtype}, the run expects "
                                f"{want.dtype}")
        if tuple(value.shape) != tuple(want.shape):
            raise ProtocolError(f"act: obs[{key!r}] has shape {tuple(value.shape)}, the run "
                                f"expects {tuple(want.shape)}")
        if value.dtype.kind == "f" and not np.all(np.isfinite(value)):
            raise ProtocolError(f"act: obs[{key!r}] contains NaN or inf")
        out[key] = value
    return out
