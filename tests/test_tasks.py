"""Every task: its expert succeeds, doing nothing does not, resets are seeded."""

import numpy as np
import pytest

from tacimag.sim import TASKS, make

# doing nothing runs every episode to its step limit, and fails the same way
# from every initial state: a few seeds show it
ZERO_ACTION_SEEDS = range(5)


def zero_action_episode(env, seed: int) -> bool:
    env.reset(seed=seed)
    for _ in range(env.max_episode_steps):
        _, _, terminated, truncated, info = env.step(np.zeros(env.action_dim))
        if terminated or truncated:
            break
    return bool(info["success"])


@pytest.fixture(scope="module", params=sorted(TASKS))
def env(request):
    # the experts read privileged state, so the cameras can stay off
    e = make(request.param, render_cameras=False)
    yield e
    e.close()


@pytest.mark.parametrize("task", sorted(TASKS))
def test_expert_succeeds_at_least_90_percent(task, expert_episodes):
    successes = [ok for ok, _ in expert_episodes(task)]
    assert np.mean(successes) >= 0.9, f"{task}: {np.mean(successes):.2f}"


def test_zero_action_policy_fails(env):
    successes = [zero_action_episode(env, seed) for seed in ZERO_ACTION_SEEDS]
    assert not any(successes), successes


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
