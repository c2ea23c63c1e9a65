"""Shared helpers for the transformers-decoder integration tests: tiny random decoders, an OpenVLA-OFT-shaped
input and the independent masked reference.

The OFT layout (github.com/moojink/openvla-oft, ``OpenVLAForActionPrediction``): ``[BOS, V x T patch
embeddings, proprio, prompt, chunk x dims action placeholders, stop]``, run once through the language
model on ``inputs_embeds``. Here the prompt is padded in place (``PROMPTS`` valid tokens of ``MAX_PROMPT``)
so that the two samples have different valid lengths while the visual span starts at the same position.

The pruning reference never goes through the integration: it is the unpatched decoder with the pruned
visual tokens' key columns masked out of every attention at layers >= K, by forward pre-hooks on those
layers' attention modules (prefill and decode steps alike: the prefix occupies the first S key columns).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import torch

GRID = (4, 4)  # tokens per view: 16
VIEWS = 2
VISUAL_START = 1  # after BOS
PROMPTS = (5, 9)  # valid prompt tokens of the two samples
MAX_PROMPT = 9
ACTIONS = 6  # chunk x dims placeholder tokens
LAYERS = 4
VOCAB = 64
HIDDEN = 64


def tiny_decoder(arch: str = "llama", implementation: str = "eager", seed: int = 0) -> Any:
    """A tiny random-weight ``*ForCausalLM`` in float32, eval mode (GQA: 4 query heads, 2 key heads).

    Llama (plain), Qwen2 (q/k/v biases), Gemma (scaled embeddings, ``1 + w`` norms), Qwen3 (per-head q/k norms).
    """
    from transformers import (
        GemmaConfig,
        GemmaForCausalLM,
        LlamaConfig,
        LlamaForCausalLM,
        Qwen2Config,
        Qwen2ForCausalLM,
        Qwen3Config,
        Qwen3ForCausalLM,
    )

    common = {"hidden_size": HIDDEN, "intermediate_size": 96, "num_hidden_layers": LAYERS, "num_attention_heads": 4,
                  "num_key_value_heads": 2, "vocab_size": VOCAB, "max_position_embeddings": 256}
    classes = {"llama": (LlamaConfig, LlamaForCausalLM), "qwen2": (Qwen2Config, Qwen2ForCausalLM),
               "gemma": (GemmaConfig, GemmaForCausalLM), "qwen3": (Qwen3Config, Qwen3ForCausalLM)}
    config_class, model_class = classes[arch]
    extra = {"head_dim": 16} if arch in ("gemma", "qwen3") else {}
    config = config_class(**common, **extra)
    config._attn_implementation = implementation
    torch.manual_seed(seed)
    model = model_class(config).eval()
    for p in model.parameters():  # wider than the default init so that attention is not near-uniform
        p.data.normal_(0.0, 0.3)
    return model


def sequence_length() -> int:
    return 1 + VIEWS * GRID[0] * GRID[1] + 1 + MAX_PROMPT + ACTIONS + 1


def oft_inputs(model: Any, batch: int = 2, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """``inputs_embeds [B, S, D]`` and the ``[B, S]`` long attention mask of an OFT-shaped batch."""
    gen = torch.Generator().manual_seed(seed)
    length = sequence_length()
    embeds = torch.randn(batch, length, model.config.hidden_size, generator=gen)
    mask = torch.ones(batch, length, dtype=torch.long)
    prompt0 = 1 + VIEWS * GRID[0] * GRID[1] + 1
    for b in range(batch):
        valid = PROMPTS[b % len(PROMPTS)]
        mask[b, prompt0 + valid: prompt0 + MAX_PROMPT] = 0
    embeds[:, -ACTIONS - 1:-1] = 0.0  # OFT zeroes the action placeholders' embeddings
    return embeds, mask


def bidirectional_mask(mask2d: torch.Tensor, implementation: str, dtype: torch.dtype) -> torch.Tensor:
    """A ``[B, 1, S, S]`` full-attention mask over the valid keys (OFT's fork runs Llama bidirectionally):
    bool for SDPA, additive for eager."""
    keys = mask2d.bool()[:, None, None, :].expand(-1, 1, mask2d.shape[1], -1)
    if implementation == "sdpa":
        return keys
    return torch.zeros(keys.shape, dtype=dtype).masked_fill(~keys, torch.finfo(dtype).min)


def pruned_mask(indices: torch.Tensor, length: int, visual_start: int = VISUAL_START,
                visual: int = VIEWS * GRID[0] * GRID[1]) -> torch.Tensor:
    """``[B, S]`` bool, True for the visual tokens that ``indices`` (``[B, V*keep]`` columns of the
    ``visual``-token span starting at ``visual_start``) drops."""
    dropped = torch.zeros(indices.shape[0], length, dtype=torch.bool)
    dropped[:, visual_start:visual_start + visual] = True
    return dropped.scatter(1, indices.cpu() + visual_start, False)


@contextlib.contextmanager
def masked_from_layer(layers: Any, layer: int, dropped: torch.Tensor) -> Iterator[None]:
    """Mask the ``dropped`` ``[B, S]`` tokens' keys out of every attention of ``layers[layer:]``."""

    def hook(module: Any, args: tuple, kwargs: dict) -> tuple[tuple, dict]:
        mask = kwargs["attention_mask"]
        assert mask is not None, "the reference needs a materialized mask (give a padded batch)"
        cols = torch.zeros(mask.shape[0], mask.shape[-1], dtype=torch.bool)
        cols[:, : dropped.shape[1]] = dropped
        masked = False if mask.dtype == torch.bool else torch.finfo(mask.dtype).min
        kwargs["attention_mask"] = mask.expand(cols.shape[0], *mask.shape[1:]).masked_fill(
            cols[:, None, None, :], masked)
        return args, kwargs

    handles = [block.self_attn.register_forward_pre_hook(hook, with_kwargs=True)
               for block in layers[layer:]]
    try:
        yield
    finally:
        for handle in handles:
            handle.remove()


@contextlib.contextmanager
def eager_weights(model: Any, layer: int) -> Iterator[list[torch.Tensor]]:
    """Collect the materialized eager attention weights ``[B, H, S, S]`` of decoder layer ``layer``."""
    captured: list[torch.Tensor] = []

    def hook(module: Any, args: tuple, output: tuple) -> None:
        captured.append(output[1].detach().clone())

    handle = model.model.layers[layer].self_attn.register_forward_hook(hook)
    try:
        yield captured
    finally:
        handle.remove()
