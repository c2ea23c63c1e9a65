"""A tiny random-weight lerobot pi0-FAST model (``build_pi0_fast("tiny")``: offline, 4 Gemma layers, 224 px
images, so 16 x 16 = 256 tokens per camera slot) and its inputs."""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator
from typing import Any

import torch

CAMERAS = 2
PROMPT = 12  # padded prompt length L
PROMPTS = (12, 7)  # valid prompt tokens of the two samples
STEPS = 5  # decoded FAST tokens per call
END_OF_ACTION = 3  # id of "|": greedy KV-cache decoding stops once every sample emitted it


@functools.cache
def tiny_pi0_fast() -> Any:
    """A cached tiny pi0-FAST in float32 (tests must leave it unpatched: use ``with enable_pruning_fast``)."""
    from geoscaffold_kernels.lerobot_tools.build_pi0_fast import build_pi0_fast

    return build_pi0_fast("tiny", num_cameras=CAMERAS, prompt_length=PROMPT, end_of_action=END_OF_ACTION)


def backbone(model: Any) -> Any:
    return model.paligemma_with_expert.paligemma.model.language_model


def tokens_per_view(model: Any) -> int:
    vision = model.paligemma_with_expert.paligemma.config.vision_config
    return (vision.image_size // vision.patch_size) ** 2


def inputs(batch: int = 2, seed: int = 0) -> dict[str, Any]:
    """``sample_actions_fast*`` arguments: images in [-1, 1], a padded prompt of different valid lengths."""
    gen = torch.Generator().manual_seed(seed)
    images = [torch.rand(batch, 3, 224, 224, generator=gen) * 2 - 1 for _ in range(CAMERAS)]
    masks = torch.zeros(batch, PROMPT, dtype=torch.bool)
    for b in range(batch):
        masks[b, : PROMPTS[b % len(PROMPTS)]] = True
    return {"images": images, "img_masks": [torch.ones(batch, dtype=torch.bool)] * CAMERAS,
            "tokens": torch.randint(4, 1000, (batch, PROMPT), generator=gen), "masks": masks,
            "max_decoding_steps": STEPS}


@contextlib.contextmanager
def logits_of(model: Any) -> Iterator[list[torch.Tensor]]:
    """Collect every ``lm_head`` output (one ``[B, 1, vocab]`` per decoded token)."""
    captured: list[torch.Tensor] = []
    handle = model.paligemma_with_expert.paligemma.lm_head.register_forward_hook(
        lambda module, args, output: captured.append(output.detach().clone()))
    try:
        yield captured
    finally:
        handle.remove()
