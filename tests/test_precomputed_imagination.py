"""Precomputed imagined tactile: each element gets one of its own frame's samples."""

import torch

from tacimag.policy.tactile import IMAGINED_KEY, PrecomputedImagination


def test_each_element_picks_one_of_its_own_samples_and_all_get_used():
    b, t, k = 64, 2, 4
    # sample j of element (i, s) is filled with the value 100 * (i * t + s) + j
    base = (torch.arange(b * t).reshape(b, t, 1) * 100).float()
    stored = (base + torch.arange(k).float()).reshape(b, t, k, 1, 1, 1).expand(b, t, k, 10, 14, 3)
    source = PrecomputedImagination("tacff")
    out = source({IMAGINED_KEY: stored.contiguous()}, torch.Generator().manual_seed(0))
    assert out.shape == (b, t, 10, 14, 3)
    picked = out[..., 0, 0, 0] - base[..., 0]  # (B, T): which sample each element got
    assert ((picked >= 0) & (picked < k)).all()
    assert (out == out[..., :1, :1, :1]).all()  # a whole field, not a mixture of samples
    assert set(picked.flatten().tolist()) == set(range(k))
