"""Collect expert demonstrations from the simulator into an :class:`EpisodeStore`.

Episode attempt ``k`` of a collection with base seed ``s`` resets the
environment with seed ``s + k`` and runs the task's scripted expert. Only
successful episodes are stored (unless ``keep_failures``); each stored episode
records its seed and how many failed attempts came just before it, so the
expert's success rate and the next seed follow from the store alone. Results
are consumed in seed order, so a collection is deterministic for a seed whatever
the number of workers. Episodes are committed one by one: a killed collection
keeps every finished episode, and ``mode="append"`` continues it.

Stored per step ``t`` (T steps): the observation *before* action ``t`` and
``action`` ``t``; the final observation is dropped::

    obs_0, a_0 | obs_1, a_1 | ... | obs_{T-1}, a_{T-1}   (then obs_T, not stored)

With ``action_noise`` sigma > 0 the simulator executes the expert's action plus
Gaussian noise (sigma action units on the three position dimensions) while the
store records the expert's own action: the disturbed states and the expert's
corrections from them become demonstrations (DART, Laskey et al., CoRL 2017),
so a policy sees how to recover from states its own errors lead to.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Iterator
from dataclasses import asdict
from pathlib import Path

import numpy as np

import tacimag
from tacimag.data.store import EpisodeStore
from tacimag.sim import SimConfig, TacimagEnv, make
from tacimag.sim.tasks import TASKS
from tacimag.testing_hooks import kill_point

_worker_env: TacimagEnv | None = None


def run_expert_episode(env: TacimagEnv, seed: int, action_noise: float = 0.0
                       ) -> tuple[dict[str, np.ndarray], bool]:
    """One expert episode; returns the per-step arrays and whether it succeeded.

    ``action_noise``: see the module docstring (the recorded action is the expert's).
    """
    obs, info = env.reset(seed=seed)
    expert = env.task.expert(env, np.random.default_rng(seed))
    # its own stream, so that noise-free collections stay what they were
    noise_rng = np.random.default_rng([seed, 1])
    steps: dict[str, list[np.ndarray]] = {key: [] for key in obs}
    steps["action"] = []
    for _ in range(env.max_episode_steps):
        action = expert.act(obs)
        for key, value in obs.items():
            steps[key].append(value)
        steps["action"].append(np.asarray(action, dtype=np.float32))
        if action_noise > 0:
            action = np.array(action, dtype=np.float32)
            action[:3] += noise_rng.normal(0.0, action_noise, 3).astype(np.float32)
            action = np.clip(action, -1.0, 1.0)
        obs, _, terminated, truncated, info = env.step(action)
        kill_point("collect.step")
        if terminated or truncated:
            break
    return {key: np.stack(values) for key, values in steps.items()}, bool(info["success"])


_worker_noise = 0.0


def _init_worker(task: str, preset: str, overrides: dict, action_noise: float) -> None:
    global _worker_env, _worker_noise
    _worker_env = make(task, preset=preset, **overrides)
    _worker_noise = action_noise


def _worker_episode(seed: int):
    return seed, *run_expert_episode(_worker_env, seed, _worker_noise)


def _episodes(task: str, preset: str, overrides: dict, first_seed: int, workers: int,
              action_noise: float = 0.0) -> Iterator[tuple[int, dict, bool]]:
    """Endless stream of (seed, steps, success), in seed order."""
    if workers <= 1:
        env = make(task, preset=preset, **overrides)
        try:
            seed = first_seed
            while True:
                yield seed, *run_expert_episode(env, seed, action_noise)
                seed += 1
        finally:
            env.close()
    else:
        import itertools

        ctx = mp.get_context("spawn")
        init_args = (task, preset, overrides, action_noise)
        with ctx.Pool(workers, initializer=_init_worker, initargs=init_args) as pool:
            yield from pool.imap(_worker_episode, itertools.count(first_seed), chunksize=1)


def dataset_attrs(task: str, config: SimConfig, seed: int, action_noise: float = 0.0) -> dict:
    """The store attributes of a simulated collection."""
    env_task = TASKS[task]
    attrs = {
        "task": task,
        "source": "tacimag.sim",
        "tacimag_version": tacimag.__version__,
        "seed": seed,
        "camera": env_task.camera,
        "action_dim": 7 if env_task.uses_gripper else 6,
        "control_hz": config.control_hz,
        "sim_config": asdict(config),
        "sensor": {
            "calibration": config.calibration,
            "side": config.sensor_side,
            "tactile_resolution": [config.tactile_height, config.tactile_width],
            "gel_max_indentation_mm": config.gel_max_indentation_mm,
            "gel_saturation_force_n": config.gel_saturation_force_n,
        },
    }
    if action_noise > 0:  # only then, so that noise-free stores keep their attributes
        attrs["action_noise"] = float(action_noise)
    return attrs


def check_collect_args(task: str, episodes: int, seed: int = 0, workers: int = 1,
                       preset: str = "quick", action_noise: float = 0.0,
                       **overrides) -> SimConfig:
    """Refuse bad collection arguments (ValueError, one line); returns the SimConfig.

    Touches nothing on disk, so callers can check before opening a store or a
    progress bar.
    """
    from tacimag.models.validation import check_int

    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; available: {', '.join(sorted(TASKS))}")
    check_int("episodes", episodes, 1)
    check_int("seed", seed, 0)
    check_int("workers", workers, 1)
    if not (np.isfinite(action_noise) and 0.0 <= action_noise <= 1.0):
        raise ValueError(f"action_noise must be in [0, 1] action units, got {action_noise}")
    config = SimConfig.preset(preset, **overrides)
    config.validate()
    return config


def collect(task: str, episodes: int, out: str, seed: int = 0, workers: int = 1,
            mode: str = "x", preset: str = "quick", keep_failures: bool = False,
            max_attempts: int | None = None, progress: Callable[[int], None] | None = None,
            action_noise: float = 0.0, **overrides) -> EpisodeStore:
    """Collect ``episodes`` expert episodes of ``task`` into the store at ``out``.

    Args:
        episodes: episodes the store should hold when done; with ``append``
            only the missing ones are collected, so rerunning a killed
            collection with ``append`` finishes it.
        mode: ``x`` (refuse an existing path), ``overwrite`` or ``append``
            (continue a store of the same task and configuration; seeds go on
            after the last stored one).
        max_attempts: give up (RuntimeError) after this many attempts; default
            ``3 * episodes + 10``.
        progress: called with 1 after each stored episode.
        action_noise: sigma of the noise added to the executed position actions
            (action units; the store records the expert's action); see the
            module docstring.
        overrides: SimConfig fields (resolutions, sensor side...).
    """
    config = check_collect_args(task, episodes, seed, workers, preset, action_noise, **overrides)
    attrs = dataset_attrs(task, config, seed, action_noise)
    if mode == "append" and not Path(out).exists():
        mode = "x"  # nothing to continue: start the store
    if mode == "append":
        # continue a previous collection (also one killed while its store was being
        # created): the same configuration, the seeds after the last one; the store's
        # own first seed stays whatever ``seed`` says now
        attrs.pop("seed")
        store = EpisodeStore.create(out, attrs, mode="append")  # refuses other settings
        seeds = [s for s in store.attrs.get("seeds", []) if s is not None]
        first_seed = (max(seeds) + 1) if seeds else store.attrs.get("seed", seed)
    else:
        store = EpisodeStore.create(out, attrs, mode=mode)
        first_seed = seed
    wanted = episodes - len(store)
    if wanted <= 0:
        return store
    limit = max_attempts or 3 * wanted + 10
    stored, failed_run, attempts = 0, 0, 0
    stream = _episodes(task, preset, overrides, first_seed, workers, action_noise)
    try:
        for episode_seed, steps, success in stream:
            attempts += 1
            if success or keep_failures:
                store.add_episode(
                    steps, {"seed": episode_seed, "success": success,
                            "failed_attempts_before": failed_run}
                )
                stored += 1
                failed_run = 0
                if progress:
                    progress(1)
            else:
                failed_run += 1
            if stored >= wanted:
                break
            if attempts >= limit:
                raise RuntimeError(
                    f"the {task} expert succeeded in only {stored} of {attempts} attempts; "
                    "stopping (raise max_attempts or check the task settings)"
                )
    finally:
        stream.close()
    return store


def expert_success_rate(store: EpisodeStore) -> float | None:
    """Successes over attempts, counting the failed attempts collection skipped."""
    metas = store.attrs.get("episodes_meta") or []
    if not metas or any("success" not in m for m in metas):
        return None
    successes = sum(bool(m["success"]) for m in metas)
    failures = sum(not m["success"] for m in metas)
    skipped = sum(int(m.get("failed_attempts_before", 0)) for m in metas)
    return successes / (successes + failures + skipped)
