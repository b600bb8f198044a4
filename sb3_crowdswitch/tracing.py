"""TorchScript traces of small inference networks, one per input shape, for one-observation latency.

Deciding one crowd per step (a shield) costs mostly the Python around a few hundred tiny tensor ops, not the
ops themselves. A trace runs the same ATen kernels in the same order without that Python (on CPU no fuser runs:
``torch._C._jit_can_fuse_on_cpu()`` is False by default), so its results are bit-identical to the eager
module's; each new trace is also checked against the eager module on its first input, and any trace that
cannot be built or does not match leaves that shape to the eager module. ``torch.jit`` is deprecated in favour
of ``torch.compile``, whose CPU kernels are not bit-identical to eager ones -- and switching decisions must not
move with the code path that computed them.
"""

from __future__ import annotations

import warnings
from typing import Any

import torch
from torch import nn


def _shape_key(value: Any) -> Any:
    if isinstance(value, torch.Tensor):
        return (tuple(value.shape), value.dtype, value.device)
    if isinstance(value, dict):
        return tuple((key, _shape_key(v)) for key, v in value.items())
    if isinstance(value, (tuple, list)):
        return tuple(_shape_key(v) for v in value)
    return value


def _equal(a: Any, b: Any) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.shape == b.shape and bool(torch.equal(a, b))
    if isinstance(a, (tuple, list)):
        return isinstance(b, (tuple, list)) and len(a) == len(b) and all(map(_equal, a, b))
    return False


class ShapeTraces:
    """Calls ``module`` through a trace per input shape (built on first use, at most ``max_traces`` kept).

    The module must compute without data-dependent Python branches (shape-dependent ones are fine: each
    shape has its own trace), and is called under ``torch.inference_mode`` by the caller. The traces share
    the module's parameters, so in-place weight updates reach them.

    :param module: the network (its ``forward`` takes tensors or dicts of tensors).
    :param max_traces: shapes traced at most; further shapes run eagerly.
    """

    def __init__(self, module: nn.Module, max_traces: int = 8) -> None:
        self.module = module
        self.max_traces = int(max_traces)
        self._traces: dict[Any, Any] = {}

    def __call__(self, *inputs: Any) -> Any:
        key = _shape_key(inputs)
        traced = self._traces.get(key)
        if traced is None:
            if len(self._traces) >= self.max_traces:
                return self.module(*inputs)
            traced, result = self._trace(inputs)
            self._traces[key] = traced
            return result
        return self.module(*inputs) if traced is False else traced(*inputs)

    def _trace(self, inputs: tuple) -> tuple[Any, Any]:
        expected = self.module(*inputs)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # deprecation and shape-read warnings (shape-keyed traces)
                traced = torch.jit.trace(self.module, inputs, check_trace=False, strict=False)
            # the graph executor optimises on the second run: compare the run that later calls repeat
            matches = all(_equal(traced(*inputs), expected) for _ in range(3))
        except Exception:  # noqa: BLE001 -- a trace is an optimisation; the eager module is always right
            return False, expected
        return (traced if matches else False), expected
