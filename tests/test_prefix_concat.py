"""integrations/lerobot/prefix_concat.py on CPU: the prefix's concatenation gets inputs of one dtype, the same values.

The memcpy nodes this removes exist only in a CUDA graph; what decides them is ``torch.cat``'s inputs (mixed
dtypes make CUDA's cat copy input by input), which a dispatch mode sees on any device. The GPU replay is
``test_whole_call_graph_concatenates_the_prefix_in_one_kernel_bit_for_bit`` in tests/test_gpu_fast_path.py.
"""

from __future__ import annotations

import contextlib
from typing import Any

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

pytest.importorskip("lerobot")

from lerobot_fixtures import NUM_STEPS, batch_for, tiny_policy

from geoscaffold_kernels.integrations.lerobot import WholeCallGraph, enable_pruning
from geoscaffold_kernels.integrations.lerobot.images_together import images_encoded_together
from geoscaffold_kernels.integrations.lerobot.prefix_concat import prefix_concatenated_in_one_kernel

pytestmark = pytest.mark.lerobot


class _Concatenations(TorchDispatchMode):
    """The input dtypes of every ``aten.cat`` of non-empty tensors."""

    def __init__(self) -> None:
        super().__init__()
        self.dtypes: list[list[torch.dtype]] = []

    def __torch_dispatch__(self, func: Any, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        if func is torch.ops.aten.cat.default:
            self.dtypes.append([t.dtype for t in args[0] if t.numel()])
        return func(*args, **(kwargs or {}))


def _call(policy: Any, inputs: dict[str, Any], one_kernel: bool, together: bool) -> tuple[torch.Tensor, list]:
    model = policy.model
    seen = _Concatenations()
    with (torch.no_grad(), images_encoded_together(model) if together else contextlib.nullcontext(),
          prefix_concatenated_in_one_kernel(model) if one_kernel else contextlib.nullcontext(), seen):
        actions = model.sample_actions(**inputs, num_steps=NUM_STEPS)
    return actions, seen.dtypes


@pytest.mark.parametrize("together", [False, True], ids=["per_slot", "images_together"])
@pytest.mark.parametrize("pruning", ["none", "geoscaffold"])
@pytest.mark.parametrize("kind", ["pi05", "pi0"])
def test_every_concatenation_has_inputs_of_one_dtype_and_the_actions_are_the_same(kind, pruning, together):
    policy = tiny_policy(kind, "bfloat16")
    inputs = batch_for(policy, seed=5)["model_inputs"]
    with enable_pruning(policy, ratio=0.8) if pruning != "none" else contextlib.nullcontext():
        plain, plain_dtypes = _call(policy, inputs, one_kernel=False, together=together)
        one, one_dtypes = _call(policy, inputs, one_kernel=True, together=together)
    # the fixture has what the module is for: lerobot's prefix of float32 image features and bfloat16 language
    assert [torch.float32, torch.float32, torch.float32, torch.bfloat16] in plain_dtypes
    mixed = [dtypes for dtypes in one_dtypes if len(set(dtypes)) > 1]
    assert mixed == []
    assert len(one_dtypes) == len(plain_dtypes)  # the same concatenations, nothing added
    assert torch.equal(one, plain)
    assert "embed_image" not in policy.model.paligemma_with_expert.__dict__  # the shadows are gone
    assert "embed_language_tokens" not in policy.model.paligemma_with_expert.__dict__


def test_a_language_embedding_without_images_before_it_keeps_its_dtype():
    model = tiny_policy("pi05", "bfloat16").model
    pwe = model.paligemma_with_expert
    tokens = torch.zeros(1, 4, dtype=torch.long)
    image = torch.zeros(1, 3, 224, 224)
    with torch.no_grad(), prefix_concatenated_in_one_kernel(model):
        assert pwe.embed_language_tokens(tokens).dtype == torch.bfloat16
        assert pwe.embed_image(image).dtype == torch.float32
        assert pwe.embed_language_tokens(tokens).dtype == torch.float32  # after an image: its dtype
        assert pwe.embed_language_tokens(tokens).dtype == torch.bfloat16  # each image counts once


def test_a_replaced_embedding_is_reported_and_undone():
    model = tiny_policy("pi05", "bfloat16").model
    pwe = model.paligemma_with_expert
    replaced = "embed_language_tokens was replaced while the prefix was concatenated"
    with pytest.raises(RuntimeError, match=replaced), prefix_concatenated_in_one_kernel(model):
        pwe.embed_language_tokens = lambda tokens: tokens
    assert "embed_language_tokens" not in pwe.__dict__ and "embed_image" not in pwe.__dict__


def test_the_whole_call_graph_checks_the_option():
    policy = tiny_policy("pi05", "bfloat16")
    with pytest.raises(TypeError, match="concat_prefix_in_one_kernel must be a bool"):
        WholeCallGraph(policy, concat_prefix_in_one_kernel="yes")
    graphs = WholeCallGraph(policy, concat_prefix_in_one_kernel=True)
    try:
        assert graphs.concat_prefix_in_one_kernel is True
    finally:
        graphs.disable()
