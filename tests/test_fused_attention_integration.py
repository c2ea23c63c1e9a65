"""``fuse_attention``: the action expert's attention routed to the fused kernel while a graph records (CPU).

The kernel runs in Triton's interpreter here (``tests/conftest.py``); its parity with transformers' eager
attention is ``tests/test_expert_attention.py``. What is tested here is the routing: inside
``FusedExpertAttention.active()`` every expert layer of every denoise step calls the kernel with its layer's
prefix cache (read where it lies, not concatenated), pruned and unpruned, the actions equal lerobot's to float32
rounding, PaliGemma's prefill keeps its own attention, and everything is as it was after the block.
The recorded GPU graph: ``tests/test_gpu_fast_path.py``.
"""

from __future__ import annotations

import contextlib

import pytest
import torch

pytest.importorskip("lerobot")
pytest.importorskip("transformers")

from lerobot_fixtures import NUM_STEPS, batch_for, layers_of, sample, tiny_policy

from geoscaffold_kernels import expert_attention as kernel_module
from geoscaffold_kernels.integrations.lerobot import capture_sample_actions, enable_pruning
from geoscaffold_kernels.integrations.lerobot.fused_attention import (
    ATTENTION_NAME,
    CONFIG_VARIABLE,
    FusedExpertAttention,
    fused_expert_attention,
    launch_options,
    stash_prefix,
)
from geoscaffold_kernels.integrations.lerobot.prefix_in_place import prefix_read_in_place

pytestmark = pytest.mark.lerobot


@pytest.fixture
def kernel_calls(monkeypatch):
    """The prefix and key lengths of every fused-kernel call."""
    calls: list[tuple[int, int]] = []
    original = kernel_module.expert_attention

    def counting(query, prefix_key, prefix_value, key, *args, **kwargs):
        calls.append((prefix_key.shape[-2], key.shape[-2]))
        return original(query, prefix_key, prefix_value, key, *args, **kwargs)

    monkeypatch.setattr(kernel_module, "expert_attention", counting)
    return calls


@pytest.mark.parametrize("pruning", ["none", "geoscaffold"])
def test_every_expert_layer_runs_the_fused_kernel_on_its_own_prefix(pruning, kernel_calls):
    policy = tiny_policy("pi05")
    model = policy.model
    _, expert_layers = layers_of(policy)
    expert_config = model.paligemma_with_expert.gemma_expert.model.config
    prefill_config = model.paligemma_with_expert.paligemma.model.language_model.config
    before = expert_config._attn_implementation
    batch = batch_for(policy, seed=31)
    handle = enable_pruning(policy, ratio=0.5) if pruning != "none" else None
    try:
        with torch.no_grad():
            want = sample(policy, batch)
            fused = FusedExpertAttention(policy)
            # unpruned, our in-place prefix reader is what a graph records (prefix_in_place=True)
            seen = []
            layer = expert_layers[0].self_attn
            # what the expert's first attention layer and the prefill run under, at call time
            spy = _spy(layer, lambda: seen.append((expert_config._attn_implementation,
                                                    prefill_config._attn_implementation)))
            try:
                with fused.active(), prefix_read_in_place(model) if handle is None else contextlib.nullcontext():
                    got = sample(policy, batch)
            finally:
                spy()
    finally:
        if handle is not None:
            handle.disable()
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    assert len(kernel_calls) == NUM_STEPS * len(expert_layers)
    suffix = batch["model_inputs"]["noise"].shape[1]
    assert {key for _, key in kernel_calls} == {suffix}  # the suffix alone: no concatenation
    prefixes = {prefix for prefix, _ in kernel_calls}
    assert min(prefixes) > 0
    if handle is not None:
        assert len(prefixes) > 1  # layers from the anchor on read their shorter, pruned prefix
    assert expert_config._attn_implementation == before
    assert {expert for expert, _ in seen} == {ATTENTION_NAME} and len(seen) == NUM_STEPS
    assert ATTENTION_NAME not in {prefill for _, prefill in seen}
    assert not stash_prefix(0, torch.zeros(1), torch.zeros(1))  # nothing active: nothing kept


