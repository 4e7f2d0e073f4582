"""How far off the shaft a held gear still goes on: ``python misled_expert.py DELTA...``.

The gear expert, with its deliberate lateral error set to zero, aims at a seat moved
DELTA (m) from the true one, on three seeds in three directions. Prints, per seed:
whether the bore went around the true shaft (``on_shaft``), success, the gear's final
height above its seat (mm) and the expert's last phase.
"""

import sys

import numpy as np

from tacimag.sim.config import SimConfig
from tacimag.sim.env import TacimagEnv
from tacimag.sim.tasks.gear import ON_SHAFT_LATERAL, SHAFT_TOP, GearAssembly

SEEDS_AND_DIRECTIONS = [(0, 0.0), (1, 2.1), (2, 4.2)]  # (seed, angle of the offset, rad)


def misled_episode(env: TacimagEnv, seed: int, offset: np.ndarray) -> tuple:
    """One expert episode aiming at the seat moved by ``offset`` (m, world frame)."""
    task = env.task
    obs, _ = env.reset(seed=seed)

    def true_seat(e):
        return GearAssembly.seat_pos(task, e)

    task.seat_pos = lambda e: true_seat(e) + offset  # the instance's, over the class's
    try:
        expert = task.expert(env, np.random.default_rng(seed))
        expert.xy_error = np.zeros(2)
        on_shaft = False
        for _ in range(env.max_episode_steps):
            obs, _, terminated, truncated, _ = env.step(expert.act(obs))
            gear, seat = task.gear_pos(env), true_seat(env)
            on_shaft |= bool(np.linalg.norm(gear[:2] - seat[:2]) < ON_SHAFT_LATERAL
                             and gear[2] < SHAFT_TOP)
            if terminated or truncated:
                break
    finally:
        del task.seat_pos
    height_mm = round(float(gear[2] - seat[2]) * 1000, 1)
    return on_shaft, GearAssembly.success(task, env), height_mm, expert.phase


def main() -> None:
    env = TacimagEnv(GearAssembly(), SimConfig(render_cameras=False))
    for delta in (float(x) for x in sys.argv[1:]):
        results = [misled_episode(env, seed, delta * np.array([np.cos(a), np.sin(a), 0.0]))
                   for seed, a in SEEDS_AND_DIRECTIONS]
        print(f"{delta * 1000:.1f} mm:", results, flush=True)


if __name__ == "__main__":
    main()
