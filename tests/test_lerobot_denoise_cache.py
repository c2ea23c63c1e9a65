"""The pruned denoise step reads the shared prefix cache in place instead of lerobot's per-step clone (CPU).

lerobot's ``denoise_step`` copies the whole prefix KV every step (``clone_past_key_values``); the pruned
step hands that clone zero-length stand-ins and reads the prefix through ``PrefixKV``. These tests pin
the three things that make the shortcut lossless: the forward really gets the empty clone (nothing was
copied), the expert's output equals the one computed over lerobot's real clone bit for bit, and the shared
cache is neither grown nor written by any step.
"""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("lerobot")
pytest.importorskip("transformers")

from lerobot_fixtures import batch_for, layers_of, tiny_policy

from geoscaffold_kernels.integrations.lerobot import enable_pruning

pytestmark = pytest.mark.lerobot


def _spy_on_forward(policy, seen: list[dict]):
    """Wrap the pruned forward on the instance (undone before the handle's disable checks ownership)."""
    pwe = policy.model.paligemma_with_expert
    ours = pwe.forward

    def spy(**kwargs):
        cache = kwargs["past_key_values"]  # its lengths as passed (the forward may grow it)
        seen.append({**kwargs, "cache_lengths": [layer.keys.shape[-2] for layer in cache.layers]})
        return ours(**kwargs)

    pwe.forward = spy
    return lambda: setattr(pwe, "forward", ours)


@pytest.mark.parametrize("kind", ["pi05", "pi0"])
@pytest.mark.parametrize("ratio", [0.0, 0.8])
def test_pruned_denoise_reads_the_prefix_in_place_bit_for_bit(kind, ratio):
    from lerobot.policies.common.vla_utils import clone_past_key_values

    from geoscaffold_kernels.integrations.lerobot.denoise import PrefixKV, is_stand_in_clone, pruned_denoise
    from geoscaffold_kernels.integrations.lerobot.prefill import PRUNED_CACHE_ATTRIBUTE
    from geoscaffold_kernels.lerobot_tools.timing import StageRunner

    policy = tiny_policy(kind)
    model = policy.model
    inputs = batch_for(policy, seed=71)["model_inputs"]
    depth = len(layers_of(policy)[0])
    with torch.no_grad(), enable_pruning(policy, ratio=ratio) as handle:
        runner = StageRunner(policy, inputs, num_steps=3)
        prefix = runner.encode()
        cache = runner.prefill(prefix)
        pruned = getattr(cache, PRUNED_CACHE_ATTRIBUTE)
        before = [(layer.keys.clone(), layer.values.clone()) for layer in cache.layers]
        seen: list[dict] = []
        undo = _spy_on_forward(policy, seen)
        try:
            extra = {"state": inputs["state"]} if "state" in inputs else {}
            timestep = torch.full((inputs["noise"].shape[0],), 0.7)
            for _ in range(2):  # a second step would see a grown cache if any step wrote it
                step = model.denoise_step(prefix_pad_masks=prefix[1], past_key_values=cache, x_t=inputs["noise"],
                                          timestep=timestep, **extra)
        finally:
            undo()
        assert len(seen) == 2
        call = seen[-1]
        # lerobot's clone ran on zero-length stand-ins: it copied no prefix byte
        assert is_stand_in_clone(call["past_key_values"], depth)
        assert call["cache_lengths"] == [0] * depth
        # the shared cache is untouched by both steps
        assert [layer.keys.shape[-2] for layer in cache.layers] == handle.last_lengths
        for layer, (keys, values) in zip(cache.layers, before):
            assert torch.equal(layer.keys, keys) and torch.equal(layer.values, values)
        # the expert over the prefix read in place equals the expert over lerobot's real clone, exactly
        expert = model.paligemma_with_expert.gemma_expert.model
        cond = call["adarms_cond"][1] if call["adarms_cond"] is not None else None
        args = (expert, call["inputs_embeds"][1], call["attention_mask"], call["position_ids"])
        kwargs = {"adarms_cond": cond, "implementation": None, "fillers": pruned.fillers > 0}
        in_place = pruned_denoise(*args, PrefixKV(cache), pruned.layer_cols, **kwargs)
        cloned = pruned_denoise(*args, clone_past_key_values(cache), pruned.layer_cols, **kwargs)
        assert torch.equal(in_place, cloned)
        # and the step's output is the action projection of exactly that
        want = model.action_out_proj(in_place[:, -model.config.chunk_size:].to(torch.float32))
        assert torch.equal(step, want)


