"""Roll out one checkpoint executing K of its predicted actions per query (a pilot).

``python action_steps.py RUN CHECKPOINT K1,K2,... INITS OUT.jsonl``: for each K, the
first INITS evaluation states (``INIT_SEED_BASE + i``), one line per rollout. The
policy's config is frozen; K is set on it in place, which is why this is a results
script and not an ``evaluate`` option.
"""

import json
import sys

import torch

import tacimag.sim as sim
from tacimag.data.store import EpisodeStore
from tacimag.evaluation.rollout import INIT_SEED_BASE, rollout
from tacimag.policy.deploy import PolicyRunner

SIM_KEYS = ("camera_height", "camera_width", "tactile_height", "tactile_width",
            "sensor_side", "calibration")


def main() -> None:
    run, checkpoint, ks, inits, out = sys.argv[1:6]
    torch.set_num_threads(1)
    runner = PolicyRunner.load(run, f"{run}/checkpoints/{checkpoint}/policy.safetensors")
    with open(f"{run}/config.json") as f:
        meta = json.load(f)
    attrs = EpisodeStore.open(meta["data"]["path"]).attrs
    sim_config = attrs.get("sim_config", {})
    env = sim.make(attrs["task"], preset="quick",
                   **{k: sim_config[k] for k in SIM_KEYS if k in sim_config})
    with open(out, "a") as f:
        for k in (int(x) for x in ks.split(",")):
            object.__setattr__(runner.policy.config, "n_action_steps", k)
            wins = 0
            for i in range(int(inits)):
                r = rollout(runner, env, INIT_SEED_BASE + i)
                wins += r["success"]
                f.write(json.dumps({"run": run, "ckpt": checkpoint, "k": k,
                                    "init": INIT_SEED_BASE + i, "success": r["success"],
                                    "steps": r["steps"], "milestones": r["milestones"]}) + "\n")
            print(run, checkpoint, "K", k, wins, "/", inits, flush=True)


if __name__ == "__main__":
    main()
