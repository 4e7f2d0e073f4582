"""Kill points: where the kill-and-resume tests (tests/test_kill_resume.py) strike.

``TACIMAG_TEST_KILL_AT=<point>:<n>`` in a process's environment makes the
n-th call of ``kill_point("<point>")`` in that process SIGKILL the process's
whole process group: the command and its children (collection or evaluation
workers, a study's running unit and the study itself), as ``kill -9`` of a
job does. Tests launch the command with ``start_new_session=True`` so that the
group holds nothing else. Killing at a named line, not after a sleep, makes
the moment of death deterministic.

The points:

* ``store.create``: a new store's root attributes are written, its ``meta/``
  and ``data/`` groups are not;
* ``collect.step``: an expert episode's step, before the episode is stored;
* ``store.commit``: an episode's rows and index entry are on disk, its commit
  record is not;
* ``train.step``: the optimiser has stepped, the step is not finished;
* ``checkpoint.write``: the training state is written into the checkpoint's
  temporary folder, the exported weights are not and the folder is not in place.

Unset (always, outside these tests) a kill point is one dictionary lookup.
"""

from __future__ import annotations

import os
import signal

ENV = "TACIMAG_TEST_KILL_AT"
_counts: dict[str, int] = {}


def kill_point(name: str) -> None:
    """SIGKILL this process group at the ``n``-th call for ``name`` if ``ENV`` asks for it."""
    spec = os.environ.get(ENV)
    if spec is None:
        return
    point, _, n = spec.rpartition(":")
    if point != name:
        return
    _counts[name] = _counts.get(name, 0) + 1
    if _counts[name] == int(n):
        os.killpg(os.getpgrp(), signal.SIGKILL)
