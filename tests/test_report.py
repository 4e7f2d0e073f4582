"""The study report: tables, figures, self-contained HTML, and a real headless browser."""

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from tacimag.checksum import sealed
from tacimag.data import EpisodeStore
from tacimag.evaluation.fidelity import evaluate_imagination
from tacimag.evaluation.report import (
    format_report_summary,
    read_study,
    shrink_video,
    write_report,
)
from tacimag.evaluation.rollout import wilson_interval
from tacimag.evaluation.video import write_frames
from tacimag.imagination.config import ImaginationConfig
from tacimag.imagination.train import train_imagination

CHROMIUM = "/usr/bin/chromium"
CAM = 32


def tiny_store(path, n_episodes=4, length=8, seed=0):
    """A store whose tactile follows the state (a pressed line that moves with ee_pos x)."""
    from tacimag.sensors import shade_height_map

    rng = np.random.default_rng(seed)
    store = EpisodeStore.create(str(path), {"task": "pih", "action_dim": 6, "camera": "wrist",
                                            "sensor": {"calibration": "gelsight"}})
    yy, xx = np.mgrid[0:30, 0:40]
    for _ in range(n_episodes):
        x = np.linspace(-1, 1, length).astype(np.float32) * rng.uniform(0.5, 1.0)
        ff = np.zeros((length, 10, 14, 3), np.float32)
        rgb = np.zeros((length, 30, 40, 3), np.uint8)
        for t, xt in enumerate(x):
            c = int(np.clip(round((xt + 1) / 2 * 13), 0, 13))
            ff[t, 2:8, c, 0] = 0.5 + 0.5 * t / length
            ff[t, 2:8, c, 1] = 0.2 * xt
            rgb[t] = shade_height_map(-0.4 * np.exp(-((xx - (c + 0.5) * 40 / 14) ** 2) / 12.0))
        cam = np.zeros((length, CAM, CAM, 3), np.uint8)
        cam[..., 0] = (np.clip((x + 1) * 127, 0, 255)).astype(np.uint8)[:, None, None]
        store.add_episode({
            "rgb_wrist": cam,
            "ee_pos": np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1),
            "ee_quat": np.tile(np.array([1, 0, 0, 0], np.float32), (length, 1)),
            "gripper": np.zeros((length, 1), np.float32), "tactile_ff": ff, "tactile_rgb": rgb,
            "action": np.zeros((length, 6), np.float32)})
    return store


