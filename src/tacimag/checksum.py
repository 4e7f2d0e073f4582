"""Checksums of the JSON that tacimag writes: the sha256 of one canonical text.

A JSON object is *sealed* by storing, under one of its own keys, the sha256 of the
canonical text of the object without that key::

    json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=True)

Python writes floats as their shortest repr, which reads back to the same float, so a
value read back from a file written with any indentation hashes as it did when written.
Used by the store's root attributes, model folders' ``config.json`` and ``eval.json``.
:func:`file_sha256` is the plain sha256 of a file's bytes (weights files, downloads).
No torch or numpy here: the report reads summaries without them.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

__all__ = ["JSON_SEAL", "file_sha256", "json_sha256", "seal_problem", "sealed"]

#: The key that seals a JSON summary or configuration file.
JSON_SEAL = "json_sha256"


def json_sha256(value: Any) -> str:
    """Hex sha256 of the canonical JSON text of ``value``."""
    text = json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode("ascii")).hexdigest()


def sealed(obj: Mapping[str, Any], key: str = JSON_SEAL) -> dict[str, Any]:
    """``obj`` with ``key`` set to the checksum of everything else in it."""
    rest = {k: v for k, v in obj.items() if k != key}
    return {**rest, key: json_sha256(rest)}


def seal_problem(obj: Mapping[str, Any], key: str = JSON_SEAL) -> str | None:
    """None when ``obj[key]`` is the checksum of the rest of ``obj``, else what is wrong."""
    recorded = obj.get(key)
    if recorded is None:
        return f"has no {key}"
    want = json_sha256({k: v for k, v in obj.items() if k != key})
    if recorded != want:
        shown = recorded[:12] if isinstance(recorded, str) else repr(recorded)[:12]
        return f"does not match its {key} (edited or damaged: {want[:12]}..., recorded {shown}...)"
    return None


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of the bytes of the file at ``path``, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
