"""Does a sorting TacFF imagination model draw the ball's texture? Roughness per ball.

For the episodes a stage-1 model held out (its ``config.json``), the first
contact frames of each episode (the grasp, before the expert decides the bowl)
are imagined from the camera and proprioception, and the roughness of the real
and the imagined pressure fields (``tacimag.imagination.metrics.normal_roughness``)
is averaged per ball. A model that carries the identity draws the golf ball
rougher than the ping-pong ball, as the real sensor does.

The ball of an expert episode is read from where the expert took it: golf
balls go to the bowl on +y, so the last end-effector y tells the ball.

    python scripts/sorting_texture.py --data runs/study/data/sorting.zarr \
        --model runs/study/sorting/imag-tacff
"""

from __future__ import annotations

import argparse

import numpy as np

from tacimag.data.store import EpisodeStore
from tacimag.imagination.metrics import normal_roughness
from tacimag.imagination.pretrained import load_pretrained, read_model_config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--model", required=True)
    parser.add_argument("--frames", type=int, default=6, help="first contact frames per episode")
    parser.add_argument("--split", choices=("val", "train"), default="val")
    args = parser.parse_args()
    store, model = EpisodeStore.open(args.data), load_pretrained(args.model)
    episodes = read_model_config(args.model)["data"][f"{args.split}_episodes"]
    keys = [*model.required_keys, "tactile_ff", "ee_pos"]
    rough = {"golf": ([], []), "pingpong": ([], [])}
    for index in episodes:
        ep = store.episode(index, keys=keys)
        ball = "golf" if ep["ee_pos"][-1, 1] > 0 else "pingpong"
        contact = np.flatnonzero(ep["tactile_ff"][..., 0].sum((1, 2)) > 0.5)[: args.frames]
        if len(contact) == 0:
            continue
        frames = {k: ep[k][contact] for k in model.required_keys}
        imagined = model.imagine_dataset(frames, 1, seed=index)[:, 0]
        rough[ball][0].extend(normal_roughness(ep["tactile_ff"][contact]))
        rough[ball][1].extend(normal_roughness(imagined))
    print(f"{args.split} episodes {len(episodes)}; first {args.frames} contact frames each")
    for ball, (real, imagined) in rough.items():
        print(f"  {ball:9s} frames {len(real):3d}  roughness real {np.mean(real):.3f} "
              f"(sd {np.std(real):.3f})  imagined {np.mean(imagined):.3f} "
              f"(sd {np.std(imagined):.3f})")


if __name__ == "__main__":
    main()
