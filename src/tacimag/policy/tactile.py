"""Tactile sources: where the policy's tactile input comes from.

The policy is handed one source and never asks which it is. Each source says
which tactile keys it may read (:attr:`TactileSource.reads`) and which other
keys it needs beside the policy's own (:attr:`TactileSource.needs`: an
imagination conditioned on a camera the policy does not read); the policy
drops every other ``tactile_*`` key *before* the source or any encoder sees the
observation, so an imagined-tactile policy cannot read a real sensor even by
mistake.

Shapes: observations are dicts of tensors ``(B, T, ...)`` (T observation
steps); a source returns tactile in dataset units, ``(B, T, *tactile_shape)``
(TacFF float newtons; TacRGB uint8), or ``None``.
"""

from __future__ import annotations

import numpy as np
import torch

from tacimag.imagination.config import DATASET_KEY

TACTILE_PREFIX = "tactile_"
# observation key of precomputed imagined tactile (no ``tactile_`` prefix: it is
# not a sensor reading)
IMAGINED_KEY = "imagined_tactile"


def strip_tactile(obs: dict, allowed: tuple[str, ...]) -> dict:
    """``obs`` without the ``tactile_*`` keys that are not in ``allowed``."""
    return {k: v for k, v in obs.items() if not k.startswith(TACTILE_PREFIX) or k in allowed}


class TactileSource:
    """No tactile input (the ``vision`` configuration)."""

    modality: str | None = None
    reads: tuple[str, ...] = ()
    needs: tuple[str, ...] = ()

    def __call__(self, obs: dict, generator: torch.Generator | None = None):
        return None


class RealTactile(TactileSource):
    """The measured signal, from the dataset or the environment."""

    def __init__(self, modality: str):
        self.modality = modality
        self.key = DATASET_KEY[modality]
        self.reads = (self.key,)

    def __call__(self, obs: dict, generator: torch.Generator | None = None):
        if self.key not in obs:
            raise KeyError(f"the {self.modality} policy needs {self.key!r} in its observations")
        return obs[self.key]


class ImaginedTactile(TactileSource):
    """The frozen imagination model G_phi, run on every observation step.

    EMA weights, eval mode, no gradients: its parameters never change.
    """

    reads = ()

    def __init__(self, model, num_steps: int | None = None):
        self.model = model.eval().requires_grad_(False)
        self.modality = model.spec.modality
        self.num_steps = num_steps
        # its camera and proprioception, which need not be the policy's (e.g. a wrist
        # policy beside an imagination from the front camera)
        self.needs = tuple(model.required_keys)

    def __deepcopy__(self, memo):
        # frozen and read-only: copies of a policy (its EMA model) share one G_phi
        return self

    @torch.no_grad()
    def __call__(self, obs: dict, generator: torch.Generator | None = None):
        keys = self.model.required_keys
        b, t = obs[keys[0]].shape[:2]
        device = obs[keys[0]].device
        if self.model.state_min.device != device:  # the policy moved (to a GPU): G_phi follows
            self.model.to(device)
        flat = {k: obs[k].reshape(b * t, *obs[k].shape[2:]) for k in keys}
        cond = self.model.condition(flat, train=False)
        x = self.model.sample(cond, self.num_steps, generator)
        tactile = self.model.unnormalize_target(x)
        if self.modality == "tacrgb":
            tactile = tactile.round().to(torch.uint8)
        return tactile.reshape(b, t, *tactile.shape[1:]).to(device)

    def imagine_frames(self, frames: dict[str, np.ndarray], samples: int, seed: int,
                       progress=None) -> np.ndarray:
        """(N, samples, *tactile_shape): every dataset frame imagined ``samples``
        times with this source's DDIM steps (``TactileImagination.imagine_dataset``)."""
        return self.model.imagine_dataset(frames, samples, seed, self.num_steps,
                                          progress=progress)


class PrecomputedImagination(TactileSource):
    """Imagined tactile computed beforehand by :meth:`ImaginedTactile.imagine_frames`.

    A training-time stand-in for :class:`ImaginedTactile`: the frozen model is
    run once over the dataset in large batches (cheap per sample) instead of on
    every batch. Each observation carries its frame's K imagined samples under
    ``IMAGINED_KEY`` (B, T, K, ...); the source picks one at random per element,
    so the policy sees the model's sampling spread as the online source gives
    it. Rollouts and deployment always run the frozen model online.
    """

    reads = ()

    def __init__(self, modality: str):
        self.modality = modality

    def __call__(self, obs: dict, generator: torch.Generator | None = None):
        stored = obs[IMAGINED_KEY]  # (B, T, K, ...)
        b, t, k = stored.shape[:3]
        pick = torch.randint(0, k, (b, t), generator=generator).to(stored.device)
        index = pick.reshape(b, t, 1, *([1] * (stored.dim() - 3)))
        index = index.expand(b, t, 1, *stored.shape[3:])
        return stored.gather(2, index).squeeze(2)
