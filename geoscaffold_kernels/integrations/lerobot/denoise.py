"""One denoising step of the action expert over a pruned prefix cache.

lerobot's ``denoise_step`` builds one ``[B, 1, S, P + S]`` additive mask for the suffix (S action tokens,
plus the state token in pi0) over the *full* prefix, and suffix position ids from the full, unpruned valid
prefix length; it then clones the prefix cache and runs ``gemma_expert.model`` with that one mask at every
layer. With a pruned cache, layer ``l`` holds only ``P_l`` prefix entries, so each layer needs the mask's
prefix columns gathered to that layer's kept positions. This module runs the live expert's own decoder
layers, rotary embedding and final norm with those per-layer masks; position ids are lerobot's, untouched.
A column ``P`` (one past the prefix) in the kept positions is a filler of the pruned prefill: a masked key.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from .tensors import attn_implementation, final_norm, gather_mask, input_dtype, mask_for


def pruned_denoise(expert: Any, suffix_embeds: Tensor, attention_mask: Tensor, position_ids: Tensor,
                   cache: Any, layer_cols: list[Tensor | None], adarms_cond: Tensor | None,
                   implementation: str | None, fillers: bool = False) -> Tensor:
    """Run the action expert on the suffix against a per-layer pruned prefix cache.

    Args:
        expert: the live ``PiGemmaModel`` of the action expert (``gemma_expert.model``).
        suffix_embeds: ``[B, S, De]``.
        attention_mask: ``[B, 1, S, P + S]`` lerobot's additive mask over the full prefix + suffix.
        position_ids: ``[B, S]`` lerobot's suffix positions (from the unpruned valid prefix length).
        cache: the cache lerobot passes (its clone of the prefill cache); layer ``l`` has ``P_l`` entries.
            It is extended with the suffix KV exactly as lerobot's own call does.
        layer_cols: per layer, ``[B, P_l]`` prefix positions held by that layer (None: all ``P``).
        adarms_cond: ``[B, De]`` the pi0.5 time condition, or None (pi0).
        implementation: attention implementation to run under (None: the expert config's).
        fillers: whether ``layer_cols`` holds filler columns ``P`` (``PrefillResult.fillers > 0``).

    Returns: ``[B, S, De]`` final-norm suffix hidden states.
    """
    layers = expert.layers
    prefix_len = attention_mask.shape[-1] - suffix_embeds.shape[1]
    hidden = input_dtype(layers, suffix_embeds)
    name = implementation or expert.config._attn_implementation
    mask = mask_for(name, attention_mask, hidden)
    prefix_mask, suffix_mask = mask[..., :prefix_len], mask[..., prefix_len:]
    if fillers:  # column P: masked for every suffix query
        prefix_mask = torch.nn.functional.pad(prefix_mask, (0, 1), value=torch.finfo(mask.dtype).min)
    # Layers share a handful of column sets (one below the anchor, one from it): build each mask once.
    layer_mask, previous = mask, None
    position_embeddings = expert.rotary_emb(hidden, position_ids)
    with attn_implementation(expert.config, implementation):
        for i, layer in enumerate(layers):
            cols = layer_cols[i]
            if i == 0 or cols is not previous:
                layer_mask = mask if cols is None else torch.cat(
                    [gather_mask(prefix_mask, None, cols), suffix_mask], dim=-1)
                previous = cols
            hidden = layer(hidden, attention_mask=layer_mask, position_ids=position_ids,
                           past_key_values=cache, use_cache=False, position_embeddings=position_embeddings,
                           adarms_cond=adarms_cond)
    return final_norm(expert.norm, hidden, adarms_cond)
