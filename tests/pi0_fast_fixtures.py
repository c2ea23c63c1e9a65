"""A tiny random-weight lerobot pi0-FAST model (``PI0FastPytorch``, built offline) and its inputs.

``PI0FastPolicy`` downloads two tokenizers at construction; the model class itself only needs the
PaliGemma tokenizer's BOS id and the id of the end-of-action marker "|", which :class:`StubTokenizer`
provides. The architecture is shrunk by ``build.lerobot_architecture("tiny")`` (4 Gemma layers of width
64, one SigLIP layer; 224 px images, so 16 x 16 = 256 tokens per camera slot).
"""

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


class StubTokenizer:
    bos_token_id = 2

    def convert_tokens_to_ids(self, token: str) -> int:
        return END_OF_ACTION


@functools.cache
def tiny_pi0_fast() -> Any:
    """A cached tiny pi0-FAST in float32 (tests must leave it unpatched: use ``with enable_pruning_fast``)."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.pi0_fast.configuration_pi0_fast import PI0FastConfig
    from lerobot.policies.pi0_fast.modeling_pi0_fast import PI0FastPytorch

    from geoscaffold_kernels.integrations.lerobot.build import lerobot_architecture

    features = {f"observation.images.camera{i}": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 224, 224))
                for i in range(CAMERAS)}
    features["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(8,))
    config = PI0FastConfig(device="cpu", dtype="float32", input_features=features, tokenizer_max_length=PROMPT,
                           output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))})
    torch.manual_seed(0)
    with lerobot_architecture("tiny"):
        model = PI0FastPytorch(config, paligemma_tokenizer=StubTokenizer())
    # the default std 0.02 leaves a 4-layer model's attention near uniform: widen the projections
    generator = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for name, param in model.named_parameters():
            if param.dim() == 2 and "embed" not in name:
                param.copy_(torch.randn(param.shape, generator=generator) / param.shape[1] ** 0.5)
    return model.eval()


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
