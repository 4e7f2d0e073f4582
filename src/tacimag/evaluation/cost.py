"""What a study costs before it runs: a device profile and each unit's estimated time.

A **device profile** holds the few timings that decide a study's cost on one
machine, measured there by ``tacimag bench profile --preset P [--device D]
--out profile.json`` (the simulator, stage-1 and stage-2 benches at one preset):

==========================  ==================================================
``sim_steps_per_s``         simulator steps per second, every sensor on
``imagination_step_s``      {modality: s per stage-1 training step}
``imagination_b64_s``       {modality: s to imagine 64 frames, 10 DDIM steps}
``policy_step_s``           {configuration: s per stage-2 training step}
``query_s``                 {configuration: s per batch-1 policy query}
``imagination_batch``,      the batch sizes those steps were timed at
``policy_batch``
``cpu_cores``               the machine's cores (rollout workers beyond them
                            do not run at once)
==========================  ==================================================

:func:`unit_costs` turns a plan (``study.build_plan``) into seconds per unit:

================  ============================================================
collect           episodes x max episode steps / sim rate / parallel workers
imagination       steps x step time x (batch / profiled batch)
distill           steps x (the 64-frame imagination time, the teacher's target,
                  + a stage-1 training step) x (batch / 64)
eval-imagination  frames x samples / 64 x the 64-frame imagination time
policy            steps x step time x (batch / profiled batch)
evaluate          rollouts x max episode steps x (1 / sim rate + query time /
                  actions per query) / parallel workers
report            10 s
================  ============================================================

Parallel workers: the unit's ``--workers``, at most the profiled machine's
cores. Collection and evaluation are upper bounds (episodes that succeed end early);
a step's time is taken as proportional to its batch, which holds on a CPU and
overstates a GPU's cost for a smaller batch. ``study --dry-run --profile`` prints
the costs and the wall time with 1 to 16 units side by side
(``study_progress.schedule_finish`` replays the runner's scheduling).
"""

from __future__ import annotations

import json
import platform
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path

REPORT_S = 10.0
SLOTS = (1, 2, 4, 8, 16)


@dataclass(frozen=True)
class DeviceProfile:
    """Step times of one machine at one model preset (module docstring)."""

    device: str
    preset: str
    sim_steps_per_s: float
    imagination_step_s: dict[str, float]
    imagination_b64_s: dict[str, float]
    imagination_batch: int
    policy_step_s: dict[str, float]
    query_s: dict[str, float]
    policy_batch: int
    cpu_cores: int
    measured: str = ""  # when, where and by which command

    @classmethod
    def load(cls, path: str | Path) -> DeviceProfile:
        """A profile written by ``tacimag bench profile``; ValueError (one line) otherwise."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such device profile")
        try:
            data = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{path}: not a device profile (not JSON: {exc})") from None
        fields = set(cls.__dataclass_fields__)
        missing = sorted(fields - {"measured"} - set(data)) if isinstance(data, dict) else []
        if not isinstance(data, dict) or missing:
            raise ValueError(f"{path}: not a device profile (missing {', '.join(missing)}); "
                             "write one with tacimag bench profile --out FILE")
        profile = cls(**{k: v for k, v in data.items() if k in fields})
        profile.check(str(path))
        return profile

    def check(self, where: str = "device profile") -> None:
        numbers = [self.sim_steps_per_s, self.imagination_batch, self.policy_batch, self.cpu_cores,
                   *self.imagination_step_s.values(), *self.imagination_b64_s.values(),
                   *self.policy_step_s.values(), *self.query_s.values()]
        if not all(isinstance(x, (int, float)) and x > 0 and x < float("inf") for x in numbers):
            raise ValueError(f"{where}: every timing must be a positive finite number")

    def save(self, path: str | Path, benches: dict | None = None) -> Path:
        """Write the profile (and, under ``benches``, the bench rows it was made from)."""
        from tacimag.models.checkpoint import write_json

        write_json({**asdict(self), **({"benches": benches} if benches else {})}, path)
        return Path(path)


def measure_profile(preset: str = "quick", device: str = "cpu", task: str = "pih"
                    ) -> tuple[DeviceProfile, dict]:
    """Run the benches that a study's cost depends on, on this machine (minutes at the
    paper preset on a CPU). Returns the profile and the benches' rows."""
    import os

    import torch

    from tacimag.imagination.bench import bench_imagination
    from tacimag.policy.bench import bench_policy
    from tacimag.sim.bench import bench_sim

    sim = bench_sim(task, preset, steps=100)
    imagination = bench_imagination(presets=(preset,), device=device)
    policy = bench_policy(presets=(preset,), device=device, ddpm=False)  # DDIM is the query
    name = (torch.cuda.get_device_name(0) if torch.device(device).type == "cuda"
            else f"CPU, {os.cpu_count()} cores, {torch.get_num_threads()} torch threads")
    now = datetime.now(timezone.utc).isoformat(timespec="seconds")
    profile = DeviceProfile(
        device=name, preset=preset, sim_steps_per_s=sim["env_steps_per_s"],
        imagination_step_s={r["modality"]: r["train_step_ms_fp32"] / 1e3 for r in imagination},
        imagination_b64_s={r["modality"]: r["ddim_latency_ms_b64"] / 1e3 for r in imagination},
        imagination_batch=imagination[0]["batch_size"],
        policy_step_s={r["tactile"]: r["train_step_ms"] / 1e3 for r in policy},
        query_s={r["tactile"]: r["query_ms_ddim10"] / 1e3 for r in policy},
        policy_batch=policy[0]["batch_size"], cpu_cores=os.cpu_count() or 1,
        measured=f"{now}, {platform.node()}, tacimag bench profile --preset {preset} "
                 f"--device {device} (sim: {task})")
    return profile, {"sim": sim, "imagination": imagination, "policy": policy}