def _spy(module, note):
    """Call ``note()`` before every forward of ``module``; returns the undo."""
    inner = module.forward

    def forward(*args, **kwargs):
        note()
        return inner(*args, **kwargs)

    module.forward = forward
    return lambda: module.__dict__.pop("forward")


def test_the_launch_configuration_comes_from_the_environment(monkeypatch):
    """GEOSCAFFOLD_EXPERT_ATTENTION_CONFIG reaches every launch (0: the launcher's default); a malformed value
    raises naming the variable when the block is entered, before any call."""
    seen: list[dict] = []
    original = kernel_module.expert_attention

    def recording(*args, **kwargs):
        seen.append({k: kwargs.get(k) for k in ("block_m", "block_n", "splits", "num_warps", "value_split")})
        return original(*args, **kwargs)

    monkeypatch.setattr(kernel_module, "expert_attention", recording)
    policy = tiny_policy("pi05")
    batch = batch_for(policy, seed=32)
    monkeypatch.setenv(CONFIG_VARIABLE, "32x64x0x4")  # (the tiny model's head dim 16 allows no value_split)
    with torch.no_grad():
        want = sample(policy, batch)
        with FusedExpertAttention(policy).active(), prefix_read_in_place(policy.model):
            got = sample(policy, batch)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    assert seen and all(s == {"block_m": 32, "block_n": 64, "splits": None, "num_warps": 4, "value_split": 1}
                        for s in seen)
    assert launch_options("") == {} and launch_options("64x32x1x8")["value_split"] == 1
    assert launch_options("64x64x0x4x2") == {"block_m": 64, "block_n": 64, "splits": None, "num_warps": 4,
                                             "value_split": 2}
    for bad in ("64x32", "64x32x1x8x2x2", "big"):
        monkeypatch.setenv(CONFIG_VARIABLE, bad)
        with pytest.raises(ValueError, match=CONFIG_VARIABLE), FusedExpertAttention(policy).active():
            pass


def test_the_capture_option_routes_through_fused_attention():
    policy = tiny_policy("pi05")
    graphs = capture_sample_actions(policy, fuse_attention=True)
    try:
        assert graphs.fuse_attention and isinstance(graphs.attention, FusedExpertAttention)
    finally:
        graphs.disable()
    with pytest.raises(TypeError, match="fuse_attention"):
        capture_sample_actions(policy, fuse_attention="yes")


def test_without_a_stashed_prefix_the_keys_are_the_whole_sequence(kernel_calls):
    """A plain cache (lerobot's own denoise step, whose update concatenates): the kernel gets an empty prefix
    and equals transformers' eager attention."""
    from types import SimpleNamespace

    from transformers.models.gemma.modeling_gemma import eager_attention_forward

    generator = torch.Generator().manual_seed(5)
    query = torch.randn(2, 4, 6, 16, generator=generator)
    key, value = torch.randn(2, 1, 9, 16, generator=generator), torch.randn(2, 1, 9, 16, generator=generator)
    mask = torch.zeros(2, 1, 6, 9)
    mask[0, :, :, 7:] = torch.finfo(torch.float32).min
    module = SimpleNamespace(layer_idx=3, num_key_value_groups=4, training=False, scaling=16 ** -0.5)
    got, weights = fused_expert_attention(module, query, key, value, mask, scaling=module.scaling)
    want, _ = eager_attention_forward(module, query, key, value, mask, scaling=module.scaling)
    assert weights is None and kernel_calls == [(0, 9)]
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    # training or dropout: transformers' eager attention, not the kernel
    module.training = True
    got, _ = fused_expert_attention(module, query, key, value, mask, scaling=module.scaling)
    torch.testing.assert_close(got, want)
    assert len(kernel_calls) == 1
