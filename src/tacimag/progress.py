"""Progress bars that a study can follow from outside the process.

Every long ``tacimag`` command draws a :class:`ProgressBar` (a tqdm bar). When
the environment variable ``TACIMAG_PROGRESS_FILE`` names a file, as the study
runner sets it for each unit it starts, the bar also keeps that file up to date
with its state: one small JSON object (:class:`BarState`), rewritten at most
once a second and when the bar closes, replaced atomically so that a reader
never sees half a file. A command with several bars in turn (e.g. imagining a
dataset's tactile, then training) leaves the state of the latest one.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from tqdm import tqdm

PROGRESS_FILE_ENV = "TACIMAG_PROGRESS_FILE"
WRITE_INTERVAL_S = 1.0  # a study polls the file about once a second


@dataclass(frozen=True)
class BarState:
    """One progress bar's state, as written to a progress file.

    ``n`` counts from 0 over the whole job; a resumed job starts at
    ``initial`` (e.g. the training step of its last checkpoint), so the work
    done by this process is ``n - initial``, in ``elapsed_s`` seconds.
    """

    desc: str
    n: int
    total: int | None
    initial: int
    unit: str  # what one item is: "step", "ep", "frame"
    elapsed_s: float  # since this process opened the bar

    @property
    def fraction(self) -> float | None:
        """Share of ``total`` done, in [0, 1]; None without a total."""
        if not self.total:
            return None
        return min(1.0, max(0.0, self.n / self.total))

    @property
    def seconds_per_item(self) -> float | None:
        """Wall seconds per item of this process's work; None before its first item."""
        done = self.n - self.initial
        return self.elapsed_s / done if done > 0 else None

    @property
    def remaining_s(self) -> float | None:
        """Seconds until ``total`` at this bar's own rate; None if it has no rate or total."""
        rate = self.seconds_per_item
        if rate is None or self.total is None:
            return None
        return max(0, self.total - self.n) * rate


def read_progress(path: str | Path) -> BarState | None:
    """The state in a progress file; None if there is none (yet) or it is not one."""
    try:
        record = json.loads(Path(path).read_text())
        return BarState(desc=str(record["desc"]), n=int(record["n"]),
                        total=None if record["total"] is None else int(record["total"]),
                        initial=int(record["initial"]), unit=str(record["unit"]),
                        elapsed_s=float(record["elapsed_s"]))
    except (OSError, ValueError, KeyError, TypeError):
        return None


def write_progress(path: str | Path, state: BarState) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(asdict(state)))
    os.replace(tmp, path)  # atomic: the study reads either the old state or the new one


class ProgressBar(tqdm):
    """A tqdm bar that also writes its state to ``$TACIMAG_PROGRESS_FILE`` when it is set.

    Used exactly like ``tqdm``; a disabled bar writes nothing.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        path = os.environ.get(PROGRESS_FILE_ENV)
        self._progress_path = Path(path) if path and not self.disable else None
        self._progress_written = float("-inf")
        self._write_state()

    def _write_state(self, force: bool = True) -> None:
        path = getattr(self, "_progress_path", None)
        if path is None:
            return
        now = time.monotonic()
        if not force and now - self._progress_written < WRITE_INTERVAL_S:
            return
        self._progress_written = now
        total = None if self.total is None else int(self.total)
        state = BarState(desc=str(self.desc), n=int(self.n), total=total,
                         initial=int(self.initial), unit=str(self.unit),
                         elapsed_s=self._time() - self.start_t)
        try:
            write_progress(path, state)
        except OSError:
            pass  # the display is a convenience: never fail the job for it

    def update(self, n=1):
        displayed = super().update(n)
        self._write_state(force=False)
        return displayed

    def close(self):
        if not getattr(self, "disable", True):
            self._write_state()
        super().close()
