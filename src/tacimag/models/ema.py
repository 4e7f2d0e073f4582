"""Exponential moving average of weights, on diffusers' ``EMAModel``.

Diffusion Policy's schedule: decay = 1 - (1 + step) ** -power, clamped to
[0, max_decay]; power 0.75 suits runs of ~10^4-10^5 steps. Buffers (e.g.
normalisation statistics) are copied from the live model, not averaged.
"""

from __future__ import annotations

import copy

import torch
from diffusers.training_utils import EMAModel
from torch import nn


class EMA:
    """Averaged weights of ``model``; :meth:`averaged_model` gives an inference copy."""

    def __init__(self, model: nn.Module, power: float = 0.75, max_decay: float = 0.9999):
        self._names = [name for name, _ in model.named_parameters()]
        self._ema = EMAModel(
            model.parameters(), decay=max_decay, use_ema_warmup=True, power=power, inv_gamma=1.0
        )

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self._ema.step(model.parameters())

    def averaged_model(self, model: nn.Module) -> nn.Module:
        """A frozen eval-mode copy of ``model`` carrying the averaged weights."""
        averaged = copy.deepcopy(model)
        self._ema.copy_to(averaged.parameters())
        return averaged.eval().requires_grad_(False)

    def state_tensors(self) -> dict[str, torch.Tensor]:
        """Flat tensors for a safetensors checkpoint (``ema.<param name>``)."""
        pairs = zip(self._names, self._ema.shadow_params)
        out = {f"ema.{n}": p.detach().contiguous() for n, p in pairs}
        out["ema_step"] = torch.tensor(self._ema.optimization_step, dtype=torch.int64)
        return out

    def load_state_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        for i, name in enumerate(self._names):
            self._ema.shadow_params[i].copy_(tensors[f"ema.{name}"])
        self._ema.optimization_step = int(tensors["ema_step"])
