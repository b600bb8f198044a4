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
from operator import attrgetter
from typing import Any

import torch
from torch import nn


def _shape_key(value: Any) -> Any:
    if isinstance(value, torch.Tensor):
        return value.shape, value.dtype, value.device  # torch.Size is a (hashable) tuple
    if isinstance(value, dict):
        return tuple([(key, _shape_key(v)) for key, v in value.items()])
    if isinstance(value, (tuple, list)):
        return tuple([_shape_key(v) for v in value])
    return value


#: torch's C++ inference-mode guard (what ``torch.inference_mode`` enters), looked up once
_INFERENCE_GUARD = getattr(torch._C, "_InferenceMode", None)


def inference_mode() -> Any:
    """``torch.inference_mode()`` as its C++ guard alone: the same mode, without the Python wrapper's set-up
    (about 13 us of a one-crowd decision's latency, which enters it twice); the wrapper where torch lacks it."""
    return torch.inference_mode() if _INFERENCE_GUARD is None else _INFERENCE_GUARD(True)


def _equal(a: Any, b: Any) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.shape == b.shape and bool(torch.equal(a, b))
    if isinstance(a, (tuple, list)):
        return isinstance(b, (tuple, list)) and len(a) == len(b) and all(map(_equal, a, b))
    return False


_VERSION = attrgetter("_version")


class ShapeTraces:
    """Calls ``module`` through a trace per input shape (built on first use, at most ``max_traces`` kept).

    The module must compute without data-dependent Python branches (shape-dependent ones are fine: each
    shape has its own trace), and is called under ``torch.inference_mode`` by the caller.

    Each trace is then frozen (``torch.jit.freeze``, without its numerics-changing passes): the module's
    weights become constants of the graph, which spares the interpreter an attribute look-up per weight on
    every call (a fifth of a one-crowd actor's latency). A frozen trace holds the weights it was frozen with,
    so it is used only while every parameter and buffer of the module keeps the version it had then: an
    in-place update (an optimiser step, ``load_state_dict``) changes a tensor's version, and the next call
    freezes again from the live trace, which shares the module's weights. A module whose weights keep
    changing (more than ``max_freezes`` freezes) is left to the live traces. Like the live trace, a frozen
    one is checked against the eager module and not used if it differs.

    :param module: the network (its ``forward`` takes tensors or dicts of tensors).
    :param max_traces: shapes traced at most; further shapes run eagerly.
    :param freeze: freeze the traces (False: live traces only; also for a module with weights made under
        inference mode, which keep no version counter).
    :param max_freezes: freezes per shape at most, after which its live trace serves.
    """

    def __init__(
        self, module: nn.Module, max_traces: int = 8, freeze: bool = True, max_freezes: int = 4
    ) -> None:
        self.module = module
        self.max_traces = int(max_traces)
        self._weights = (*module.parameters(), *module.buffers())
        # weights made under inference mode keep no version counter: nothing could tell a frozen copy is stale
        self.freeze = bool(freeze) and not any(weight.is_inference() for weight in self._weights)
        self.max_freezes = int(max_freezes)
        self._traces: dict[Any, Any] = {}  # shape key -> live trace, or False: eager
        # shape key -> (the frozen trace's forward, versions()): a script module's forward called directly
        # skips nn.Module.__call__'s Python (hooks it cannot have): 2.5 us a call warm, some 18 us on a
        # decision's cold caches
        self._frozen: dict[Any, tuple[Any, int]] = {}
        self._freezes: dict[Any, int] = {}

    def __getstate__(self) -> dict[str, Any]:
        # the traces are caches of the module: a copy or a pickle rebuilds them on first use (torch can neither
        # copy nor pickle a script method)
        return {**self.__dict__, "_traces": {}, "_frozen": {}, "_freezes": {}}

    def versions(self) -> int:
        """The sum of the version counters of every parameter and buffer: an in-place update advances a
        tensor's counter, and counters never go back, so the sum changes whenever any weight does."""
        return sum(map(_VERSION, self._weights))

    def __call__(self, *inputs: Any) -> Any:
        key = _shape_key(inputs)
        frozen = self._frozen.get(key)  # (never filled without version counters: see __init__)
        if frozen is not None and frozen[1] == self.versions():
            return frozen[0](*inputs)
        traced = self._traces.get(key)
        if traced is None:
            if len(self._traces) >= self.max_traces:
                return self.module(*inputs)
            traced, result = self._trace(inputs)
            self._traces[key] = traced
            if traced is not False:
                self._freeze(key, traced, inputs, result)
            return result
        if traced is False:
            return self.module(*inputs)
        result = traced.forward(*inputs)
        self._freeze(key, traced, inputs, result)
        return result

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

    def _freeze(self, key: Any, traced: Any, inputs: tuple, expected: Any) -> None:
        """Freeze ``traced`` for the module's current weights, if allowed and if it gives ``expected`` (the
        live trace's result on ``inputs``); else drop the stale frozen trace, if any."""
        self._frozen.pop(key, None)
        count = self._freezes.get(key, 0)
        if not self.freeze or count >= self.max_freezes or any(m.training for m in self.module.modules()):
            return  # freezing bakes the mode in (and torch refuses a module in training mode)
        self._freezes[key] = count + 1
        versions = self.versions()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                frozen = torch.jit.freeze(traced, optimize_numerics=False)
            matches = all(_equal(frozen(*inputs), expected) for _ in range(3))
        except Exception:  # noqa: BLE001 -- freezing is an optimisation; the live trace is always right
            return
        if matches:
            self._frozen[key] = (frozen.forward, versions)
