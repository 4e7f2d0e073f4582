"""``tacimag study``: the paper's experiment end to end, as a plan of units.

Each unit is one ``tacimag`` command: collect the demonstrations of a task,
train and score stage 1 per task and representation, distil it into a one-step
student and score that (the imagination the ``*_imag`` policies read), train
stage 2 per task x configuration x seed, evaluate each policy, write the
report. Units form a dependency graph; ``--dry-run`` prints it, ``--plan-out jobs.json`` writes it
for a cluster scheduler, ``--jobs N`` runs independent units side by side, and
``--executor ray`` runs them as tasks on a Ray cluster (``executors``).

Resumable: a finished unit leaves ``units/<id>.json`` holding a hash of its
command and of its dependencies' hashes. A rerun skips units whose hash
matches and redoes a unit whose inputs or configuration changed (and every unit
downstream of it); killing a study loses at most the units in progress, and
the commands themselves resume (collection appends, training resumes from its
last checkpoint).

Each unit's output goes to ``logs/<id>.log``; its progress bar also keeps
``logs/<id>.progress.json`` (``tacimag.progress``), from which the console
shows the study's progress and time left (``study_progress``).
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import TextIO

from tacimag.evaluation.executors import Executor, LocalExecutor
from tacimag.evaluation.study_progress import (
    StudyDisplay,
    StudyProgress,
    format_duration,
    measured_costs,
)
from tacimag.policy.config import TACTILE_CONFIGS
from tacimag.progress import PROGRESS_FILE_ENV


@dataclass(frozen=True)
class StudySettings:
    """Sizes of one study (the ``quick`` preset fits a 2-core CPU)."""

    episodes: int = 50
    # 5,000: at 1,500 the sorting TacFF model drew no dimple texture at all, and
    # ff_imag fell below vision; by 5,000 it draws the golf ball's texture on
    # held-out episodes and beats the nearest-neighbour baseline on contact
    # frames (docs/results.md); ~15-25 min a model on one core
    imagination_steps: int = 5000
    # The *_imag policies of these representations read a student distilled from the
    # stage-1 model (``tacimag distill-imagination``) that imagines in
    # ``imagination_student_steps`` DDIM steps; the others read the 10-step model. TacFF,
    # one step: within 0.001 in cosine of the teacher on the held-out episodes of five
    # tasks, about a fifth of its latency, and on pih 153/300 successes for policies on
    # its fields against 160/300 on the teacher's (docs/imagination.md); 600 steps took
    # 6-9 min a model on one core. TacRGB, one step (sorting): SSIM 0.950 against the
    # teacher's 0.950 at 10 steps, 0.14 of its latency; 600 steps took 33 min beside
    # two trainings. No rgb_imag policy on a TacRGB student has been rolled out yet.
    distilled_modalities: tuple[str, ...] = ("tacff", "tacrgb")
    imagination_student_steps: int = 1
    distill_steps: int = 600
    # 4,000 steps at batch 32: sorting's vision and ff_real policies have
    # plateaued by 3,000 (docs/results.md); ~11 min a policy on one core
    policy_steps: int = 4000
    policy_batch_size: int = 32
    checkpoint_every: int = 500
    eval_checkpoints: int = 3
    eval_inits: int = 20
    workers: int = 2
    videos: int = 1

    @classmethod
    def preset(cls, name: str) -> StudySettings:
        presets = {
            "quick": cls(),
            # distillation in the quick preset's proportion to stage 1 (600 / 5,000 steps)
            "paper": cls(episodes=100, imagination_steps=50000, distill_steps=6000,
                         policy_steps=100000,
                         checkpoint_every=5000, eval_checkpoints=10, eval_inits=50, workers=8,
                         videos=2),
            # a few minutes, for a first look and for tests
            "tiny": cls(episodes=3, imagination_steps=20, distill_steps=4, policy_steps=20,
                        policy_batch_size=8,
                        checkpoint_every=10, eval_checkpoints=1, eval_inits=2, workers=2,
                        videos=1),
        }
        if name not in presets:
            raise ValueError(f"unknown study preset {name!r}; choose one of {sorted(presets)}")
        return presets[name]


@dataclass
class Unit:
    id: str
    kind: str
    command: list[str]
    deps: list[str] = field(default_factory=list)
    output: str = ""  # folder or file the unit owns (cleared when it is redone)
    # its size for the time-left estimate: items its progress bar counts, in work_unit
    # ("ep": episodes or rollouts, "step": training steps); 1 and "" for a unit without a bar
    work: int = 1
    work_unit: str = ""
    # what it asks of a cluster (``executors.RayExecutor``; not part of its hash): CPUs
    # (a collection's or an evaluation's workers), and a GPU when the cluster has one
    cpus: int = 1
    wants_gpu: bool = False


def _tacimag() -> list[str]:
    return [sys.executable, "-m", "tacimag.cli"]


def build_plan(out: str, tasks: list[str], tactile: list[str], seeds: list[int],
               preset: str = "quick", settings: StudySettings | None = None) -> list[Unit]:
    """The units of a study, in a valid execution order."""
    from tacimag.sim import TASKS

    s = settings or StudySettings.preset("quick" if preset == "paper" else preset)
    model_preset = "paper" if preset == "paper" else "quick"
    for task in tasks:
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; available: {', '.join(sorted(TASKS))}")
    for name in tactile:
        if name not in TACTILE_CONFIGS:
            raise ValueError(f"unknown configuration {name!r}; choose from "
                             f"{', '.join(TACTILE_CONFIGS)}")
    root = Path(out)
    units: list[Unit] = []
    for task in tasks:
        data = str(root / "data" / f"{task}.zarr")
        units.append(Unit(f"collect:{task}", "collect", [
            "collect", "--task", task, "--episodes", str(s.episodes), "--out", data,
            "--seed", "0", "--workers", str(s.workers), "--append", "--preset", model_preset],
            output=data, work=s.episodes, work_unit="ep", cpus=s.workers))
        # a stage-1 model (and its fidelity) for each representation a configuration imagines
        modalities = sorted({TACTILE_CONFIGS[t][0] for t in tactile
                             if TACTILE_CONFIGS[t][1] == "imagined"})
        # what the *_imag policies of each representation read: (unit, model folder)
        imagined = {m: (f"distill:{task}:{m}", str(root / task / f"imag-{m}-student"))
                    if m in s.distilled_modalities else
                    (f"imagination:{task}:{m}", str(root / task / f"imag-{m}"))
                    for m in modalities}
        for modality in modalities:
            model = str(root / task / f"imag-{modality}")
            units.append(Unit(f"imagination:{task}:{modality}", "imagination", [
                "train-imagination", "--data", data, "--modality", modality, "--out", model,
                "--preset", model_preset, "--steps", str(s.imagination_steps)],
                deps=[f"collect:{task}"], output=model, work=s.imagination_steps,
                work_unit="step", wants_gpu=True))
            units.append(Unit(f"eval-imagination:{task}:{modality}", "eval-imagination", [
                "eval-imagination", "--model", model, "--data", data, "--max-frames", "600"],
                deps=[f"imagination:{task}:{modality}"]))
            if modality in s.distilled_modalities:
                student = imagined[modality][1]
                units.append(Unit(f"distill:{task}:{modality}", "distill", [
                    "distill-imagination", "--model", model, "--data", data, "--out", student,
                    "--preset", model_preset,
                    "--student-steps", str(s.imagination_student_steps),
                    "--steps", str(s.distill_steps),
                    "--checkpoint-every", str(max(1, s.distill_steps // 4))],
                    deps=[f"imagination:{task}:{modality}"], output=student,
                    work=s.distill_steps, work_unit="step", wants_gpu=True))
                units.append(Unit(f"eval-imagination:{task}:{modality}:student",
                                  "eval-imagination", [
                    "eval-imagination", "--model", student, "--data", data,
                    "--max-frames", "600"], deps=[f"distill:{task}:{modality}"]))
        for name in tactile:
            modality, source = TACTILE_CONFIGS[name]
            for seed in seeds:
                run = str(root / task / name / f"seed{seed}")
                command = ["train-policy", "--data", data, "--tactile", name, "--out", run,
                           "--preset", model_preset, "--steps", str(s.policy_steps),
                           "--seed", str(seed), "--batch-size", str(s.policy_batch_size),
                           "--checkpoint-every", str(s.checkpoint_every)]
                deps = [f"collect:{task}"]
                if source == "imagined":
                    unit_id, folder = imagined[modality]
                    command += ["--imagination", folder]
                    deps.append(unit_id)
                units.append(Unit(f"policy:{task}:{name}:seed{seed}", "policy", command,
                                  deps=deps, output=run, work=s.policy_steps,
                                  work_unit="step", wants_gpu=True))
                units.append(Unit(f"evaluate:{task}:{name}:seed{seed}", "evaluate", [
                    "evaluate", "--run", run, "--checkpoints", str(s.eval_checkpoints),
                    "--inits", str(s.eval_inits), "--workers", str(s.workers),
                    "--videos", str(s.videos)], deps=[f"policy:{task}:{name}:seed{seed}"],
                    work=s.eval_checkpoints * s.eval_inits, work_unit="ep", cpus=s.workers))
    units.append(Unit("report", "report", ["report", "--study", str(root)],
                      deps=[u.id for u in units if u.kind in ("evaluate", "eval-imagination")]))
    return units


def unit_hashes(units: list[Unit]) -> dict[str, str]:
    """Hash of each unit's command and of its dependencies' hashes."""
    hashes: dict[str, str] = {}
    for unit in units:
        text = json.dumps([unit.command, [hashes[d] for d in unit.deps]])
        hashes[unit.id] = hashlib.sha256(text.encode()).hexdigest()[:16]
    return hashes


def plan_json(units: list[Unit]) -> dict:
    hashes = unit_hashes(units)
    return {"units": [{**asdict(u), "hash": hashes[u.id],
                       "shell": " ".join(["tacimag", *u.command])} for u in units]}


def format_plan(units: list[Unit], done: set[str] | None = None,
                costs: dict[str, float] | None = None) -> str:
    """One entry per unit: done or to do, its dependencies, its command, and with
    ``costs`` (seconds per unit id; ``cost.unit_costs``) its estimated time."""
    done = done or set()
    lines = []
    for u in units:
        state = "done" if u.id in done else "todo"
        deps = f"  (after {', '.join(u.deps)})" if u.deps and u.kind != "report" else ""
        if u.kind == "report":
            deps = f"  (after all {len(u.deps)} evaluations)"
        cost = f"  ~{format_duration(costs[u.id])}" if costs is not None else ""
        lines.append(f"[{state}] {u.id}{cost}{deps}\n        tacimag {' '.join(u.command)}")
    return "\n".join(lines)


def _marker(root: Path, unit_id: str) -> Path:
    return root / "units" / (unit_id.replace(":", "__") + ".json")


def finished_units(root: Path, units: list[Unit]) -> set[str]:
    """Units whose marker matches their current hash."""
    hashes = unit_hashes(units)
    done = set()
    for unit in units:
        marker = _marker(root, unit.id)
        if marker.is_file():
            try:
                if json.loads(marker.read_text()).get("hash") == hashes[unit.id]:
                    done.add(unit.id)
            except json.JSONDecodeError:
                pass
    return done


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _log_file(root: Path, unit_id: str) -> Path:
    return root / "logs" / (unit_id.replace(":", "__") + ".log")


def _progress_file(root: Path, unit_id: str) -> Path:
    """Where a unit's progress bar keeps its state (``tacimag.progress``) for the console."""
    return root / "logs" / (unit_id.replace(":", "__") + ".progress.json")


