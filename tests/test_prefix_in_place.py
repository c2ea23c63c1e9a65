"""``prefix_read_in_place``: an unpruned denoise step reads the prefix cache in place, bit for bit lerobot's (CPU).

What the whole-call graph relies on when it records an unpruned call without lerobot's per-step cache copy:
the copy really moves nothing, the step's output and the whole call's actions equal lerobot's exactly, the
shared cache is neither grown nor written, and the model is left as it was found.
"""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("lerobot")
pytest.importorskip("transformers")

from lerobot_fixtures import NUM_STEPS, batch_for, layers_of, sample, tiny_policy

from geoscaffold_kernels.integrations.lerobot.prefix_in_place import prefix_read_in_place

pytestmark = pytest.mark.lerobot


def _spy_on_forward(model, seen: list[list[int]]):
    """Record each forward's cache lengths as passed (instance attribute, removed by the returned undo)."""
    pwe = model.paligemma_with_expert
    inner = pwe.forward

    def spy(**kwargs):
        cache = kwargs["past_key_values"]
        seen.append(None if cache is None else [layer.keys.shape[-2] for layer in cache.layers])
        return inner(**kwargs)

    pwe.forward = spy
    return lambda: setattr(pwe, "forward", inner)


@pytest.mark.parametrize("kind", ["pi05", "pi0"])
def test_denoise_step_reads_the_prefix_in_place_bit_for_bit(kind):
    from geoscaffold_kernels.lerobot_tools.timing import StageRunner

    policy = tiny_policy(kind)
    model = policy.model
    inputs = batch_for(policy, seed=81)["model_inputs"]
    depth = len(layers_of(policy)[1])
    extra = {"state": inputs["state"]} if "state" in inputs else {}
    with torch.no_grad():
        runner = StageRunner(policy, inputs, num_steps=NUM_STEPS)
        prefix = runner.encode()
        cache = runner.prefill(prefix)
        before = [(layer.keys.clone(), layer.values.clone()) for layer in cache.layers]
        timestep = torch.full((inputs["noise"].shape[0],), 0.6)
        step = dict(prefix_pad_masks=prefix[1], past_key_values=cache, x_t=inputs["noise"], timestep=timestep,
                    **extra)
        want = model.denoise_step(**step)
        seen: list = []
        with prefix_read_in_place(model):
            undo = _spy_on_forward(model, seen)  # inside: it wraps our forward
            try:
                got = [model.denoise_step(**step) for _ in range(2)]  # a second step would see a grown cache
            finally:
                undo()
    assert seen == [[0] * depth] * 2  # lerobot's clone ran on zero-length stand-ins: no prefix byte copied
    for layer, (keys, values) in zip(cache.layers, before, strict=True):
        assert torch.equal(layer.keys, keys) and torch.equal(layer.values, values)
    assert all(torch.equal(g, want) for g in got)


@pytest.mark.parametrize("kind", ["pi05", "pi0"])
def test_whole_call_equals_lerobots_and_the_model_is_restored(kind):
    policy = tiny_policy(kind)
    model = policy.model
    batch = batch_for(policy, seed=82)
    instance_attributes = (dict(model.__dict__), dict(model.paligemma_with_expert.__dict__))
    with torch.no_grad():
        want = sample(policy, batch)
        with prefix_read_in_place(model):
            assert "denoise_step" in model.__dict__ and "forward" in model.paligemma_with_expert.__dict__
            got = sample(policy, batch)
    assert torch.equal(got, want)
    assert (dict(model.__dict__), dict(model.paligemma_with_expert.__dict__)) == instance_attributes


def test_restored_after_an_error_and_a_replacement_is_reported():
    policy = tiny_policy("pi05")
    model = policy.model
    with pytest.raises(KeyError), prefix_read_in_place(model):
        raise KeyError("inside")
    assert "denoise_step" not in model.__dict__ and "forward" not in model.paligemma_with_expert.__dict__
    with pytest.raises(RuntimeError, match="denoise_step was replaced"), prefix_read_in_place(model):
        model.denoise_step = lambda *a, **k: None
    assert "denoise_step" not in model.__dict__


def test_a_foreign_cache_takes_lerobots_step():
    """A cache with another layer count than the expert (not this model's prefix) goes through lerobot's clone."""
    from transformers import DynamicCache

    policy = tiny_policy("pi05")
    model = policy.model
    called = []

    def original(prefix_pad_masks=None, past_key_values=None, x_t=None, timestep=None):
        called.append(past_key_values)
        return "lerobot's"

    model.denoise_step = original
    try:
        foreign = DynamicCache()
        with prefix_read_in_place(model):
            assert model.denoise_step(past_key_values=foreign) == "lerobot's"
    finally:
        del model.denoise_step
    assert called == [foreign]


def test_whole_call_graph_checks_prefix_in_place():
    from geoscaffold_kernels.integrations.lerobot import capture_sample_actions

    with pytest.raises(TypeError, match="prefix_in_place must be a bool"):
        capture_sample_actions(tiny_policy("pi05"), prefix_in_place="yes")
