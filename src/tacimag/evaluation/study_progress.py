"""The study runner's console: overall progress, one live bar per running unit, time left.

Each unit the runner starts writes its progress bar's state to a small JSON
file (``tacimag.progress``); :class:`StudyProgress` polls those files and
estimates the time left, and :class:`StudyDisplay` shows it: redrawn in place
on a terminal, as plain lines at an interval anywhere else (a pipe, CI, a log
file), so that logs hold no carriage-return redraws.

How the time left is estimated. Every unit has a size in items
(``Unit.work``: episodes to collect, training steps, rollouts), counted by its
progress bar, and its kind (collect, policy, ...) has a cost: a fixed part
(start-up and wrap-up: the unit's wall time outside its bar) and seconds per
item (wall time inside the bar / items).

* A running unit's time left is its bar's items left at its own rate, or,
  before its first item, at its kind's rate (and at least at the time the bar
  has been open, which the first item already took); before its bar opens,
  what is left of its kind's fixed part plus all its items at its kind's rate.
* A kind's cost comes from this run's units of that kind, finished (final bar
  state against duration) and running (bar so far; time before the bar); a kind
  not run yet takes the cost measured in an earlier study on the 2-core
  machine (:data:`MEASURED_COSTS`; for the quick preset only).
* The units left are then scheduled as the runner schedules them (plan order,
  after their dependencies, ``jobs`` at a time), and the time left is when the
  last one would finish. A unit whose cost is not known yet counts as 0, and
  the estimate is shown as a lower bound ("more than ...").
"""

from __future__ import annotations

import heapq
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from tacimag.progress import BarState, read_progress


@dataclass(frozen=True)
class KindCost:
    """One unit of a kind costs ``fixed_s`` plus ``seconds_per_item`` per item (None: unknown)."""

    fixed_s: float | None
    seconds_per_item: float | None


@dataclass(frozen=True)
class MeasuredCost:
    """Finished study units of one kind: each one's wall time (``durations_s``), the part
    of it inside its progress bar (``bar_s``) and the items the bar counted."""

    durations_s: tuple[float, ...]
    bar_s: tuple[float, ...]
    items: tuple[int, ...]
    source: str

    def cost(self) -> KindCost:
        outside = [d - b for d, b in zip(self.durations_s, self.bar_s)]
        rate = sum(self.bar_s) / sum(self.items) if sum(self.items) else None
        return KindCost(sum(outside) / len(outside), rate)


_DEMO = ("results/demo: `tacimag demo`, 2026-12-16, idle 2-core machine, 2 units side by "
         "side (BENCHMARKS.md); bar time from log.jsonl's / eval.json's elapsed time")
_SORTING = ("results/study-sorting: quick study, 2026-12-16, 2-core machine, 2 units side by "
            "side, the machine shared")
_FEW_STEP = ("results/few-step-tasks: `tacimag distill-imagination --steps 600`, "
             "2026-12-21, 2-core machine, 2-3 jobs side by side; log.jsonl's elapsed time, "
             "start-up not recorded")
# what units of each kind cost at the quick preset, two side by side on 2 cores
MEASURED_COSTS: dict[str, MeasuredCost] = {
    # 50 sorting episodes; the log does not split start-up from episodes: all per episode
    "collect": MeasuredCost((25.8,), (25.8,), (50,), _DEMO),
    # vision and ff_real, 3,000 steps at batch 32 each
    "policy": MeasuredCost((320.4, 416.5), (310.5, 406.4), (3000, 3000), _DEMO),
    # 60 rollouts each (vision, ff_real)
    "evaluate": MeasuredCost((91.3, 52.8), (87.4, 49.0), (60, 60), _DEMO),
    "report": MeasuredCost((1.0,), (0.0,), (0,), _DEMO),
    # TacFF, 1,500 steps each (sorting, sorting_blind)
    "imagination": MeasuredCost((461.9, 514.9), (449.4, 494.2), (1500, 1500), _SORTING),
    "eval-imagination": MeasuredCost((20.5, 14.5), (0.0, 0.0), (0, 0), _SORTING),
    # TacFF, 600 steps each (usb, plug, gear)
    "distill": MeasuredCost((530.8, 513.6, 362.2), (530.8, 513.6, 362.2), (600, 600, 600),
                            _FEW_STEP),
}


