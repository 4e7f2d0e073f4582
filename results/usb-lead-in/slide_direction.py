"""Which way the plug slides after the touch, over every rollout of a `usb` run (a reading).

``python slide_direction.py RUN OUT.json [CHECKPOINTS...]``: the rollouts of RUN's
eval.json (its checkpoints and initial states, or only the CHECKPOINTS named), run
again step by step; with ``--frozen-touch`` first, the policy is shown the episode's
first TacFF frame (the grasp, before any contact) at every step instead of the
measured one, and the success may differ from eval.json's (a question, not a rerun);
``python slide_direction.py --expert N OUT.json``: N expert
episodes (initial states 0..N-1). Per episode, per step from the first plug-port
contact: the tip's offset from the port's axis (x, y, mm, world frame), its height
above the face (mm), the mean shear over the pad (N, sensor frame) and whether the
plug touches the port. A rerun's success must equal eval.json's (checked), so the
traces are the evaluated rollouts. Run it on the code the run was evaluated with.
"""

import json
import sys

import numpy as np
import torch

import tacimag.sim as sim
from tacimag.policy.deploy import PolicyRunner

AFTER = 25  # steps kept after the first touch


def trace(env, make_act, seed: int) -> dict:
    """``make_act()``, called after the reset, gives the episode's ``act(obs)``."""
    task = env.task
    obs, info = env.reset(seed=seed)
    act = make_act()
    rows, touched = [], None
    for step in range(env.max_episode_steps):
        action = act(obs)
        tip, _ = task.plug_tip(env)
        mouth, _ = task.port_mouth(env)
        touching = bool(task.touching(env))
        if touching and touched is None:
            touched = step
        if touched is not None and step <= touched + AFTER:
            shear = obs["tactile_ff"][..., 1:].reshape(-1, 2).mean(axis=0)
            rows.append({"step": step, "offset_mm": (1000 * (tip[:2] - mouth[:2])).tolist(),
                         "height_mm": float(1000 * (tip[2] - mouth[2])),
                         "shear_n": shear.tolist(), "touching": touching})
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return {"init_seed": seed, "success": bool(info["success"]), "touched_at": touched,
            "milestones": task.milestones(env), "rows": rows}


def frozen_touch(act):
    """``act`` shown the first TacFF frame it is given at every later step."""
    first = {}

    def act_frozen(obs):
        first.setdefault("tactile_ff", obs["tactile_ff"].copy())
        return act({**obs, "tactile_ff": first["tactile_ff"]})
    return act_frozen


def main() -> None:
    torch.set_num_threads(1)
    env = sim.make("usb", preset="quick")
    out = []
    if sys.argv[1] == "--expert":
        n, path = int(sys.argv[2]), sys.argv[3]
        for seed in range(n):
            def make_expert(seed=seed):
                return env.task.expert(env, np.random.default_rng(seed)).act
            episode = trace(env, make_expert, seed)
            out.append({"checkpoint": "expert", **episode})
    else:
        frozen = sys.argv[1] == "--frozen-touch"
        args = sys.argv[2:] if frozen else sys.argv[1:]
        run, path, only = args[0], args[1], set(args[2:])
        with open(f"{run}/eval.json") as f:
            ev = json.load(f)
        runners = {}
        for r in ev["rollouts"]:
            c = r["checkpoint"]
            if only and c not in only:
                continue
            if c not in runners:
                runners[c] = PolicyRunner.load(run, f"{run}/checkpoints/{c}/policy.safetensors")
            runner = runners[c]
            runner.reset(seed=r["init_seed"])
            act = frozen_touch(runner.act) if frozen else runner.act
            episode = trace(env, lambda act=act: act, r["init_seed"])
            if not frozen and episode["success"] != r["success"]:
                raise SystemExit(f"{c} init {r['init_seed']}: the rerun's success differs")
            if not frozen and episode["milestones"] != r["milestones"]:
                raise SystemExit(f"{c} init {r['init_seed']}: the rerun's milestones differ")
            out.append({"checkpoint": c, "frozen_touch": frozen, **episode})
            print(c, r["init_seed"], episode["success"], flush=True)
    with open(path, "w") as f:
        json.dump(out, f)


if __name__ == "__main__":
    main()
