"""kill -9 at a chosen moment, then rerun: the result is the uninterrupted run's, byte for byte.

Each killed run is the real command (``python -m tacimag.cli ...``) in a session
of its own, with ``TACIMAG_TEST_KILL_AT=<point>:<n>`` (``tacimag.testing_hooks``):
the n-th time it reaches the named point it SIGKILLs its process group, so the
moment of death is fixed, not a matter of timing. The rerun (in-process, through
``tacimag.cli.main``) must finish the work, and what it leaves must equal what
an uninterrupted run of the same seed writes: every file of the dataset, the
training state (model, EMA, optimiser, schedule) and the exported weights bit
for bit, the training log but for its wall times, the evaluation but for its
paths and wall time.

Bit-for-bit training needs the same floating-point work in both runs, so every
run here is single-threaded (``OMP_NUM_THREADS=1`` in the commands,
``torch.set_num_threads(1)`` in-process): a different thread count may sum in
another order.

The uninterrupted references are in-process runs of the commands a tiny study
(``--size tiny``) runs; the study test compares its results with them too.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from tacimag.checksum import JSON_SEAL
from tacimag.cli import main
from tacimag.data import EpisodeStore
from tacimag.testing_hooks import ENV as KILL_ENV

STUDY = ["--tasks", "pih", "--tactile", "vision", "--seeds", "0", "--size", "tiny"]
# the study's units at --size tiny (the study collects with 2 workers, the same episodes)
COLLECT = ["collect", "--task", "pih", "--episodes", "3", "--seed", "0", "--preset", "quick"]
POLICY = ["train-policy", "--tactile", "vision", "--preset", "quick", "--steps", "20",
          "--seed", "0", "--batch-size", "8", "--checkpoint-every", "10"]
IMAGINATION = ["train-imagination", "--modality", "tacff", "--preset", "quick", "--steps", "6",
               "--batch-size", "4", "--checkpoint-every", "2"]


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """In-process runs, and the units a study starts, use one thread as the killed commands do."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("OMP_NUM_THREADS", "1")
        patch.delenv(KILL_ENV, raising=False)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        yield
        torch.set_num_threads(threads)


def run(*argv: str) -> None:
    """The command, in-process; it must succeed."""
    assert main(list(argv)) == 0, argv