def _option(command: list[str], name: str, default: float) -> float:
    return float(command[command.index(name) + 1]) if name in command else default


def _workers(command: list[str], profile: DeviceProfile) -> float:
    return min(_option(command, "--workers", 1), profile.cpu_cores)


def unit_costs(units: list, profile: DeviceProfile) -> dict[str, float]:
    """Estimated seconds of each unit of a plan on the profiled machine (module docstring)."""
    from tacimag.imagination.config import ImaginationConfig
    from tacimag.imagination.distill import DistillationConfig
    from tacimag.policy.config import PolicyConfig
    from tacimag.sim import TASKS

    costs: dict[str, float] = {}
    sim_step = 1.0 / profile.sim_steps_per_s
    for unit in units:
        parts = unit.id.split(":")
        command = unit.command
        if unit.kind == "report":
            costs[unit.id] = REPORT_S
            continue
        task = parts[1]
        max_steps = TASKS[task].max_episode_steps
        if unit.kind == "collect":
            costs[unit.id] = unit.work * max_steps * sim_step / _workers(command, profile)
        elif unit.kind == "imagination":
            modality = parts[2]
            batch = _option(command, "--batch-size",
                            ImaginationConfig.preset(profile.preset, modality).batch_size)
            costs[unit.id] = (unit.work * profile.imagination_step_s[modality]
                              * batch / profile.imagination_batch)
        elif unit.kind == "distill":
            modality = parts[2]
            batch = _option(command, "--batch-size", DistillationConfig.batch_size)
            per_64 = (profile.imagination_b64_s[modality]
                      + profile.imagination_step_s[modality] * 64 / profile.imagination_batch)
            costs[unit.id] = unit.work * per_64 * batch / 64
        elif unit.kind == "eval-imagination":
            frames = _option(command, "--max-frames", 600) * _option(command, "--samples", 8)
            costs[unit.id] = frames / 64 * profile.imagination_b64_s[parts[2]]
        elif unit.kind == "policy":
            batch = _option(command, "--batch-size", profile.policy_batch)
            costs[unit.id] = (unit.work * profile.policy_step_s[parts[2]]
                              * batch / profile.policy_batch)
        elif unit.kind == "evaluate":
            per_query = PolicyConfig.preset(profile.preset, parts[2]).n_action_steps
            step = sim_step + profile.query_s[parts[2]] / per_query
            costs[unit.id] = unit.work * max_steps * step / _workers(command, profile)
        else:
            raise ValueError(f"no cost model for a {unit.kind!r} unit")
    return costs


def measured_unit_costs(units: list, preset: str) -> dict[str, float] | None:
    """Each unit's time from what its kind cost in earlier studies on the 2-core machine
    (``study_progress.MEASURED_COSTS``; quick preset only, else None)."""
    from tacimag.evaluation.study_progress import measured_costs

    kinds = measured_costs(preset)
    if not kinds or any(u.kind not in kinds for u in units):
        return None
    return {u.id: (kinds[u.kind].fixed_s or 0.0) + (kinds[u.kind].seconds_per_item or 0.0)
            * u.work for u in units}


def format_costs(units: list, costs: dict[str, float], done: set[str], source: str) -> str:
    """The total of the units not done, and the wall time with 1-16 units side by side."""
    from tacimag.evaluation.study_progress import format_duration, schedule_finish

    todo = [u for u in units if u.id not in done]
    total = sum(costs[u.id] for u in todo)
    by_kind: dict[str, float] = {}
    for unit in todo:
        by_kind[unit.kind] = by_kind.get(unit.kind, 0.0) + costs[unit.id]
    lines = [f"cost of the {len(todo)} units to run ({source}): {total / 3600:.1f} unit-hours",
             "  " + ", ".join(f"{kind} {format_duration(s)}" for kind, s in by_kind.items())]
    walls = [f"{n}: {format_duration(schedule_finish(units, done, {}, costs, n))}"
             for n in SLOTS]
    lines.append("  wall time with N units side by side (N GPUs or CPU slots): "
                 + ", ".join(walls))
    return "\n".join(lines)


def plan_costs(units: list, done: set[str], preset: str, profile_path: str | None = None
               ) -> tuple[dict[str, float] | None, str]:
    """Each unit's estimated seconds (None where nothing can cost them) and the dry run's
    summary: from the device profile at ``profile_path``, else (quick preset) from what
    the units of earlier studies took."""
    if profile_path:
        profile = DeviceProfile.load(profile_path)
        if profile.preset != preset:
            raise ValueError(f"{profile_path}: profiled at the {profile.preset} preset, the "
                             f"study is at {preset}")
        costs = unit_costs(units, profile)
        return costs, format_costs(units, costs, done, f"{profile.device}, {profile_path}")
    costs = measured_unit_costs(units, preset)
    if costs is None:
        return None, (f"no cost estimate at the {preset} preset without a device profile: "
                      f"measure one with tacimag bench profile --preset {preset} --out FILE, "
                      "then --profile FILE")
    return costs, format_costs(units, costs, done, "as units of earlier studies took, two "
                                                   "side by side on 2 CPU cores")
