"""``tacimag eval-imagination``: imagination fidelity on held-out episodes, and pictures.

Scores a trained imagination model against the real tactile signal of the
validation episodes it never trained on (the split is stored with the model),
next to baselines (trivial ones, the training mean, and the nearest neighbour:
the real tactile of the training frame whose camera image and proprioception are
nearest), over all frames and over the contact frames only, and draws:

* ``samples.png``: real vs imagined across the contact phases of held-out
  episodes (TacRGB images; TacFF as heat map plus shear arrows);
* ``denoising.png``: one sample's denoising sequence from noise (k = 100) to the
  result (k = 0), as the paper's Fig. 3B;
* ``reliability.png`` (with K >= 2 samples per frame): the reliability diagram
  of the TacFF contact probability and the per-frame spread against the error.

With ``samples`` K >= 2 (default 8) every frame is imagined K times in one batch;
the fidelity rows score the first sample of each frame (one draw, as the policy
gets), and ``metrics.json["uncertainty"]`` scores the K samples' spread
(:func:`tacimag.imagination.metrics.uncertainty_report`). ``compare_steps``
adds a few-step table (``metrics.json["few_step"]``): single-draw fidelity and
batch-1 latency (one torch thread) per number of DDIM steps.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from tacimag.data.frames import load_frames, split_episodes
from tacimag.data.store import DatasetError, EpisodeStore
from tacimag.evaluation.video import force_field_image
from tacimag.imagination import metrics
from tacimag.imagination.model import (
    ImaginedSamples,
    TactileImagination,
    check_num_steps,
    conditioning_state,
)
from tacimag.imagination.pretrained import load_pretrained, read_model_config
from tacimag.imagination.train import sensor_background
from tacimag.models.checkpoint import CheckpointError, write_json
from tacimag.models.validation import check_int

PANEL_HEIGHT = 120
DEFAULT_SAMPLES = 8  # imagined samples per frame for the uncertainty metrics
LATENCY_REPEATS = 30  # batch-1 imagine() calls per step count; the median is reported


def check_model_matches_data(model: TactileImagination, store: EpisodeStore) -> None:
    """Refuse a dataset whose keys or shapes differ from what the model was fitted on."""
    spec = model.spec
    for key in (*model.required_keys, spec.target_key):
        if key not in store.keys():
            raise CheckpointError(f"{store.path} has no {key!r}, which the model needs")
    target = store.get(spec.target_key)
    if tuple(target.shape[1:]) != tuple(spec.tactile_shape):
        raise CheckpointError(
            f"model imagines {spec.target_key} of shape {tuple(spec.tactile_shape)}, the dataset "
            f"holds {tuple(target.shape[1:])}"
        )
    camera = store.get(spec.camera_key)
    if tuple(camera.shape[1:3]) != tuple(spec.camera_shape):
        raise CheckpointError(
            f"model expects {spec.camera_key} of {tuple(spec.camera_shape)} px, the dataset holds "
            f"{tuple(camera.shape[1:3])}"
        )


def imagine_episode(model_folder: str | Path, store: EpisodeStore, episode: dict
                    ) -> tuple[str, np.ndarray]:
    """One sample of an imagination model's tactile for every step of ``episode``.

    ``episode`` is ``store.episode(i)``; the model is refused (CheckpointError)
    when ``store`` lacks a key it needs or holds other shapes than it was fitted
    on. Returns the dataset key it imagines (``tactile_ff`` or ``tactile_rgb``)
    and the imagined ``(T, *shape)`` array in dataset units (TacFF float32
    newtons, TacRGB uint8); DDIM from seeded noise, so reruns agree.
    """
    model = load_pretrained(model_folder)
    check_model_matches_data(model, store)
    return model.spec.target_key, model.imagine_dataset(episode)[:, 0]


def _episodes_of_split(meta: dict, store: EpisodeStore, split: str) -> list[int]:
    data = meta.get("data", {})
    train_ids, val_ids = data.get("train_episodes"), data.get("val_episodes")
    if train_ids is None:
        cfg = meta["config"]
        train_ids, val_ids = split_episodes(len(store), cfg["val_fraction"], cfg["seed"])
    n = len(store)
    if max(train_ids + val_ids, default=-1) >= n:
        raise CheckpointError(f"the model's episode split does not fit {store.path} "
                              f"({n} episodes): a different dataset?")
    return {"val": val_ids, "train": train_ids, "all": list(range(n))}[split]


def _label(image: np.ndarray, text: str) -> np.ndarray:
    out = image.copy()
    cv2.putText(out, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def _panel(tactile: np.ndarray, modality: str, max_force: float) -> np.ndarray:
    if modality == "tacff":
        width = int(round(PANEL_HEIGHT * 14 / 10))
        return force_field_image(tactile, PANEL_HEIGHT, width, max_force=max_force)
    h, w = tactile.shape[:2]
    return cv2.resize(tactile, (int(round(PANEL_HEIGHT * w / h)), PANEL_HEIGHT))


def samples_figure(real: np.ndarray, imagined: np.ndarray, modality: str, picks: list[int],
                   captions: list[str]) -> np.ndarray:
    """Two rows (real, imagined) by len(picks) columns."""
    max_force = float(np.abs(real[picks]).max()) if modality == "tacff" else 0.0
    rows = []
    for name, source in (("real", real), ("imagined", imagined)):
        tiles = [_label(_panel(source[i], modality, max_force), f"{name} {c}")
                 for i, c in zip(picks, captions)]
        rows.append(np.concatenate([np.pad(t, ((2, 2), (2, 2), (0, 0))) for t in tiles], axis=1))
    return np.concatenate(rows, axis=0)


def pick_contact_phases(frames: dict, target: np.ndarray, modality: str, background, n: int = 6):
    """Frames spread over the range of contact intensity (free, touching, pressing...)."""
    if modality == "tacff":
        intensity = np.abs(target).sum(axis=(1, 2, 3))
    else:
        intensity = np.abs(target.astype(np.float32) - background.astype(np.float32)).mean(
            axis=(1, 2, 3))
    order = np.argsort(intensity, kind="stable")
    picks = [int(order[int(q * (len(order) - 1))]) for q in np.linspace(0, 1, n)]
    captions = [f"ep{frames['episode'][i]} t{frames['t'][i]}" for i in picks]
    return picks, captions


def denoising_figure(model: TactileImagination, obs: dict, real: np.ndarray, seed: int = 0,
                     num_steps: int | None = None) -> np.ndarray:
    generator = torch.Generator().manual_seed(seed)
    batch = {k: torch.as_tensor(np.asarray(v[:1])) for k, v in obs.items()}
    with torch.no_grad():
        cond = model.condition(batch)
        _, sequence = model.sample(cond, num_steps, generator=generator, return_sequence=True)
        images = [(k, model.unnormalize_target(x).cpu().numpy()[0]) for k, x in sequence]
    modality = model.spec.modality
    max_force = float(np.abs(real).max()) if modality == "tacff" else 0.0
    tiles = []
    for k, x in images:
        value = x if modality == "tacff" else np.clip(x, 0, 255).astype(np.uint8)
        tiles.append(_label(_panel(value, modality, max_force), f"k={k}"))
    tiles.append(_label(_panel(real, modality, max_force), "real"))
    return np.concatenate([np.pad(t, ((2, 2), (2, 2), (0, 0))) for t in tiles], axis=1)


def nearest_neighbour_baseline(store: EpisodeStore, camera_key: str, state_keys, train: dict,
                               frames: dict, target_key: str,
                               max_train: int = metrics.DEFAULT_NN_MAX_TRAIN,
                               image_size: int = metrics.DEFAULT_NN_IMAGE_SIZE,
                               with_tracking_error: bool = False
                               ) -> tuple[np.ndarray, dict]:
    """The nearest-neighbour baseline's prediction of the evaluated ``frames``.

    ``train`` is :func:`load_frames` of the training episodes with ``target_key``
    (and its ``episode`` / ``t`` columns). At most ``max_train`` of its frames,
    evenly spaced, are used; only their camera images (downsampled to
    ``image_size`` grey at once) and proprioception are read, episode by episode.
    The proprioception is the model's (``imagination.model.conditioning_state``:
    the state keys, and the tracking error ``with_tracking_error``).
    See :func:`tacimag.imagination.metrics.nearest_neighbour_index` for the distance.
    """
    state_keys = tuple(state_keys)
    n = len(train[target_key])
    keep = np.unique(np.linspace(0, n - 1, min(n, int(max_train))).round().astype(np.int64))
    episodes, steps = train["episode"][keep], train["t"][keep]
    starts = np.concatenate([[0], np.flatnonzero(np.diff(episodes)) + 1, [len(keep)]])
    greys, states = [], []
    for a, b in zip(starts[:-1], starts[1:]):
        ep = store.episode(int(episodes[a]), keys=[camera_key, *state_keys])
        rows = steps[a:b]
        greys.append(metrics.downsample_grey(np.asarray(ep[camera_key])[rows], image_size))
        states.append(conditioning_state({k: np.asarray(ep[k])[rows] for k in state_keys},
                                         state_keys, with_tracking_error))
    prediction, info = metrics.nearest_neighbour_predictions(
        np.concatenate(greys), np.concatenate(states), train[target_key][keep],
        frames[camera_key], conditioning_state(frames, state_keys, with_tracking_error),
        image_size=image_size, max_train=None)
    info["n_train_episodes"] = len(np.unique(train["episode"]))
    return prediction, info


def reliability_figure(unc: dict, frame_spread: np.ndarray, frame_error: np.ndarray,
                       path: Path, title: str) -> Path:
    """Reliability diagram of the contact probability (TacFF) beside a scatter of the
    per-frame spread against the per-frame error of the sample mean (log axes)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    contact = unc["contact"]
    panels = 2 if contact.get("computed") else 1
    fig = Figure(figsize=(4.2 * panels, 4.0), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, panels, squeeze=False)[0]
    if contact.get("computed"):
        ax = axes[0]
        bins = [b for b in contact["bins"] if b["count"]]
        width = 1.0 / contact["n_bins"]
        ax.bar([b["lower"] + width / 2 for b in bins], [b["observed_frequency"] for b in bins],
               width * 0.9, color="#90cdf4", edgecolor="#2b6cb0", label="observed frequency")
        ax.plot([b["mean_probability"] for b in bins], [b["observed_frequency"] for b in bins],
                "o", color="#c53030", label="bin mean probability")
        for b in bins:
            ax.annotate(str(b["count"]), (b["lower"] + width / 2, b["observed_frequency"]),
                        textcoords="offset points", xytext=(0, 4), ha="center", fontsize=7)
        ax.plot([0, 1], [0, 1], "--", color="#555", linewidth=0.8, label="perfect calibration")
        ax.set_xlim(-0.03, 1.03)  # probabilities 0 and 1 are common: keep their markers
        ax.set_ylim(-0.03, 1.08)
        ax.set_xlabel("imagined contact probability", fontsize=8)
        ax.set_ylabel("fraction of frames in real contact", fontsize=8)
        ax.set_title(f"contact: ECE {contact['ece']:.3f} ({contact['n_bins']} bins, "
                     f"{contact['n_frames']} frames)", fontsize=9)
        ax.legend(fontsize=7, loc="upper left")
    ax = axes[-1]
    se = unc["spread_error"]
    floor = 1e-6  # log axes: frames with zero spread or error sit on the floor
    ax.scatter(np.maximum(frame_spread, floor), np.maximum(frame_error, floor), s=6,
               alpha=0.6, color="#2f855a")
    ax.set_xscale("log")
    ax.set_yscale("log")
    rho = se.get("spearman")
    ax.set_title(f"spread vs error: Spearman {rho:.3f}" if rho is not None
                 else "spread vs error: Spearman n/a", fontsize=9)
    ax.set_xlabel(f"per-frame spread over {unc['samples']} samples ({se['unit']})", fontsize=8)
    ax.set_ylabel(f"per-frame MAE of the sample mean ({se['unit']})", fontsize=8)
    for a in axes:
        a.tick_params(labelsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    return path


def interleaved_latency(model: TactileImagination, obs: dict, steps: list[int],
                        repeats: int = LATENCY_REPEATS, warmup: int = 2) -> dict[int, dict]:
    """Batch-1 :meth:`TactileImagination.imagine` wall time per number of DDIM steps,
    one torch thread, the step counts interleaved round by round (so that a change
    in the machine's load hits them all alike).

    Returns ``{n: {"median_ms", "ratio_to_reference"}}``; the ratio is the median
    over rounds of ``time(n) / time(max(steps))`` within the same round. Key
    ``"conditioning"``: ``{"median_ms"}`` of the camera and proprio encoding alone
    (:meth:`TactileImagination.condition`), the part no step count removes.
    """
    reference = max(steps)
    times = {n: [] for n in steps}
    conditioning = []
    tensors = {k: torch.as_tensor(np.asarray(v)) for k, v in obs.items()}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a batch-1 query: one thread, as the benchmarks time it
    try:
        for n in steps:
            for _ in range(warmup):
                model.imagine(obs, n)
        for _ in range(repeats):
            for n in steps:
                start = time.perf_counter()
                model.imagine(obs, n)
                times[n].append(time.perf_counter() - start)
            start = time.perf_counter()
            with torch.no_grad():
                model.condition(tensors)
            conditioning.append(time.perf_counter() - start)
    finally:
        torch.set_num_threads(threads)
    ref = np.asarray(times[reference])
    out: dict = {n: {"median_ms": 1e3 * float(np.median(times[n])),
                     "ratio_to_reference": float(np.median(np.asarray(times[n]) / ref))}
                 for n in steps}
    out["conditioning"] = {"median_ms": 1e3 * float(np.median(conditioning))}
    return out


def few_step_table(model: TactileImagination, frames: dict, real: np.ndarray,
                   steps: list[int], *, background=None, seed: int = 0,
                   latency_repeats: int = LATENCY_REPEATS) -> dict:
    """Single-draw fidelity and batch-1 latency per number of DDIM steps.

    Every step count imagines every frame once from the same initial noise
    (``seed``) and is scored as the model row of the fidelity report (over all
    frames; LPIPS skipped). Latency: :func:`interleaved_latency` of one
    :meth:`TactileImagination.imagine` call on one held-out frame (encoder, DDIM,
    un-normalisation). Deltas and ratios are against the largest step count in
    ``steps`` (the reference).
    """
    mod = model.spec.modality
    names = metrics.FEW_STEP_METRICS[mod]
    rows = []
    for n in steps:
        imagined = model.imagine_dataset(frames, 1, seed, n, batch_size=64)[:, 0]
        scored = metrics.fidelity_report(mod, real, imagined, background=background,
                                         compute_lpips=False)["model"]
        rows.append({"num_steps": n, **{k: scored.get(k) for k in names}})
    one = {k: frames[k][:1] for k in model.required_keys}
    latency = interleaved_latency(model, one, steps, latency_repeats)
    reference = max(rows, key=lambda r: r["num_steps"])
    headline = names[0]
    for r in rows:
        ref, value = reference[headline], r[headline]
        r[f"{headline}_minus_reference"] = (None if ref is None or value is None
                                            else value - ref)
        r["latency_ms_b1_1thread"] = latency[r["num_steps"]]["median_ms"]
        r["latency_ratio_to_reference"] = latency[r["num_steps"]]["ratio_to_reference"]
    return {"modality": mod, "steps": [r["num_steps"] for r in rows],
            "reference_steps": reference["num_steps"],
            "headline_metric": headline, "n_frames": len(real), "seed": seed,
            "latency": {"batch": 1, "torch_threads": 1, "repeats": latency_repeats,
                        "statistic": "median, step counts interleaved round by round; ratio: "
                                     "median of the per-round ratios",
                        "call": "TactileImagination.imagine",
                        "conditioning_ms": latency["conditioning"]["median_ms"]},
            "rows": rows}


def _check_eval_options(model: TactileImagination, samples: int, num_steps: int | None,
                        compare_steps, max_frames: int | None) -> list[int]:
    check_int("samples", samples, 1)
    total = model.config.num_train_timesteps
    if num_steps is not None:
        check_num_steps(num_steps, total)
    if max_frames is not None:
        check_int("max_frames", max_frames, 1)
    steps = sorted(set(compare_steps or ()))
    for n in steps:
        check_num_steps(n, total)
    return steps


def evaluate_imagination(model_dir: str, data: str, split: str = "val", out: str | None = None,
                         max_frames: int | None = None, seed: int = 0,
                         samples: int = DEFAULT_SAMPLES, num_steps: int | None = None,
                         compare_steps=None) -> dict:
    """Score a model on a split of ``data``; writes metrics.json, metrics.md and the figures.

    ``samples``: imagined samples per frame (>= 2 adds the uncertainty metrics and
    ``reliability.png``); ``num_steps``: DDIM steps (default: the model's);
    ``compare_steps``: step counts for the few-step table (none by default).
    """
    meta = read_model_config(model_dir)
    model = load_pretrained(model_dir)
    steps = _check_eval_options(model, samples, num_steps, compare_steps, max_frames)
    store = EpisodeStore.open(data)
    check_model_matches_data(model, store)
    if split not in ("val", "train", "all"):
        raise ValueError(f"split must be val, train or all; got {split!r}")
    episodes = _episodes_of_split(meta, store, split)
    if not episodes:
        raise DatasetError(data, f"the {split} split is empty")
    spec = model.spec
    keys = [*model.required_keys, spec.target_key]
    frames = load_frames(store, keys, episodes)
    if max_frames and len(frames[spec.target_key]) > max_frames:
        keep = np.linspace(0, len(frames[spec.target_key]) - 1, max_frames).astype(int)
        frames = {k: v[keep] for k, v in frames.items()}
    real = frames[spec.target_key]
    imagination: ImaginedSamples = model.imagine_dataset(frames, samples, seed, num_steps,
                                                         batch_size=64, summary=True)
    imagined = imagination.samples[:, 0]
    train_ids = meta.get("data", {}).get("train_episodes") or list(range(len(store)))
    train = load_frames(store, [spec.target_key], train_ids[:200])
    train_target = train[spec.target_key]
    background = sensor_background(store, train_target) if spec.modality == "tacrgb" else None
    train_mean = train_target.astype(np.float32).mean(axis=0)
    if spec.modality == "tacrgb":
        train_mean = np.round(train_mean).astype(np.uint8)
    nn_prediction, nn_info = nearest_neighbour_baseline(
        store, spec.camera_key, spec.state_keys, train, frames, spec.target_key,
        with_tracking_error=spec.tracking_error_scale is not None)
    report = metrics.fidelity_report(spec.modality, real, imagined, background=background,
                                     train_mean=train_mean, nn_prediction=nn_prediction,
                                     nn_info=nn_info)
    used_steps = model.config.num_inference_steps if num_steps is None else num_steps
    report.update({"model": report["model"], "split": split, "episodes": episodes,
                   "data": str(Path(data).resolve()), "model_dir": str(Path(model_dir).resolve()),
                   "model_step": meta.get("step"), "num_inference_steps": used_steps,
                   "samples_per_frame": samples})
    if samples >= 2:
        report["uncertainty"] = metrics.uncertainty_report(
            spec.modality, real, imagination.mean, imagination.spread,
            imagination.contact_probability, samples=samples)
    if steps:
        report["few_step"] = few_step_table(model, frames, real, steps, background=background,
                                             seed=seed)
    out_dir = Path(out or model_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(report, out_dir / "metrics.json")
    table = metrics.format_markdown_table(report)
    extra = ""
    if "uncertainty" in report:
        extra += "\n" + metrics.format_uncertainty_markdown(report["uncertainty"])
    if "few_step" in report:
        extra += "\n" + metrics.format_few_step_markdown(report["few_step"])
    (out_dir / "metrics.md").write_text(
        f"# Imagination fidelity: {spec.modality}, {spec.task}, {split} split "
        f"({len(real)} frames, {len(episodes)} episodes, {used_steps} DDIM steps)\n\n"
        f"{table}{extra}"
    )
    files = ["metrics.json", "metrics.md", "samples.png", "denoising.png"]
    picks, captions = pick_contact_phases(frames, real, spec.modality, background)
    cv2.imwrite(str(out_dir / "samples.png"),
                cv2.cvtColor(samples_figure(real, imagined, spec.modality, picks, captions),
                             cv2.COLOR_RGB2BGR))
    strongest = picks[-1]
    obs = {k: frames[k][strongest : strongest + 1] for k in model.required_keys}
    sequence = denoising_figure(model, obs, real[strongest], seed, num_steps)
    cv2.imwrite(str(out_dir / "denoising.png"), cv2.cvtColor(sequence, cv2.COLOR_RGB2BGR))
    if "uncertainty" in report:
        error = np.abs(imagination.mean - real.astype(np.float32)).reshape(len(real), -1)
        reliability_figure(report["uncertainty"], imagination.frame_spread, error.mean(axis=1),
                           out_dir / "reliability.png",
                           f"{spec.task} {spec.modality}, {split} split: {samples} samples "
                           f"per frame, {used_steps} DDIM steps")
        files.append("reliability.png")
    report["table"] = table + extra
    report["files"] = [str(out_dir / n) for n in files]
    return report


def print_report(report: dict, as_json: bool) -> str:
    if as_json:
        return json.dumps({k: v for k, v in report.items() if k != "table"}, indent=2)
    return report["table"] + "\n" + "\n".join(f"wrote {f}" for f in report["files"])