def fake_video(path, n=12, h=64, w=96, noise=False):
    rng = np.random.default_rng(0)
    frames = []
    for i in range(n):
        f = np.zeros((h, w, 3), np.uint8)
        if noise:
            f[:] = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        f[:, : (i + 1) * w // n, 1] = 200
        f[h // 3 : 2 * h // 3, :, 2] = 40 * (i % 5)
        frames.append(f)
    return write_frames(frames, path, fps=10)


def make_eval(task, tactile, successes, n, videos=()) -> dict:
    """An eval.json as ``tacimag evaluate`` writes it (2 checkpoints x n/2 inits), unsealed
    like one written before the seal."""
    rollouts = [{"checkpoint": f"step_{k % 2:08d}", "init_seed": 100000 + k // 2, "steps": 150,
                 "success": k < successes} for k in range(n)]
    checkpoints = ["step_00000000", "step_00000001"]
    per_checkpoint = {c: sum(r["success"] for r in rollouts if r["checkpoint"] == c) / (n // 2)
                      for c in checkpoints}
    return {"run": f"/runs/{task}/{tactile}", "task": task, "tactile": tactile,
            "success_rate": successes / n, "successes": successes, "n_rollouts": n,
            "wilson95": list(wilson_interval(successes, n)), "checkpoints": checkpoints,
            "inits": n // 2, "init_seeds": [100000 + i for i in range(n // 2)],
            "per_checkpoint": per_checkpoint, "rollouts": rollouts, "videos": list(videos),
            "duration_s": 12.5}


def fake_eval(folder, task, tactile, successes, n, videos=0):
    folder.mkdir(parents=True, exist_ok=True)
    paths = [str(fake_video(folder / "eval" / f"rollout_{i}.mp4")) for i in range(videos)]
    (folder / "eval.json").write_text(json.dumps(make_eval(task, tactile, successes, n, paths)))


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    root = tmp_path_factory.mktemp("study")
    data = root / "data" / "pih.zarr"
    data.parent.mkdir()
    tiny_store(data)
    for mod in ("tacff", "tacrgb"):
        config = ImaginationConfig.quick(mod, block_channels=(8, 16), steps=4, batch_size=4,
                                         val_every=4, checkpoint_every=4, warmup_steps=1,
                                         tacrgb_size=(16, 20), tacrgb_unshuffle=2)
        folder = train_imagination(str(data), str(root / "pih" / f"imag-{mod}"), config,
                                   progress=False)
        evaluate_imagination(str(folder), str(data))
    # vision: 10/20 and 8/20 (mean 45 %); ff_real: 13/20 and 11/20 (mean 60 %, the best);
    # ff_imag is asked for in study.json but never run
    fake_eval(root / "pih" / "vision" / "seed0", "pih", "vision", 10, 20, videos=1)
    fake_eval(root / "pih" / "vision" / "seed1", "pih", "vision", 8, 20)
    fake_eval(root / "pih" / "ff_real" / "seed0", "pih", "ff_real", 13, 20, videos=3)
    fake_eval(root / "pih" / "ff_real" / "seed1", "pih", "ff_real", 11, 20)
    (root / "study.json").write_text(json.dumps({
        "tasks": ["pih"], "tactile": ["vision", "ff_real", "ff_imag"], "seeds": [0, 1],
        "preset": "quick", "settings": {"policy": {"steps": 100}, "imagination_steps": 4},
        "versions": {"tacimag": "0.0.test", "torch": "2.x", "mujoco": "3.x", "python": "3.11"},
        "machine": "test machine, 2 cores", "started": "2025-01-01T10:00:00+00:00",
        "finished": "2025-01-01T12:30:00+00:00"}))
    (root / "units").mkdir()
    for i, (kind, dur) in enumerate([("collect", 61.0), ("imagination", 700.0),
                                     ("policy", 3600.0), ("evaluate", 95.5)]):
        (root / "units" / f"u{i}-{kind}.json").write_text(json.dumps({
            "id": f"u{i}-{kind}", "kind": kind, "command": ["tacimag", kind, "pih"],
            "hash": f"h{i}", "started": f"2025-01-01T1{i}:00:00+00:00",
            "finished": f"2025-01-01T1{i}:30:00+00:00", "duration_s": dur}))
    paths = write_report(root)
    return root, paths


def md_row(md: str, label: str) -> str:
    rows = [line for line in md.splitlines() if line.startswith(f"| {label} |")]
    assert rows, f"no row {label!r}"
    return rows[0]


def test_writes_the_files(study):
    root, paths = study
    assert Path(paths["md"]) == root / "report.md" and Path(paths["html"]) == root / "report.html"
    for name in ("improvement.png", "strip_pih_tacff.png", "strip_pih_tacrgb.png"):
        f = root / "figures" / name
        assert str(f) in paths["figures"] and f.stat().st_size > 2000, name
    assert paths["warnings"] == []


def test_success_table_has_both_configurations_a_bold_best_and_not_run(study):
    md = (study[0] / "report.md").read_text()
    assert "Success rate (%)" in md
    vision, ff, imag = (md_row(md, x) for x in ("Vision", "Vision + TacFF",
                                                  "Vision + TacFF (imag.)"))
    low, high = wilson_interval(24, 40)
    assert f"**60.0** [{100 * low:.1f}, {100 * high:.1f}]" in ff  # mean of seeds, pooled Wilson
    assert "| 45.0 [" in vision and "**45.0**" not in vision.split("|")[2]
    assert "| 24.4 |" in vision and "| 29.2 |" in ff  # the paper's Table I beside ours
    assert "not run" in imag and "| 31.3 |" in imag
    assert "contact-sensitive avg. ours" in md and "texture-sensitive" not in md_row(
        md, "Configuration")
    assert "ours (tacimag sim)" in md and "paper (ManiFeel/IsaacGym)" in md


def test_fidelity_table_has_the_model_the_baselines_and_the_paper(study):
    root = study[0]
    md = (root / "report.md").read_text()
    ff = json.loads((root / "pih" / "imag-tacff" / "metrics.json").read_text())
    rgb = json.loads((root / "pih" / "imag-tacrgb" / "metrics.json").read_text())
    assert "Imagination fidelity per task" in md
    row = md_row(md, "Peg-in-hole (pih)")
    assert f"{ff['model']['force_cosine']:.3f}" in row and f"{rgb['model']['ssim']:.3f}" in row
    assert "| 0.937 |" in row and "| 0.960 |" in row and "| 0.158 |" in row
    average = md_row(md, "Average")
    assert "0.890" in average and "0.953" in average and "0.157" in average
    if rgb["lpips"]["computed"]:
        assert f"{rgb['model']['lpips']:.3f}" in row
    else:
        assert "not computed [a]" in row
        assert f"[a] LPIPS not computed: {rgb['lpips']['reason']}" in md
    for label in ("pih / baseline: zero force", "pih / baseline: training mean",
                  "pih / baseline: background"):
        md_row(md, label)
    zero = md_row(md, "pih / baseline: zero force")
    assert f"{ff['baseline_zero']['mae_n']:.4f}" in zero


def test_the_students_fidelity_is_a_row_beside_its_teachers(study, tmp_path):
    teacher = json.loads((study[0] / "pih" / "imag-tacff" / "metrics.json").read_text())
    student = {**teacher, "num_inference_steps": 1,
               "model": {**teacher["model"], "force_cosine": 0.5}}
    root = tmp_path / "study"
    for folder, metrics in (("imag-tacff", teacher), ("imag-tacff-student", student)):
        (root / "pih" / folder).mkdir(parents=True)
        (root / "pih" / folder / "metrics.json").write_text(json.dumps(metrics))
    (root / "study.json").write_text(json.dumps({"tasks": ["pih"], "tactile": ["ff_imag"]}))
    assert read_study(root).student_fidelity[("pih", "tacff")]["num_inference_steps"] == 1
    write_report(root)
    md = (root / "report.md").read_text()
    row = md_row(md, "pih / its 1-step student (ours, read by the policies)")
    assert "| 0.500 |" in row
    # the teacher stays the model of the summary table (the paper's Table III)
    assert f"{teacher['model']['force_cosine']:.3f}" in md_row(md, "Peg-in-hole (pih)")
    assert "pih TacFF, student:" in md


def test_improvement_and_run_sections(study):
    md = (study[0] / "report.md").read_text()
    assert "| Vision + TacFF | +15.0 | +4.8 |" in md  # 60 - 45; the paper: 29.2 - 24.4
    assert "figures/improvement.png" in md and "figures/strip_pih_tacff.png" in md
    assert "pih/imag-tacrgb/denoising.png" in md and "pih/imag-tacff/samples.png" in md
    assert "| wall time (started to finished) | 2 h 30 min |" in md
    assert "| total | 4 unit(s) | 1 h 14 min |" in md  # 61 + 700 + 3600 + 95.5 s
    assert "| total: policy | 1 unit(s) | 1 h 00 min |" in md
    assert "tacimag policy pih" in md and "test machine, 2 cores" in md
    # at most 2 videos per task and configuration, linked from the Markdown
    assert md.count("- pih / ff_real / seed 0:") == 2 and md.count("- pih / vision /") == 1


def test_html_is_self_contained(study):
    page = (study[0] / "report.html").read_text()
    assert 'src="http' not in page and 'href="http' not in page
    assert "<link" not in page and "@import" not in page and "url(" not in page
    srcs = re.findall(r'<img[^>]*\ssrc="([^"]*)"', page)
    assert len(srcs) >= 7 and all(s.startswith("data:image/") for s in srcs)
    videos = re.findall(r'<video[^>]*\ssrc="([^"]*)"', page)
    assert len(videos) == 3 and all(v.startswith("data:video/mp4;base64,") for v in videos)
    assert re.findall(r'src="([^"]*)"', page) == [
        s for s in re.findall(r'src="([^"]*)"', page) if s.startswith("data:")]
    assert page.count("<table") >= 8 and page.count("<caption>") == page.count("<table")
    assert page.count("<figcaption>") >= 7
    assert "not run" in page and "<strong>60.0</strong>" in page


def test_missing_pieces_never_crash(tmp_path):
    empty = tmp_path / "empty"
    paths = write_report(empty)
    assert Path(paths["html"]).is_file() and "nothing has been run" in Path(paths["md"]).read_text()
    partial = tmp_path / "partial"
    (partial / "pih" / "vision" / "seed0").mkdir(parents=True)
    (partial / "pih" / "vision" / "seed0" / "eval.json").write_text("{not json")
    (partial / "pih" / "imag-tacff").mkdir()
    (partial / "pih" / "imag-tacff" / "config.json").write_text("{}")  # not a model
    (partial / "study.json").write_text(json.dumps({"tasks": ["pih", "sorting"],
                                                    "tactile": ["vision", "rgb_imag"],
                                                    "seeds": [0], "finished": None}))
    paths = write_report(partial)
    md = Path(paths["md"]).read_text()
    assert md_row(md, "Vision").count("not run") == 4  # pih, sorting, and both group averages
    assert "not finished" in md and "## Warnings" in md and "unreadable" in md
    assert any("strip pih tacff" in w for w in paths["warnings"])
    assert "not run (model trained, fidelity not evaluated)" in md
    assert "no policy evaluations yet" in format_report_summary(partial)


def test_closed_loop_imagination_table_pools_the_seeds_frames(tmp_path):
    root = tmp_path / "closed-loop"
    scores = [{"force_cosine": 0.9, "mae_n": 0.004, "total_normal_mae_n": 0.3,
               "contact_accuracy": 1.0, "n_frames": 30},
              {"force_cosine": 0.6, "mae_n": 0.010, "total_normal_mae_n": 0.9,
               "contact_accuracy": 0.5, "n_frames": 10}]
    for seed, score in enumerate(scores):
        folder = root / "pih" / "ff_imag" / f"seed{seed}"
        folder.mkdir(parents=True)
        ev = make_eval("pih", "ff_imag", 5, 10)
        ev["imagination_at_rollout"] = score
        (folder / "eval.json").write_text(json.dumps(ev))
    (root / "study.json").write_text(json.dumps({"tasks": ["pih"], "tactile": ["ff_imag"],
                                                 "seeds": [0, 1]}))
    paths = write_report(root)
    md = Path(paths["md"]).read_text()
    assert not any("eval.json" in w for w in paths["warnings"])
    row = md_row(md, "pih: policy rollouts")
    # frame-weighted: (0.9 * 30 + 0.6 * 10) / 40 = 0.825; (0.3 * 30 + 0.9 * 10) / 40 = 0.45
    assert "| 40 (2 seed(s)) |" in row and "| 0.825 |" in row and "| 0.450 |" in row
    assert "| 0.0055 |" in row  # MAE (0.004 * 30 + 0.010 * 10) / 40
    assert "| 0.875 |" in row  # contact accuracy (30 + 5) / 40


def _edit(ev: dict, **changes) -> dict:
    return {**ev, **changes}


def _rename(ev: dict, old: str, new: str) -> dict:
    return {(new if k == old else k): v for k, v in ev.items()}


def _flip_rollout(ev: dict) -> dict:
    rollouts = [dict(r) for r in ev["rollouts"]]
    rollouts[0]["success"] = not rollouts[0]["success"]
    return {**ev, "rollouts": rollouts}


EVAL_DAMAGE = {
    "success_rate": (lambda ev: _edit(ev, success_rate=0.95), "success_rate 0.95 is not "
                     "successes / n_rollouts (10/20)"),
    "successes": (lambda ev: _edit(ev, successes=11, success_rate=11 / 20),
                  "successes 11 is not the 10 successful rollouts"),
    "rollout": (_flip_rollout, "successes 10 is not the 9 successful rollouts"),
    "n_rollouts": (lambda ev: _edit(ev, n_rollouts=40), "n_rollouts 40 is not the 20 rollouts"),
    "per_checkpoint": (lambda ev: _edit(ev, per_checkpoint={**ev["per_checkpoint"],
                                                            "step_00000000": 0.9}),
                       "per_checkpoint['step_00000000'] 0.9 is not"),
    "wilson95": (lambda ev: _edit(ev, wilson95=[0.2, 0.7]), "wilson95 [0.2, 0.7] is not"),
    "misspelt": (lambda ev: _rename(ev, "duration_s", "duration_z"),
                 "unknown key(s) ['duration_z']"),
    "missing": (lambda ev: {k: v for k, v in ev.items() if k != "checkpoints"},
                "missing key(s) ['checkpoints']"),
    "sealed-edit": (lambda ev: _edit(sealed(ev), duration_s=99.5),
                    "does not match its json_sha256"),
    "sealed-misspelt": (lambda ev: _rename(sealed(ev), "json_sha256", "json_sha257"),
                        "unknown key(s) ['json_sha257']"),
}


@pytest.mark.parametrize("name", sorted(EVAL_DAMAGE))
def test_damaged_eval_json_is_left_out_with_one_warning(tmp_path, name):
    edit, problem = EVAL_DAMAGE[name]
    seed_dir = tmp_path / "pih" / "vision" / "seed0"
    seed_dir.mkdir(parents=True)
    ev = make_eval("pih", "vision", 10, 20)
    for good in (ev, sealed(ev)):  # written before the seal, and sealed: both read
        (seed_dir / "eval.json").write_text(json.dumps(good, indent=2))
        study = read_study(tmp_path)
        assert study.cells[("pih", "vision")].seeds[0].success_rate == 0.5, study.warnings
        assert study.warnings == [f"{tmp_path / 'study.json'}: missing; tasks and "
                                  "configurations are taken from the folders found"]
    (seed_dir / "eval.json").write_text(json.dumps(edit(ev), indent=2))
    study = read_study(tmp_path)
    assert ("pih", "vision") not in study.cells
    warning = study.warnings[-1]
    assert warning.startswith(f"{seed_dir / 'eval.json'}: ") and warning.endswith("; ignored")
    assert problem in warning and "\n" not in warning, warning


def test_summary_names_the_report_and_the_headline_table(study):
    text = format_report_summary(study[0])
    assert str(study[0] / "report.html") in text
    lines = text.splitlines()
    assert any(line.split()[:2] == ["ff_real", "60.0"] for line in lines)
    assert any(line.split()[:2] == ["ff_imag", "not"] for line in lines)
    assert len(lines) <= 8


def test_big_videos_are_shrunk(tmp_path):
    big = fake_video(tmp_path / "big.mp4", n=16, h=360, w=640, noise=True)
    size = big.stat().st_size
    mime, data, note = shrink_video(big, size // 3)
    assert len(data) <= size // 3 and "re-encoded" in note
    out = tmp_path / ("small.mp4" if mime == "video/mp4" else "small.gif")
    out.write_bytes(data)
    if mime == "image/gif":
        frames = iio.imread(out, index=None)
    else:
        import imageio.v2 as iio2

        with iio2.get_reader(str(out), format="FFMPEG") as reader:
            frames = np.stack([f for f in reader])  # not list(): len(reader) is "infinite"
    assert frames.shape[0] >= 5 and frames.shape[2] <= 480
    assert shrink_video(big, size + 1) == ("video/mp4", big.read_bytes(), "")


def _chromium_args(profile: Path) -> list[str]:
    return [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
            "--no-first-run", "--disable-background-networking", "--disable-component-update",
            "--disable-sync", "--host-resolver-rules=MAP * ~NOTFOUND",
            f"--user-data-dir={profile}", "--enable-logging=stderr", "--v=0",
            "--virtual-time-budget=15000", "--window-size=1280,2000"]


@pytest.mark.skipif(not os.access(CHROMIUM, os.X_OK),
                    reason=f"no headless browser: {CHROMIUM} is missing (apt-get install -y "
                           "chromium, or run scripts/setup.sh as root)")
def test_html_renders_in_a_headless_browser(study, tmp_path):
    url = (study[0] / "report.html").resolve().as_uri()
    dom = subprocess.run([*_chromium_args(tmp_path / "profile1"), "--dump-dom", url],
                         capture_output=True, text=True, timeout=180)
    assert dom.returncode == 0, dom.stderr[-2000:]
    body = re.search(r"<body([^>]*)>", dom.stdout)
    assert body, dom.stdout[:500]
    attrs = dict(re.findall(r'data-([a-z-]+)="(\d+)"', body.group(1)))
    assert int(attrs["images-total"]) >= 7, attrs
    assert attrs["images-loaded"] == attrs["images-total"], attrs  # every image decoded
    assert attrs["videos-loaded"] == attrs["videos-total"] == "3", attrs  # H.264 decoded too
    assert dom.stdout.count("<table") >= 8 and "Success rate (%)" in dom.stdout
    problems = [line for line in dom.stderr.splitlines()
                if ":CONSOLE" in line or "net::ERR" in line or "Failed to load" in line]
    assert problems == [], problems  # no console messages, nothing fetched

    shot = tmp_path / "shot.png"
    run = subprocess.run([*_chromium_args(tmp_path / "profile2"), f"--screenshot={shot}", url],
                         capture_output=True, text=True, timeout=180)
    assert run.returncode == 0 and shot.is_file(), run.stderr[-2000:]
    pixels = iio.imread(shot)
    assert pixels.shape[:2] == (2000, 1280)
    assert pixels[..., :3].std() > 10  # not blank
    assert len(np.unique(pixels[..., :3].reshape(-1, 3), axis=0)) > 200  # text, tables, figures
    keep = os.environ.get("TACIMAG_REPORT_SCREENSHOT")
    if keep:  # e.g. docs/report_screenshot.png, to refresh the picture in the docs
        shutil.copyfile(shot, keep)
