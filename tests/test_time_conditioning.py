"""``TimeConditioningTable``: pi0.5's step-constant time conditioning recorded once and served, bit for bit (CPU).

What the whole-call graph relies on when its capture reads the adaptive norms' modulation and the time MLP from a
recording instead of computing them: the values really do not depend on the observation or the noise (served
from one observation, the call on another equals lerobot's exactly, pruned or not), serving runs nothing that
reads those weights, a capture that calls them differently is refused, changed weights are seen, and the model
is left as it was found.
"""

from __future__ import annotations

import copy

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

pytest.importorskip("lerobot")
pytest.importorskip("transformers")

from lerobot_fixtures import NUM_STEPS, batch_for, tiny_policy
from test_whole_call_graph import CpuReplay

from geoscaffold_kernels.integrations.lerobot import capture_sample_actions, enable_pruning
from geoscaffold_kernels.integrations.lerobot.time_conditioning import (
    TimeConditioningTable,
    step_constant_linears,
)

pytestmark = pytest.mark.lerobot


class _ReadsOf(TorchDispatchMode):
    """Counts the operations that take one of ``tensors`` as an argument."""

    def __init__(self, tensors: list[torch.Tensor]) -> None:
        super().__init__()
        self.watched = {id(t) for t in tensors}
        self.reads = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        flat = [*args, *kwargs.values()]
        self.reads += any(isinstance(a, torch.Tensor) and id(a) in self.watched for a in flat)
        return func(*args, **kwargs)


def _inputs(policy, seed, **kwargs):
    return batch_for(policy, seed=seed, **kwargs)["model_inputs"]


def test_which_linears_are_step_constant():
    pi05 = tiny_policy("pi05").model
    linears = step_constant_linears(pi05)
    expert = pi05.paligemma_with_expert.gemma_expert.model
    norms = [layer.input_layernorm for layer in expert.layers] + [layer.post_attention_layernorm
                                                                    for layer in expert.layers] + [expert.norm]
    assert {id(n.dense) for n in norms} | {id(pi05.time_mlp_in), id(pi05.time_mlp_out)} == {id(x) for x in linears}
    assert len(linears) == 2 * len(expert.layers) + 3
    assert step_constant_linears(tiny_policy("pi0").model) == []  # pi0 mixes its time with the noisy actions


@pytest.mark.parametrize("pruning", ["unpruned", "geoscaffold", "geoscaffold+drop_padding"])
def test_served_from_one_observation_the_call_on_another_equals_lerobots(pruning):
    policy = tiny_policy("pi05")
    model = policy.model
    a, b = _inputs(policy, 11), _inputs(policy, 12)
    assert not torch.equal(a["noise"], b["noise"])
    handle = None
    if pruning != "unpruned":
        handle = enable_pruning(policy, ratio=0.8, drop_padding=pruning.endswith("drop_padding"))
    try:
        with torch.no_grad():
            want = model.sample_actions(**b, num_steps=NUM_STEPS)
            if handle is not None and handle.config.drop_padding:  # as before a capture (a and b share masks)
                handle.pin_drop_plan(handle.last_drop_plan)
            table = TimeConditioningTable(model)
            with table.recording():
                model.sample_actions(**a, num_steps=NUM_STEPS)
            assert len(table) == len(table.linears) * NUM_STEPS  # one call per Linear and denoise step
            weights = [p for linear in table.linears for p in linear.parameters()]
            reads = _ReadsOf(weights)
            with table.serving(), reads:
                got = model.sample_actions(**b, num_steps=NUM_STEPS)
    finally:
        if handle is not None:
            handle.disable()
    assert reads.reads == 0  # served: nothing read those weights
    assert torch.equal(got, want)
    assert all(type(linear) is torch.nn.Linear and "_geoscaffold_time_conditioning" not in linear.__dict__
               for linear in table.linears)


def test_a_capture_that_calls_differently_is_refused():
    policy = tiny_policy("pi05")
    model = policy.model
    inputs = _inputs(policy, 13)
    table = TimeConditioningTable(model)
    with torch.no_grad():
        with table.recording():
            model.sample_actions(**inputs, num_steps=NUM_STEPS)
        with pytest.raises(RuntimeError, match="fewer calls than the warm-up"), table.serving():
            model.sample_actions(**inputs, num_steps=NUM_STEPS - 1)
        with pytest.raises(RuntimeError, match=f"called {NUM_STEPS + 1} times during the capture"), table.serving():
            model.sample_actions(**inputs, num_steps=NUM_STEPS + 1)
        with pytest.raises(RuntimeError, match="input at call 0"), table.serving():
            model.sample_actions(**_inputs(policy, 13, batch_size=1, prompts=(7,)), num_steps=NUM_STEPS)
        with pytest.raises(RuntimeError, match="modified in place during the warm-up"), table.recording():
            table.linears[0](torch.ones(1, table.linears[0].in_features)).add_(1)
        with pytest.raises(RuntimeError, match="already routed"), table.recording(), table.serving():
            pass
    assert all(type(linear) is torch.nn.Linear for linear in table.linears)  # every refusal put them back


