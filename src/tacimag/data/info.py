"""Human-readable summary of an episode store (``tacimag info PATH``)."""

from __future__ import annotations

from typing import Any

__all__ = ["format_info"]


def _seeds_text(seeds: list[Any] | None, limit: int = 8) -> str:
    if not seeds:
        return "not recorded"
    known = [s for s in seeds if s is not None]
    if not known:
        return "not recorded"
    ints = all(isinstance(s, int) and not isinstance(s, bool) for s in known)
    if ints and len(known) == len(seeds) and known == list(range(known[0], known[0] + len(known))):
        return f"{known[0]}..{known[-1]} ({len(known)})"
    shown = ", ".join(str(s) for s in seeds[:limit])
    more = f", ... ({len(seeds)} in all)" if len(seeds) > limit else ""
    return shown + more


def format_info(info: dict[str, Any]) -> str:
    """Render ``EpisodeStore.info()`` as multi-line text (no trailing newline)."""
    lines = []

    def row(label: str, value: Any) -> None:
        lines.append(f"{label + ':':<10} {value}")

    row("path", info.get("path", "?"))
    row("task", info.get("task") or "(none recorded)")
    if info.get("is_tacimag"):
        schema = info.get("schema")
        unsealed = " (written before schema 2: root attributes not sealed)" if schema == 1 else ""
        row("format", f"tacimag store, schema {schema}{unsealed}")
    else:
        row("format", "replay buffer without tacimag attributes")
    row("episodes", info.get("episodes", 0))
    steps = f"{info.get('steps', 0)}"
    length = info.get("episode_length")
    if length:
        steps += (
            f"  (episode length min {length['min']}, mean {length['mean']:.1f}, "
            f"max {length['max']})"
        )
    row("steps", steps)
    rate = info.get("success_rate")
    if rate is None:
        row("success", "not recorded")
    else:
        row(
            "success",
            f"{100.0 * rate:.1f}% ({info.get('n_success')}/{info.get('n_success_recorded')} "
            "episodes recorded)",
        )
    row("seeds", _seeds_text(info.get("seeds")))
    if "chunk_record" in info:
        row(
            "chunks",
            "sizes and CRC-32 recorded (sizes checked at open)"
            if info["chunk_record"]
            else "no chunk record (presence checked at open)",
        )

    keys = info.get("keys") or {}
    if not keys:
        row("keys", "(none)")
    else:
        header = ("key", "shape (per step)", "dtype", "chunks")
        table = [header]
        for name, k in keys.items():
            table.append(
                (
                    name,
                    str(tuple(k.get("shape", []))),
                    str(k.get("dtype", "?")),
                    "x".join(str(c) for c in k.get("chunks", [])) or "-",
                )
            )
        widths = [max(len(r[c]) for r in table) for c in range(len(header))]
        lines.append("keys:")
        for r in table:
            cells = (cell.ljust(w) for cell, w in zip(r, widths, strict=True))
            lines.append(("  " + "  ".join(cells)).rstrip())
    verified = info.get("verified")
    if verified:
        lines.append(f"verified: {verified['chunks']} chunks of {verified['arrays']} arrays")
    return "\n".join(lines)
