"""``tacimag bench sim``: simulator throughput with every sensor on.

Measures, on one process:

* env steps per second while the task's expert runs (its own time excluded),
  cameras and tactile sensors all on;
* per TacRGB frame, the in-pad depth render and the Taxim shading separately
  (measured on a state in contact, repeated);
* per TacFF frame, reading the pad's contact forces and spreading them.
"""

from __future__ import annotations

import platform
import time

import numpy as np

from tacimag.sensors import gel
from tacimag.sim import make
from tacimag.sim.scene import TACTILE_CAMERA_BEHIND
from tacimag.timing import median_seconds


def bench_sim(task: str = "pih", preset: str = "quick", steps: int = 300,
              repeats: int = 100, seed: int = 0) -> dict:
    """Run the benchmark; returns a JSON-ready dict."""
    env = make(task, preset=preset)
    step_times = []
    components: dict = {}
    in_contact = 0
    obs, _ = env.reset(seed=seed)
    expert = env.task.expert(env, np.random.default_rng(seed))
    episode_seed = seed
    for _ in range(steps):
        action = expert.act(obs)
        start = time.perf_counter()
        obs, _, terminated, truncated, _ = env.step(action)
        step_times.append(time.perf_counter() - start)
        in_contact = in_contact + 1 if env.pad_wrench(env.sensors[0])[0] > 0.5 else 0
        if in_contact == 3 and not components:
            # rendering and reading forces leave the physics state untouched
            components = _time_tactile_components(env, repeats)
        if terminated or truncated:
            episode_seed += 1
            obs, _ = env.reset(seed=episode_seed)
            expert = env.task.expert(env, np.random.default_rng(episode_seed))
    result = {
        "task": task,
        "preset": preset,
        "camera": [env.config.camera_height, env.config.camera_width],
        "tactile": [env.config.tactile_height, env.config.tactile_width],
        "env_steps": steps,
        "env_steps_per_s": float(1.0 / np.mean(step_times)),
        "env_step_ms_median": float(np.median(step_times) * 1e3),
        **components,
        "machine": f"{platform.machine()}, {_cpu_count()} cores, "
                   f"python {platform.python_version()}, {platform.platform()}",
    }
    env.close()
    return result


def _ms(fn, repeats: int) -> float:
    return 1e3 * median_seconds(fn, repeats)


def _time_tactile_components(env, repeats: int) -> dict:
    d, cfg = env.data, env.config
    sensor = env.sensors[0]
    renderer = env._tactile_renderer
    normal, _, _ = env.pad_wrench(sensor)

    def depth():
        renderer.update_scene(d, sensor.camera_id, env._tactile_option)
        return renderer.render()

    depth_map = depth()
    press = gel.indentation_mm(normal, cfg.gel_max_indentation_mm, cfg.gel_saturation_force_n)
    height = gel.height_map(depth_map, TACTILE_CAMERA_BEHIND, press)

    def tacff():
        n, s, points = env.pad_wrench(sensor)
        return gel.force_field(-height, n, s, points)

    return {
        "tacrgb_depth_render_ms": _ms(depth, repeats),
        "tacrgb_height_map_ms": _ms(
            lambda: gel.height_map(depth_map, TACTILE_CAMERA_BEHIND, press), repeats),
        "tacrgb_shading_ms": _ms(lambda: env._shader.shade(height), repeats),
        "tacff_ms": _ms(tacff, repeats),
        "contact_pressed_pixels": int((height < 0).sum()),
        "contact_normal_force_n": float(normal),
    }


def _cpu_count() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def format_bench_sim(result: dict) -> str:
    lines = [f"tacimag bench sim  task={result['task']}  preset={result['preset']}  "
             f"cameras={result['camera']}  tactile={result['tactile']}"]
    lines.append(f"  env steps/s (all sensors on)  {result['env_steps_per_s']:8.1f}")
    for key, label in [("tacrgb_depth_render_ms", "TacRGB depth render, ms"),
                       ("tacrgb_height_map_ms", "TacRGB height map, ms"),
                       ("tacrgb_shading_ms", "TacRGB shading, ms"),
                       ("tacff_ms", "TacFF, ms")]:
        if key in result:
            lines.append(f"  {label:<30}{result[key]:8.2f}")
    lines.append(f"  machine: {result['machine']}")
    return "\n".join(lines)