def measured_costs(preset: str) -> dict[str, KindCost]:
    """Each unit kind's cost before a study has measured its own (quick preset only)."""
    if preset != "quick":
        return {}
    return {kind: measured.cost() for kind, measured in MEASURED_COSTS.items()}


@dataclass(frozen=True)
class Estimate:
    """Seconds until the study is done; a lower bound where ``exact`` is False."""

    seconds: float
    exact: bool


def format_duration(seconds: float) -> str:
    """``42s``, ``3m07s``, ``1h02m``."""
    s = max(0, round(seconds))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


def format_left(estimate: Estimate | None) -> str:
    if estimate is None or (not estimate.exact and estimate.seconds == 0):
        return "time left unknown"
    if not estimate.exact:
        return f"more than {format_duration(estimate.seconds)} left"
    return f"~{format_duration(estimate.seconds)} left"


def text_bar(fraction: float, width: int = 20) -> str:
    """``[#######-------------]`` for a fraction in [0, 1]."""
    filled = round(min(1.0, max(0.0, fraction)) * width)
    return "[" + "#" * filled + "-" * (width - filled) + "]"


def schedule_finish(units: list, done: set[str], running: dict[str, float],
                    durations: dict[str, float], jobs: int) -> float:
    """When the last unit finishes if the runner's scheduling is replayed.

    Args:
        units: the plan, in the runner's order (each with ``id`` and ``deps``).
        done: ids already finished.
        running: seconds left of each running unit.
        durations: seconds each unit not yet started takes.
        jobs: units run side by side.
    """
    now, finished = 0.0, set(done)
    events = [(left, uid) for uid, left in running.items()]
    heapq.heapify(events)
    pending = [u for u in units if u.id not in done and u.id not in running]
    while pending or events:
        for unit in [u for u in pending if all(d in finished for d in u.deps)]:
            if len(events) >= max(1, jobs):
                break
            heapq.heappush(events, (now + durations.get(unit.id, 0.0), unit.id))
            pending.remove(unit)
        if not events:  # what is left can never start (the runner refuses such a plan)
            break
        now, uid = heapq.heappop(events)
        finished.add(uid)
    return now


