"""Misled gear expert: aims at a seat moved by delta (m) along angle, no deliberate
lateral error; reports whether the bore went around the true shaft and success."""
import sys
import numpy as np
from tacimag.sim.config import SimConfig
from tacimag.sim.env import TacimagEnv
from tacimag.sim.tasks.gear import GearAssembly, SHAFT_TOP, ON_SHAFT_LATERAL

env = TacimagEnv(GearAssembly(), SimConfig(render_cameras=False))
task = env.task
for delta in [float(x) for x in sys.argv[1:]]:
    res = []
    for seed, ang in [(0, 0.0), (1, 2.1), (2, 4.2)]:
        obs, info = env.reset(seed=seed)
        true_seat = lambda e: GearAssembly.seat_pos(task, e)
        off = delta * np.array([np.cos(ang), np.sin(ang), 0.0])
        task.seat_pos = lambda e: true_seat(e) + off
        expert = task.expert(env, np.random.default_rng(seed))
        expert.xy_error = np.zeros(2)
        on = False
        for t in range(env.max_episode_steps):
            obs, _, term, trunc, info = env.step(expert.act(obs))
            g, s = task.gear_pos(env), true_seat(env)
            on |= bool(np.linalg.norm(g[:2] - s[:2]) < ON_SHAFT_LATERAL and g[2] < SHAFT_TOP)
            if term or trunc:
                break
        del task.seat_pos
        ok = GearAssembly.success(task, env)
        res.append((on, ok, round(float(g[2] - s[2]) * 1000, 1), expert.phase))
    print(delta * 1000, "mm:", res, flush=True)
