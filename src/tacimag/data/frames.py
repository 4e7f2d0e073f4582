"""Reading a store for learning: episode splits, frames, proprioception.

Splits are by *episode*, never by frame: neighbouring frames of one episode are
nearly identical, so a frame split would leak the validation set into training.
"""

from __future__ import annotations

import numpy as np

from tacimag.data.store import DatasetError, EpisodeStore

STATE_KEYS = ("ee_pos", "ee_quat")
TARGET_KEY = "ee_target_pos"
GRIPPER_KEY = "gripper"


def split_episodes(n_episodes: int, val_fraction: float = 0.1, seed: int = 0
                   ) -> tuple[list[int], list[int]]:
    """Deterministic train / validation episode ids.

    With ``val_fraction > 0`` and at least two episodes, at least one episode is
    held out and at least one is kept for training.
    """
    if n_episodes < 1:
        raise ValueError("the dataset has no episodes")
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    order = np.random.default_rng(seed).permutation(n_episodes)
    n_val = 0
    if val_fraction > 0 and n_episodes >= 2:
        n_val = min(n_episodes - 1, max(1, int(round(val_fraction * n_episodes))))
    return sorted(order[n_val:].tolist()), sorted(order[:n_val].tolist())


def state_keys(store: EpisodeStore) -> tuple[str, ...]:
    """Proprioception keys: ee_pos ++ ee_quat (++ ee_target_pos where the store has it)
    (++ gripper where the task uses it).

    ``ee_target_pos`` (the commanded TCP position) is in every store the simulator
    has written since it was observed; stores written before, and imported ones,
    go without it.
    """
    keys = set(store.keys())
    missing = [k for k in STATE_KEYS if k not in keys]
    if missing:
        raise DatasetError(store.path, f"no proprioception key(s) {missing}")
    target = (TARGET_KEY,) if TARGET_KEY in keys else ()
    uses_gripper = int(store.attrs.get("action_dim", 6)) == 7 and GRIPPER_KEY in keys
    return STATE_KEYS + target + ((GRIPPER_KEY,) if uses_gripper else ())


def load_frames(store: EpisodeStore, keys: list[str], episodes: list[int]) -> dict[str, np.ndarray]:
    """Concatenate ``keys`` over ``episodes``; adds ``episode`` (int) and ``t`` (int) per row.

    A key named twice is read once (else its rows would repeat and fall out of step
    with the other keys')."""
    keys = list(dict.fromkeys(keys))
    for key in keys:
        if key not in store.keys():
            raise DatasetError(store.path, f"has no key {key!r} (keys: {sorted(store.keys())})")
    out: dict[str, list[np.ndarray]] = {k: [] for k in [*keys, "episode", "t"]}
    for i in episodes:
        ep = store.episode(i, keys=list(keys))
        length = len(ep[keys[0]])
        for k in keys:
            out[k].append(ep[k])
        out["episode"].append(np.full(length, i, dtype=np.int64))
        out["t"].append(np.arange(length, dtype=np.int64))
    return {k: np.concatenate(v) for k, v in out.items()}


def state_vector(frames: dict[str, np.ndarray], keys: tuple[str, ...]) -> np.ndarray:
    """(N, D) float32 proprioception ``ee_pos ++ ee_quat (++ gripper)``."""
    return np.concatenate([frames[k].reshape(len(frames[k]), -1) for k in keys], axis=1).astype(
        np.float32
    )
