"""The TacFF shear the `plug` expert's demonstrations show in each phase (a reading).

``python expert_shear.py [N]``: N (20) expert episodes from the collection's seeds
(0, 1, ...); per expert phase, the pads' TacFF shear (sum of |shear_x| + |shear_y|
over the cells, N) and how far the commanded target lies below the gripper (mm):
median and 90th percentile over the steps of that phase. Then the same for the
steps whose pins are inside the holes (more than 2 mm below the face).
"""

import sys
from collections import defaultdict

import numpy as np

import tacimag.sim as sim


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 20
    env = sim.make("plug", preset="quick", render_cameras=False)
    task = env.task
    shear, push = defaultdict(list), defaultdict(list)
    for seed in range(n):
        obs, info = env.reset(seed=seed)
        expert = task.expert(env, np.random.default_rng(seed))
        for _ in range(env.max_episode_steps):
            phase = expert.phase
            obs, _, terminated, truncated, info = env.step(expert.act(obs))
            tip, _ = task.plug_tip(env)
            mouth, _ = task.port_mouth(env)
            key = "inside the holes" if mouth[2] - tip[2] > 0.002 else phase
            shear[key].append(float(np.abs(obs["tactile_ff"][..., 1:]).sum()))
            push[key].append(1000 * (obs["ee_pos"][2] - obs["ee_target_pos"][2]))
            if terminated or truncated:
                break
    for key in shear:
        s, p = np.array(shear[key]), np.array(push[key])
        print(f"{key:18s} {len(s):5d} steps  shear median {np.median(s):5.2f} N, "
              f"p90 {np.percentile(s, 90):5.2f} N  target below: median {np.median(p):5.2f} mm")


if __name__ == "__main__":
    main()
