"""Draw one picture per task, all made the same way: ``docs/tasks/<task>.png``.

For each task it collects one expert episode (seed 0, the default ``quick``
preset) into a temporary store with :func:`tacimag.data.collect.collect`, picks
*the moment of contact* and draws that step with
:func:`tacimag.evaluation.video.compose_frame`: front camera, wrist camera,
TacRGB and TacFF side by side, with a footer naming the task, seed, step and
rule.

The moment of contact, from the stored TacFF of the left pad (``N_t``: the sum
of the normal force over the taxels; ``S_t``: the magnitude of the summed shear
vector; step ``t`` is the observation before action ``t``):

* tasks with a gripper (``gear``, ``bulb``, ``sorting``: the episode starts
  with open fingers): the first step with pad contact, ``N_t > 0``;
* tasks that start holding their part (``usb``, ``plug``, ``pih``: the pad is
  in contact from the first step): the part meeting its fixture shows as a
  jump of the TacFF versus the step before, ``rise_t = (S_t - S_{t-1}) +
  (N_t - N_{t-1})``; the picture is the first step ``t >= 1`` whose rise is at
  least half the episode's largest rise, i.e. the onset of the largest jump.
  (The largest *absolute* change is no good: it is the moment the expert lifts
  the part off the rim and the shear drops back, a frame without contact.)

Usage::

    python scripts/task_pictures.py                # all six tasks into docs/tasks/
    python scripts/task_pictures.py --task usb --out /tmp/pictures
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np

from tacimag.data.collect import collect
from tacimag.data.store import EpisodeStore
from tacimag.evaluation.video import compose_frame
from tacimag.sim.tasks import TASKS

DOCS = Path(__file__).resolve().parent.parent / "docs" / "tasks"
PANEL_KEYS = ("rgb_front", "rgb_wrist", "tactile_rgb", "tactile_ff")


def tacff_totals(tactile_ff: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per step: total normal force ``N`` and the magnitude of the total shear ``S``."""
    ff = np.asarray(tactile_ff, dtype=np.float64)
    normal = ff[..., 0].sum(axis=(1, 2))
    shear = np.linalg.norm(ff[..., 1:].sum(axis=(1, 2)), axis=-1)
    return normal, shear


def moment_of_contact(task: str, tactile_ff: np.ndarray) -> tuple[int, str]:
    """The step to draw and the rule that chose it (see the module docstring)."""
    normal, shear = tacff_totals(tactile_ff)
    if TASKS[task].uses_gripper:
        touching = np.flatnonzero(normal > 0.0)
        if len(touching) == 0:
            raise RuntimeError(f"{task}: the pad never touches anything in this episode")
        return int(touching[0]), "first pad contact"
    if len(normal) < 2:
        raise RuntimeError(f"{task}: the episode is too short to compare steps")
    rise = np.diff(shear) + np.diff(normal)
    return int(np.flatnonzero(rise >= 0.5 * rise.max())[0]) + 1, "onset of largest TacFF rise"


def task_picture(task: str, seed: int = 0, panel_height: int = 192) -> tuple[np.ndarray, int, str]:
    """The picture of ``task`` (RGB uint8), the step it shows and the rule."""
    with tempfile.TemporaryDirectory(prefix=f"tacimag_{task}_") as tmp:
        store = collect(task, 1, str(Path(tmp) / "store"), seed=seed)
        episode = EpisodeStore.open(store.path).episode(0, keys=list(PANEL_KEYS))
    step, rule = moment_of_contact(task, episode["tactile_ff"])
    frame = compose_frame(
        {key: episode[key][step] for key in PANEL_KEYS},
        panel_height=panel_height,
        footer=f"{task} seed={seed} step={step} {rule}",
    )
    return frame, step, rule


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", action="append", choices=sorted(TASKS),
                        help="a task to draw (repeat for several; default: all)")
    parser.add_argument("--out", type=Path, default=DOCS, help="folder for <task>.png")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for task in args.task or list(TASKS):
        frame, step, rule = task_picture(task, args.seed)
        path = args.out / f"{task}.png"
        if not cv2.imwrite(str(path), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {path}")
        print(f"{task}: step {step} ({rule}) -> {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
