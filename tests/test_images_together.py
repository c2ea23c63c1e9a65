"""``images_encoded_together``: the camera slots of a call in one vision-tower pass (CPU, tiny pi0.5 / pi0).

What ``capture_sample_actions(encode_images_together=True)`` records: one tower call over ``V * B`` images in
place of lerobot's ``V`` calls, the same actions to float32 rounding, the slots a pinned ``drop_padding`` plan
drops not encoded at all, a wrong ``views`` costing speed and never the result, and the model left as found.
"""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("lerobot")
pytest.importorskip("transformers")

from lerobot_fixtures import CAMERAS, MASKED, MAX_LENGTH, batch_for, sample, tiny_policy, vision_tower_batches

from geoscaffold_kernels.integrations.lerobot import DropPlan, enable_pruning
from geoscaffold_kernels.integrations.lerobot.images_together import images_encoded_together

pytestmark = pytest.mark.lerobot

# float32 sums of a batched GEMM against one per image (bit for bit on the CPU this was written on; another BLAS may
# block a larger batch differently)
ATOL = 1e-5


@pytest.mark.parametrize("kind", ["pi05", "pi0"])
def test_one_tower_pass_and_the_same_actions(kind):
    policy = tiny_policy(kind)
    model = policy.model
    batch = batch_for(policy, seed=91)
    size = batch["model_inputs"]["noise"].shape[0]
    instance_attributes = (dict(model.__dict__), dict(model.paligemma_with_expert.__dict__))
    with torch.no_grad(), vision_tower_batches(model) as sizes:
        want = sample(policy, batch)
        assert sizes == [size] * CAMERAS  # lerobot: one pass per camera slot
        sizes.clear()
        with images_encoded_together(model):
            got = sample(policy, batch)
    assert sizes == [CAMERAS * size]
    torch.testing.assert_close(got, want, atol=ATOL, rtol=0)
    assert not torch.equal(got, sample(policy, batch_for(policy, seed=92)))  # the actions do depend on the images
    assert (dict(model.__dict__), dict(model.paligemma_with_expert.__dict__)) == instance_attributes


def test_a_pinned_drop_plan_encodes_only_its_slots():
    policy = tiny_policy("pi05")
    model = policy.model
    batch = batch_for(policy, seed=93)
    size = batch["model_inputs"]["noise"].shape[0]
    kept = tuple(v for v in range(CAMERAS) if v not in MASKED)
    with (torch.no_grad(), vision_tower_batches(model) as sizes,
          enable_pruning(policy, ratio=0.8, drop_padding=True, drop_plan=DropPlan(kept, MAX_LENGTH))):
        want = sample(policy, batch)
        sizes.clear()
        with images_encoded_together(model, views=kept):
            got = sample(policy, batch)
        assert sizes == [len(kept) * size]  # the dropped slot is not encoded
        sizes.clear()
        # views that disagree with the seam's slots: the missing slot is encoded on its own, the extra one in
        # vain, and the actions stay the same
        wrong = (kept[0], *MASKED)
        with images_encoded_together(model, views=wrong):
            again = sample(policy, batch)
        assert sizes == [len(wrong) * size, size]
    torch.testing.assert_close(got, want, atol=ATOL, rtol=0)
    torch.testing.assert_close(again, want, atol=ATOL, rtol=0)


def test_restored_after_an_error_and_a_replacement_is_reported():
    model = tiny_policy("pi05").model
    pwe = model.paligemma_with_expert
    with pytest.raises(KeyError), images_encoded_together(model):
        raise KeyError("inside")
    assert "embed_prefix" not in model.__dict__ and "embed_image" not in pwe.__dict__
    with pytest.raises(RuntimeError, match="embed_image was replaced"), images_encoded_together(model):
        pwe.embed_image = lambda image: image
    assert "embed_image" not in pwe.__dict__


def test_whole_call_graph_checks_encode_images_together():
    from geoscaffold_kernels.integrations.lerobot import capture_sample_actions

    with pytest.raises(TypeError, match="encode_images_together must be a bool"):
        capture_sample_actions(tiny_policy("pi05"), encode_images_together=1)
