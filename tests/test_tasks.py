"""Every task: its expert succeeds, doing nothing does not, resets are seeded."""

import numpy as np
import pytest

from tacimag.sim import TASKS, make

SEEDS = range(20)


def rollout(env, seed, policy):
    obs, info = env.reset(seed=seed)
    expert = env.task.expert(env, np.random.default_rng(seed))
    for _ in range(env.max_episode_steps):
        action = policy(expert, obs, env)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return info["success"]


@pytest.fixture(scope="module", params=sorted(TASKS))
def env(request):
    # the experts read privileged state, so the cameras can stay off
    e = make(request.param, render_cameras=False)
    yield e
    e.close()


def test_expert_succeeds_at_least_90_percent(env):
    successes = [rollout(env, seed, lambda ex, obs, e: ex.act(obs)) for seed in SEEDS]
    assert np.mean(successes) >= 0.9, f"{env.task.name}: {np.mean(successes):.2f}"


def test_zero_action_policy_fails(env):
    successes = [
        rollout(env, seed, lambda ex, obs, e: np.zeros(e.action_dim)) for seed in SEEDS
    ]
    assert np.mean(successes) < 0.1


def test_reset_is_seeded(env):
    first, _ = env.reset(seed=7)
    again, _ = env.reset(seed=7)
    other, _ = env.reset(seed=8)
    for key in first:
        np.testing.assert_array_equal(first[key], again[key])
    assert not np.array_equal(first["ee_pos"], other["ee_pos"])


def test_task_modules_import_no_other_task():
    """What tasks share lives in base, meshes, scene or env, never in another task."""
    import ast
    import pathlib

    import tacimag.sim.tasks as tasks

    allowed = {"tacimag.sim.tasks.base", "tacimag.sim.meshes", "tacimag.sim.scene",
               "tacimag.sim.env"}
    for path in pathlib.Path(tasks.__file__).parent.glob("*.py"):
        if path.name in ("__init__.py", "base.py"):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("tacimag"):
                assert node.module in allowed, f"{path.name} imports {node.module}"
            if isinstance(node, ast.Import):
                assert not any(a.name.startswith("tacimag") for a in node.names), path.name