def _die_with_parent() -> None:
    """In a unit's subprocess (Linux): end when the process that started it ends, so that
    a killed study (or Ray worker) leaves no unit running on unseen."""
    import ctypes
    import signal

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def run_unit(root: Path, unit: Unit, unit_hash: str, threads: int | None = None,
             cwd: str | None = None, env: dict[str, str] | None = None) -> None:
    """Run one unit's command to its end and leave its marker; raise if it fails.

    ``threads``: its torch threads (None: the default); ``cwd``: the folder its
    relative paths (``root``, the command's) are relative to (default: this
    process's); ``env``: variables added to its environment.
    """
    if cwd is not None:
        root = Path(cwd) / root
    marker = _marker(root, unit.id)
    output = Path(cwd or ".") / unit.output if unit.output else None
    if marker.exists():  # stale: its inputs or configuration changed
        marker.unlink()
        retrained = unit.kind in ("imagination", "distill", "policy")
        if output is not None and output.exists() and retrained:
            # the command refuses a folder trained with other settings: start it afresh
            shutil.rmtree(output)
    started, t0 = _now(), time.time()
    log_file = _log_file(root, unit.id)
    log_file.parent.mkdir(parents=True, exist_ok=True)
    progress_file = _progress_file(root, unit.id)
    progress_file.unlink(missing_ok=True)  # an earlier run's state is not this run's
    env = dict(os.environ, **(env or {}), PYTHONUNBUFFERED="1",
               **{PROGRESS_FILE_ENV: str(progress_file.resolve())})
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    with open(log_file, "a") as f:
        proc = subprocess.run([*_tacimag(), *unit.command], stdout=f, stderr=subprocess.STDOUT,
                              env=env, cwd=cwd,
                              preexec_fn=_die_with_parent if sys.platform == "linux" else None)
    if proc.returncode != 0:
        tail = log_file.read_text().strip().splitlines()[-1:] or ["(no output)"]
        raise RuntimeError(f"study unit {unit.id} failed (exit {proc.returncode}): {tail[0]} "
                           f"-- see {log_file}")
    marker.parent.mkdir(parents=True, exist_ok=True)
    marker.write_text(json.dumps({"id": unit.id, "kind": unit.kind, "command": unit.command,
                                  "hash": unit_hash, "started": started, "finished": _now(),
                                  "duration_s": time.time() - t0}, indent=2))


