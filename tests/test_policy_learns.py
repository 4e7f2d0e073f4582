"""Stage 2 learns: a policy trained on a handful of demonstrations replays them
and predicts held-out demonstrations far better than the mean action.

The one test here trains a real policy (2,500 steps at batch 32, ~6 min on 2
idle cores), so it is marked slow: ``make test-slow`` runs it, CI's 15 minutes
do not hold it.
Measured once (2026-12-16, scratch run of the same settings): 8/8 training
initial states replayed, held-out open-loop ratio 0.24. With a 1,500-step
schedule it replayed 4/8: the bar is not met with less.
"""

import multiprocessing as mp

import numpy as np
import pytest

from tacimag.data.collect import collect
from tacimag.data.store import EpisodeStore
from tacimag.evaluation.open_loop import open_loop_error
from tacimag.evaluation.rollout import rollout
from tacimag.policy.config import PolicyConfig
from tacimag.policy.pretrained import load_policy, read_policy_config
from tacimag.policy.train import train_policy

FIRST_SEED = 7


def _replay(args):
    run, seeds = args
    import torch

    from tacimag.policy.deploy import PolicyRunner
    from tacimag.sim import make

    torch.set_num_threads(1)
    runner, env = PolicyRunner.load(run), make("sorting")
    try:
        return [rollout(runner, env, seed)["success"] for seed in seeds]
    finally:
        env.close()


@pytest.mark.slow
def test_a_policy_replays_its_demonstrations_and_predicts_held_out_ones(tmp_path):
    data = str(tmp_path / "sorting.zarr")
    store = collect("sorting", 10, data, seed=FIRST_SEED)
    config = PolicyConfig.quick("vision", steps=2500, batch_size=32, val_fraction=0.2,
                                checkpoint_every=2500, val_every=500)
    run = str(train_policy(data, str(tmp_path / "vision"), config, progress=False))
    split = read_policy_config(run)["data"]
    train_ids, val_ids = split["train_episodes"], split["val_episodes"]
    assert len(train_ids) == 8 and len(val_ids) == 2

    # closed loop from the initial states of its own training demonstrations
    seeds = [int(store.attrs["seeds"][i]) for i in train_ids]
    halves = [seeds[::2], seeds[1::2]]
    with mp.get_context("spawn").Pool(2) as pool:
        outcomes = sum(pool.map(_replay, [(run, h) for h in halves]), [])
    assert np.mean(outcomes) >= 0.8, outcomes

    # open loop on the held-out demonstrations
    policy = load_policy(run).eval()
    scores = open_loop_error(policy, EpisodeStore.open(data), val_ids, train_ids)
    assert scores["ratio"] <= 1 / 3, scores
