"""Observation/action sequence sampling with edge padding, for a Diffusion Policy.

Data layout: Diffusion Policy's replay buffer. Every per-step array holds all episodes
concatenated along axis 0; episode i spans rows ``episode_ends[i-1]:episode_ends[i]``
(from row 0 for i = 0).

Timing convention. One sample is anchored at a step t of an episode (every step of the
episode is an anchor, so an episode of L steps gives L samples). With observation horizon
``n_obs`` and prediction horizon ``horizon``::

    step:          t-n_obs+1  ...  t-1    t    t+1  ...  t+horizon-1
    observations:  [o ........... o      o]
    actions:                            [a    a  ...........  a]

The observations end at the current step t; the first predicted action is the one
executed at step t, after observing o_t. With n_obs = 2, horizon = 16 the policy sees
(o_{t-1}, o_t) and predicts (a_t, ..., a_{t+15}).

Edge padding. Steps before the episode's first step repeat its first frame; steps after
its last step repeat its last frame (for actions: the last action). For an episode
starting at row s with L steps, local step k maps to row ``s + clip(k, 0, L - 1)``; no
index ever leaves its own episode. E.g. L = 3, n_obs = 2, horizon = 4, anchor t = 0::

    obs steps  -1  0        -> rows s+0  s+0
    act steps   0  1  2  3  -> rows s+0  s+1  s+2  s+2
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np


def _episode_bounds(episode_ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(E,) cumulative ends -> (E,) start rows, (E,) lengths."""
    ends = np.asarray(episode_ends, dtype=np.int64)
    if ends.ndim != 1:
        raise ValueError(f"episode_ends must be 1-D, got shape {ends.shape}")
    starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
    lengths = ends - starts
    if (lengths < 0).any():
        raise ValueError("episode_ends is not non-decreasing from 0")
    return starts, lengths


def sequence_indices(episode_ends: np.ndarray, n_obs: int, horizon: int,
                     episodes: list[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Row indices of every sample of the chosen episodes, edge-padded.

    episode_ends (E,) cumulative episode lengths; episodes: indices into it (all if None),
    taken in the order given. Returns obs_idx (N, n_obs) and action_idx (N, horizon), int64
    rows into the concatenated arrays, N = total steps of the chosen episodes; row j is the
    sample anchored at the j-th step (episode by episode, in time order), so
    ``obs_idx[j, -1] == action_idx[j, 0]`` is the anchor's own row.
    """
    if n_obs < 1 or horizon < 1:
        raise ValueError(f"n_obs and horizon must be >= 1, got {n_obs}, {horizon}")
    starts, lengths = _episode_bounds(episode_ends)
    if episodes is None:
        chosen = np.arange(len(starts))
    else:
        chosen = np.asarray(episodes, dtype=np.int64).reshape(-1)
        if ((chosen < 0) | (chosen >= len(starts))).any():
            raise IndexError(f"episodes {episodes} out of range for {len(starts)} episodes")
    obs_offsets = np.arange(n_obs) - (n_obs - 1)  # (n_obs,) -n_obs+1 .. 0
    act_offsets = np.arange(horizon)  # (horizon,) 0 .. horizon-1
    obs_parts, act_parts = [], []
    for e in chosen:
        start, length = starts[e], lengths[e]
        t = np.arange(length)[:, None]  # (L, 1) local anchor steps
        obs_parts.append(start + np.clip(t + obs_offsets, 0, length - 1))
        act_parts.append(start + np.clip(t + act_offsets, 0, length - 1))
    if not obs_parts:
        return np.zeros((0, n_obs), np.int64), np.zeros((0, horizon), np.int64)
    return (np.concatenate(obs_parts).astype(np.int64),
            np.concatenate(act_parts).astype(np.int64))


def _n_rows(array: Any) -> int:
    shape = getattr(array, "shape", None)
    return int(shape[0]) if shape is not None else len(array)


def _take(array: Any, rows: np.ndarray) -> np.ndarray:
    """array indexed by rows (any shape) along axis 0 -> (*rows.shape, ...) numpy array.

    Reads each distinct row once, in increasing order (cheap for chunked stores such as
    zarr, and legal for backends that require sorted indices).
    """
    unique, inverse = np.unique(rows.reshape(-1), return_inverse=True)
    values = np.asarray(array[unique])
    return values[inverse].reshape(*rows.shape, *values.shape[1:])


class SequenceSampler:
    """Edge-padded (observation, action) sequences from a replay buffer.

    data: key -> concatenated per-step array (numpy, zarr, ... anything indexable by an
    int array along axis 0 with at least ``episode_ends[-1]`` rows). ``sample`` returns
    each obs key as (B, n_obs, ...) and the actions, under the key ``"action"`` whatever
    ``action_key`` is, as (B, horizon, A), all numpy arrays.
    """

    def __init__(self, data: Mapping[str, Any], episode_ends: np.ndarray,
                 obs_keys: Sequence[str], action_key: str = "action", n_obs: int = 2,
                 horizon: int = 16, episodes: list[int] | None = None):
        self.obs_keys = list(obs_keys)
        if "action" in self.obs_keys and action_key != "action":
            raise ValueError("an obs key named 'action' would clash with the action output")
        self.action_key, self.n_obs, self.horizon = action_key, n_obs, horizon
        n_rows = int(np.asarray(episode_ends)[-1]) if len(episode_ends) else 0
        for key in [*self.obs_keys, action_key]:
            if key not in data:
                raise KeyError(f"no data key {key!r}; have {sorted(data)}")
            rows = _n_rows(data[key])
            if rows < n_rows:
                raise ValueError(f"data[{key!r}] has {rows} rows, "
                                 f"episode_ends needs {n_rows}")
        self.data = data
        self.obs_idx, self.action_idx = sequence_indices(episode_ends, n_obs, horizon, episodes)

    def __len__(self) -> int:
        """Number of anchors (total steps of the chosen episodes)."""
        return len(self.obs_idx)

    def sample(self, index_array: np.ndarray | Sequence[int]) -> dict[str, np.ndarray]:
        """(B,) anchor indices in [0, len) -> {obs key: (B, n_obs, ...), "action": (B, H, A)}."""
        index_array = np.asarray(index_array, dtype=np.int64).reshape(-1)
        obs_rows = self.obs_idx[index_array]  # (B, n_obs)
        batch = {key: _take(self.data[key], obs_rows) for key in self.obs_keys}
        batch["action"] = _take(self.data[self.action_key], self.action_idx[index_array])
        return batch

    def random_batch(self, rng: np.random.Generator, batch_size: int) -> dict[str, np.ndarray]:
        """batch_size anchors drawn uniformly with replacement -> ``sample`` of them."""
        if len(self) == 0:
            raise ValueError("no anchors to sample from")
        return self.sample(rng.integers(0, len(self), size=batch_size))
