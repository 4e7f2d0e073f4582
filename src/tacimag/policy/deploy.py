"""Running a trained policy on a robot (or the simulator): :class:`PolicyRunner`.

``runner = PolicyRunner.load("runs/pih/ff_imag/seed0")``; per episode
``runner.reset()``, then per control step ``action = runner.act(obs)``. An
``*_imag`` or ``vision`` policy needs only the camera and proprioception: any
``tactile_*`` key in ``obs`` is dropped before the policy sees it.

Action chunking: with an empty queue the runner stacks the last ``n_obs_steps``
observations (the first one repeated at the start of an episode), predicts
``horizon`` actions starting at the current step and queues the first
``n_action_steps``; each ``act`` pops one (a ``relative`` policy's commanded
position becomes the env's move from the target observed at that step).

Imagination uncertainty (``*_imag`` runs, ``uncertainty_samples=K``): at each
query the runner also draws K imagined samples of the newest frame, with a
generator of its own (the actions stay those of a runner without it), and keeps
their summary in :attr:`PolicyRunner.last_uncertainty`: the TacFF contact
probability and the spread, a sign that the imagined touch is a guess.

Several runners may share one policy (the policy server keeps one runner per
client session): each has its own history, queue and generator, and
``model_lock`` (any context manager; none by default) serialises their model
queries, since the sampler's timestep state lives on the shared policy.
"""

from __future__ import annotations

from collections import deque
from contextlib import AbstractContextManager, nullcontext
from pathlib import Path

import numpy as np
import torch

from tacimag.data.frames import TARGET_KEY
from tacimag.models.validation import check_int
from tacimag.policy.actions import (
    QUAT_KEY,
    chunk_to_deltas,
    env_action,
    next_commanded_quat,
    rotation_action,
    rotvec_to_quat,
)
from tacimag.policy.model import DiffusionPolicy
from tacimag.policy.pretrained import load_policy
from tacimag.policy.tactile import strip_tactile

UNCERTAINTY_SEED = 7919  # offset of the uncertainty generator's seed from the runner's


def check_uncertainty_samples(policy: DiffusionPolicy, samples: int) -> None:
    """ValueError (one line) unless ``samples`` is 0 or the policy imagines its touch."""
    check_int("uncertainty_samples", samples, 0)
    if samples and policy.config.source != "imagined":
        raise ValueError(f"imagination uncertainty needs an *_imag run; this one is "
                         f"{policy.config.tactile!r}")


