"""One denoising step of the action expert over a pruned prefix cache.

lerobot's ``denoise_step`` builds one ``[B, 1, S, P + S]`` additive mask for the suffix (S action tokens,
plus the state token in pi0) over the *full* prefix, and suffix position ids from the full, unpruned valid
prefix length; it then clones the prefix cache and runs ``gemma_expert.model`` with that one mask at every
layer. With a pruned cache, layer ``l`` holds only ``P_l`` prefix entries, so each layer needs the mask's
prefix columns gathered to that layer's kept positions. This module runs the live expert's own decoder
layers, rotary embedding and final norm with those per-layer masks; position ids are lerobot's, untouched.
A column ``P`` (one past the prefix) in the kept positions is a filler of the pruned prefill: a masked key.

The clone is skipped, losslessly. lerobot's ``clone_past_key_values`` copies every layer's prefix KV twice
per step (``.clone()``, then the fresh ``DynamicCache``'s first ``torch.cat`` onto an empty tensor) only so
that the suffix's ``update`` grows a throwaway cache object rather than the shared one. The pruned denoise
step hands lerobot's clone zero-length views (:func:`empty_stand_in`: nothing to copy) and reads the shared
prefix through :class:`PrefixKV`, whose ``update`` returns ``[prefix, suffix]`` and stores nothing: the same
keys and values, bit for bit, with one concatenation per layer and step instead of three copies.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from .fused_attention import fused_implementation, stash_prefix
from .suffix_in_place import joined_keys_values
from .tensors import attn_implementation, final_norm, gather_mask, input_dtype, mask_for


class PrefixKV:
    """A prefix cache read by the suffix without a copy (what lerobot's per-step clone is for, minus the copy).

    ``update(key_states, value_states, layer_idx)`` is the one cache call an attention layer makes: it
    returns that layer's ``[B, Hkv, P_l + S, Dh]`` prefix + suffix keys and values and stores nothing, so
    the shared prefix cache is never grown or written and every denoise step reads the same one. Under
    :class:`~.fused_attention.FusedExpertAttention` it hands the prefix to the fused attention call instead and
    returns the suffix's alone (no concatenation); under :func:`~.suffix_in_place.suffix_written_in_place` the
    concatenation is built in the call's first step and later steps write their suffix into it.
    """

    def __init__(self, cache: Any) -> None:
        self.layers = cache.layers  # transformers' DynamicLayer objects: .keys / .values [B, Hkv, P_l, Dh]

    def update(self, key_states: Tensor, value_states: Tensor, layer_idx: int, *args: Any,
               **kwargs: Any) -> tuple[Tensor, Tensor]:
        layer = self.layers[layer_idx]
        if stash_prefix(layer_idx, layer.keys, layer.values):  # the fused attention reads the prefix where it is
            return key_states, value_states
        joined = joined_keys_values(layer, key_states, value_states)  # the call's kept concatenation, if recording
        if joined is not None:
            return joined
        return torch.cat([layer.keys, key_states], dim=-2), torch.cat([layer.values, value_states], dim=-2)


def empty_stand_in(cache: Any) -> tuple[tuple[Tensor, Tensor, None], ...]:
    """What lerobot's ``clone_past_key_values`` gets in place of a pruned prefix cache: per layer, zero-length
    ``[B, Hkv, 0, Dh]`` views of its keys / values (no sliding window), so the clone moves no bytes."""
    return tuple((layer.keys[..., :0, :], layer.values[..., :0, :], None) for layer in cache.layers)


def is_stand_in_clone(cache: Any, depth: int) -> bool:
    """Whether ``cache`` is lerobot's clone of :func:`empty_stand_in` (every one of ``depth`` layers empty).
    Shapes only: static under compile, no host sync."""
    layers = getattr(cache, "layers", None)
    return layers is not None and len(layers) == depth and all(layer.keys.shape[-2] == 0 for layer in layers)


def pruned_denoise(expert: Any, suffix_embeds: Tensor, attention_mask: Tensor, position_ids: Tensor,
                   cache: Any, layer_cols: list[Tensor | None], adarms_cond: Tensor | None,
                   implementation: str | None, fillers: bool = False,
                   call_masks: dict[tuple, list[Tensor]] | None = None) -> Tensor:
    """Run the action expert on the suffix against a per-layer pruned prefix cache.

    Args:
        expert: the live ``PiGemmaModel`` of the action expert (``gemma_expert.model``).
        suffix_embeds: ``[B, S, De]``.
        attention_mask: ``[B, 1, S, P + S]`` lerobot's additive mask over the full prefix + suffix.
        position_ids: ``[B, S]`` lerobot's suffix positions (from the unpruned valid prefix length).
        cache: the prefix cache, layer ``l`` with ``P_l`` entries, read through ``update`` as the attention
            layers call it: a :class:`PrefixKV` of the prefill's cache (or lerobot's clone of it).
        layer_cols: per layer, ``[B, P_l]`` prefix positions held by that layer (None: all ``P``).
        adarms_cond: ``[B, De]`` the pi0.5 time condition, or None (pi0).
        implementation: attention implementation to run under (None: the expert config's).
        fillers: whether ``layer_cols`` holds filler columns ``P`` (``PrefillResult.fillers > 0``).
        call_masks: the call's per-layer masks (:meth:`~.prefill.PrunedPrefix.step_masks`): built from the
            first step's ``attention_mask`` and read by every later step of the call, which saves each step's
            gathers and concatenations (2-3 kernels a step). lerobot's step mask is a function of the prefix's
            pad mask and of the suffix's masks, which do not depend on the step (``embed_suffix``: all valid, a
            fixed attention pattern), so every step's is the same (``tests/test_lerobot_denoise_cache.py``
            checks that lerobot still builds them so). None builds them every step.

    Returns: ``[B, S, De]`` final-norm suffix hidden states.
    """
    layers = expert.layers
    prefix_len = attention_mask.shape[-1] - suffix_embeds.shape[1]
    hidden = input_dtype(layers, suffix_embeds)
    implementation = fused_implementation() or implementation  # the fused kernel while a graph records with it
    name = implementation or expert.config._attn_implementation
    key = (name, hidden.dtype, attention_mask.dtype, tuple(attention_mask.shape))
    masks = call_masks.get(key) if call_masks is not None else None
    if masks is None:
        masks = layer_masks(mask_for(name, attention_mask, hidden), prefix_len, layer_cols, fillers)
        if call_masks is not None:
            call_masks[key] = masks
    position_embeddings = expert.rotary_emb(hidden, position_ids)
    with attn_implementation(expert.config, implementation):
        for layer, layer_mask in zip(layers, masks, strict=True):
            hidden = layer(hidden, attention_mask=layer_mask, position_ids=position_ids,
                           past_key_values=cache, use_cache=False, position_embeddings=position_embeddings,
                           adarms_cond=adarms_cond)
    return final_norm(expert.norm, hidden, adarms_cond)


def layer_masks(mask: Tensor, prefix_len: int, layer_cols: list[Tensor | None], fillers: bool) -> list[Tensor]:
    """Per layer, the step mask ``[B, 1, S, P + S]`` with its prefix columns gathered to that layer's kept
    positions ``[B, 1, S, P_l + S]`` (``mask`` itself where the layer holds all ``P``)."""
    prefix_mask, suffix_mask = mask[..., :prefix_len], mask[..., prefix_len:]
    if fillers:  # column P: masked for every suffix query
        prefix_mask = torch.nn.functional.pad(prefix_mask, (0, 1), value=torch.finfo(mask.dtype).min)
    # Layers share a handful of column sets (one below the anchor, one from it): build each mask once.
    masks: list[Tensor] = []
    for i, cols in enumerate(layer_cols):
        if i == 0 or cols is not layer_cols[i - 1]:
            built = mask if cols is None else torch.cat([gather_mask(prefix_mask, None, cols), suffix_mask], dim=-1)
        masks.append(built)
    return masks