def run_units(root: Path, units: list[Unit], done: set[str], executor: Executor | None = None,
              display: StudyDisplay | None = None,
              before_start: Callable[[Unit], None] | None = None) -> None:
    """Run the units of a plan not done, each after its dependencies, on ``executor``
    (default: one local unit at a time; ``executors``).

    The console (``display``; by default one on stdout that knows ``done``, the
    ids already finished; a given display's progress holds them itself) shows a
    ``start``/``done`` line per unit and, between them, the study's progress and
    time left. ``before_start(unit)`` is called just before a unit starts.
    """
    hashes = unit_hashes(units)
    executor = executor or LocalExecutor(1)
    if display is None:
        display = StudyDisplay(StudyProgress(units, done, executor.parallelism))
    progress = display.progress
    pending = {u.id: u for u in units if u.id not in progress.done}
    running: dict = {}
    try:
        while pending or running:
            ready = [u for u in pending.values() if all(d in progress.done for d in u.deps)]
            if executor.capacity is not None:
                ready = ready[: executor.capacity - len(running)]
            for unit in ready:
                if before_start is not None:
                    before_start(unit)
                progress.start(unit.id, _progress_file(root, unit.id))
                display.message(f"start {unit.id}")
                running[executor.submit(root, unit, hashes[unit.id])] = unit.id
                pending.pop(unit.id)
            if not running:
                raise RuntimeError("study plan has unsatisfiable dependencies")
            for handle in executor.wait(list(running), timeout=display.tick_s):
                unit_id = running.pop(handle)
                executor.result(handle)  # re-raises a failed unit
                duration = progress.finish(unit_id)
                display.message(f"done  {unit_id}  ({format_duration(duration)}; "
                                f"{len(progress.done)}/{len(units)} units done)")
            display.refresh()
    finally:
        display.close()  # before the executor waits for units still running
        executor.close()


