"""pi0-FAST (lerobot) with a pruned prefill: both sampling paths against independent references (CPU, tiny)."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("lerobot")
pytest.importorskip("transformers")

from pi0_fast_fixtures import CAMERAS, backbone, inputs, logits_of, tiny_pi0_fast, tokens_per_view
from transformers_fixtures import masked_from_layer, pruned_mask

from geoscaffold_kernels.integrations.lerobot.pi0_fast import Pi0FastPruningHandle, enable_pruning_fast

pytestmark = pytest.mark.lerobot

PATHS = ["sample_actions_fast_kv_cache", "sample_actions_fast"]
IMPLS = ["eager", "sdpa"]


@pytest.fixture(scope="module")
def model():
    return tiny_pi0_fast()


@pytest.fixture(params=IMPLS)
def impl(request, model):
    config = backbone(model).config
    saved = config._attn_implementation
    config._attn_implementation = request.param
    yield request.param
    config._attn_implementation = saved


def sample(model, path, batch):
    with torch.no_grad(), logits_of(model) as logits:
        tokens = getattr(model, path)(**batch)
    return tokens, logits


def shadowed(model) -> list[str]:
    layers = backbone(model).layers
    names = [f"layer{i}" for i, b in enumerate(layers) if "forward" in b.__dict__]
    names += ["norm"] if "forward" in backbone(model).norm.__dict__ else []
    return names + (["embed_prefix_fast"] if "embed_prefix_fast" in model.__dict__ else [])


@pytest.mark.parametrize("path", PATHS)
def test_keep_all_matches_unpatched(model, impl, path):
    batch = inputs()
    reference, reference_logits = sample(model, path, batch)
    with enable_pruning_fast(model, ratio=0.0) as handle:
        tokens, logits = sample(model, path, batch)
    assert handle.last_indices.shape == (2, CAMERAS * tokens_per_view(model))
    assert torch.equal(tokens, reference)
    for a, b in zip(logits, reference_logits, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0)


@pytest.mark.parametrize("path", PATHS)
def test_pruning_matches_masked_reference(model, impl, path):
    batch = inputs()
    layer = 2
    with enable_pruning_fast(model, keep=32, layer=layer) as handle:
        tokens, logits = sample(model, path, batch)
        indices = handle.last_indices.clone()
    prefix = CAMERAS * tokens_per_view(model) + batch["tokens"].shape[1] + 1  # + BOS
    dropped = pruned_mask(indices, prefix, visual_start=0, visual=CAMERAS * tokens_per_view(model))
    with masked_from_layer(backbone(model).layers, layer, dropped):
        reference, reference_logits = sample(model, path, batch)
    _, unpruned_logits = sample(model, path, batch)
    assert torch.equal(tokens, reference)
    for step, (a, b) in enumerate(zip(logits, reference_logits, strict=True)):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=0, msg=f"decode step {step}")
    assert (logits[0] - unpruned_logits[0]).abs().max() > 1e-3  # the pruning is real


def test_both_paths_keep_the_same_tokens(model):
    """The plain path re-selects at every step from the prompt rows only: the same set as the cached path."""
    batch = inputs(seed=3)
    with enable_pruning_fast(model, ratio=0.875, record=True) as handle:
        cached, cached_logits = sample(model, PATHS[0], batch)
        cached_indices = handle.last_indices.clone()
        assert handle.last_attention.shape[1] == batch["tokens"].shape[1] + 1  # prompt + BOS rows
        plain, plain_logits = sample(model, PATHS[1], batch)
        assert torch.equal(handle.last_indices, cached_indices)  # the last step's selection
    assert torch.equal(plain, cached)
    for a, b in zip(plain_logits, cached_logits, strict=True):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=0)


def test_decode_steps_read_the_pruned_cache(model):
    batch = inputs()
    caches = []
    prefill = model.paligemma_with_expert.forward

    def spy(**kwargs):
        out = prefill(**kwargs)
        caches.append([cached.keys.shape[-2] for cached in out[1].layers])
        return out

    with enable_pruning_fast(model, keep=32):
        model.paligemma_with_expert.forward = spy
        try:
            with torch.no_grad():
                model.sample_actions_fast_kv_cache(**batch)
        finally:
            del model.paligemma_with_expert.forward
    full = CAMERAS * tokens_per_view(model) + batch["tokens"].shape[1] + 1
    kept = full - CAMERAS * (tokens_per_view(model) - 32)
    assert caches[0] == [full, full, kept, kept]
    assert caches[1] == [full + 1, full + 1, kept + 1, kept + 1]


def test_disable_restores_bit_identical_outputs(model):
    batch = inputs()
    before, before_logits = sample(model, PATHS[0], batch)
    handle = enable_pruning_fast(model, ratio=0.9)
    assert isinstance(handle, Pi0FastPruningHandle) and handle.enabled
    sample(model, PATHS[0], batch)
    handle.disable()
    handle.disable()  # no-op
    assert shadowed(model) == []
    after, after_logits = sample(model, PATHS[0], batch)
    assert torch.equal(after, before)
    assert all(torch.equal(a, b) for a, b in zip(after_logits, before_logits, strict=True))


def test_handle_only_undoes_its_own_patch(model):
    handle = enable_pruning_fast(model, keep=16)
    with pytest.raises(RuntimeError, match="already enabled"):
        enable_pruning_fast(model, keep=16)
    ours = model.__dict__["embed_prefix_fast"]
    model.embed_prefix_fast = lambda *a, **k: ours(*a, **k)
    with pytest.raises(RuntimeError, match="patched again"):
        handle.disable()
    assert handle.enabled and len(shadowed(model)) == 5  # layers 1-3, norm, the foreign embed_prefix_fast
    model.embed_prefix_fast = ours
    block = backbone(model).layers[2]
    theirs = block.__dict__["forward"]
    block.forward = lambda *a, **k: theirs(*a, **k)
    with pytest.raises(RuntimeError, match="patched again"):
        handle.disable()
    assert model.__dict__["embed_prefix_fast"] is ours  # nothing was restored
    block.forward = theirs
    handle.disable()
    assert shadowed(model) == []


def test_bad_policy_and_wrong_camera_count(model):
    from lerobot_fixtures import tiny_policy

    with pytest.raises(TypeError, match="PI0FastPolicy"):
        enable_pruning_fast(torch.nn.Linear(2, 2), keep=4)
    with pytest.raises(TypeError, match="PI0FastPolicy.*got PI05Policy"):  # a pi0.5 policy is not a pi0-FAST one
        enable_pruning_fast(tiny_policy("pi05"), keep=4)
    batch = inputs()
    batch["images"], batch["img_masks"] = batch["images"][:1], batch["img_masks"][:1]
    with enable_pruning_fast(model, keep=4), pytest.raises(ValueError, match="image tokens"):
        sample(model, PATHS[0], batch)


def test_enable_pruning_routes_pi0_fast_to_its_handle(model):
    """One call for every lerobot policy: ``enable_pruning`` on a pi0-FAST model gives the pi0-FAST handle."""
    from geoscaffold_kernels.integrations.lerobot import enable_pruning

    with enable_pruning(model, ratio=0.8) as handle:
        assert isinstance(handle, Pi0FastPruningHandle)
    with pytest.raises(ValueError, match="drop_padding"):
        enable_pruning(model, ratio=0.8, drop_padding=True)