def test_unpruned_caches_still_take_lerobots_path():
    """A cache the pruned prefill did not make (pruning off, or a foreign cache) goes through lerobot's own
    clone and forward untouched."""
    from geoscaffold_kernels.lerobot_tools.timing import StageRunner

    policy = tiny_policy("pi05")
    inputs = batch_for(policy, seed=72)["model_inputs"]
    with torch.no_grad():
        runner = StageRunner(policy, inputs, num_steps=3)
        prefix = runner.encode()
        cache = runner.prefill(prefix)  # before enabling: a plain DynamicCache
        timestep = torch.full((inputs["noise"].shape[0],), 0.7)
        want = policy.model.denoise_step(prefix_pad_masks=prefix[1], past_key_values=cache, x_t=inputs["noise"],
                                         timestep=timestep)
        with enable_pruning(policy, ratio=0.8):
            seen: list[dict] = []
            undo = _spy_on_forward(policy, seen)
            try:
                got = policy.model.denoise_step(prefix_pad_masks=prefix[1], past_key_values=cache,
                                                x_t=inputs["noise"], timestep=timestep)
            finally:
                undo()
    lengths = [layer.keys.shape[-2] for layer in cache.layers]
    assert seen[0]["cache_lengths"] == lengths  # lerobot's real clone
    assert torch.equal(got, want)


@pytest.mark.parametrize("kind", ["pi05", "pi0"])
def test_lerobot_builds_the_same_step_mask_every_step_of_a_call(kind):
    """What lets a pruned call build its per-layer masks once (PrunedPrefix.step_masks): every denoise step of a
    call hands the expert the same mask and the same pad-mask tensor. Fails if lerobot makes them step-dependent."""
    policy = tiny_policy(kind)
    model = policy.model
    inputs = batch_for(policy, seed=73)["model_inputs"]
    masks, pads = [], []
    denoise_step = model.denoise_step

    def spy(*args, **kwargs):
        pads.append(kwargs["prefix_pad_masks"] if "prefix_pad_masks" in kwargs else args[0])
        return denoise_step(*args, **kwargs)

    pwe = model.paligemma_with_expert
    forward = pwe.forward

    def spy_forward(**kwargs):
        if kwargs["inputs_embeds"][0] is None:  # a denoise step's expert call
            masks.append(kwargs["attention_mask"])
        return forward(**kwargs)

    model.denoise_step, pwe.forward = spy, spy_forward
    try:
        with torch.no_grad():
            model.sample_actions(**inputs, num_steps=4)
    finally:
        del model.denoise_step, pwe.forward
    assert len(masks) == 4 and len(pads) == 4
    assert all(torch.equal(mask, masks[0]) for mask in masks[1:])
    assert all(pad is pads[0] for pad in pads[1:])


@pytest.mark.parametrize("drop", [False, True])
def test_a_pruned_call_builds_its_step_masks_once_and_acts_the_same(drop, monkeypatch):
    from geoscaffold_kernels.integrations.lerobot import denoise
    from geoscaffold_kernels.integrations.lerobot.prefill import PrunedPrefix

    policy = tiny_policy("pi05")
    inputs = batch_for(policy, seed=74)["model_inputs"]
    built = []
    layer_masks = denoise.layer_masks

    def counting(*args, **kwargs):
        built.append(1)
        return layer_masks(*args, **kwargs)

    monkeypatch.setattr(denoise, "layer_masks", counting)
    with torch.no_grad(), enable_pruning(policy, ratio=0.8, drop_padding=drop):
        once = policy.model.sample_actions(**inputs, num_steps=4)
        assert len(built) == 1
        policy.model.sample_actions(**inputs, num_steps=4)
        assert len(built) == 2  # a new call, a new prefix: its own masks
        built.clear()
        monkeypatch.setattr(PrunedPrefix, "step_masks", lambda self, pad_masks: None)  # built every step
        every_step = policy.model.sample_actions(**inputs, num_steps=4)
        assert len(built) == 4
    assert torch.equal(once, every_step)


def test_step_masks_are_fresh_for_another_pad_mask_tensor():
    from geoscaffold_kernels.integrations.lerobot.prefill import PrunedPrefix

    pruned = PrunedPrefix(layer_cols=[None], fillers=0)
    pads = torch.ones(1, 4, dtype=torch.bool)
    first = pruned.step_masks(pads)
    first["key"] = [torch.zeros(1)]
    assert pruned.step_masks(pads) is first  # the same call's later steps
    assert pruned.step_masks(pads.clone()) == {}  # another tensor (equal values or not): built again
