"""Frozen denoisers: the same outputs as the module, traced again when the weights change."""

import copy
import pickle

import pytest
import torch

from tacimag.models.frozen import FrozenDenoiser
from tacimag.models.unet1d import ConditionalUNet1D
from tacimag.models.unet2d import ConditionalUNet2D


def _unet1d() -> tuple[ConditionalUNet1D, tuple]:
    torch.manual_seed(0)
    net = ConditionalUNet1D(6, 24, down_dims=(16, 32)).eval()
    inputs = (torch.randn(2, 8, 6), torch.tensor(40), torch.randn(2, 24))
    return net, inputs


def test_frozen_outputs_equal_the_modules_bit_for_bit():
    net, (x, _, cond) = _unet1d()
    frozen = FrozenDenoiser(net)
    with torch.no_grad():
        for step in (90, 40, 0):  # one graph serves every timestep
            t = torch.tensor(step)
            assert torch.equal(frozen(x, t, cond), net(x, t, cond))
        assert len(frozen._graphs) == 1
        x1, c1 = x[:1], cond[:1]  # another batch size: a second graph
        assert torch.equal(frozen(x1, torch.tensor(5), c1), net(x1, torch.tensor(5), c1))
        assert len(frozen._graphs) == 2
    torch.manual_seed(1)
    net2d = ConditionalUNet2D(3, 10, 14, 16, (16, 32)).eval()
    frozen2d = FrozenDenoiser(net2d)
    image, cond2d = torch.randn(3, 3, 10, 14), torch.randn(3, 16)
    with torch.no_grad():
        for step in (7, 99, 0):  # the step stays an input of the 2-D U-Net's graph too
            assert torch.equal(frozen2d(image, torch.tensor(step), cond2d),
                               net2d(image, torch.tensor(step), cond2d))
    assert not frozen2d.untraceable and len(frozen2d._graphs) == 1


class _StepAsPythonNumber(torch.nn.Module):
    """Turns the step into a Python int, which a trace would keep fixed."""

    def __init__(self):
        super().__init__()
        self.scale = torch.nn.Parameter(torch.ones(3))

    def forward(self, x, t):
        return x * self.scale + int(t)


def test_a_graph_that_keeps_a_value_fixed_is_not_used():
    module = _StepAsPythonNumber().eval()
    frozen = FrozenDenoiser(module)
    x = torch.zeros(2, 3)
    with torch.no_grad(), pytest.warns(RuntimeWarning, match="could not be shown"):
        assert torch.equal(frozen(x, torch.tensor(5)), x + 5)
    with torch.no_grad():
        assert torch.equal(frozen(x, torch.tensor(9)), x + 9)
    assert frozen.untraceable and not frozen._graphs


class _StepTable(torch.nn.Module):
    """Looks the step up in a table of 10 rows, so step 9 + 1 is out of range."""

    def __init__(self):
        super().__init__()
        self.table = torch.nn.Parameter(torch.randn(10, 3))

    def forward(self, x, t):
        return x + self.table[t]


def test_a_graph_that_cannot_be_checked_is_not_used():
    module = _StepTable().eval()
    frozen = FrozenDenoiser(module)
    x, last = torch.zeros(2, 3), torch.tensor(9)  # the check would ask for row 10
    with torch.no_grad(), pytest.warns(RuntimeWarning, match="could not be shown"):
        assert torch.equal(frozen(x, last), module(x, last))
    with torch.no_grad():
        assert torch.equal(frozen(x, torch.tensor(3)), module(x, torch.tensor(3)))
    assert frozen.untraceable and not frozen._graphs


def test_changed_weights_are_traced_again():
    net, inputs = _unet1d()
    frozen = FrozenDenoiser(net)
    with torch.no_grad():
        before = frozen(*inputs)
        for p in net.parameters():  # an in-place update, as an optimiser step makes
            p.mul_(1.5)
        after = frozen(*inputs)
        assert not torch.equal(before, after)
        assert torch.equal(after, net(*inputs))
        net.load_state_dict({k: torch.zeros_like(v) for k, v in net.state_dict().items()})
        assert torch.equal(frozen(*inputs), net(*inputs))
        net.load_state_dict({k: torch.randn_like(v) for k, v in net.state_dict().items()})
        before = frozen(*inputs)
        embedding = net.step_embed[0]  # a buffer replaced by a new tensor, as ``.to`` does
        embedding.freqs = embedding.freqs * 2.0
        after = frozen(*inputs)
        assert not torch.equal(before, after) and torch.equal(after, net(*inputs))


def test_gradients_training_mode_and_inference_mode_run_the_module_itself():
    net, inputs = _unet1d()
    frozen = FrozenDenoiser(net)
    out = frozen(*inputs)  # gradients on: the module, with its graph for backward
    assert out.requires_grad and not frozen._graphs
    net.train()
    with torch.no_grad():
        frozen(*inputs)
    assert not frozen._graphs
    net.eval()
    with torch.inference_mode():
        frozen(*inputs)
    assert not frozen._graphs


def test_copies_and_pickles_leave_the_graphs_behind():
    net, inputs = _unet1d()
    frozen = FrozenDenoiser(net)
    with torch.no_grad():
        frozen(*inputs)
    holder = torch.nn.Module()
    holder.net, holder.frozen = net, frozen
    twin = copy.deepcopy(holder)
    assert twin.frozen.module is twin.net and not twin.frozen._graphs
    unpickled = pickle.loads(pickle.dumps(frozen))
    assert not unpickled._graphs
    with torch.no_grad():
        assert torch.equal(twin.frozen(*inputs), net(*inputs))
        assert torch.equal(unpickled(*inputs), net(*inputs))