def killed(point: str, n: int, *argv: str) -> None:
    """Run the command until its process group kills itself at the ``n``-th ``point``."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", KILL_ENV: f"{point}:{n}"}
    proc = subprocess.run([sys.executable, "-m", "tacimag.cli", *argv], env=env,
                          capture_output=True, text=True, start_new_session=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, (proc.returncode, proc.stderr[-2000:])


def files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def assert_same_files(got: Path, want: Path) -> None:
    a, b = files(got), files(want)
    assert sorted(a) == sorted(b)
    for name in a:
        assert a[name] == b[name], name


def log_lines(run_dir: Path) -> list[dict]:
    """The training log without its wall times."""
    lines = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
    return [{k: v for k, v in line.items() if k != "elapsed_s"} for line in lines]


def checkpoints(run_dir: Path) -> list[str]:
    """Checkpoint folders; a half-written one is ``.step_<N>`` (its random suffix cut)."""
    return sorted(p.name[:14] for p in (run_dir / "checkpoints").iterdir())


def assert_same_training(got: Path, want: Path, exported: str) -> None:
    """The same checkpoints (every tensor of the training state, the exported weights)
    and the same exported model and log."""
    steps = sorted(p.name for p in (got / "checkpoints").iterdir())
    assert steps == sorted(p.name for p in (want / "checkpoints").iterdir())
    for step in steps:
        a, b = got / "checkpoints" / step, want / "checkpoints" / step
        state_a, state_b = load_file(a / "state.safetensors"), load_file(b / "state.safetensors")
        assert state_a.keys() == state_b.keys()
        for key in state_a:
            assert torch.equal(state_a[key], state_b[key]), (step, key)
        assert sorted(p.name for p in a.iterdir()) == sorted(p.name for p in b.iterdir())
        for file in a.iterdir():  # state.json, a policy's exported weights
            assert file.read_bytes() == (b / file.name).read_bytes(), (step, file.name)
    assert (got / exported).read_bytes() == (want / exported).read_bytes()
    assert log_lines(got) == log_lines(want)


@pytest.fixture(scope="module")
def refs(tmp_path_factory) -> Path:
    """The uninterrupted runs: ``data`` (collected), ``policy``, ``imagination`` (trained on it)."""
    root = tmp_path_factory.mktemp("ref")
    run(*COLLECT, "--out", str(root / "data"))
    run(*POLICY, "--data", str(root / "data"), "--out", str(root / "policy"))
    run(*IMAGINATION, "--data", str(root / "data"), "--out", str(root / "imagination"))
    return root


@pytest.mark.parametrize("point, n, stored", [
    ("collect.step", 30, 1),  # in the second episode, the first one stored
    ("store.commit", 2, 1),  # the second episode's rows on disk, its commit not
    ("store.create", 1, None),  # the root attributes written, meta/ and data/ not yet
])
def test_killed_collection_appended_equals_uninterrupted(tmp_path, refs, point, n, stored):
    out = tmp_path / "pih.zarr"
    killed(point, n, *COLLECT, "--out", str(out))
    if stored is not None:
        assert len(EpisodeStore.open(out)) == stored  # it opens, with the finished episode
    run(*COLLECT, "--out", str(out), "--append")
    assert_same_files(out, refs / "data")


def test_policy_killed_mid_step_resumes_to_the_same_weights(tmp_path, refs):
    out = tmp_path / "run"
    killed("train.step", 15, *POLICY, "--data", str(refs / "data"), "--out", str(out))
    assert checkpoints(out) == ["step_00000010"]
    run(*POLICY, "--data", str(refs / "data"), "--out", str(out))
    assert_same_training(out, refs / "policy", "policy.safetensors")

    def config(run_dir: Path) -> dict:
        # the run folder differs, and with it the seal over the whole file
        return {k: v for k, v in json.loads((run_dir / "config.json").read_text()).items()
                if k not in ("run_dir", JSON_SEAL)}

    assert config(out) == config(refs / "policy")


@pytest.mark.parametrize("point, n, left", [
    ("train.step", 5, []),  # in step 5: resumes from step 4
    ("checkpoint.write", 3, [".step_00000006"]),  # the last one half-written: from step 4
])
def test_imagination_killed_resumes_to_the_same_weights(tmp_path, refs, point, n, left):
    out = tmp_path / "model"
    killed(point, n, *IMAGINATION, "--data", str(refs / "data"), "--out", str(out))
    assert checkpoints(out) == [*left, "step_00000002", "step_00000004"]
    run(*IMAGINATION, "--data", str(refs / "data"), "--out", str(out))
    assert_same_training(out, refs / "imagination", "model.safetensors")
    for name in ("config.json", "run.json"):
        assert (out / name).read_text() == (refs / "imagination" / name).read_text()


def markers(root: Path) -> dict[str, dict]:
    return {p.name: json.loads(p.read_text()) for p in (root / "units").glob("*.json")}


def evaluation(run_dir: Path) -> dict:
    """eval.json without its paths and wall time (nor the seal, which covers them)."""
    report = json.loads((run_dir / "eval.json").read_text())
    return {k: v for k, v in report.items()
            if k not in ("run", "videos", "duration_s", JSON_SEAL)}


def reference_evaluation(tmp_path: Path, refs: Path) -> tuple[subprocess.Popen, Path]:
    """The uninterrupted run's evaluation, as a study's but without its video, started in
    the background (on the core a single-threaded study leaves free), and its log."""
    log = tmp_path / "reference-evaluate.log"
    with open(log, "w") as out:
        reference = subprocess.Popen(
            [sys.executable, "-m", "tacimag.cli", "evaluate", "--run", str(refs / "policy"),
             "--checkpoints", "1", "--inits", "2", "--workers", "1", "--videos", "0"],
            stdout=out, stderr=subprocess.STDOUT)
    return reference, log


def test_study_killed_mid_unit_reruns_to_the_same_results(tmp_path, refs):
    reference, log = reference_evaluation(tmp_path, refs)
    try:
        root = tmp_path / "study"
        # the policy unit, and the study with it, die writing the policy's last checkpoint
        killed("checkpoint.write", 2, "study", *STUDY, "--out", str(root))
        before = markers(root)
        assert sorted(before) == ["collect__pih.json"]
        run_dir = root / "pih" / "vision" / "seed0"
        assert checkpoints(run_dir) == [".step_00000020", "step_00000010"]
        run("study", *STUDY, "--out", str(root))
        assert reference.wait(timeout=300) == 0, log.read_text()[-2000:]
    finally:
        reference.kill()
    after = markers(root)
    assert after.pop("collect__pih.json") == before["collect__pih.json"]  # not redone
    assert sorted(after) == ["evaluate__pih__vision__seed0.json", "policy__pih__vision__seed0.json",
                             "report.json"]

    assert_same_files(root / "data" / "pih.zarr", refs / "data")
    assert_same_training(run_dir, refs / "policy", "policy.safetensors")
    # each rollout is seeded on its own: one worker gives the study's two workers' results
    assert evaluation(run_dir) == evaluation(refs / "policy")
    # the report is the rerun's, of the final evaluation
    ev = evaluation(run_dir)
    assert f"| {ev['successes']} / {ev['n_rollouts']} |" in (root / "report.md").read_text()
    shutil.rmtree(root)  # weights and videos: free the disk for the tests after


def test_a_run_killed_writing_its_first_run_json_starts_over(tmp_path):
    from tacimag.models.training import check_run_folder

    identity = {"kind": "test", "seed": 0}
    out = tmp_path / "run"
    out.mkdir()
    leftover = out / ".run.json.k2j4.tmp"  # what write_json's temporary copy is called
    leftover.write_text('{"kind": "te')
    check_run_folder(out, identity)  # only the leftover: accepted, and it is gone
    assert not leftover.exists()
    leftover.write_text('{"kind": "te')
    (out / "notes.txt").write_text("mine")  # anything else: refused, nothing touched
    with pytest.raises(FileExistsError, match="not a tacimag training run"):
        check_run_folder(out, identity)
    assert leftover.exists() and (out / "notes.txt").read_text() == "mine"


def unit_processes(root: Path) -> list[int]:
    """Pids of processes whose command line names the study folder ``root``."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and str(root) in (proc / "cmdline").read_bytes().decode(
                    errors="replace").replace("\0", " "):
                pids.append(int(proc.name))
        except OSError:
            pass
    return pids


