"""Replay `plug` rollouts step by step after the pins enter (a reading).

``python entry_replay.py RUN stuck|succeeded [N]``: from checkpoint 12,000's rollouts
in RUN/eval.json, the first N (3) that entered and did not succeed (``stuck``) or that
succeeded; per step from the entry (the pins' midpoint 2 mm below the face) on: the
depth of the pins below the face (mm), their lateral offset from the axis (mm), how
far the commanded target (``ee_target_pos``) lies below the gripper (mm), the pads'
total normal force (N, left + right) and the TacFF shear sum (N). Run it on the code
the run was evaluated with (the socket of its store).
"""

import json
import sys

import numpy as np
import torch

import tacimag.sim as sim
from tacimag.policy.deploy import PolicyRunner

CHECKPOINT = "step_00012000"


def chosen_inits(ev: dict, which: str, n: int) -> list[int]:
    def wanted(r):
        return r["success"] if which == "succeeded" else (r["milestones"]["entered"]
                                                          and not r["success"])
    return [r["init_seed"] for r in ev["rollouts"]
            if r["checkpoint"] == CHECKPOINT and wanted(r)][:n]


def main() -> None:
    run, which = sys.argv[1], sys.argv[2]
    n = int(sys.argv[3]) if len(sys.argv) > 3 else 3
    torch.set_num_threads(1)
    with open(f"{run}/eval.json") as f:
        ev = json.load(f)
    runner = PolicyRunner.load(run, f"{run}/checkpoints/{CHECKPOINT}/policy.safetensors")
    env = sim.make("plug", preset="quick")
    task = env.task
    for seed in chosen_inits(ev, which, n):
        obs, info = env.reset(seed=seed)
        runner.reset(seed=seed)
        rows = []
        for step in range(env.max_episode_steps):
            action = runner.act(obs)
            obs, _, terminated, truncated, info = env.step(action)
            tip, _ = task.plug_tip(env)
            mouth, _ = task.port_mouth(env)
            push = 1000 * (obs["ee_pos"][2] - obs["ee_target_pos"][2])
            normal = sum(v["normal"] for v in env.last_tactile_info.values())
            shear = float(np.abs(obs["tactile_ff"][..., 1:]).sum())  # [normal, shear_x, shear_y]
            rows.append((step, 1000 * (mouth[2] - tip[2]),
                         1000 * np.linalg.norm(tip[:2] - mouth[:2]), push, normal, shear))
            if terminated or truncated:
                break
        print(f"init {seed}: success {info['success']}, {len(rows)} steps")
        first = next((i for i, r in enumerate(rows) if r[1] > 2.0), len(rows))
        for step, depth, lateral, push, normal, shear in rows[max(0, first - 3):][::3][:14]:
            print(f"  step {step:3d}  depth {depth:6.2f} mm  lateral {lateral:.2f} mm  "
                  f"target below {push:5.2f} mm  normal {normal:5.2f} N  shear {shear:6.2f}")


if __name__ == "__main__":
    main()
