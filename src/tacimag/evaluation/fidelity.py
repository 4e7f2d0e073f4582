"""``tacimag eval-imagination``: imagination fidelity on held-out episodes, and pictures.

Scores a trained imagination model against the real tactile signal of the
validation episodes it never trained on (the split is stored with the model),
next to baselines (trivial ones, the training mean, and the nearest neighbour:
the real tactile of the training frame whose camera image and proprioception are
nearest), over all frames and over the contact frames only, and draws:

* ``samples.png``: real vs imagined across the contact phases of held-out
  episodes (TacRGB images; TacFF as heat map plus shear arrows);
* ``denoising.png``: one sample's denoising sequence from noise (k = 100) to the
  result (k = 0), as the paper's Fig. 3B.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import torch

from tacimag.data.frames import load_frames, split_episodes, state_vector
from tacimag.data.store import DatasetError, EpisodeStore
from tacimag.evaluation.video import force_field_image
from tacimag.imagination import metrics
from tacimag.imagination.model import TactileImagination
from tacimag.imagination.pretrained import load_pretrained, read_model_config
from tacimag.imagination.train import sensor_background
from tacimag.models.checkpoint import CheckpointError, write_json

PANEL_HEIGHT = 120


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


def denoising_figure(model: TactileImagination, obs: dict, real: np.ndarray, seed: int = 0
                     ) -> np.ndarray:
    generator = torch.Generator().manual_seed(seed)
    batch = {k: torch.as_tensor(np.asarray(v[:1])) for k, v in obs.items()}
    with torch.no_grad():
        cond = model.condition(batch)
        _, sequence = model.sample(cond, generator=generator, return_sequence=True)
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
                               image_size: int = metrics.DEFAULT_NN_IMAGE_SIZE
                               ) -> tuple[np.ndarray, dict]:
    """The nearest-neighbour baseline's prediction of the evaluated ``frames``.

    ``train`` is :func:`load_frames` of the training episodes with ``target_key``
    (and its ``episode`` / ``t`` columns). At most ``max_train`` of its frames,
    evenly spaced, are used; only their camera images (downsampled to
    ``image_size`` grey at once) and proprioception are read, episode by episode.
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
        states.append(state_vector({k: np.asarray(ep[k])[rows] for k in state_keys}, state_keys))
    prediction, info = metrics.nearest_neighbour_predictions(
        np.concatenate(greys), np.concatenate(states), train[target_key][keep],
        frames[camera_key], state_vector(frames, state_keys), image_size=image_size,
        max_train=None)
    info["n_train_episodes"] = len(np.unique(train["episode"]))
    return prediction, info


def evaluate_imagination(model_dir: str, data: str, split: str = "val", out: str | None = None,
                         max_frames: int | None = None, seed: int = 0) -> dict:
    """Score a model on a split of ``data``; writes metrics.json, metrics.md and the figures."""
    meta = read_model_config(model_dir)
    model = load_pretrained(model_dir)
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
    imagined = model.imagine_dataset(frames, 1, seed, batch_size=64)[:, 0]
    train_ids = meta.get("data", {}).get("train_episodes") or list(range(len(store)))
    train = load_frames(store, [spec.target_key], train_ids[:200])
    train_target = train[spec.target_key]
    background = sensor_background(store, train_target) if spec.modality == "tacrgb" else None
    train_mean = train_target.astype(np.float32).mean(axis=0)
    if spec.modality == "tacrgb":
        train_mean = np.round(train_mean).astype(np.uint8)
    nn_prediction, nn_info = nearest_neighbour_baseline(store, spec.camera_key, spec.state_keys,
                                                        train, frames, spec.target_key)
    report = metrics.fidelity_report(spec.modality, real, imagined, background=background,
                                     train_mean=train_mean, nn_prediction=nn_prediction,
                                     nn_info=nn_info)
    report.update({"model": report["model"], "split": split, "episodes": episodes,
                   "data": str(Path(data).resolve()), "model_dir": str(Path(model_dir).resolve()),
                   "model_step": meta.get("step"), "num_inference_steps":
                   model.config.num_inference_steps})
    out_dir = Path(out or model_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(report, out_dir / "metrics.json")
    table = metrics.format_markdown_table(report)
    (out_dir / "metrics.md").write_text(
        f"# Imagination fidelity: {spec.modality}, {spec.task}, {split} split "
        f"({len(real)} frames, {len(episodes)} episodes)\n\n{table}\n"
    )
    picks, captions = pick_contact_phases(frames, real, spec.modality, background)
    cv2.imwrite(str(out_dir / "samples.png"),
                cv2.cvtColor(samples_figure(real, imagined, spec.modality, picks, captions),
                             cv2.COLOR_RGB2BGR))
    strongest = picks[-1]
    obs = {k: frames[k][strongest : strongest + 1] for k in model.required_keys}
    sequence = denoising_figure(model, obs, real[strongest], seed)
    cv2.imwrite(str(out_dir / "denoising.png"), cv2.cvtColor(sequence, cv2.COLOR_RGB2BGR))
    report["table"] = table
    report["files"] = [str(out_dir / n) for n in ("metrics.json", "metrics.md", "samples.png",
                                                  "denoising.png")]
    return report


def print_report(report: dict, as_json: bool) -> str:
    if as_json:
        return json.dumps({k: v for k, v in report.items() if k != "table"}, indent=2)
    return report["table"] + "\n" + "\n".join(f"wrote {f}" for f in report["files"])
