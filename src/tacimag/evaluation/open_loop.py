"""Open-loop action error: how close a policy's predictions are to the demonstrations.

For every ``stride``-th step t of the chosen episodes the policy gets the
demonstration's observations (t-1, t) and predicts its action sequence; the
first ``n_action_steps`` predicted actions (the ones a rollout executes) are
compared with the demonstrated a_t .. a_{t+7} (edge-padded at the episode's
end, as in training). The yardstick is the *mean-action baseline*: the
training episodes' mean action, predicted everywhere. A policy that has
learned nothing from its observations scores about the baseline; the issue's
bar for a policy that learned is a third of it. A ``relative`` policy's
commanded positions are compared as the moves between them (``chunk_to_deltas``).

Errors are mean absolute differences in action units (the env's [-1, 1]), per
action dimension and averaged over the dimensions that move (those whose
demonstrated actions span more than ``MIN_MOVING_RANGE``; the upright-keeping
rotation of most tasks is ~0 everywhere and would dilute the average).
"""

from __future__ import annotations

import numpy as np
import torch

from tacimag.data.frames import TARGET_KEY, load_frames
from tacimag.data.sequences import SequenceSampler
from tacimag.data.store import EpisodeStore
from tacimag.policy.actions import QUAT_KEY, chunk_to_deltas

MIN_MOVING_RANGE = 0.1  # action units


def open_loop_error(policy, store: EpisodeStore, episodes: list[int],
                    baseline_episodes: list[int], stride: int = 4, seed: int = 0) -> dict:
    """Policy vs mean-action baseline on ``episodes``; baseline mean from
    ``baseline_episodes`` (the training episodes).

    Returns ``{"policy": [A], "baseline": [A], "moving": [A] bool, "policy_mean",
    "baseline_mean", "ratio"}``; ``ratio`` = policy_mean / baseline_mean.
    """
    keys = list(policy.observation_keys)
    frames = load_frames(store, [*keys, "action"], list(episodes))
    ends = np.cumsum([np.sum(frames["episode"] == e) for e in episodes])
    sampler = SequenceSampler({k: frames[k] for k in [*keys, "action"]}, ends, keys,
                              n_obs=policy.config.n_obs_steps, horizon=policy.config.horizon)
    anchors = np.arange(0, len(sampler), stride)
    mean_action = load_frames(store, ["action"], list(baseline_episodes))["action"].mean(0)
    generator = torch.Generator().manual_seed(seed)
    executed = policy.config.n_action_steps
    errors, base_errors = [], []
    for start in range(0, len(anchors), 64):
        batch = sampler.sample(anchors[start:start + 64])
        obs = {k: torch.from_numpy(np.ascontiguousarray(batch[k])) for k in keys}
        predicted = policy.predict_actions(obs, generator=generator).numpy()
        relative = policy.config.position_actions == "relative"
        turning = policy.config.rotation_actions == "relative"
        if relative or turning:
            # the rotation's start: the observed orientation (the target's is not observed)
            predicted = chunk_to_deltas(predicted, batch[TARGET_KEY][:, -1] if relative else None,
                                        batch[QUAT_KEY][:, -1] if turning else None)
        predicted = predicted[:, :executed]
        demonstrated = batch["action"][:, :executed]
        errors.append(np.abs(predicted - demonstrated).reshape(-1, demonstrated.shape[-1]))
        base_errors.append(np.abs(mean_action - demonstrated).reshape(-1, demonstrated.shape[-1]))
    per_dim = np.concatenate(errors).mean(0)
    per_dim_base = np.concatenate(base_errors).mean(0)
    actions = frames["action"]
    moving = (actions.max(0) - actions.min(0)) > MIN_MOVING_RANGE
    policy_mean = float(per_dim[moving].mean())
    baseline_mean = float(per_dim_base[moving].mean())
    return {"policy": per_dim.tolist(), "baseline": per_dim_base.tolist(),
            "moving": moving.tolist(), "policy_mean": policy_mean,
            "baseline_mean": baseline_mean, "ratio": policy_mean / baseline_mean}
