"""How hard does a policy press once its part touches? Against the expert, on the same starts.

The action moves the gripper's commanded position (the controller's target); a
blocked gripper's target runs ahead of the TCP, up to 20 mm, and the part is
pressed the harder the further it runs. This script rolls out a trained policy
and the task's expert from the same initial states and reports, over the steps
in contact (part-fixture force above 0.5 N): how far the target ran below the
TCP, the contact force, and the largest TacFF value per frame. A policy that
winds its target up sees touch far outside its demonstrations.

    python scripts/contact_press.py --run runs/study/pih/ff_real/seed0 [--inits 10]
"""

from __future__ import annotations

import argparse

import numpy as np

from tacimag.policy.deploy import PolicyRunner
from tacimag.sim import make

PARTS = {"pih": ("peg", "hole"), "usb": ("plug", "port"), "plug": ("plug", "socket")}


def summary(name: str, leads: list, forces: list, peaks: list) -> str:
    leads, forces, peaks = np.array(leads) * 1000, np.array(forces), np.array(peaks)
    touching = forces > 0.5
    if not touching.any():
        return f"{name}: never in contact"
    lead = leads[touching]
    return (f"{name}: in contact {touching.mean():.2f} of steps; target below the TCP "
            f"median {np.median(lead):.1f} mm (p90 {np.percentile(lead, 90):.1f}); "
            f"contact force median {np.median(forces[touching]):.1f} N "
            f"(p90 {np.percentile(forces[touching], 90):.1f}); largest |TacFF| per frame "
            f"p90 {np.percentile(peaks, 90):.3f} N")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True)
    parser.add_argument("--inits", type=int, default=10)
    args = parser.parse_args()
    runner = PolicyRunner.load(args.run)
    task = runner.policy.spec.task
    if task not in PARTS:
        raise SystemExit(f"contact_press.py: task {task!r} has no part-fixture pair here")
    env = make(task)
    part, fixture = PARTS[task]
    inits = range(100000, 100000 + args.inits)  # the evaluation's initial states
    for name in ("policy", "expert"):
        leads, forces, peaks, successes = [], [], [], 0
        for seed in inits:
            obs, _ = env.reset(seed=seed)
            if name == "policy":
                runner.reset(seed=seed)
                act = runner.act
            else:
                act = env.task.expert(env, np.random.default_rng(seed)).act
            for _ in range(env.max_episode_steps):
                obs, _, terminated, truncated, info = env.step(act(obs))
                leads.append(env.tcp_pos[2] - env.data.mocap_pos[0][2])
                forces.append(env.body_contact_force(part, fixture))
                peaks.append(float(np.abs(obs["tactile_ff"]).max()))
                if terminated or truncated:
                    break
            successes += bool(info.get("success"))
        print(summary(f"{name} ({successes}/{len(inits)} succeed)", leads, forces, peaks))
    env.close()


if __name__ == "__main__":
    main()
