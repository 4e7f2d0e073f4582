"""Pilot: the same checkpoint rolled out executing K actions per query (scratch, not committed)."""
import json, sys, dataclasses
import numpy as np
from tacimag.policy.deploy import PolicyRunner
from tacimag.evaluation.rollout import rollout, INIT_SEED_BASE
import tacimag.sim as sim
from tacimag.data.store import EpisodeStore
import torch
torch.set_num_threads(1)
run, ckpt, ks, n = sys.argv[1], sys.argv[2], [int(k) for k in sys.argv[3].split(",")], int(sys.argv[4])
out = sys.argv[5]
runner = PolicyRunner.load(run, f"{run}/checkpoints/{ckpt}/policy.safetensors")
meta = json.load(open(f"{run}/config.json"))
attrs = EpisodeStore.open(meta["data"]["path"]).attrs
sc = attrs.get("sim_config", {})
ov = {k: sc[k] for k in ("camera_height","camera_width","tactile_height","tactile_width","sensor_side","calibration") if k in sc}
env = sim.make(attrs["task"], preset="quick", **ov)
cfg = runner.policy.config
with open(out, "a") as f:
    for k in ks:
        try:
            object.__setattr__(cfg, "n_action_steps", k)
        except Exception:
            cfg.n_action_steps = k
        wins = 0
        for i in range(n):
            r = rollout(runner, env, INIT_SEED_BASE + i)
            wins += r["success"]
            f.write(json.dumps({"run": run, "ckpt": ckpt, "k": k, "init": INIT_SEED_BASE + i,
                                "success": r["success"], "steps": r["steps"], "milestones": r["milestones"]}) + "\n")
            f.flush()
        print(run, ckpt, "K", k, wins, "/", n, flush=True)
