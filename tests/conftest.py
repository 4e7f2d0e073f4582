import os

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

# tacimag.sim chooses MuJoCo's OpenGL platform; it must be imported before mujoco.
import tacimag.sim  # noqa: E402, F401


@pytest.fixture
def no_lpips_weights(tmp_path, monkeypatch):
    """A home without tacimag's weights folder: LPIPS is "not computed"."""
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.delenv("TACIMAG_WEIGHTS", raising=False)
    return tmp_path


@pytest.fixture(scope="session")
def expert_episodes():
    """``episodes(task)``: ``(success, phases the expert went through)`` for the
    scripted expert from seeds 0-19 of ``task``, run once per session.

    Rolling an expert out is the slow part of the task tests; the suite-wide
    success check (``test_tasks.py``) and the task-family checks of how the
    expert behaved (``test_tasks_assembly.py``) read the same episodes.
    """
    from tacimag.sim import make

    cache: dict[str, list[tuple[bool, set[str]]]] = {}

    def episodes(task: str) -> list[tuple[bool, set[str]]]:
        if task not in cache:
            # the experts read privileged state, so the cameras can stay off
            env = make(task, render_cameras=False)
            try:
                cache[task] = [_expert_episode(env, seed) for seed in range(20)]
            finally:
                env.close()
        return cache[task]

    return episodes


def _expert_episode(env, seed: int) -> tuple[bool, set[str]]:
    obs, info = env.reset(seed=seed)
    expert = env.task.expert(env, np.random.default_rng(seed))
    phases = {getattr(expert, "phase", None)}
    for _ in range(env.max_episode_steps):
        action = expert.act(obs)
        phases.add(getattr(expert, "phase", None))
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return bool(info["success"]), phases - {None}