class PolicyRunner:
    def __init__(self, policy: DiffusionPolicy, seed: int = 0,
                 model_lock: AbstractContextManager | None = None,
                 uncertainty_samples: int = 0):
        self.policy = policy.eval()
        self.seed = seed
        self.model_lock = model_lock if model_lock is not None else nullcontext()
        self.keys = policy.observation_keys
        check_uncertainty_samples(policy, uncertainty_samples)
        self.uncertainty_samples = uncertainty_samples
        self.reset()

    @classmethod
    def load(cls, run_dir: str | Path, weights: str | Path | None = None, seed: int = 0,
             uncertainty_samples: int = 0, device: str = "cpu",
             real_touch: bool = False) -> PolicyRunner:
        """``real_touch``: an ``*_imag`` run fed the measured signal (``load_policy``)."""
        return cls(load_policy(run_dir, weights, device=device, real_touch=real_touch),
                   seed=seed, uncertainty_samples=uncertainty_samples)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.seed = seed
        self.history: deque = deque(maxlen=self.policy.config.n_obs_steps)
        self.queue: deque = deque()
        self.generator = torch.Generator().manual_seed(self.seed)
        # its own stream, so that asking for uncertainty never changes the actions
        self.uncertainty_generator = torch.Generator().manual_seed(self.seed + UNCERTAINTY_SEED)
        self.last_uncertainty: dict | None = None  # see imagination_uncertainty
        self.last_tactile = None  # what the policy saw at its last query (for videos)
        self.last_position = None  # a relative policy's last commanded position (m)
        self.last_orientation = None  # ... and orientation (rotation vector, rad)
        self.commanded_quat = None  # the target orientation, from the actions sent

    def _observe(self, obs: dict) -> None:
        obs = strip_tactile(obs, self.policy.tactile.reads)
        missing = [k for k in self.keys if k not in obs]
        if missing:
            raise KeyError(f"observation lacks {missing} (the policy reads {list(self.keys)})")
        step = {k: np.asarray(obs[k]) for k in self.keys}
        for key, value in step.items():
            if value.dtype != np.uint8 and not np.all(np.isfinite(value)):
                raise ValueError(f"observation {key!r} contains NaN or inf")
        if not self.history:
            for _ in range(self.policy.config.n_obs_steps):
                self.history.append(step)
        else:
            self.history.append(step)

    def predict_chunk(self) -> np.ndarray:
        """(horizon, A) actions from the current history (no queueing), as
        ``DiffusionPolicy.predict_actions`` gives them."""
        batch = {k: torch.as_tensor(np.stack([h[k] for h in self.history]))[None]
                 for k in self.keys}
        actions, tactile = self.policy.predict_actions(batch, generator=self.generator,
                                                       return_tactile=True)
        if tactile is not None:
            self.last_tactile = tactile[0, -1].numpy()
        if self.uncertainty_samples:
            self.last_uncertainty = self.imagination_uncertainty()
        return actions[0].numpy().astype(np.float32)

    def imagination_uncertainty(self) -> dict:
        """K imagined samples of the newest observed frame, summarised.

        Returns ``contact_probability`` (float in [0, 1], the share of samples whose
        total normal force is above the contact threshold; TacFF only, else None),
        ``spread`` (float: the per-cell standard deviation over the samples,
        averaged over the frame; newtons for TacFF, grey levels for TacRGB),
        ``mean`` (the mean sample, the tactile shape, float32) and ``samples`` (K).
        """
        model = self.policy.tactile.model
        newest = {k: np.array(self.history[-1][k])[None] for k in model.required_keys}  # writable
        with torch.no_grad():
            drawn = model.imagine(newest, num_steps=self.policy.tactile.num_steps,
                                  generator=self.uncertainty_generator,
                                  samples=self.uncertainty_samples)
        probability = drawn.contact_probability
        return {"contact_probability": None if probability is None else float(probability[0]),
                "spread": float(drawn.frame_spread[0]), "mean": drawn.mean[0],
                "samples": self.uncertainty_samples}

    def act(self, obs: dict) -> np.ndarray:
        self._observe(obs)
        if not self.queue:
            with self.model_lock:
                chunk = self.predict_chunk()
            self.queue.extend(chunk[: self.policy.config.n_action_steps])
        action = np.array(self.queue.popleft(), dtype=np.float32)
        config = self.policy.config
        if config.rotation_actions == "relative":
            # an orientation: the turn from the target orientation, which this runner
            # keeps from the actions it sent (it starts where the first obs shows the TCP)
            if self.commanded_quat is None:
                self.commanded_quat = np.asarray(obs[QUAT_KEY], np.float64)
            self.last_orientation = action[3:6].copy()
            action[3:6] = rotation_action(action[3:6], self.commanded_quat)
        if config.position_actions == "relative":
            # a commanded position: the env's delta from the target observed now
            self.last_position = action[:3].copy()
            action = env_action(action, obs[TARGET_KEY])
        action = np.clip(action, -1.0, 1.0)
        if config.rotation_actions == "relative":
            self.commanded_quat = next_commanded_quat(
                torch.as_tensor(self.commanded_quat, dtype=torch.float64),
                torch.as_tensor(action[3:6], dtype=torch.float64)).numpy()
        return action

    def queued_actions(self) -> np.ndarray:
        """(k, A) env actions still queued after the last ``act`` (a relative policy's
        positions as moves, each from the one before it, the first from the position
        the last ``act`` commanded: what runs if the controller keeps up)."""
        rest = np.asarray(list(self.queue), np.float32).reshape(-1, self.policy.spec.action_dim)
        config = self.policy.config
        if len(rest):
            target = self.last_position[None] if config.position_actions == "relative" else None
            quat = (rotvec_to_quat(torch.as_tensor(self.last_orientation[None])).numpy()
                    if config.rotation_actions == "relative" else None)
            rest = chunk_to_deltas(rest[None], target, quat)[0]
        return np.clip(rest, -1.0, 1.0)