class StudyProgress:
    """What the runner knows of a study in progress, and the time left (module docstring).

    Times are seconds of ``clock`` (monotonic by default).
    """

    def __init__(self, units: list, done: set[str], jobs: int = 1,
                 costs: dict[str, KindCost] | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.units = list(units)
        self.by_id = {u.id: u for u in self.units}
        self.done = set(done)
        self.jobs = max(1, jobs)
        self.costs = dict(costs or {})  # the measured costs, until this run has its own
        self.clock = clock
        self.started_at = clock()
        self.running: dict[str, float] = {}  # id -> when it started
        self.files: dict[str, Path] = {}
        self.bars: dict[str, BarState] = {}
        self.bar_seen: dict[str, float] = {}  # when the bar's current state was first read
        # units finished in this run: kind, time outside the bar, time in the bar, its items
        self.finished: dict[str, tuple[str, float, float, int]] = {}

    def start(self, unit_id: str, progress_file: str | Path | None = None) -> None:
        self.running[unit_id] = self.clock()
        if progress_file is not None:
            self.files[unit_id] = Path(progress_file)

    def finish(self, unit_id: str) -> float:
        """Marks a unit done; returns how long it ran."""
        self.poll()  # its bar's final state
        duration = self.clock() - self.running.pop(unit_id)
        bar = self.bars.pop(unit_id, None)
        self.bar_seen.pop(unit_id, None)
        if bar is not None and self._is_main_bar(unit_id, bar):
            bar_s, items = min(duration, bar.elapsed_s), bar.n - bar.initial
        else:
            bar_s, items = 0.0, 0
        self.finished[unit_id] = (self.by_id[unit_id].kind, duration - bar_s, bar_s, items)
        self.done.add(unit_id)
        self.files.pop(unit_id, None)
        return duration

    def poll(self) -> None:
        """Reads the progress file of every running unit."""
        for unit_id, path in self.files.items():
            bar = read_progress(path)
            if bar is not None and bar != self.bars.get(unit_id):
                self.bars[unit_id], self.bar_seen[unit_id] = bar, self.clock()

    def bar_open_s(self, unit_id: str) -> float:
        """How long the unit's bar has been open by now: the file is rewritten only as
        items are done, so a bar waiting for its next item is older than its file says."""
        return self.bars[unit_id].elapsed_s + self.clock() - self.bar_seen[unit_id]

    def elapsed(self) -> float:
        return self.clock() - self.started_at

    def unit_elapsed(self, unit_id: str) -> float:
        return self.clock() - self.running[unit_id]

    def _is_main_bar(self, unit_id: str, bar: BarState) -> bool:
        """Whether the bar counts the unit's own work (not a phase before it)."""
        work_unit = self.by_id[unit_id].work_unit
        return bool(work_unit) and bar.unit == work_unit

    def kind_cost(self, kind: str) -> KindCost:
        """This run's cost of a unit kind where it has measured it, else the measured one."""
        fixed, bar_s, items = [], 0.0, 0
        for k, outside, inside, n in self.finished.values():
            if k == kind:
                fixed.append(outside)
                bar_s, items = bar_s + inside, items + n
        for unit_id, bar in self.bars.items():
            if self.by_id[unit_id].kind == kind and self._is_main_bar(unit_id, bar):
                fixed.append(max(0.0, self.unit_elapsed(unit_id) - self.bar_open_s(unit_id)))
                if bar.n > bar.initial:
                    bar_s, items = bar_s + bar.elapsed_s, items + bar.n - bar.initial
        known = self.costs.get(kind, KindCost(None, None))
        return KindCost(sum(fixed) / len(fixed) if fixed else known.fixed_s,
                        bar_s / items if items else known.seconds_per_item)

    def unit_left(self, unit_id: str) -> float | None:
        """Seconds until the unit is done; None if not known yet."""
        unit = self.by_id[unit_id]
        cost = self.kind_cost(unit.kind)
        elapsed = self.unit_elapsed(unit_id) if unit_id in self.running else 0.0
        if not unit.work_unit:  # no bar: all of it is the fixed part
            return None if cost.fixed_s is None else max(0.0, cost.fixed_s - elapsed)
        items = None if cost.seconds_per_item is None else unit.work * cost.seconds_per_item
        bar = self.bars.get(unit_id)
        if bar is None:  # not started, or starting: what is left of the fixed part, then its items
            return None if items is None else max(0.0, (cost.fixed_s or 0.0) - elapsed) + items
        if self._is_main_bar(unit_id, bar):
            total = bar.total if bar.total is not None else unit.work
            if bar.seconds_per_item is not None:
                return max(0, total - bar.n) * bar.seconds_per_item
            if cost.seconds_per_item is None:
                return None
            # no item done yet: the first one takes at least as long as the bar has been open
            opened = self.bar_open_s(unit_id)
            rate = max(cost.seconds_per_item, opened)
            return max(0.0, max(0, total - bar.n) * rate - opened)
        phase = bar.remaining_s  # e.g. imagining the dataset's tactile before training
        return None if phase is None or items is None else phase + items

    def estimate(self) -> Estimate:
        exact = True
        running, durations = {}, {}
        for unit in self.units:
            if unit.id in self.done:
                continue
            left = self.unit_left(unit.id)
            if left is None:
                exact, left = False, 0.0
            (running if unit.id in self.running else durations)[unit.id] = left
        seconds = schedule_finish(self.units, self.done, running, durations, self.jobs)
        return Estimate(seconds, exact)

    # lines shared by the terminal and the plain display

    def overall_line(self) -> str:
        n_done, n_running = len(self.done), len(self.running)
        head = f"study: {n_done}/{len(self.units)} units done"
        if n_running:
            head += f", {n_running} running"
        parts = [head, f"{format_duration(self.elapsed())} elapsed"]
        if n_done < len(self.units):
            parts.append(format_left(self.estimate()))
        return " | ".join(parts)

    def unit_line(self, unit_id: str, bar_width: int | None = 20, id_width: int = 0) -> str:
        """One running unit: its bar (``bar_width`` None: none), count, time run, time left;
        the id padded to ``id_width`` so that the bars of several units line up."""
        bar = self.bars.get(unit_id)
        name = unit_id.ljust(id_width)
        elapsed = format_duration(self.unit_elapsed(unit_id))
        left = self.unit_left(unit_id)
        left_text = "" if left is None else f", ~{format_duration(left)} left"
        if bar is None:
            return f"{name}  starting, {elapsed} so far{left_text}"
        fraction = bar.fraction
        count = f"{bar.n}/{bar.total}" if bar.total is not None else f"{bar.n}"
        count += f" {bar.unit}"
        if not self._is_main_bar(unit_id, bar) and bar.desc:
            count += f" ({bar.desc})"
        shown = f"{fraction:4.0%} {count}" if fraction is not None else count
        if bar_width is not None and fraction is not None:
            shown = f"{text_bar(fraction, bar_width)} {shown}"
        return f"{name}  {shown}, {elapsed} so far{left_text}"


class StudyDisplay:
    """Shows a :class:`StudyProgress` on ``stream``.

    On a terminal the overall line and one line per running unit are redrawn in
    place (every :meth:`refresh`), below the permanent lines of :meth:`message`
    (``start``/``done``). Elsewhere the same lines are printed plainly, at the
    first refresh and then once every ``plain_interval_s`` seconds.
    """

    def __init__(self, progress: StudyProgress, stream: TextIO | None = None,
                 tty: bool | None = None, plain_interval_s: float = 60.0,
                 width: int | None = None):
        self.progress = progress
        self.stream = stream if stream is not None else sys.stdout
        if tty is None:
            isatty = getattr(self.stream, "isatty", None)
            tty = bool(isatty and isatty())
        self.tty = tty
        self.plain_interval_s = plain_interval_s
        self.width = width
        self.tick_s = 0.5 if tty else 1.0  # how often the runner should call refresh
        self._drawn = 0  # lines of the live block on screen
        self._closed = False
        self._last_plain = float("-inf")  # the first refresh prints, then one per interval

    def _columns(self) -> int:
        return self.width or shutil.get_terminal_size((100, 24)).columns

    def live_lines(self) -> list[str]:
        p = self.progress
        lines = [p.overall_line()]
        id_width = max(map(len, p.running), default=0)
        lines += ["  " + p.unit_line(uid, 20 if self.tty else None, id_width)
                  for uid in p.running]
        return lines

    def _clear(self) -> None:
        if self._drawn:
            # back to the first line of the block, and erase it to the end of the screen
            self.stream.write(f"\x1b[{self._drawn}F\x1b[J")
            self._drawn = 0

    def _draw(self) -> None:
        room = max(20, self._columns() - 1)  # a wrapped line would break the redraw
        lines = [line[:room] for line in self.live_lines()]
        self.stream.write("".join(line + "\n" for line in lines))
        self._drawn = len(lines)

    def message(self, text: str) -> None:
        """A permanent line (``start``/``done``), above the live block."""
        if self.tty and not self._closed:
            self._clear()
            self.stream.write(text + "\n")
            self.progress.poll()
            self._draw()
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def refresh(self) -> None:
        if self._closed:
            return
        self.progress.poll()
        if self.tty:
            self._clear()
            self._draw()
        elif self.progress.clock() - self._last_plain >= self.plain_interval_s:
            self._last_plain = self.progress.clock()
            self.stream.write("".join(line + "\n" for line in self.live_lines()))
        else:
            return
        self.stream.flush()

    def close(self) -> None:
        """Removes the live block (the permanent lines stay); later messages are plain."""
        self._closed = True
        if self.tty:
            self._clear()
            self.stream.flush()
