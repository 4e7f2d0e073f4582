"""Few-step imagination by distillation (``tacimag distill-imagination``)."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from test_cli_refusals import refused
from test_imagination import obs_batch, synthetic_store, tiny_config

from tacimag.data import EpisodeStore
from tacimag.imagination.distill import DistillationConfig, distill_imagination, folder_digest
from tacimag.imagination.pretrained import load_pretrained
from tacimag.imagination.train import train_imagination
from tacimag.policy.tactile import ImaginedTactile

TEACHER_STEPS = 4  # the default is the teacher's 10; 4 keeps the tests fast


def tiny_distillation(**kw):
    base = dict(teacher_steps=TEACHER_STEPS, steps=80, batch_size=8, lr=2e-3, warmup_steps=5,
                val_every=40, checkpoint_every=40, val_frames=32)
    base.update(kw)
    return DistillationConfig.quick(**base)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    path = tmp_path_factory.mktemp("distil") / "syn.zarr"
    synthetic_store(str(path), n_episodes=6)
    return str(path)


@pytest.fixture(scope="module")
def teacher(data, tmp_path_factory):
    folder = tmp_path_factory.mktemp("teacher") / "m"
    return str(train_imagination(data, str(folder), tiny_config(steps=30), progress=False))


@pytest.fixture(scope="module")
def student(teacher, data, tmp_path_factory):
    folder = tmp_path_factory.mktemp("student") / "s"
    return str(distill_imagination(teacher, data, str(folder), tiny_distillation(),
                                   progress=False))


def gap_to_teacher(model, teacher, obs, steps=None):
    """Mean squared gap (normalised units) to the teacher's many-step field, same noise."""
    with torch.no_grad():
        torch_obs = {k: torch.as_tensor(v) for k, v in obs.items()}
        noise = torch.randn((len(obs["rgb_wrist"]), *teacher.target_chw),
                            generator=torch.Generator().manual_seed(7))
        target = teacher.denoise(teacher.condition(torch_obs), noise, TEACHER_STEPS)
        field = model.denoise(model.condition(torch_obs), noise, steps)
    return float(((field - target) ** 2).mean())


def test_the_one_step_student_is_closer_to_its_teacher_than_one_teacher_step(
        teacher, student, data):
    store = EpisodeStore.open(data)
    obs = {k: np.concatenate([store.episode(i)[k] for i in range(len(store))])
           for k in obs_batch(store)}
    t = load_pretrained(teacher)
    s = load_pretrained(student)
    one_step_teacher = gap_to_teacher(t, t, obs, steps=1)
    distilled = gap_to_teacher(s, t, obs)
    assert distilled < 0.5 * one_step_teacher, (distilled, one_step_teacher)
    log = [json.loads(line) for line in Path(student, "log.jsonl").read_text().splitlines()]
    assert log[-1]["val_loss"] < log[0]["val_loss"]
    assert {"val_student_error", "val_teacher_error"} <= set(log[-1])


def test_the_student_is_an_ordinary_model_that_samples_in_one_step(teacher, student, data):
    meta = json.loads(Path(student, "config.json").read_text())
    assert meta["config"]["num_inference_steps"] == 1
    assert meta["config"]["sampler_spacing"] == "trailing"
    assert meta["distilled_from"]["sha256"] == folder_digest(teacher)
    assert meta["distilled_from"]["teacher_steps"] == TEACHER_STEPS
    model = load_pretrained(student)
    calls = []  # one per denoising step
    original = model.sampler.step
    model.sampler.step = lambda *a, **k: calls.append(1) or original(*a, **k)
    out = model.imagine(obs_batch(EpisodeStore.open(data)))
    assert out.shape == (3, 10, 14, 3) and len(calls) == 1
    # a policy's imagined-touch source runs the student's one step
    source = ImaginedTactile(model)
    obs = {k: torch.as_tensor(v)[None] for k, v in obs_batch(EpisodeStore.open(data)).items()}
    calls.clear()
    assert source(obs).shape == (1, 3, 10, 14, 3) and len(calls) == 1
    # the teacher is untouched
    assert load_pretrained(teacher).config.num_inference_steps == 10


def test_distillation_resumes_after_a_kill_exactly(teacher, data, tmp_path):
    config = tiny_distillation(steps=4, checkpoint_every=2, val_every=2, teacher_steps=2)
    full = distill_imagination(teacher, data, str(tmp_path / "full"), config, progress=False)
    part = tmp_path / "part"
    distill_imagination(teacher, data, str(part), config, progress=False)
    shutil.rmtree(part / "checkpoints" / "step_00000004")  # killed after step 2
    distill_imagination(teacher, data, str(part), config, progress=False)
    a, b = load_pretrained(full).state_dict(), load_pretrained(part).state_dict()
    for key in a:
        torch.testing.assert_close(a[key], b[key], msg=key)


def test_bad_distillation_input_is_refused(teacher, student, data, tmp_path, capsys):
    out = str(tmp_path / "s")
    base = ["distill-imagination", "--data", data, "--out", out]
    refused(capsys, [*base, "--model", str(tmp_path / "nope")], "no such folder", tmp_path)
    refused(capsys, [*base, "--model", teacher, "--student-steps", "3"],
            "student_steps must be <= 2", tmp_path)
    refused(capsys, [*base, "--model", teacher, "--teacher-steps", "1"],
            "teacher_steps must be >= 2", tmp_path)
    refused(capsys, [*base, "--model", teacher, "--steps", "0"], "steps must be >= 1", tmp_path)
    other = tmp_path / "other.zarr"
    synthetic_store(str(other), n_episodes=2, task="pih")
    refused(capsys, [*base, "--model", teacher, "--data", str(other)],
            "imagines 'synthetic'", tmp_path)
    # an existing student folder of other settings is not overwritten
    refused(capsys, ["distill-imagination", "--model", teacher, "--data", data, "--out",
                     student, "--steps", "7"], "another", Path(student))
