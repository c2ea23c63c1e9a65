"""``suffix_written_in_place``: each expert layer's ``[prefix, suffix]`` built once per call, bit for bit (CPU).

What ``capture_sample_actions(suffix_in_place=True)`` relies on: inside the block the whole call's actions equal
the concatenating call exactly (pruned, unpruned with the prefix read in place, pi0), later steps of a call
reuse their layer's first tensors with the step's own suffix written in, a new call (a new prefill) builds new
ones, and outside the block nothing is kept.
"""

from __future__ import annotations

import contextlib

import pytest
import torch

pytest.importorskip("lerobot")
pytest.importorskip("transformers")

from lerobot_fixtures import NUM_STEPS, batch_for, layers_of, sample, tiny_policy

from geoscaffold_kernels.integrations.lerobot import capture_sample_actions, enable_pruning
from geoscaffold_kernels.integrations.lerobot import suffix_in_place as module
from geoscaffold_kernels.integrations.lerobot.prefix_in_place import prefix_read_in_place
from geoscaffold_kernels.integrations.lerobot.suffix_in_place import (
    joined_keys_values,
    suffix_written_in_place,
)

pytestmark = pytest.mark.lerobot


@pytest.fixture
def joins(monkeypatch):
    """Every joined_keys_values answer: (layer id, keys, values, the concatenation it must equal)."""
    seen: list[tuple[int, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]] = []
    original = module.joined_keys_values

    def recording(layer, key_states, value_states):
        out = original(layer, key_states, value_states)
        if out is not None:
            # the concatenation now, before a later step overwrites the suffix rows
            seen.append((id(layer), out[0], out[1], torch.cat([layer.keys, key_states], dim=-2).clone(),
                         torch.cat([layer.values, value_states], dim=-2).clone()))
            assert torch.equal(out[0], seen[-1][3]) and torch.equal(out[1], seen[-1][4])
        return out

    monkeypatch.setattr("geoscaffold_kernels.integrations.lerobot.denoise.joined_keys_values", recording)
    return seen


@pytest.mark.parametrize(("kind", "pruning"), [("pi05", "none"), ("pi05", "geoscaffold"), ("pi05", "drop_padding"),
                                               ("pi0", "geoscaffold")])
def test_whole_call_is_bit_for_bit_and_steps_reuse_the_first_tensors(kind, pruning, joins):
    policy = tiny_policy(kind)
    model = policy.model
    batch = batch_for(policy, seed=91)
    handle = None
    if pruning != "none":
        handle = enable_pruning(policy, ratio=0.5, drop_padding=pruning == "drop_padding")
    depth = len(layers_of(policy)[1])
    try:
        with torch.no_grad():
            want = sample(policy, batch)
            # an unpruned call reads the prefix through our reader only with prefix_in_place (what a graph records)
            reader = prefix_read_in_place(model) if handle is None else contextlib.nullcontext()
            with suffix_written_in_place(), reader:
                got = sample(policy, batch)
                again = sample(policy, batch)  # a second call: its own prefill, its own tensors
    finally:
        if handle is not None:
            handle.disable()
    assert torch.equal(got, want) and torch.equal(again, want)
    assert len(joins) == 2 * NUM_STEPS * depth
    for call in (joins[:NUM_STEPS * depth], joins[NUM_STEPS * depth:]):
        first_step = {layer: (keys.data_ptr(), values.data_ptr()) for layer, keys, values, *_ in call[:depth]}
        assert len(first_step) == depth
        for layer, keys, values, *_ in call[depth:]:
            assert (keys.data_ptr(), values.data_ptr()) == first_step[layer]  # written in place, not rebuilt


def test_outside_the_block_nothing_is_kept_and_a_new_prefix_is_a_new_pair():
    class Layer:
        def __init__(self, rows):
            self.keys, self.values = torch.randn(1, 1, rows, 4), torch.randn(1, 1, rows, 4)

    layer = Layer(5)
    suffix = torch.randn(1, 1, 3, 4), torch.randn(1, 1, 3, 4)
    assert joined_keys_values(layer, *suffix) is None
    with suffix_written_in_place():
        keys, values = joined_keys_values(layer, *suffix)
        nxt = torch.randn(1, 1, 3, 4), torch.randn(1, 1, 3, 4)
        keys2, values2 = joined_keys_values(layer, *nxt)
        assert keys2 is keys and values2 is values
        assert torch.equal(keys, torch.cat([layer.keys, nxt[0]], dim=-2))
        assert torch.equal(values, torch.cat([layer.values, nxt[1]], dim=-2))
        longer = torch.randn(1, 1, 4, 4), torch.randn(1, 1, 4, 4)  # another suffix length: a new pair
        keys3, _ = joined_keys_values(layer, *longer)
        assert keys3 is not keys and keys3.shape[-2] == 9
        layer.keys = torch.randn(1, 1, 5, 4)  # new prefix tensors (a new prefill): a new pair
        keys4, _ = joined_keys_values(layer, *longer)
        assert keys4 is not keys3 and torch.equal(keys4, torch.cat([layer.keys, longer[0]], dim=-2))
    assert not module._kept


def test_the_capture_option_is_checked():
    policy = tiny_policy("pi05")
    graphs = capture_sample_actions(policy, suffix_in_place=True)
    try:
        assert graphs.suffix_in_place
    finally:
        graphs.disable()
    with pytest.raises(TypeError, match="suffix_in_place"):
        capture_sample_actions(policy, suffix_in_place="yes")
