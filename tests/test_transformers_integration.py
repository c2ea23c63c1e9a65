"""Physical pruning inside transformers decoders (Llama, Qwen2, Gemma, Qwen3) on an OpenVLA-OFT-shaped input,
against independent references (CPU, tiny random models)."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

pytest.importorskip("transformers")

from transformers_fixtures import (
    ACTIONS,
    GRID,
    MAX_PROMPT,
    VIEWS,
    VISUAL_START,
    bidirectional_mask,
    eager_weights,
    masked_from_layer,
    oft_inputs,
    pruned_mask,
    sequence_length,
)
from transformers_fixtures import tiny_decoder as _tiny_decoder

from geoscaffold_kernels import select
from geoscaffold_kernels.integrations.transformers import PruningHandle, enable_pruning

ARCHS = ["llama", "qwen2", "gemma", "qwen3"]
IMPLS = ["eager", "sdpa"]
MASKS = ["causal", "bidirectional"]  # stock causal decoder / OFT's bidirectional fork, as a 4-D mask
TOKENS = GRID[0] * GRID[1]
VISUAL_END = VISUAL_START + VIEWS * TOKENS
SPAN = {"visual_start": VISUAL_START, "num_views": VIEWS, "grid": GRID}
_MODELS: dict[tuple[str, str], object] = {}


def tiny_decoder(arch: str, impl: str):
    key = (arch, impl)
    if key not in _MODELS:
        _MODELS[key] = _tiny_decoder(arch, impl)
    return _MODELS[key]


def run(model, embeds, mask2d, kind="causal", **kwargs):
    """One OFT-style pass: ``language_model(inputs_embeds=..., attention_mask=..., output_hidden_states=True)``."""
    mask = mask2d
    if kind == "bidirectional":
        mask = bidirectional_mask(mask2d, model.config._attn_implementation, embeds.dtype)
    with torch.no_grad():
        return model(inputs_embeds=embeds, attention_mask=mask, output_hidden_states=True, **kwargs)


def forwards_shadowed(model) -> list[str]:
    stack = model.model
    return [f"layer{i}" for i, b in enumerate(stack.layers) if "forward" in b.__dict__] + \
        (["norm"] if "forward" in stack.norm.__dict__ else [])


def test_import_does_not_import_transformers():
    code = ("import sys, geoscaffold_kernels.integrations.transformers; "
            "assert 'transformers' not in sys.modules, sorted(sys.modules)")
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("kind", MASKS)
@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("arch", ARCHS)
def test_keep_all_matches_unpatched(arch, impl, kind):
    model = tiny_decoder(arch, impl)
    embeds, mask = oft_inputs(model)
    reference = run(model, embeds, mask, kind)
    with enable_pruning(model, **SPAN, ratio=0.0) as handle:
        out = run(model, embeds, mask, kind)
    assert handle.last_indices.shape == (2, VIEWS * TOKENS)
    torch.testing.assert_close(out.logits, reference.logits, atol=1e-5, rtol=0)
    torch.testing.assert_close(out.hidden_states[-1], reference.hidden_states[-1], atol=1e-5, rtol=0)


@pytest.mark.parametrize("kind", MASKS)
@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("arch", ARCHS)
@pytest.mark.parametrize("method", ["geoscaffold", "fastv"])
def test_pruning_matches_masked_reference(arch, impl, kind, method):
    model = tiny_decoder(arch, impl)
    embeds, mask = oft_inputs(model)
    length = embeds.shape[1]
    layer, keep = 2, 5
    with enable_pruning(model, **SPAN, keep=keep, layer=layer, method=method) as handle:
        out = run(model, embeds, mask, kind, use_cache=True)
        indices = handle.last_indices.clone()
    dropped = pruned_mask(indices, length)
    with masked_from_layer(model.model.layers, layer, dropped):
        reference = run(model, embeds, mask, kind)
    kept = ~dropped
    assert out.logits.shape == reference.logits.shape  # scattered back: fixed positions keep working
    torch.testing.assert_close(out.logits[kept], reference.logits[kept], atol=1e-4, rtol=0)
    # OFT's action head reads the last hidden states at the action positions
    actions = slice(length - ACTIONS - 2, length - 2)
    torch.testing.assert_close(out.hidden_states[-1][:, actions], reference.hidden_states[-1][:, actions],
                               atol=1e-4, rtol=0)
    # the pruning is real: the unmasked model gives other outputs, and layers >= K cache fewer tokens
    unmasked = run(model, embeds, mask, kind)
    assert (unmasked.logits[kept] - out.logits[kept]).abs().max() > 1e-2
    kept_len = length - VIEWS * (TOKENS - keep)
    lengths = [cached.keys.shape[-2] for cached in out.past_key_values.layers]
    assert lengths == [length] * layer + [kept_len] * (len(lengths) - layer)


@pytest.mark.parametrize("impl", IMPLS)
def test_generation_on_pruned_cache_matches_masked_reference(impl):
    model = tiny_decoder("llama", impl)
    embeds, mask = oft_inputs(model)
    options = {"max_new_tokens": 4, "do_sample": False, "return_dict_in_generate": True, "output_logits": True,
                   "pad_token_id": 0}
    with torch.no_grad():
        with enable_pruning(model, **SPAN, keep=5) as handle:
            pruned = model.generate(inputs_embeds=embeds, attention_mask=mask, **options)
            indices = handle.last_indices.clone()
        with masked_from_layer(model.model.layers, 2, pruned_mask(indices, embeds.shape[1])):
            reference = model.generate(inputs_embeds=embeds, attention_mask=mask, **options)
    assert torch.equal(pruned.sequences, reference.sequences)
    for step, (a, b) in enumerate(zip(pruned.logits, reference.logits, strict=True)):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=0, msg=f"decode step {step}")


def test_scores_are_the_anchor_layers_eager_attention():
    model = tiny_decoder("llama", "eager")
    embeds, mask = oft_inputs(model)
    layer = 2
    with eager_weights(model, layer - 1) as captured:
        run(model, embeds, mask)
    expected = captured[0][:, :, VISUAL_END:, VISUAL_START:VISUAL_END].mean(dim=1)  # [B, Tq, V*T]
    with enable_pruning(model, **SPAN, keep=5, layer=layer, record=True) as handle:
        run(model, embeds, mask)
    torch.testing.assert_close(handle.last_attention, expected, atol=1e-6, rtol=0)
    assert torch.equal(handle.last_query_mask, mask[:, VISUAL_END:].bool())
    assert torch.equal(handle.last_indices, select(expected, keep=5, grid=GRID, num_views=VIEWS,
                                                   query_mask=mask[:, VISUAL_END:].bool()))


def test_queries_restrict_the_scoring_rows():
    """OFT: score with the prompt tokens only (after the proprio token, before the action placeholders)."""
    model = tiny_decoder("llama", "eager")
    embeds, mask = oft_inputs(model)
    prompt0 = VISUAL_END + 1
    with eager_weights(model, 1) as captured:
        run(model, embeds, mask)
    expected = captured[0][:, :, prompt0:prompt0 + MAX_PROMPT, VISUAL_START:VISUAL_END].mean(dim=1)
    with enable_pruning(model, **SPAN, keep=5, queries=(prompt0, -(ACTIONS + 1)), record=True) as handle:
        run(model, embeds, mask)
    assert handle.last_attention.shape == (2, MAX_PROMPT, VIEWS * TOKENS)
    torch.testing.assert_close(handle.last_attention, expected, atol=1e-6, rtol=0)
    assert torch.equal(handle.last_query_mask, mask[:, prompt0:prompt0 + MAX_PROMPT].bool())


def test_sdpa_without_mask_equals_eager():
    """B = 1 without padding: SDPA gets no mask at all (is_causal), eager a materialized one."""
    embeds, _ = oft_inputs(tiny_decoder("llama", "eager"), batch=1)
    results = []
    for impl in IMPLS:
        model = tiny_decoder("llama", impl)
        with enable_pruning(model, **SPAN, keep=5, record=True) as handle:
            out = run(model, embeds, None)
        results.append((out.logits, handle.last_indices, handle.last_attention))
    (eager_logits, eager_idx, eager_attn), (sdpa_logits, sdpa_idx, sdpa_attn) = results
    torch.testing.assert_close(sdpa_attn, eager_attn, atol=1e-6, rtol=0)
    assert torch.equal(sdpa_idx, eager_idx)
    torch.testing.assert_close(sdpa_logits, eager_logits, atol=1e-5, rtol=0)


def test_calls_without_the_visual_span_run_unpruned():
    model = tiny_decoder("llama", "eager")
    ids = torch.randint(0, 64, (2, VISUAL_END - 3))
    with torch.no_grad():
        reference = model(input_ids=ids).logits
        with enable_pruning(model, **SPAN, keep=1) as handle:
            out = model(input_ids=ids).logits
    assert handle.last_indices is None
    assert torch.equal(out, reference)


def test_disable_restores_bit_identical_outputs():
    model = tiny_decoder("qwen2", "sdpa")
    embeds, mask = oft_inputs(model)
    before = run(model, embeds, mask).logits
    handle = enable_pruning(model, **SPAN, ratio=0.75)
    assert forwards_shadowed(model) == [f"layer{i}" for i in range(1, 4)] + ["norm"]
    pruned = run(model, embeds, mask).logits
    handle.disable()
    assert forwards_shadowed(model) == []
    after = run(model, embeds, mask).logits
    assert not torch.equal(pruned, before)
    assert torch.equal(after, before)
    assert "disabled" in repr(handle)


def test_handle_only_undoes_its_own_patch():
    model = tiny_decoder("llama", "sdpa")
    embeds, mask = oft_inputs(model)
    unpatched = run(model, embeds, mask).logits
    handle = enable_pruning(model, **SPAN, keep=3)
    pruned = run(model, embeds, mask).logits
    with pytest.raises(RuntimeError, match="already enabled"):
        enable_pruning(model, **SPAN, keep=3)
    # another patch on top of one of our shadows: disable refuses and changes nothing
    block = model.model.layers[3]
    ours = block.__dict__["forward"]
    block.forward = lambda *a, **k: ours(*a, **k)
    with pytest.raises(RuntimeError, match="patched again"):
        handle.disable()
    assert handle.enabled
    assert torch.equal(run(model, embeds, mask).logits, pruned)
    block.forward = ours  # the other patch undone: ours can go
    handle.disable()
    handle.disable()  # a disabled handle's disable() is a no-op
    assert forwards_shadowed(model) == []
    assert torch.equal(run(model, embeds, mask).logits, unpatched)
    # and a fresh handle can be enabled again
    with enable_pruning(model, **SPAN, keep=3):
        assert torch.equal(run(model, embeds, mask).logits, pruned)


def test_a_pre_existing_instance_forward_is_restored():
    model = _tiny_decoder("llama", "eager", seed=3)
    block = model.model.layers[2]
    calls = []
    original = block.forward

    def wrapped(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    block.forward = wrapped
    embeds, mask = oft_inputs(model)
    with enable_pruning(model, **SPAN, keep=5):
        run(model, embeds, mask)
    assert calls and block.__dict__["forward"] is wrapped


def test_modified_pruned_cache_raises():
    model = tiny_decoder("llama", "eager")
    embeds, mask = oft_inputs(model)
    with enable_pruning(model, **SPAN, keep=5):
        out = run(model, embeds, mask, use_cache=True)
        cache = out.past_key_values
        cache.crop(sequence_length() - 2)  # crops every layer to the same length: breaks the kept layout
        with pytest.raises(RuntimeError, match="modified outside"):
            model(input_ids=torch.zeros(2, 1, dtype=torch.long), past_key_values=cache,
                  attention_mask=torch.cat([mask[:, :-2], torch.ones(2, 1, dtype=torch.long)], dim=1))


def test_accepts_the_decoder_or_a_wrapper():
    model = tiny_decoder("llama", "eager")
    with enable_pruning(model.model, **SPAN, keep=5) as handle:
        assert handle.decoder is model.model

    class VLA(torch.nn.Module):  # OpenVLA-OFT keeps its LlamaForCausalLM as .language_model
        def __init__(self):
            super().__init__()
            self.language_model = model

    with enable_pruning(VLA(), **SPAN, keep=5) as handle:
        assert handle.decoder is model.model
    assert isinstance(handle, PruningHandle)


@pytest.mark.parametrize(("kwargs", "error", "match"), [
    ({"ratio": 0.5, "keep": 3}, ValueError, "exactly one"),
    ({}, ValueError, "exactly one"),
    ({"ratio": 1.0}, ValueError, "ratio"),
    ({"keep": TOKENS + 1}, ValueError, "keep"),
    ({"keep": 2.0}, TypeError, "keep"),
    ({"keep": 2, "layer": 0}, ValueError, "layer"),
    ({"keep": 2, "layer": 4}, ValueError, "layer"),
    ({"keep": 2, "layer": True}, TypeError, "layer"),
    ({"keep": 2, "visual_start": -1}, ValueError, "visual_start"),
    ({"keep": 2, "num_views": 0}, ValueError, "num_views"),
    ({"keep": 2, "grid": (4,)}, TypeError, "grid"),
    ({"keep": 2, "method": "nope"}, ValueError, "method"),
    ({"keep": 2, "rho": 0.0}, ValueError, "rho"),
    ({"keep": 2, "queries": (1.5, None)}, TypeError, "queries"),
], ids=lambda x: x if isinstance(x, str) else None)
def test_bad_arguments_name_themselves(kwargs, error, match):
    model = tiny_decoder("llama", "eager")
    arguments = {**SPAN, **kwargs}
    with pytest.raises(error, match=match):
        enable_pruning(model, **arguments)
    assert forwards_shadowed(model) == []


def test_bad_models_and_calls():
    with pytest.raises(TypeError, match="transformers decoder"):
        enable_pruning(torch.nn.Linear(2, 2), **SPAN, keep=2)
    model = tiny_decoder("llama", "eager")
    embeds, mask = oft_inputs(model)
    with enable_pruning(model, **SPAN, keep=2, queries=(0, VISUAL_START + 3)), \
            pytest.raises(ValueError, match="overlap the visual span"):
        run(model, embeds, mask)
    with enable_pruning(model, **SPAN, keep=2), pytest.raises(TypeError, match="position_embeddings"):
        model.model.layers[1](embeds, attention_mask=None)  # an older loop: rotary left to the attention
    with enable_pruning(model, **SPAN, keep=2):
        model.config._attn_implementation = "flex_attention"
        try:
            with pytest.raises(ValueError, match="'eager' and 'sdpa'"):
                run(model, embeds, mask)
        finally:
            model.config._attn_implementation = "eager"


def test_sliding_window_decoders_are_refused():
    from transformers import Qwen2Config, Qwen2ForCausalLM

    config = Qwen2Config(hidden_size=32, intermediate_size=64, num_hidden_layers=3, num_attention_heads=2,
                         num_key_value_heads=1, vocab_size=32, use_sliding_window=True, sliding_window=8,
                         max_window_layers=0)
    with pytest.raises(ValueError, match="sliding-window"):
        enable_pruning(Qwen2ForCausalLM(config), **SPAN, keep=2)


@pytest.mark.parametrize("use_cache", [False, True], ids=["one-pass", "with-cache"])
def test_pruned_forward_traces_in_one_graph(use_cache):
    """torch.compile(fullgraph=True) traces the whole pruned forward: no graph break, no host sync
    (backend="eager" checks the trace without paying for Inductor on CPU)."""
    model = tiny_decoder("llama", "sdpa")
    embeds, mask = oft_inputs(model)

    def forward(e, m):
        return model(inputs_embeds=e, attention_mask=m, use_cache=use_cache).logits

    torch._dynamo.reset()
    with torch.no_grad(), enable_pruning(model, **SPAN, keep=5) as handle:
        compiled = torch.compile(forward, backend="eager", fullgraph=True)
        for seed in range(2):
            inputs = torch.randn(embeds.shape, generator=torch.Generator().manual_seed(seed))
            out = compiled(inputs, mask)
            traced_indices = handle.last_indices
            assert torch.equal(out, forward(inputs, mask))
            assert torch.equal(traced_indices, handle.last_indices)