@pytest.mark.slow
@pytest.mark.skipif(sys.platform != "linux", reason="reads /proc")
def test_study_on_ray_with_its_driver_killed_reruns_to_the_local_results(tmp_path, refs):
    pytest.importorskip("ray")
    import time

    reference, log = reference_evaluation(tmp_path, refs)
    root = tmp_path / "study"
    command = [sys.executable, "-m", "tacimag.cli", "study", *STUDY, "--out", str(root),
               "--executor", "ray"]
    driver = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        # kill the driver alone (not its process group) once collection is done
        deadline = time.time() + 240
        while time.time() < deadline and driver.poll() is None:
            if (root / "units" / "collect__pih.json").exists():
                break
            time.sleep(0.2)
        assert driver.poll() is None, "the study ended before it could be killed"
        os.kill(driver.pid, signal.SIGKILL)
        driver.wait()
        # Ray's processes end with their driver, and each unit with the worker that ran it
        deadline = time.time() + 60
        while unit_processes(root) and time.time() < deadline:
            time.sleep(0.5)
        assert unit_processes(root) == []
        before = markers(root)
        assert "collect__pih.json" in before and "report.json" not in before

        run("study", *STUDY, "--out", str(root), "--executor", "ray")
        assert reference.wait(timeout=300) == 0, log.read_text()[-2000:]
    finally:
        driver.kill()
        reference.kill()
    after = markers(root)
    for name, marker in before.items():
        assert after[name] == marker, name  # finished units were not redone
    assert sorted(after) == ["collect__pih.json", "evaluate__pih__vision__seed0.json",
                             "policy__pih__vision__seed0.json", "report.json"]
    # the local executor's results, bit for bit (the study test: the same on local units)
    run_dir = root / "pih" / "vision" / "seed0"
    assert_same_files(root / "data" / "pih.zarr", refs / "data")
    assert_same_training(run_dir, refs / "policy", "policy.safetensors")
    assert evaluation(run_dir) == evaluation(refs / "policy")
    shutil.rmtree(root)
