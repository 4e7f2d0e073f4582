"""Denoisers traced and frozen for inference on the CPU.

A policy query runs its temporal U-Net ten times at batch 1, where eager
PyTorch spends much of each call in Python's per-module dispatch and in
per-call kernel set-up. A traced U-Net drops the first (0.69x the eager call in
one measurement), and ``torch.jit.freeze`` turns its weights into constants of
the graph, which the JIT folds and prepares once (0.54x). On the 2-core CPU
machine a quick-preset U-Net call takes 0.54-0.68x its eager time, and a whole
query 0.63-0.86x (vision 0.68-0.74x, ``ff_imag`` with a one-step student
0.63-0.73x; 1 and 2 threads), with bit-identical outputs (BENCHMARKS.md,
"frozen denoisers for queries"). ``torch.compile`` gave the U-Net
call 0.70-0.80x after 30-60 s of compilation per process, which every rollout
worker would pay.

``torch.jit`` is deprecated in torch 2.x in favour of ``torch.compile`` and
``torch.export`` but still ships (the project pins torch 2.13;
``constraints.txt``); its deprecation warnings are silenced here, nowhere else.

:class:`FrozenDenoiser` wraps a module and is called like it. It uses the
frozen graph only where that is safe and measured:

* gradients off (``torch.no_grad``), not in ``torch.inference_mode`` (a trace
  cannot record inference tensors), and the module in eval mode;
* every input a tensor on the CPU;
* a new graph must reproduce the module on a second set of inputs (each
  float input halved and shifted, each integer input plus one): a trace
  bakes in any value the forward turns into a Python number (``int(t)``), and
  such a graph would answer every later timestep with the first one's. One
  that fails, or that cannot be checked because the module refuses those
  inputs, is not used: the module runs eagerly from then on, with one
  warning;
* the graph is traced for the inputs' shapes and dtypes and for the weights
  as they are: a parameter or buffer that was replaced (``.to``) or changed in
  place (an optimiser step, ``load_state_dict``, an EMA update) bumps the key,
  and the next call traces again. A few graphs are kept, one per input shape.

Anything else runs the module itself, so training and distillation (which
need gradients) are untouched.
"""

from __future__ import annotations

import copy
import warnings

import torch
from torch import nn

MAX_GRAPHS = 4  # input shapes kept per weights version (a query's batch, a last partial batch)


def _weights_key(modules: list[nn.Module]) -> tuple:
    """Changes whenever a parameter or buffer of ``modules`` is replaced (``.to``
    replaces buffers) or modified in place (an optimiser step,
    ``load_state_dict``, ``copy_``)."""
    return tuple((t.data_ptr(), t._version) for m in modules
                 for t in (*m._parameters.values(), *m._buffers.values()) if t is not None)


class FrozenDenoiser:
    """``module(*inputs)``, through a frozen trace where gradients are off.

    ``inputs``: the module's positional tensor arguments, e.g. for a denoiser
    ``(noisy sample, timestep, conditioning)``; outputs are the module's.
    """

    enabled = True  # False: every call runs the module (to measure or to debug)

    def __init__(self, module: nn.Module):
        self.module = module
        # the submodules are listed once: walking the module tree at every call
        # (``module.parameters()``) cost ~4 ms of a 6 ms U-Net call
        self._modules = list(module.modules())
        self._weights: tuple | None = None
        self._graphs: dict[tuple, torch.jit.ScriptModule] = {}
        self.untraceable = False  # a graph failed its check: always run the module

    def __deepcopy__(self, memo):  # a copy of the module; its graphs are traced again
        return FrozenDenoiser(copy.deepcopy(self.module, memo))

    def __getstate__(self):  # pickling (spawned workers) drops the graphs as well
        return {"module": self.module, "_modules": self._modules, "_weights": None,
                "_graphs": {}, "untraceable": self.untraceable}

    def _usable(self, inputs: tuple) -> bool:
        return (self.enabled and not self.untraceable and not self.module.training
                and not torch.is_grad_enabled() and not torch.is_inference_mode_enabled()
                and all(torch.is_tensor(x) and x.device.type == "cpu" for x in inputs))

    def __call__(self, *inputs: torch.Tensor) -> torch.Tensor:
        if not self._usable(inputs):
            return self.module(*inputs)
        weights = _weights_key(self._modules)
        if weights != self._weights:
            self._weights, self._graphs = weights, {}
        shapes = tuple((tuple(x.shape), x.dtype) for x in inputs)
        graph = self._graphs.get(shapes)
        if graph is None:
            if len(self._graphs) >= MAX_GRAPHS:
                self._graphs.pop(next(iter(self._graphs)))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                warnings.simplefilter("ignore", torch.jit.TracerWarning)
                graph = torch.jit.freeze(torch.jit.trace(self.module, inputs, check_trace=False))
            other = tuple(x * 0.5 + 0.25 if x.is_floating_point() else x + 1 for x in inputs)
            try:
                reproduced = torch.equal(graph(*other), self.module(*other))
            except (RuntimeError, IndexError, ValueError):
                # the module refuses the shifted inputs (a step past the end of a table,
                # say): the graph cannot be checked, so it is not used
                reproduced = False
            if not reproduced:
                self.untraceable = True
                warnings.warn(f"{type(self.module).__name__}: a frozen graph could not be shown "
                              "to reproduce the module on other inputs (the trace may keep a "
                              "value fixed); running it eagerly", RuntimeWarning, stacklevel=2)
                return self.module(*inputs)
            self._graphs[shapes] = graph
        return graph(*inputs)
