import numpy as np
import pytest

from tacimag.data.sequences import SequenceSampler, sequence_indices

# Two episodes of lengths 3 and 5: rows 0..2 and 3..7.
ENDS = np.array([3, 8])
N_OBS, H = 2, 4


def _buffer() -> dict[str, np.ndarray]:
    rows = np.arange(8)
    return {
        "state": np.repeat(rows[:, None], 3, axis=1).astype(np.float32),  # (8, 3)
        "img": np.broadcast_to(rows[:, None, None, None], (8, 2, 2, 3)).astype(np.uint8),
        "action": np.repeat(rows[:, None], 7, axis=1).astype(np.float32) + 0.5,  # (8, 7)
    }


def _reference(ends, n_obs, horizon, episodes):
    obs, act = [], []
    for e in episodes:
        start = 0 if e == 0 else ends[e - 1]
        last = ends[e] - 1
        for t in range(start, ends[e]):
            obs.append([min(max(t + k, start), last) for k in range(-n_obs + 1, 1)])
            act.append([min(max(t + k, start), last) for k in range(horizon)])
    return np.array(obs).reshape(-1, n_obs), np.array(act).reshape(-1, horizon)


def test_first_anchor_pads_with_first_frame():
    obs, act = sequence_indices(ENDS, N_OBS, H)
    np.testing.assert_array_equal(obs[0], [0, 0])
    np.testing.assert_array_equal(act[0], [0, 1, 2, 2])
    # first anchor of the second episode: padded with its own first frame, not row 2
    np.testing.assert_array_equal(obs[3], [3, 3])
    np.testing.assert_array_equal(act[3], [3, 4, 5, 6])


def test_last_anchor_pads_actions_with_last_action():
    obs, act = sequence_indices(ENDS, N_OBS, H)
    np.testing.assert_array_equal(obs[-1], [6, 7])
    np.testing.assert_array_equal(act[-1], [7, 7, 7, 7])
    # last anchor of the first episode: padded with row 2, not row 3
    np.testing.assert_array_equal(obs[2], [1, 2])
    np.testing.assert_array_equal(act[2], [2, 2, 2, 2])


@pytest.mark.parametrize("n_obs,horizon", [(2, 4), (1, 1), (3, 16), (2, 16)])
@pytest.mark.parametrize("episodes", [None, [1], [0], [1, 0]])
def test_matches_loop_reference_and_stays_in_episode(n_obs, horizon, episodes):
    obs, act = sequence_indices(ENDS, n_obs, horizon, episodes)
    chosen = [0, 1] if episodes is None else episodes
    ref_obs, ref_act = _reference(ENDS, n_obs, horizon, chosen)
    np.testing.assert_array_equal(obs, ref_obs)
    np.testing.assert_array_equal(act, ref_act)
    assert obs.dtype.kind == "i" and act.dtype.kind == "i"
    assert len(obs) == len(act) == sum(ENDS[e] - (0 if e == 0 else ENDS[e - 1]) for e in chosen)
    anchor = act[:, 0]
    episode_of = np.searchsorted(ENDS, np.arange(8), side="right")
    for idx in (obs, act):
        assert (episode_of[idx] == episode_of[anchor][:, None]).all()


def test_n_is_total_steps_of_chosen_episodes():
    assert len(sequence_indices(ENDS, N_OBS, H)[0]) == 8
    assert len(sequence_indices(ENDS, N_OBS, H, [1])[0]) == 5
    assert len(sequence_indices(ENDS, N_OBS, H, [0])[0]) == 3
    assert len(sequence_indices(ENDS, N_OBS, H, [])[0]) == 0
    assert len(SequenceSampler(_buffer(), ENDS, ["state"], n_obs=N_OBS, horizon=H,
                               episodes=[1])) == 5


def test_bad_episode_is_refused():
    with pytest.raises(IndexError):
        sequence_indices(ENDS, N_OBS, H, [2])


def test_sample_shapes_and_values():
    data = _buffer()
    sampler = SequenceSampler(data, ENDS, ["state", "img"], n_obs=N_OBS, horizon=H)
    batch = sampler.sample(np.arange(len(sampler)))
    assert set(batch) == {"state", "img", "action"}
    assert batch["state"].shape == (8, N_OBS, 3)
    assert batch["img"].shape == (8, N_OBS, 2, 2, 3) and batch["img"].dtype == np.uint8
    assert batch["action"].shape == (8, H, 7)
    obs_idx, act_idx = sequence_indices(ENDS, N_OBS, H)
    np.testing.assert_array_equal(batch["state"][..., 0], obs_idx)
    np.testing.assert_array_equal(batch["img"][..., 0, 0, 0], obs_idx)
    np.testing.assert_array_equal(batch["action"][..., 0], act_idx + 0.5)


def test_action_horizon_starts_at_anchor_step():
    sampler = SequenceSampler(_buffer(), ENDS, ["state"], n_obs=N_OBS, horizon=16)
    batch = sampler.sample(np.arange(len(sampler)))
    anchor_rows = np.arange(8)  # anchors are every step, in order
    np.testing.assert_array_equal(batch["action"][:, 0, 0], anchor_rows + 0.5)
    np.testing.assert_array_equal(batch["state"][:, -1, 0], anchor_rows)


def test_random_batch_and_custom_action_key():
    data = _buffer()
    data["cmd"] = data.pop("action")
    sampler = SequenceSampler(data, ENDS, ["state"], action_key="cmd", n_obs=N_OBS, horizon=H)
    batch = sampler.random_batch(np.random.default_rng(0), 32)
    assert batch["action"].shape == (32, H, 7) and batch["state"].shape == (32, N_OBS, 3)
    np.testing.assert_array_equal(batch["action"][:, 0, 0], batch["state"][:, -1, 0] + 0.5)


class _SortedOnly:
    """An array-like that, like h5py, accepts only strictly increasing index arrays."""

    def __init__(self, array):
        self.array, self.shape = array, array.shape

    def __getitem__(self, idx):
        idx = np.asarray(idx)
        assert (np.diff(idx) > 0).all(), idx
        return self.array[idx]


def test_array_likes_are_read_with_sorted_unique_rows():
    data = {k: _SortedOnly(v) for k, v in _buffer().items()}
    sampler = SequenceSampler(data, ENDS, ["state"], n_obs=N_OBS, horizon=H)
    batch = sampler.sample([7, 0, 0, 4])
    np.testing.assert_array_equal(batch["state"][:, :, 0], [[6, 7], [0, 0], [0, 0], [3, 4]])
    np.testing.assert_array_equal(batch["action"][:, :, 0] - 0.5,
                                  [[7, 7, 7, 7], [0, 1, 2, 2], [0, 1, 2, 2], [4, 5, 6, 7]])
