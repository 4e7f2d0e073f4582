"""Does a sorting imagination model draw the ball's texture? Texture per ball.

For the episodes of a store (by default those a stage-1 model held out, its
``config.json``; ``--split all`` for a store the model never saw), every
contact frame is imagined from the camera and proprioception, and a texture
score of the real and the imagined tactile is compared between the balls. A
model that carries the identity draws the golf ball more textured than the
ping-pong ball, as the real sensor does. Frames are split into the grasp (the
first ``--frames`` contact frames of each episode, before the expert lifts and
decides the bowl) and the rest (lifted and carried).

Texture score, per frame:

* TacFF: the roughness of the pressure field
  (``tacimag.imagination.metrics.normal_roughness``);
* TacRGB: the mean absolute high-pass (the image minus its Gaussian blur,
  sigma 1.5 px, averaged over the colour channels, 0..255) over the pixels in
  contact (``metrics.contact_mask`` of the real image against the sensor's
  background frame, ``imagination.train.sensor_background``); frames with
  fewer than 50 such pixels are left out.

Printed per ball and group: the mean score of the real and the imagined frames,
and the AUC of the score for golf against ping-pong (0.5: the score does not
tell the balls apart; 1.0: every golf frame scores above every ping-pong frame).

The ball of an expert episode is read from where the expert took it: golf
balls go to the bowl on +y, so the last end-effector y tells the ball.

    python scripts/sorting_texture.py --data runs/study/data/sorting.zarr \
        --model runs/study/sorting/imag-tacff
    python scripts/sorting_texture.py --data heldout.zarr --split all --model runs/imag-tacrgb
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from tacimag.data.frames import load_frames
from tacimag.data.store import EpisodeStore
from tacimag.imagination.metrics import contact_mask, normal_roughness
from tacimag.imagination.pretrained import load_pretrained, read_model_config
from tacimag.imagination.train import sensor_background

MIN_CONTACT_PX = 50


def tacrgb_texture(images: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(N, H, W, 3) uint8 and (N, H, W) bool -> (N,): mean |high-pass| in the mask
    (NaN where the mask has fewer than ``MIN_CONTACT_PX`` pixels)."""
    out = np.full(len(images), np.nan)
    for i, (image, region) in enumerate(zip(images.astype(np.float32), mask)):
        if region.sum() >= MIN_CONTACT_PX:
            high_pass = np.abs(image - cv2.GaussianBlur(image, (0, 0), 1.5)).mean(-1)
            out[i] = high_pass[region].mean()
    return out


def auc(score: np.ndarray, positive: np.ndarray) -> float:
    """P(a positive's score > a negative's), ties counted half."""
    pos, neg = score[positive], score[~positive]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    return float((pos[:, None] > neg[None]).mean() + 0.5 * (pos[:, None] == neg[None]).mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--model", required=True)
    parser.add_argument("--frames", type=int, default=6, help="grasp: first contact frames "
                        "of each episode")
    parser.add_argument("--split", choices=("val", "train", "all"), default="val")
    args = parser.parse_args()
    store, model = EpisodeStore.open(args.data), load_pretrained(args.model)
    modality, target = model.spec.modality, model.spec.target_key
    if args.split == "all":
        episodes = list(range(len(store)))
    else:
        episodes = read_model_config(args.model)["data"][f"{args.split}_episodes"]
    frames = load_frames(store, [*model.required_keys, target, "tactile_ff", "ee_pos"], episodes)
    last_y = {i: store.episode(i, keys=["ee_pos"])["ee_pos"][-1, 1] for i in episodes}
    golf = np.array([last_y[i] > 0 for i in frames["episode"]])
    in_contact = frames["tactile_ff"][..., 0].sum((1, 2)) > 0.5
    grasp = np.zeros(len(golf), bool)
    for i in episodes:
        grasp[np.flatnonzero((frames["episode"] == i) & in_contact)[: args.frames]] = True
    keep = np.flatnonzero(in_contact)
    inputs = {k: frames[k][keep] for k in model.required_keys}
    imagined = model.imagine_dataset(inputs, 1, seed=0)[:, 0]
    real = frames[target][keep]
    if modality == "tacff":
        scores = {"real": normal_roughness(real), "imagined": normal_roughness(imagined)}
    else:
        background = sensor_background(store, real)
        mask = contact_mask(real, background, dilate_px=0)
        scores = {"real": tacrgb_texture(real, mask), "imagined": tacrgb_texture(imagined, mask)}
    golf, grasp = golf[keep], grasp[keep]
    print(f"{modality} on {args.split} episodes ({len(episodes)}): {len(keep)} contact frames, "
          f"grasp = the first {args.frames} of each episode")
    for group, rows in (("grasp", grasp), ("lifted", ~grasp)):
        for name, score in scores.items():
            ok = rows & ~np.isnan(score)
            print(f"  {group:6s} {name:8s} golf {np.mean(score[ok & golf]):.3f} "
                  f"({(ok & golf).sum()} frames)  ping-pong {np.mean(score[ok & ~golf]):.3f} "
                  f"({(ok & ~golf).sum()})  AUC {auc(score[ok], golf[ok]):.2f}")


if __name__ == "__main__":
    main()