def test_changed_weights_make_the_table_stale():
    policy = copy.deepcopy(tiny_policy("pi05"))
    model = policy.model
    table = TimeConditioningTable(model)
    with torch.no_grad(), table.recording():
        model.sample_actions(**_inputs(policy, 14), num_steps=NUM_STEPS)
    assert not table.stale()
    model.load_state_dict(model.state_dict())  # the same values, written in place: a version bump
    assert table.stale()
    with torch.no_grad(), table.recording():
        model.sample_actions(**_inputs(policy, 14), num_steps=NUM_STEPS)
    assert not table.stale()
    model.time_mlp_in.weight = torch.nn.Parameter(model.time_mlp_in.weight.detach().clone())  # replaced
    assert table.stale()


def test_the_whole_call_graph_serves_it_and_captures_again_after_new_weights():
    policy = copy.deepcopy(tiny_policy("pi05"))
    model = policy.model
    a, b = _inputs(policy, 15), _inputs(policy, 16)
    with torch.no_grad(), CpuReplay(policy) as graphs:
        model.sample_actions(**a, num_steps=NUM_STEPS)
        (captured,) = graphs._graphs.values()
        assert captured.time_table is not None and len(captured.time_table) == len(captured.time_table.linears) * 3
        torch.testing.assert_close(model.sample_actions(**b, num_steps=NUM_STEPS),
                                   graphs._eager(**b, num_steps=NUM_STEPS), atol=0, rtol=0)
        assert graphs.stats.last == "replay"
        for norm_dense in step_constant_linears(model)[:3]:
            norm_dense.bias.mul_(2)  # new weights in place: the recorded modulation is stale
        got = model.sample_actions(**b, num_steps=NUM_STEPS)
        assert graphs.stats.recaptures == 1 and graphs.stats.last == "capture"
        torch.testing.assert_close(got, graphs._eager(**b, num_steps=NUM_STEPS), atol=0, rtol=0)
        model.sample_actions(**b, num_steps=NUM_STEPS)
        assert graphs.stats.last == "replay" and graphs.stats.recaptures == 1
    with CpuReplay(policy, precompute_time_conditioning=False) as graphs:
        model.sample_actions(**a, num_steps=NUM_STEPS)
        assert next(iter(graphs._graphs.values())).time_table is None
    with CpuReplay(tiny_policy("pi0")) as graphs:  # nothing step-constant: no table
        graphs.model.sample_actions(**_inputs(tiny_policy("pi0"), 17), num_steps=NUM_STEPS)
        assert next(iter(graphs._graphs.values())).time_table is None
    with pytest.raises(TypeError, match="precompute_time_conditioning"):
        capture_sample_actions(policy, precompute_time_conditioning=1)
    assert "sample_actions" not in model.__dict__


class _TableBreaksCapture(CpuReplay):
    """A capture that fails whenever it is given a time table (as a GPU capture the table broke would)."""

    def _record(self, args, kwargs, device, time_table):
        if time_table is not None:
            raise RuntimeError("stand-in for a capture the table broke")
        return super()._record(args, kwargs, device, time_table)


def test_a_capture_the_table_breaks_is_tried_again_without_it():
    policy = tiny_policy("pi05")
    model = policy.model
    a, b = _inputs(policy, 18), _inputs(policy, 19)
    with torch.no_grad(), _TableBreaksCapture(policy) as graphs:
        with pytest.warns(RuntimeWarning, match="capturing again with it computed in the graph"):
            model.sample_actions(**a, num_steps=NUM_STEPS)
        assert not graphs.failures and graphs.stats.last == "capture"
        assert next(iter(graphs._graphs.values())).time_table is None
        torch.testing.assert_close(model.sample_actions(**b, num_steps=NUM_STEPS),
                                   graphs._eager(**b, num_steps=NUM_STEPS), atol=0, rtol=0)
        assert graphs.stats.last == "replay"
