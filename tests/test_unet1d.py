import pytest
import torch

from tacimag.models.unet1d import ConditionalUNet1D

A, COND = 7, 40


def _model(**kw) -> ConditionalUNet1D:
    torch.manual_seed(0)
    return ConditionalUNet1D(A, COND, **kw).eval()


@pytest.mark.parametrize("batch", [1, 3, 8])
@pytest.mark.parametrize("horizon", [16, 8])
def test_output_shape(batch, horizon):
    model = _model()
    sample = torch.randn(batch, horizon, A)
    with torch.no_grad():
        out = model(sample, torch.randint(0, 100, (batch,)), torch.randn(batch, COND))
    assert out.shape == (batch, horizon, A)
    assert torch.isfinite(out).all()


def test_scalar_timestep_matches_batched():
    model = _model()
    sample, cond = torch.randn(3, 16, A), torch.randn(3, COND)
    with torch.no_grad():
        a = model(sample, 17, cond)
        b = model(sample, torch.tensor(17), cond)
        c = model(sample, torch.full((3,), 17), cond)
    torch.testing.assert_close(a, c)
    torch.testing.assert_close(b, c)


def test_horizon_not_divisible_is_refused():
    with pytest.raises(ValueError, match="divisible"):
        _model()(torch.randn(1, 10, A), 0, torch.randn(1, COND))


def test_global_cond_changes_output():
    model = _model()
    sample = torch.randn(2, 16, A)
    t = torch.tensor([5, 5])
    with torch.no_grad():
        a = model(sample, t, torch.randn(2, COND))
        b = model(sample, t, torch.randn(2, COND))
    assert (a - b).abs().mean() > 1e-3 * a.abs().mean()


def test_timestep_changes_output():
    model = _model()
    sample, cond = torch.randn(2, 16, A), torch.randn(2, COND)
    with torch.no_grad():
        a = model(sample, torch.tensor([3, 3]), cond)
        b = model(sample, torch.tensor([80, 80]), cond)
    assert (a - b).abs().mean() > 1e-3 * a.abs().mean()


def test_batch_elements_are_independent():
    # GroupNorm normalises per sample, so one element's output must not depend on another's.
    model = _model()
    sample, cond, t = torch.randn(4, 16, A), torch.randn(4, COND), torch.tensor([1, 2, 3, 4])
    with torch.no_grad():
        full = model(sample, t, cond)
        single = model(sample[2:3], t[2:3], cond[2:3])
    torch.testing.assert_close(full[2:3], single, rtol=1e-4, atol=1e-5)


def test_param_count_default_is_about_5_9M():
    model = ConditionalUNet1D(7, 400, down_dims=(64, 128, 256))
    n = sum(p.numel() for p in model.parameters())
    assert 5.7e6 < n < 6.0e6, n


def test_fits_targets_from_conditioning_alone():
    # Same noisy input and step for all four: only global_cond can tell the targets apart.
    torch.manual_seed(0)
    model = ConditionalUNet1D(A, COND)
    sample = torch.randn(1, 16, A).expand(4, -1, -1)
    cond, target = torch.randn(4, COND), torch.randn(4, 16, A)
    t = torch.full((4,), 10)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    with torch.no_grad():
        initial = ((model(sample, t, cond) - target) ** 2).mean().item()
    for _ in range(200):
        loss = ((model(sample, t, cond) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        final = ((model(sample, t, cond) - target) ** 2).mean().item()
    assert final < 0.1 * initial, (initial, final)
