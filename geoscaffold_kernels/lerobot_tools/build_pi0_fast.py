"""Random-weight pi0-FAST models (``PI0FastPytorch``) built through lerobot's own class, offline.

``PI0FastPolicy`` downloads the FAST and PaliGemma tokenizers at construction; the model class needs only
the PaliGemma tokenizer's BOS id and the id of the end-of-action marker "|" (:class:`StubTokenizer`).
"tiny" shrinks the architecture with ``build.lerobot_architecture`` (4 Gemma layers of width 64, one
SigLIP layer); "full" is pi0-FAST's real size (gemma_2b, SigLIP-so400m at 224 px: 16 x 16 tokens a view).
"""

from __future__ import annotations

from typing import Any

import torch


class StubTokenizer:
    """The two ids ``PI0FastPytorch`` reads from its PaliGemma tokenizer.

    Args:
        end_of_action: the id decoded as "|" (greedy KV-cache decoding stops once every sample emitted it;
            -1 never matches, so every call decodes ``max_decoding_steps`` tokens).
    """

    bos_token_id = 2

    def __init__(self, end_of_action: int = -1) -> None:
        self.end_of_action = end_of_action

    def convert_tokens_to_ids(self, token: str) -> int:
        return self.end_of_action


def build_pi0_fast(size: str = "tiny", *, dtype: str = "float32", device: str = "cpu", num_cameras: int = 2,
                   prompt_length: int = 48, seed: int = 0, end_of_action: int = -1) -> Any:
    """A random-weight ``PI0FastPytorch`` in eval mode, its weights created on ``device``.

    Args:
        size: "tiny" or "full"; dtype: "float32" or "bfloat16".
        num_cameras: camera slots (``config.image_features``), each one view.
        prompt_length: ``config.tokenizer_max_length`` (the padded prompt length L).
    """
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.pi0_fast.configuration_pi0_fast import PI0FastConfig
    from lerobot.policies.pi0_fast.modeling_pi0_fast import PI0FastPytorch

    from .build import lerobot_architecture

    if size not in ("tiny", "full"):
        raise ValueError(f"size must be 'tiny' or 'full', got {size!r}")
    features = {f"observation.images.camera{i}": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 224, 224))
                for i in range(num_cameras)}
    features["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(8,))
    config = PI0FastConfig(device=device, dtype=dtype, input_features=features, tokenizer_max_length=prompt_length,
                           output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))})
    torch.manual_seed(seed)
    with lerobot_architecture(size), torch.device(device):
        model = PI0FastPytorch(config, paligemma_tokenizer=StubTokenizer(end_of_action))
    if size == "tiny":
        # the default std 0.02 leaves a 4-layer model's attention near uniform: widen the projections
        generator = torch.Generator().manual_seed(seed + 1)
        with torch.no_grad():
            for name, param in model.named_parameters():
                if param.dim() == 2 and "embed" not in name:
                    param.copy_(torch.randn(param.shape, generator=generator).to(param) / param.shape[1] ** 0.5)
    return model.eval()