def _versions() -> dict:
    import mujoco
    import torch

    import tacimag

    return {"tacimag": tacimag.__version__, "torch": torch.__version__,
            "mujoco": mujoco.__version__, "python": platform.python_version()}


def run_study(out: str, tasks: list[str], tactile: list[str], seeds: list[int],
              preset: str = "quick", jobs: int = 1, settings: StudySettings | None = None,
              console: TextIO | None = None, executor: Executor | None = None) -> Path:
    """Run a study's plan (``build_plan``), skipping the units already done, on
    ``executor`` (default: ``jobs`` local units side by side), and show its progress
    on ``console`` (default stdout; ``StudyDisplay``)."""
    root = Path(out)
    units = build_plan(out, tasks, tactile, seeds, preset, settings)
    s = settings or StudySettings.preset("quick" if preset == "paper" else preset)
    root.mkdir(parents=True, exist_ok=True)
    study_file = root / "study.json"
    info = {"tasks": tasks, "tactile": tactile, "seeds": seeds, "preset": preset,
            "settings": asdict(s), "versions": _versions(),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.platform()}",
            "started": _now(), "finished": None}
    study_file.write_text(json.dumps(info, indent=2))
    done = finished_units(root, units)
    # a unit downstream of one that must run is not done either
    for unit in units:
        if any(d not in done for d in unit.deps):
            done.discard(unit.id)
    executor = executor or LocalExecutor(jobs)
    progress = StudyProgress(units, done, executor.parallelism, costs=measured_costs(preset))
    display = StudyDisplay(progress, console)
    display.message(f"study {root}: {len(units)} units, {len(done)} already done, "
                    f"{len(units) - len(done)} to run (logs in {root / 'logs'})")

    def before_start(unit: Unit) -> None:
        if unit.kind == "report":
            # every experiment unit is done: the report may call the study finished
            info["finished"] = _now()
            study_file.write_text(json.dumps(info, indent=2))

    run_units(root, units, done, executor, display, before_start)
    display.message(f"study done: {len(progress.done)}/{len(units)} units, "
                    f"{format_duration(progress.elapsed())}")
    if info["finished"] is None:  # nothing was left to run
        info["finished"] = _now()
        study_file.write_text(json.dumps(info, indent=2))
    return root


