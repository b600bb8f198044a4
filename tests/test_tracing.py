"""ShapeTraces: traced and frozen calls give the eager module's bits, and follow in-place weight updates."""

from __future__ import annotations

import copy
import pickle

import torch
from torch import nn

from sb3_crowdswitch.tracing import ShapeTraces


def small_net() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(3, 16), nn.ELU(), nn.Linear(16, 2)).eval()


def inputs(count: int = 5) -> list[torch.Tensor]:
    generator = torch.Generator().manual_seed(1)
    return [torch.randn(1, 4, 3, generator=generator) for _ in range(count)]


def test_traced_calls_are_bit_identical_to_the_eager_module_and_use_a_frozen_trace():
    net = small_net()
    traces = ShapeTraces(net)
    with torch.inference_mode():
        for x in inputs():
            assert torch.equal(traces(x), net(x))
    assert len(traces._frozen) == 1  # one shape, frozen


def test_an_in_place_weight_update_reaches_the_next_call():
    net = small_net()
    traces = ShapeTraces(net)
    x = inputs(1)[0]
    with torch.inference_mode():
        before = traces(x)
    for step in range(6):  # more updates than max_freezes: the live trace takes over, still right
        with torch.no_grad():
            net[2].weight.add_(0.25)
        with torch.inference_mode():
            after = traces(x)
            assert torch.equal(after, net(x)), step
            assert not torch.equal(after, before)
        before = after
    assert traces._freezes[next(iter(traces._traces))] == traces.max_freezes
    assert traces._frozen == {}


def test_load_state_dict_reaches_the_next_call():
    net, other = small_net(), nn.Sequential(nn.Linear(3, 16), nn.ELU(), nn.Linear(16, 2))
    traces = ShapeTraces(net)
    x = inputs(1)[0]
    with torch.inference_mode():
        traces(x)
    net.load_state_dict(other.state_dict())
    with torch.inference_mode():
        assert torch.equal(traces(x), other.eval()(x))


def test_a_module_in_training_mode_is_traced_but_not_frozen():
    net = small_net().train()
    traces = ShapeTraces(net)
    with torch.inference_mode():
        for x in inputs(3):
            assert torch.equal(traces(x), net(x))
    assert traces._frozen == {} and len(traces._traces) == 1


def test_freeze_false_keeps_live_traces_only():
    net = small_net()
    traces = ShapeTraces(net, freeze=False)
    with torch.inference_mode():
        for x in inputs(3):
            assert torch.equal(traces(x), net(x))
    assert traces._frozen == {}


def test_weights_made_under_inference_mode_are_traced_live():
    # such tensors keep no version counter, so a frozen copy could go stale unseen: no freezing
    with torch.inference_mode():
        net = small_net()
        traces = ShapeTraces(net)
        for x in inputs(3):
            assert torch.equal(traces(x), net(x))
    assert not traces.freeze and traces._frozen == {} and len(traces._traces) == 1


def test_a_copy_or_pickle_rebuilds_the_traces_of_its_own_module():
    net = small_net()
    traces = ShapeTraces(net)
    x = inputs(1)[0]
    with torch.inference_mode():
        traces(x)
    assert traces._frozen
    for clone in (copy.deepcopy(traces), pickle.loads(pickle.dumps(traces))):
        assert clone._traces == {} and clone._frozen == {}  # caches, rebuilt on first use
        with torch.no_grad():
            clone.module[2].weight.add_(1.0)  # the clone's own weights, not the original's
        with torch.inference_mode():
            assert torch.equal(clone(x), clone.module(x))
            assert not torch.equal(clone(x), traces(x))
        assert clone._frozen
