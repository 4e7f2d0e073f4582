"""Open-loop action error: how close a policy's predictions are to the demonstrations.

For every ``stride``-th step t of the chosen episodes the policy gets the
demonstration's observations (t-1, t) and predicts its action sequence; the
first ``n_action_steps`` predicted actions (the ones a rollout executes) are
compared with the demonstrated a_t .. a_{t+7} (edge-padded at the episode's
end, as in training). The yardstick is the *mean-action baseline*: the
training episodes' mean action, predicted everywhere. A policy that has
learned nothing from its observations scores about the baseline; the issue's
bar for a policy that learned is a third of it. A ``relative`` policy is
scored on what it learns, its commanded poses relative to the TCP at the query
(``open_loop_error``): compared as the moves between them, two nearly right
positions would make a wrong move.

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
from tacimag.policy.actions import (
    QUAT_KEY,
    TCP_KEY,
    commanded_actions,
    in_action_units,
    relative_poses,
)

MIN_MOVING_RANGE = 0.1  # action units


def _learnt_sequences(policy, store: EpisodeStore, episodes: list[int],
                      observed: bool = True) -> SequenceSampler:
    """(observation, learnt action) sequences of ``episodes``: the recorded actions,
    or the commanded poses a relative policy learns (``policy.actions``); with
    ``observed`` False only the TCP's pose is observed (for the baseline's mean)."""
    config = policy.config
    keys = [*policy.observation_keys] if observed else []
    keys = list(dict.fromkeys([*keys, TCP_KEY, QUAT_KEY]))
    if config.position_actions == "relative":
        keys = list(dict.fromkeys([*keys, TARGET_KEY]))
    frames = load_frames(store, [*keys, "action"], list(episodes))
    frames["action"] = commanded_actions(frames, config.position_actions,
                                         config.rotation_actions)
    ends = np.cumsum([np.sum(frames["episode"] == e) for e in episodes])
    return SequenceSampler({k: frames[k] for k in [*keys, "action"]}, ends, keys,
                           n_obs=config.n_obs_steps, horizon=config.horizon)


def _in_policy_terms(policy, actions: np.ndarray, batch: dict) -> np.ndarray:
    """(B, H, A) world actions -> relative to the query's TCP where the policy learns
    so, in the env's action units."""
    config = policy.config
    obs = {k: torch.from_numpy(np.ascontiguousarray(batch[k])) for k in (TCP_KEY, QUAT_KEY)}
    relative = relative_poses(torch.from_numpy(actions).float(), obs, config.position_actions,
                              config.rotation_actions, sign=-1.0)
    return in_action_units(relative.numpy(), config.position_actions, config.rotation_actions)


def open_loop_error(policy, store: EpisodeStore, episodes: list[int],
                    baseline_episodes: list[int], stride: int = 4, seed: int = 0) -> dict:
    """Policy vs mean-action baseline on ``episodes``; baseline mean from
    ``baseline_episodes`` (the training episodes).

    Errors are taken in what the policy learns: for ``relative`` position or
    rotation actions, the commanded poses relative to the query's TCP (in action
    units: 0.01 m, 0.05 rad), and the baseline is their mean over the training
    episodes' (query, step) pairs.

    Returns ``{"policy": [A], "baseline": [A], "moving": [A] bool, "policy_mean",
    "baseline_mean", "ratio"}``; ``ratio`` = policy_mean / baseline_mean.
    """
    keys = list(policy.observation_keys)
    executed = policy.config.n_action_steps
    reference = _learnt_sequences(policy, store, list(baseline_episodes), observed=False)
    every = reference.sample(np.arange(len(reference)))
    mean_action = _in_policy_terms(policy, every["action"], every)[:, :executed].reshape(
        -1, every["action"].shape[-1]).mean(0)
    sampler = _learnt_sequences(policy, store, list(episodes))
    anchors = np.arange(0, len(sampler), stride)
    generator = torch.Generator().manual_seed(seed)
    errors, base_errors, shown = [], [], []
    for start in range(0, len(anchors), 64):
        batch = sampler.sample(anchors[start:start + 64])
        obs = {k: torch.from_numpy(np.ascontiguousarray(batch[k])) for k in keys}
        predicted = policy.predict_actions(obs, generator=generator).numpy()
        predicted = _in_policy_terms(policy, predicted, batch)[:, :executed]
        demonstrated = _in_policy_terms(policy, batch["action"], batch)[:, :executed]
        width = demonstrated.shape[-1]
        errors.append(np.abs(predicted - demonstrated).reshape(-1, width))
        base_errors.append(np.abs(mean_action - demonstrated).reshape(-1, width))
        shown.append(demonstrated.reshape(-1, width))
    per_dim = np.concatenate(errors).mean(0)
    per_dim_base = np.concatenate(base_errors).mean(0)
    actions = np.concatenate(shown)
    moving = (actions.max(0) - actions.min(0)) > MIN_MOVING_RANGE
    policy_mean = float(per_dim[moving].mean())
    baseline_mean = float(per_dim_base[moving].mean())
    return {"policy": per_dim.tolist(), "baseline": per_dim_base.tolist(),
            "moving": moving.tolist(), "policy_mean": policy_mean,
            "baseline_mean": baseline_mean, "ratio": policy_mean / baseline_mean}
