"""A tiny study end to end: killed mid-way, resumed without redoing finished units."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tacimag.cli import main
from tacimag.evaluation.report import read_study
from tacimag.evaluation.study import StudySettings, build_plan, finished_units, unit_hashes

TASKS, TACTILE, SEEDS = ["pih"], ["vision", "ff_imag"], [0]
ARGS = ["--tasks", "pih", "--tactile", "vision,ff_imag", "--seeds", "0", "--size", "tiny"]


def markers(root: Path) -> dict[str, dict]:
    return {json.loads(p.read_text())["id"]: json.loads(p.read_text())
            for p in (root / "units").glob("*.json")}


@pytest.mark.slow
def test_tiny_study_survives_a_kill_and_completes(tmp_path, capsys):
    root = tmp_path / "study"
    cmd = [sys.executable, "-m", "tacimag.cli", "study", *ARGS, "--out", str(root)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if "imagination:pih:tacff" in markers(root) if (root / "units").exists() else False:
            break
        time.sleep(0.5)
    # kill the whole process group mid-study (the running unit dies with it)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    before = markers(root)
    assert "collect:pih" in before and "imagination:pih:tacff" in before
    assert "report" not in before

    code = main(["study", *ARGS, "--out", str(root)])
    assert code == 0
    after = markers(root)
    # finished units were not redone
    for unit_id, marker in before.items():
        assert after[unit_id]["finished"] == marker["finished"], unit_id
    units = build_plan(str(root), TASKS, TACTILE, SEEDS, "quick", StudySettings.preset("tiny"))
    assert set(after) == {u.id for u in units}

    # the dry run lists the same units the run executed, all done now
    capsys.readouterr()
    assert main(["study", *ARGS, "--out", str(root), "--dry-run"]) == 0
    # "[done] <id>  ~<cost>  (after ...)": the id ends at the first double space
    listed = [line.split("] ", 1)[1].split("  ")[0] for line in
              capsys.readouterr().out.splitlines() if line.startswith("[")]
    assert listed == [u.id for u in units]
    assert finished_units(root, units) == set(listed)

    # the report has its tables and pictures
    md = (root / "report.md").read_text()
    assert "vision" in md and "ff_imag" in md
    html = (root / "report.html").read_text()
    assert "<table" in html and "data:image/png;base64" in html
    for run in ("vision", "ff_imag"):
        report = json.loads((root / "pih" / run / "seed0" / "eval.json").read_text())
        assert report["n_rollouts"] == 2 and "json_sha256" in report  # sealed
    # and what evaluate wrote passes the report's checks
    assert not [w for w in read_study(root).warnings if "eval.json" in w]

    # the summaries outlive the machine: no weights or data, and the report's
    # success table rebuilt from them alone is the study's own
    saved = tmp_path / "results" / "study"
    assert main(["report", "--study", str(root), "--save-summaries", str(saved)]) == 0
    names = {p.name for p in saved.rglob("*") if p.is_file()}
    assert {"study.json", "eval.json", "config.json"} <= names
    assert not any(n.endswith((".safetensors", ".zarr", ".mp4")) for n in names)
    assert not (saved / "data").exists()
    assert main(["report", "--study", str(saved)]) == 0

    def success_table(md: str) -> str:
        return md.split("## 1.", 1)[1].split("## 2.", 1)[0]

    assert success_table((saved / "report.md").read_text()) == success_table(
        (root / "report.md").read_text())


def test_changed_settings_change_the_hashes_downstream(tmp_path):
    tiny = StudySettings.preset("tiny")
    a = unit_hashes(build_plan(str(tmp_path), TASKS, TACTILE, SEEDS, "quick", tiny))
    more = StudySettings(**{**tiny.__dict__, "imagination_steps": tiny.imagination_steps + 1})
    b = unit_hashes(build_plan(str(tmp_path), TASKS, TACTILE, SEEDS, "quick", more))
    assert a["collect:pih"] == b["collect:pih"]
    assert a["policy:pih:vision:seed0"] == b["policy:pih:vision:seed0"]
    for changed in ("imagination:pih:tacff", "policy:pih:ff_imag:seed0",
                    "evaluate:pih:ff_imag:seed0", "report"):
        assert a[changed] != b[changed], changed


def test_imagined_policies_read_a_distilled_student_unless_told_otherwise(tmp_path):
    tiny = StudySettings.preset("tiny")
    units = {u.id: u for u in build_plan(str(tmp_path), TASKS, TACTILE, SEEDS, "quick", tiny)}
    distill, policy = units["distill:pih:tacff"], units["policy:pih:ff_imag:seed0"]
    student = str(tmp_path / "pih" / "imag-tacff-student")
    assert distill.deps == ["imagination:pih:tacff"] and distill.output == student
    assert distill.command[distill.command.index("--steps") + 1] == str(tiny.distill_steps)
    assert policy.command[policy.command.index("--imagination") + 1] == student
    assert "distill:pih:tacff" in policy.deps
    assert units["eval-imagination:pih:tacff:student"].deps == ["distill:pih:tacff"]
    assert "eval-imagination:pih:tacff:student" in units["report"].deps
    # the distillation's length reaches the imagined policy, not the vision one
    longer = StudySettings(**{**tiny.__dict__, "distill_steps": tiny.distill_steps + 1})
    a = unit_hashes(list(units.values()))
    b = unit_hashes(build_plan(str(tmp_path), TASKS, TACTILE, SEEDS, "quick", longer))
    assert a["imagination:pih:tacff"] == b["imagination:pih:tacff"]
    assert a["policy:pih:vision:seed0"] == b["policy:pih:vision:seed0"]
    assert a["policy:pih:ff_imag:seed0"] != b["policy:pih:ff_imag:seed0"]

    # rgb_imag reads its TacRGB student the same way
    units = {u.id: u for u in build_plan(str(tmp_path), TASKS, ["rgb_imag"], SEEDS, "quick",
                                         tiny)}
    assert units["distill:pih:tacrgb"].deps == ["imagination:pih:tacrgb"]
    policy = units["policy:pih:rgb_imag:seed0"]
    assert policy.command[policy.command.index("--imagination") + 1] == str(
        tmp_path / "pih" / "imag-tacrgb-student")

    teacher_only = StudySettings(**{**tiny.__dict__, "distilled_modalities": ()})
    units = {u.id: u for u in build_plan(str(tmp_path), TASKS, TACTILE, SEEDS, "quick",
                                         teacher_only)}
    assert not [u for u in units.values() if u.kind == "distill"]
    policy = units["policy:pih:ff_imag:seed0"]
    assert policy.command[policy.command.index("--imagination") + 1] == str(
        tmp_path / "pih" / "imag-tacff")
    assert "imagination:pih:tacff" in policy.deps


def test_plan_out_writes_every_unit_with_its_command(tmp_path, capsys):
    plan = tmp_path / "jobs.json"
    assert main(["study", *ARGS, "--out", str(tmp_path / "s"), "--plan-out", str(plan)]) == 0
    jobs = json.loads(plan.read_text())["units"]
    ids = [j["id"] for j in jobs]
    assert ids[0] == "collect:pih" and ids[-1] == "report"
    for job in jobs:
        assert job["shell"].startswith("tacimag ") and all(d in ids for d in job["deps"])
    assert not (tmp_path / "s").exists()  # planning runs nothing


def test_unknown_configuration_is_one_error_line(tmp_path, capsys):
    code = main(["study", "--tasks", "pih", "--tactile", "touch", "--out", str(tmp_path / "s")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "touch" in err[0]


@pytest.mark.parametrize("extra, named", [
    (["--executor", "ray", "--jobs", "2"], "--jobs"),
    (["--address", "auto"], "--address"),
])
def test_executor_options_that_do_not_go_together_are_one_error_line(tmp_path, capsys, extra,
                                                                     named):
    code = main(["study", *ARGS, "--out", str(tmp_path / "s"), *extra])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and named in err[0]
    assert not (tmp_path / "s").exists()  # refused before anything runs


def test_ray_tasks_ask_for_the_workers_cpus_and_a_gpu_only_to_train():
    from tacimag.evaluation.executors import RayExecutor

    units = {u.kind: u for u in build_plan("s", TASKS, TACTILE, SEEDS, "quick",
                                           StudySettings(workers=8))}
    executor = object.__new__(RayExecutor)  # its resource rule, without a cluster
    executor.gpus, executor.node_cpus = 4, 16
    asked = {kind: executor.resources(unit) for kind, unit in units.items()}
    assert asked["policy"] == asked["imagination"] == asked["distill"] == {"num_cpus": 1,
                                                                           "num_gpus": 1}
    assert asked["collect"] == asked["evaluate"] == {"num_cpus": 8, "num_gpus": 0}
    assert asked["report"] == asked["eval-imagination"] == {"num_cpus": 1, "num_gpus": 0}
    executor.gpus, executor.node_cpus = 0, 2  # a CPU cluster of 2-core nodes
    assert executor.resources(units["policy"]) == {"num_cpus": 1, "num_gpus": 0}
    assert executor.resources(units["evaluate"]) == {"num_cpus": 2, "num_gpus": 0}


def test_videos_sets_each_evaluations_videos_and_refuses_a_negative_count(tmp_path, capsys):
    plan = tmp_path / "jobs.json"
    assert main(["study", *ARGS, "--out", str(tmp_path / "s"), "--videos", "0",
                 "--plan-out", str(plan)]) == 0
    evaluations = [j for j in json.loads(plan.read_text())["units"] if j["kind"] == "evaluate"]
    assert evaluations and all(j["command"][-2:] == ["--videos", "0"] for j in evaluations)
    capsys.readouterr()
    code = main(["study", *ARGS, "--out", str(tmp_path / "s"), "--videos", "-1", "--dry-run"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "videos" in err[0]
