"""The study runner's console: overall progress, one live bar per running unit, time left.

Each unit the runner starts writes its progress bar's state to a small JSON
file (``tacimag.progress``); :class:`StudyProgress` polls those files and
estimates the time left, and :class:`StudyDisplay` shows it: redrawn in place
on a terminal, as plain lines at an interval anywhere else (a pipe, CI, a log
file), so that logs hold no carriage-return redraws.

How the time left is estimated: every unit has a size in items (``Unit.work``:
episodes to collect, training steps, rollouts; 1 for a unit without a bar).

* A running unit's remaining items come from its own bar, at its own rate
  (wall seconds per item this run); before its first item, at its kind's rate.
* A kind's rate (seconds per item) is that of this run's units of the kind:
  the finished ones (duration / size, start-up included) and the running ones
  (their bars); before any has run, the rate measured in an earlier study on
  the 2-core machine (:data:`MEASURED_COSTS`, quick preset only).
* The units left are then scheduled as the runner schedules them (plan order,
  after their dependencies, ``jobs`` at a time), and the time left is when the
  last one would finish. Where some unit's time is not known (a kind with no
  rate yet), it counts as 0 and the estimate is shown as a lower bound.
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
class MeasuredCost:
    """Wall time of finished study units of one kind: ``seconds`` for ``items`` together."""

    seconds: float
    items: int
    source: str

    @property
    def seconds_per_item(self) -> float:
        return self.seconds / self.items


_DEMO = ("results/demo/units: `tacimag demo`, 2026-12-16, idle 2-core machine, "
         "2 units side by side (BENCHMARKS.md)")
_SORTING = ("results/study-sorting/units: quick study, 2026-12-16, 2-core machine, "
            "2 units side by side, machine shared")
# seconds per item of each unit kind at the quick preset, two units side by side on 2 cores
MEASURED_COSTS: dict[str, MeasuredCost] = {
    "collect": MeasuredCost(25.8, 50, _DEMO),  # 50 sorting episodes
    "policy": MeasuredCost(320.4 + 416.5, 2 * 3000, _DEMO),  # vision, ff_real, batch 32
    "evaluate": MeasuredCost(91.3 + 52.8, 2 * 60, _DEMO),  # rollouts
    "report": MeasuredCost(1.0, 1, _DEMO),
    "imagination": MeasuredCost(461.9 + 514.9, 2 * 1500, _SORTING),  # TacFF steps
    "eval-imagination": MeasuredCost(20.5 + 14.5, 2, _SORTING),
}


def measured_costs(preset: str) -> dict[str, float]:
    """Seconds per item of each unit kind before a study has measured its own (quick only)."""
    if preset != "quick":
        return {}
    return {kind: cost.seconds_per_item for kind, cost in MEASURED_COSTS.items()}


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
                 costs: dict[str, float] | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.units = list(units)
        self.by_id = {u.id: u for u in self.units}
        self.done = set(done)
        self.jobs = max(1, jobs)
        self.costs = dict(costs or {})
        self.clock = clock
        self.started_at = clock()
        self.running: dict[str, float] = {}  # id -> when it started
        self.files: dict[str, Path] = {}
        self.bars: dict[str, BarState] = {}
        self.durations: dict[str, float] = {}  # units finished in this run

    def start(self, unit_id: str, progress_file: str | Path | None = None) -> None:
        self.running[unit_id] = self.clock()
        if progress_file is not None:
            self.files[unit_id] = Path(progress_file)

    def finish(self, unit_id: str) -> float:
        """Marks a unit done; returns how long it ran."""
        duration = self.clock() - self.running.pop(unit_id)
        self.durations[unit_id] = duration
        self.done.add(unit_id)
        self.files.pop(unit_id, None)
        self.bars.pop(unit_id, None)
        return duration

    def poll(self) -> None:
        """Reads the progress file of every running unit."""
        for unit_id, path in self.files.items():
            bar = read_progress(path)
            if bar is not None:
                self.bars[unit_id] = bar

    def elapsed(self) -> float:
        return self.clock() - self.started_at

    def unit_elapsed(self, unit_id: str) -> float:
        return self.clock() - self.running[unit_id]

    def _is_main_bar(self, unit_id: str, bar: BarState) -> bool:
        """Whether the bar counts the unit's own work (not a phase before it)."""
        work_unit = self.by_id[unit_id].work_unit
        return bool(work_unit) and bar.unit == work_unit

    def seconds_per_item(self, kind: str) -> float | None:
        """This run's rate for a unit kind, else the measured one, else None."""
        seconds = items = 0.0
        for unit_id, duration in self.durations.items():
            unit = self.by_id[unit_id]
            if unit.kind == kind:
                seconds, items = seconds + duration, items + max(1, unit.work)
        for unit_id, bar in self.bars.items():
            if self.by_id[unit_id].kind == kind and self._is_main_bar(unit_id, bar) \
                    and bar.n > bar.initial:
                seconds, items = seconds + bar.elapsed_s, items + bar.n - bar.initial
        if items:
            return seconds / items
        return self.costs.get(kind)

    def unit_left(self, unit_id: str) -> float | None:
        """Seconds until the unit is done; None if not known yet."""
        unit = self.by_id[unit_id]
        rate = self.seconds_per_item(unit.kind)
        whole = None if rate is None else max(1, unit.work) * rate
        if unit_id not in self.running:
            return whole
        bar = self.bars.get(unit_id)
        if bar is None:  # still starting: its kind's whole time, less what it has run
            return None if whole is None else max(0.0, whole - self.unit_elapsed(unit_id))
        if self._is_main_bar(unit_id, bar):
            own = bar.seconds_per_item or rate
            total = bar.total if bar.total is not None else unit.work
            return None if own is None else max(0, total - bar.n) * own
        phase = bar.remaining_s  # e.g. imagining the dataset's tactile before training
        return None if phase is None or whole is None else phase + whole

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

    def unit_line(self, unit_id: str, bar_width: int | None = 20) -> str:
        """One running unit: its bar (``bar_width`` None: none), count, time run, time left."""
        bar = self.bars.get(unit_id)
        elapsed = format_duration(self.unit_elapsed(unit_id))
        left = self.unit_left(unit_id)
        left_text = "" if left is None else f", ~{format_duration(left)} left"
        if bar is None:
            return f"{unit_id}  starting, {elapsed} so far{left_text}"
        fraction = bar.fraction
        count = f"{bar.n}/{bar.total}" if bar.total is not None else f"{bar.n}"
        count += f" {bar.unit}"
        if not self._is_main_bar(unit_id, bar) and bar.desc:
            count += f" ({bar.desc})"
        shown = f"{fraction:4.0%} {count}" if fraction is not None else count
        if bar_width is not None and fraction is not None:
            shown = f"{text_bar(fraction, bar_width)} {shown}"
        return f"{unit_id}  {shown}, {elapsed} so far{left_text}"


class StudyDisplay:
    """Shows a :class:`StudyProgress` on ``stream``.

    On a terminal the overall line and one line per running unit are redrawn in
    place (every :meth:`refresh`), below the permanent lines of :meth:`message`
    (``start``/``done``). Elsewhere the same lines are printed plainly, once
    every ``plain_interval_s`` seconds.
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
        self._last_plain = progress.clock()

    def _columns(self) -> int:
        return self.width or shutil.get_terminal_size((100, 24)).columns

    def live_lines(self) -> list[str]:
        p = self.progress
        lines = [p.overall_line()]
        lines += ["  " + p.unit_line(uid, bar_width=20 if self.tty else None)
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
        if self.tty:
            self._clear()
            self.stream.write(text + "\n")
            self.progress.poll()
            self._draw()
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def refresh(self) -> None:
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
        """Removes the live block (the permanent lines stay)."""
        if self.tty:
            self._clear()
            self.stream.flush()
