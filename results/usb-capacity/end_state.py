"""Where do `usb` rollouts end?

For one checkpoint of a run and the first N evaluation inits (100000, 100001, ...):
the steps taken, the plug tip's final lateral offset from the port's axis (mm), its
height above the mouth (mm), its yaw error against the port (deg) and whether it
touched the port.
Run from the folder the run's paths are relative to:
``python end_state.py RUN step_00012000 20 > end_state.jsonl``.
"""
import json
import sys

import numpy as np
import torch

import tacimag.sim as sim
from tacimag.policy.deploy import PolicyRunner
from tacimag.sim.tasks.base import wrap_angle

torch.set_num_threads(1)
run, checkpoint, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
runner = PolicyRunner.load(run, f"{run}/checkpoints/{checkpoint}/policy.safetensors")
env = sim.make("usb")
for seed in range(100000, 100000 + n):
    obs, info = env.reset(seed=seed)
    runner.reset(seed=seed)
    task, touched, steps, done = env.task, False, 0, False
    while steps < env.max_episode_steps and not done:
        steps += 1
        obs, _, terminated, truncated, info = env.step(runner.act(obs))
        touched |= task.touching(env)
        done = terminated or truncated
    tip, yaw = task.plug_tip(env)
    mouth, port_yaw = task.port_mouth(env)
    print(json.dumps({
        "seed": seed, "success": bool(info["success"]), "steps": steps,
        "lat_mm": 1e3 * float(np.linalg.norm((tip - mouth)[:2])),
        "dz_mm": 1e3 * float(tip[2] - mouth[2]),
        "yaw_err_deg": float(np.degrees(wrap_angle(yaw - port_yaw))),
        "port_yaw_deg": float(np.degrees(port_yaw)), "touched": bool(touched)}), flush=True)
