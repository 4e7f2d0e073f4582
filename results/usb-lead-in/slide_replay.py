"""Replay rollouts of a `usb` run step by step around the first touch (a reading).

``python slide_replay.py RUN failed|succeeded``: from checkpoint 12,000's rollouts in
RUN/eval.json, the first three that came within the catch and did not enter
(``failed``) or that succeeded; per step from two before the first plug-port contact,
the tip's lateral offset from the port's axis (mm), its height above the face (mm),
the z of the action sent (units of 1 cm) and whether the plug touches the port.
Run it on the code the run was evaluated with (the port of its store).
"""

import json
import sys

import numpy as np
import torch

import tacimag.sim as sim
from tacimag.policy.deploy import PolicyRunner

CHECKPOINT = "step_00012000"


def chosen_inits(ev: dict, which: str) -> list[int]:
    def wanted(r):
        m = r["milestones"]
        return r["success"] if which == "succeeded" else m["over_axis"] and not m["entered"]
    return [r["init_seed"] for r in ev["rollouts"]
            if r["checkpoint"] == CHECKPOINT and wanted(r)][:3]


def main() -> None:
    run, which = sys.argv[1], sys.argv[2]
    torch.set_num_threads(1)
    with open(f"{run}/eval.json") as f:
        ev = json.load(f)
    runner = PolicyRunner.load(run, f"{run}/checkpoints/{CHECKPOINT}/policy.safetensors")
    env = sim.make("usb", preset="quick")
    task = env.task
    for seed in chosen_inits(ev, which):
        obs, info = env.reset(seed=seed)
        runner.reset(seed=seed)
        rows = []
        for step in range(env.max_episode_steps):
            action = runner.act(obs)
            tip, _ = task.plug_tip(env)
            mouth, _ = task.port_mouth(env)
            rows.append((step, 1000 * np.linalg.norm(tip[:2] - mouth[:2]),
                         1000 * (tip[2] - mouth[2]), float(action[2]), int(task.touching(env))))
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        print(f"init {seed}: success {info['success']}")
        first = next((i for i, r in enumerate(rows) if r[4]), None)
        for step, lateral, height, action_z, touch in rows[max(0, (first or 0) - 2):
                                                           (first or 0) + 25]:
            print(f"  step {step}  lateral {lateral:.2f} mm  height {height:.2f} mm  "
                  f"action z {action_z:.3f}  touch {touch}")


if __name__ == "__main__":
    main()
