"""Summarise slide_direction.py's traces: which way the tip moves after the touch.

``python slide_summary.py TRACES.json [...]``: per file, over the episodes that
touched, the tip's lateral offset from the port's axis at the first touch and 5
steps later (mm, medians), how many moved towards the axis by more than 0.2 mm,
away by more than 0.2 mm, or neither, split by outcome (success / within the catch
but never entered / the rest), and, for the episodes that moved, the angle between
the move and the direction to the axis (median, degrees); and how many had moved
away by more than 0.2 mm 10 steps after the touch.
"""

import json
import sys

import numpy as np

LATER = 5  # steps after the touch
LONGER = 10  # ... and a second look, later


def reading(episode: dict) -> dict | None:
    rows = episode["rows"]
    if not rows or len(rows) <= LATER:
        return None
    start, later = np.array(rows[0]["offset_mm"]), np.array(rows[LATER]["offset_mm"])
    move = later - start
    towards = -start / max(np.linalg.norm(start), 1e-9)
    change = float(np.linalg.norm(later) - np.linalg.norm(start))
    longer = rows[min(LONGER, len(rows) - 1)]["offset_mm"]
    change_longer = float(np.linalg.norm(longer) - np.linalg.norm(start))
    angle = float(np.degrees(np.arccos(np.clip(move @ towards / max(np.linalg.norm(move), 1e-9),
                                               -1, 1))))
    return {"start": float(np.linalg.norm(start)), "later": float(np.linalg.norm(later)),
            "change": change, "change_longer": change_longer,
            "moved": float(np.linalg.norm(move)), "angle": angle}


def outcome(episode: dict) -> str:
    if episode["success"]:
        return "success"
    m = episode.get("milestones")
    if m and m["over_axis"] and not m["entered"]:
        return "catch, not entered"
    return "other"


def main() -> None:
    for path in sys.argv[1:]:
        with open(path) as f:
            episodes = json.load(f)
        print(f"{path}: {len(episodes)} episodes, "
              f"{sum(e['touched_at'] is not None for e in episodes)} touched")
        groups: dict[str, list[dict]] = {}
        for e in episodes:
            r = reading(e)
            if r is not None:
                groups.setdefault(outcome(e), []).append(r)
                groups.setdefault("all", []).append(r)
        for name, rs in groups.items():
            change = np.array([r["change"] for r in rs])
            moved = [r["angle"] for r in rs if r["moved"] > 0.2]
            print(f"  {name:>20}: n {len(rs):3d}  offset at touch "
                  f"{np.median([r['start'] for r in rs]):.2f} -> "
                  f"{np.median([r['later'] for r in rs]):.2f} mm  "
                  f"towards {np.sum(change < -0.2):3d}"
                  f"  away {np.sum(change > 0.2):3d}  neither {np.sum(abs(change) <= 0.2):3d}"
                  f"  angle to the axis {np.median(moved) if moved else float('nan'):.0f} deg"
                  f"  away after {LONGER} steps "
                  f"{sum(r['change_longer'] > 0.2 for r in rs):3d}")


if __name__ == "__main__":
    main()