# the small files of a study worth keeping in git: what the report is rebuilt from
SUMMARY_FILES = ("study.json", "eval.json", "metrics.json", "metrics.md", "config.json",
                 "run.json", "log.jsonl")
SUMMARY_LIMIT_BYTES = 2_000_000  # per file; weights and datasets never qualify


def save_summaries(study_dir: str | Path, out: str | Path) -> list[Path]:
    """Copy a study's summaries (``SUMMARY_FILES`` and ``units/``), keeping the
    folder layout, into ``out`` (created; files there are replaced). Weights,
    datasets, videos and logs of progress bars stay behind. Returns the files written."""
    import shutil

    root, dest = Path(study_dir), Path(out)
    if not (root / "study.json").is_file():
        raise FileNotFoundError(f"{root}: no study.json, so not a study folder")
    if dest.resolve() == root.resolve():
        raise ValueError("--save-summaries must name another folder than the study")
    written = []
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root)
        if not path.is_file() or rel.parts[0] in ("data", "logs", "figures"):
            continue
        keep = path.name in SUMMARY_FILES or rel.parts[0] == "units"
        if keep and path.stat().st_size <= SUMMARY_LIMIT_BYTES and "checkpoints" not in rel.parts:
            target = dest / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, target)
            written.append(target)
    return written
