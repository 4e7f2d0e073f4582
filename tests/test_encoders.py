"""Image encoders: the keypoint pool keeps where things are; normalisation ranges."""

import numpy as np
import pytest
import torch

from tacimag.models.encoders import SpatialSoftmax, crop_camera, make_image_encoder
from tacimag.policy.model import ForceFieldEncoder, widened_range


def test_spatial_softmax_finds_a_bright_spot():
    pool = SpatialSoftmax(1, keypoints=1)
    with torch.no_grad():  # the keypoint map is the input itself, sharpened
        pool.to_maps.weight.fill_(50.0)
        pool.to_maps.bias.zero_()
    x = torch.zeros(2, 1, 9, 13)
    x[0, 0, 0, 12] = 1.0  # top right
    x[1, 0, 8, 0] = 1.0  # bottom left
    out = pool(x)  # (B, 2): expected x, expected y
    assert out.shape == (2, 2)
    assert out[0].tolist() == pytest.approx([1.0, -1.0], abs=1e-3)
    assert out[1].tolist() == pytest.approx([-1.0, 1.0], abs=1e-3)


@pytest.mark.parametrize("name", ["small", "resnet18"])
@pytest.mark.parametrize("pool", ["mean", "spatial_softmax"])
def test_encoders_give_their_declared_width(name, pool):
    encoder = make_image_encoder(name, pool)
    assert encoder(torch.zeros(2, 3, 48, 48)).shape == (2, encoder.out_dim)


def test_keypoints_follow_a_shifted_square():
    torch.manual_seed(0)
    image = torch.zeros(1, 3, 64, 64)
    image[:, :, 8:16, 8:16] = 1.0
    shifted = torch.roll(image, shifts=(40, 40), dims=(2, 3))
    encoder = make_image_encoder("small", "spatial_softmax")
    keypoints, features = encoder.pool, encoder.convs
    with torch.no_grad():
        a, b = keypoints(features(image)), keypoints(features(shifted))
    assert (b - a).abs().max() > 0.1  # the keypoints follow the square


def _frames_with_coordinates(b: int, h: int, w: int) -> torch.Tensor:
    """(B, H, W, 3) uint8 whose channels hold (row, column, frame index)."""
    rows = torch.arange(h)[None, :, None].expand(b, h, w)
    cols = torch.arange(w)[None, None, :].expand(b, h, w)
    index = torch.arange(b)[:, None, None].expand(b, h, w)
    return torch.stack([rows, cols, index], dim=-1).to(torch.uint8)


def test_crop_camera_gives_each_frame_its_own_window():
    frames = _frames_with_coordinates(16, 20, 24)
    out = crop_camera(frames, (16, 18), train=True, generator=torch.Generator().manual_seed(0))
    assert out.shape == (16, 3, 16, 18) and out.is_contiguous()
    pixels = torch.round((out + 1.0) * 127.5).to(torch.int64)  # back to the uint8 values
    tops, lefts = pixels[:, 0, 0, 0], pixels[:, 1, 0, 0]
    assert pixels[:, 2].eq(torch.arange(16)[:, None, None]).all()  # each frame from itself
    for i in range(16):  # a window of consecutive rows and columns, inside the frame
        assert pixels[i, 0, :, 0].tolist() == list(range(tops[i], tops[i] + 16))
        assert pixels[i, 1, 0, :].tolist() == list(range(lefts[i], lefts[i] + 18))
    assert 0 <= tops.min() and tops.max() <= 4 and 0 <= lefts.min() and lefts.max() <= 6
    assert len(set(zip(tops.tolist(), lefts.tolist()))) > 4  # offsets differ across the batch
    again = crop_camera(frames, (16, 18), train=True, generator=torch.Generator().manual_seed(0))
    assert torch.equal(out, again)  # the generator decides the windows


def test_crop_camera_centres_in_evaluation_and_scales_to_unit_range():
    frames = _frames_with_coordinates(2, 20, 24)
    out = crop_camera(frames, (16, 18), train=False)
    pixels = torch.round((out + 1.0) * 127.5).to(torch.int64)
    assert pixels[:, 0, 0, 0].tolist() == [2, 2] and pixels[:, 1, 0, 0].tolist() == [3, 3]
    full = crop_camera(torch.full((1, 4, 4, 3), 255, dtype=torch.uint8), (4, 4), train=True)
    assert full.shape == (1, 3, 4, 4) and torch.all(full == 1.0)
    with pytest.raises(ValueError, match="larger than images"):
        crop_camera(frames, (21, 18), train=True)


def test_unknown_pool_is_refused():
    with pytest.raises(ValueError, match="unknown pool"):
        make_image_encoder("small", "max")


def test_widened_range_keeps_wide_ranges_and_widens_narrow_ones():
    low, high = widened_range(np.array([-0.5, 0.999]), np.array([0.5, 1.0]), np.array([0.2, 0.2]))
    assert low.tolist() == pytest.approx([-0.5, 0.8995])
    assert high.tolist() == pytest.approx([0.5, 1.0995])


def _pressed_field(row: int, col: int) -> torch.Tensor:
    """(1, 3, 10, 14) normalised TacFF: a 2 x 2 patch of normal force at (row, col)."""
    field = torch.zeros(1, 3, 10, 14)
    field[0, 2, row:row + 2, col:col + 2] = 3.0
    return field


def test_force_field_encoder_keeps_where_the_pad_is_pressed():
    torch.manual_seed(0)
    flatten, mean = ForceFieldEncoder(pool="flatten"), ForceFieldEncoder(pool="mean")
    # the same patch, moved by an even number of cells and kept clear of the
    # borders: a convolution's features move with it, so their mean hardly
    # changes (only through the zero padding at the borders); the flattened map does
    left, right = _pressed_field(4, 2), _pressed_field(4, 8)
    with torch.no_grad():
        moved_mean = (mean(left) - mean(right)).abs().max()
        moved_flatten = (flatten(left) - flatten(right)).abs().max()
    assert moved_flatten > 10 * moved_mean


def test_force_field_encoder_refuses_an_unknown_pool():
    with pytest.raises(ValueError, match="flatten or mean"):
        ForceFieldEncoder(pool="max")
