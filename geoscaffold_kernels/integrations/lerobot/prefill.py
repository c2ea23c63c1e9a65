"""The pruned prefill: the live backbone's own decoder layers, run full below the anchor and pruned from it.

Layout of the prefix the prefill sees (``embed_prefix``; with ``drop_padding`` the dead camera slots are
already gone): ``V`` camera slots of ``T`` visual tokens each, then ``L`` language tokens:
``[view 0 | view 1 | ... | view V-1 | text]``, length ``P = V*T + L``.

Layers ``0 .. K-1`` run on all ``P`` tokens (with ``drop_padding``: on the visual tokens and the valid text
first, padding to the plan's text length). After layer ``K-1``, :func:`anchor_selection` recomputes that
layer's text -> visual attention from its rotated text queries and cached keys
(``torch.ops.geoscaffold.text_visual_attention``, eager and SDPA alike), ``geoscaffold_kernels.select``
picks ``keep`` tokens per view, and layers ``K ..`` run on ``V*keep + L`` tokens: hidden states, both axes
of the additive mask, the position ids (kept tokens keep their original positions) and the rotary
``cos``/``sin`` are gathered, so those layers' KV-cache entries are physically shorter. That length is
rounded up to a multiple of ``PruningConfig.length_multiple`` with *fillers*: copies of the last prefix
token whose keys are masked for every query (prefix and action expert), so they change no output.
Nothing here syncs with the host.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from .config import PruningConfig
from .padding import text_columns
from .tensors import (
    attn_implementation,
    final_norm,
    gather_mask,
    gather_tokens,
    input_dtype,
    mask_for,
    valid_tokens,
)

# Resolved once by load_dependencies() outside any traced region: an import statement inside a function
# that torch.compile traces is a graph break (transformers' modules are lazy proxies dynamo refuses).
_DEPS: dict[str, Any] = {}

# The attribute of a prefix cache made by pruned_prefill that tells the denoise step how it was pruned.
PRUNED_CACHE_ATTRIBUTE = "geoscaffold_pruned_prefix"


def load_dependencies() -> None:
    """Import transformers / the selection op (lazily, so importing this package stays lerobot-free)."""
    if _DEPS:
        return
    from transformers.cache_utils import DynamicCache
    from transformers.models.gemma.modeling_gemma import apply_rotary_pos_emb

    from geoscaffold_kernels import select
    from geoscaffold_kernels.text_visual_attention import text_visual_attention

    _DEPS.update(DynamicCache=DynamicCache, apply_rotary_pos_emb=apply_rotary_pos_emb, select=select,
                 text_visual_attention=text_visual_attention)


@dataclass(frozen=True)
class PrefixLayout:
    """Python ints (never tensors) that ``embed_prefix`` tells the prefill that follows it.

    Attributes:
        views: the camera slots in the prefix, as indices of the policy's slots (all of them unless
            ``drop_padding`` left dead ones out of ``embed_prefix``).
        num_slots: the policy's camera slots.
        length: ``P``, the prefix length ``embed_prefix`` returned.
        text_len: ``L``, the language tokens' padded length (None if unknown).
        text_keep: with ``drop_padding``, the text length the prefill keeps (valid tokens first); None when it
            keeps the whole prompt (nothing to drop: the text runs as it is).
    """

    views: tuple[int, ...]
    num_slots: int
    length: int
    text_len: int | None
    text_keep: int | None = None


@dataclass(frozen=True)
class PrunedPrefix:
    """How a prefix cache was pruned, for the action expert (carried on the cache, per call).

    Attributes:
        layer_cols: per decoder layer, ``[B, P_l]`` int64 positions (in the prefix ``embed_prefix``
            returned) whose KV the layer holds, ascending; None where the layer holds all ``P``. Fillers are
            the last columns and hold ``P``, one past the prefix: a masked key.
        fillers: masked filler tokens appended from layer K on (``length_multiple`` rounding).
    """

    layer_cols: list[Tensor | None]
    fillers: int
    # (prefix pad mask, the denoise steps' masks over it): see step_masks; one entry per capture state
    _step_masks: dict[bool, tuple[Tensor, dict]] = field(default_factory=dict, compare=False, repr=False)

    def step_masks(self, prefix_pad_masks: Tensor) -> dict[tuple, list[Tensor]]:
        """Where the denoise steps over this cache and ``prefix_pad_masks`` (``[B, P]``, the tensor lerobot
        passes every step of a call) keep their per-layer masks: ``pruned_denoise``'s ``call_masks``, built by
        the first step and read by the later ones.

        Another pad-mask tensor gets a fresh one, and so does a CUDA-graph capture: masks built outside a
        capture would be read by its replays as constants, where the capture's own first step records their
        construction from each replay's inputs.
        """
        # (fake CUDA tensors on a machine without a GPU: tests/test_capture_legality.py)
        capturing = (prefix_pad_masks.is_cuda and torch.cuda.is_available()
                     and torch.cuda.is_current_stream_capturing())
        owner, masks = self._step_masks.get(capturing, (None, None))
        if owner is not prefix_pad_masks or masks is None:
            masks = {}
            self._step_masks[capturing] = (prefix_pad_masks, masks)
        return masks


@dataclass
class PrefillResult:
    """What the pruned prefill leaves behind.

    Attributes:
        hidden: ``[B, P_last, D]`` final-norm hidden states of the tokens the last layer ran on.
        cache: the ``DynamicCache`` (layer ``l`` holds ``[B, Hkv, P_l, d]``), carrying a :class:`PrunedPrefix`
            as attribute ``PRUNED_CACHE_ATTRIBUTE``.
        indices: ``[B, V*keep]`` kept visual tokens as columns ``slot*T + t`` of the policy's visual axis
            (all its camera slots, dropped ones included), per view ascending.
        attention: ``[B, Tq, num_slots*T]`` head-averaged anchor-layer text -> visual attention
            (``record=True``; dropped slots read 0), rows the text queries the prefill ran.
        query_mask: ``[B, Tq]`` valid text queries of ``attention`` (``record=True``).
        lengths: per decoder layer, the prefix length it ran on.
    """

    hidden: Tensor
    cache: Any
    indices: Tensor
    attention: Tensor | None = None
    query_mask: Tensor | None = None
    lengths: list[int] = field(default_factory=list)


def _text_queries(layer: Any, hidden: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotated queries ``[B, H, Tq, d]`` of ``layer`` for the text rows ``hidden: [B, Tq, D]``.

    The decoder layer does not expose its queries, so recompute them with its own input norm, ``q_proj``
    and transformers' rotary function (queries are per token, so only the text rows are computed).
    """
    attn = layer.self_attn
    normed = final_norm(layer.input_layernorm, hidden)
    query = attn.q_proj(normed).view(*hidden.shape[:-1], -1, attn.head_dim).transpose(1, 2)
    query, _ = _DEPS["apply_rotary_pos_emb"](query, query, cos, sin)
    return query


def anchor_selection(layer: Any, layer_input: Tensor, keys: Tensor, mask: Tensor, cos: Tensor, sin: Tensor,
                     text_valid: Tensor, *, num_views: int, config: PruningConfig) -> tuple[Tensor, Tensor]:
    """Score and select at the anchor: ``(picked [B, V*keep], attention [B, Tq, V*T] float32)``.

    ``layer`` is decoder layer K-1, ``layer_input: [B, P, D]`` its input, ``keys`` its cached keys
    ``[B, Hkv, P, d]``, ``mask: [B, 1, P, P]``; text rows are the positions after ``num_views * T``.
    ``picked`` are columns of this prefix's visual axis.
    """
    vis = num_views * config.tokens_per_view
    text = slice(vis, layer_input.shape[1])
    query = _text_queries(layer, layer_input[:, text], cos[:, text], sin[:, text])
    attn = _DEPS["text_visual_attention"](query, keys, mask[:, :, text, :], layer.self_attn.scaling, 0, vis, True)
    picked = _DEPS["select"](attn, keep=config.keep, grid=config.grid, num_views=num_views, method=config.method,
                             regions=config.regions, rho=config.rho, query_mask=text_valid,
                             generator=config.generator,
                             check_finite=False)  # softmax output is finite; the check would be a host sync
    return picked, attn


def _to_slot_columns(picked: Tensor, layout: PrefixLayout, keep: int, tokens_per_view: int) -> Tensor:
    """Columns of the prefix's visual axis -> columns of the policy's (all slots); python-int offsets only."""
    if layout.views == tuple(range(layout.num_slots)):
        return picked
    return torch.cat([picked[:, r * keep:(r + 1) * keep] + (slot - r) * tokens_per_view
                      for r, slot in enumerate(layout.views)], dim=1)


def _to_slot_attention(attn: Tensor, layout: PrefixLayout, tokens_per_view: int) -> Tensor:
    if layout.views == tuple(range(layout.num_slots)):
        return attn
    blocks = [attn.new_zeros(*attn.shape[:2], tokens_per_view)] * layout.num_slots
    for r, slot in enumerate(layout.views):
        blocks[slot] = attn[..., r * tokens_per_view:(r + 1) * tokens_per_view]
    return torch.cat(blocks, dim=-1)


def pruned_prefill(backbone: Any, inputs_embeds: Tensor, attention_mask: Tensor, position_ids: Tensor, *,
                   layout: PrefixLayout, config: PruningConfig) -> PrefillResult:
    """Prefill the prefix through ``backbone``'s own layers, pruning visual tokens at ``config.layer``.

    Args:
        backbone: the live ``PiGemmaModel`` (``paligemma.model.language_model``): its ``layers``,
            ``rotary_emb``, ``norm`` and ``config`` are used as they are.
        inputs_embeds: ``[B, P, D]`` prefix embeddings from ``embed_prefix``, ``P = V*T + L``.
        attention_mask: ``[B, 1, P, P]`` additive mask (``prepare_attention_masks_4d``).
        position_ids: ``[B, P]`` (``cumsum(pad_masks) - 1``).
        layout: what ``embed_prefix`` returned (views, text length, drop_padding's text length).
        config: the pruning settings.

    Returns: a :class:`PrefillResult` (its cache is what lerobot's denoising loop consumes).
    """
    load_dependencies()
    layers = backbone.layers
    depth, anchor = len(layers), config.layer
    batch, length, _ = inputs_embeds.shape
    tokens_per_view = config.tokens_per_view
    num_views = len(layout.views)
    vis = num_views * tokens_per_view
    if vis >= length:
        raise ValueError(f"prefix of {length} tokens cannot hold {num_views} views of {tokens_per_view} "
                         "tokens plus text")
    if layout.text_len is not None and length - vis != layout.text_len:
        raise ValueError(f"the prefix has {length - layout.text_len} visual tokens for {num_views} views, but "
                         f"the vision config's grid {config.grid[0]}x{config.grid[1]} gives {tokens_per_view} "
                         "per view")
    implementation = config.attn_implementation or backbone.config._attn_implementation
    if implementation not in ("eager", "sdpa"):
        raise ValueError(f"attn_implementation must be 'eager' or 'sdpa', got {implementation!r} "
                         "(flash attention cannot take pi0's additive prefix mask)")

    hidden = input_dtype(layers, inputs_embeds)
    mask = mask_for(implementation, attention_mask, hidden)
    valid = valid_tokens(attention_mask)
    pos = position_ids
    cos, sin = backbone.rotary_emb(hidden, pos)
    cols0: Tensor | None = None
    if layout.text_keep is not None:  # drop_padding: language padding goes before layer 0
        visual = torch.arange(vis, device=hidden.device).expand(batch, -1)
        cols0 = torch.cat([visual, vis + text_columns(valid[:, vis:], layout.text_keep)], dim=1)
        hidden, pos = gather_tokens(hidden, cols0), torch.gather(pos, 1, cols0)
        cos, sin = gather_tokens(cos, cols0), gather_tokens(sin, cols0)
        mask = gather_mask(mask, cols0, cols0)
        valid = torch.gather(valid, 1, cols0)
    run_len = hidden.shape[1]

    cache = _DEPS["DynamicCache"]()
    lengths: list[int] = []
    picked = attention = cols1 = None
    fillers = 0
    anchor_input = hidden
    with attn_implementation(backbone.config, config.attn_implementation):
        for i, layer in enumerate(layers):
            if i == anchor:
                picked, attention = anchor_selection(layers[i - 1], anchor_input, cache.layers[i - 1].keys, mask,
                                                     cos, sin, valid[:, vis:], num_views=num_views, config=config)
                text_cols = torch.arange(vis, run_len, device=picked.device).expand(batch, -1)
                cols1 = torch.cat([picked, text_cols], dim=1)  # [B, P1] ascending
                fillers = -cols1.shape[1] % config.length_multiple
                if fillers:  # copies of the last token; their keys are masked below
                    cols1 = torch.cat([cols1, cols1[:, -1:].expand(-1, fillers)], dim=1)
                hidden, pos = gather_tokens(hidden, cols1), torch.gather(pos, 1, cols1)
                cos, sin = gather_tokens(cos, cols1), gather_tokens(sin, cols1)
                mask = gather_mask(mask, cols1, cols1)
                if fillers:
                    mask[..., -fillers:] = torch.finfo(mask.dtype).min  # a fresh gather: not the caller's
                if cols0 is not None:  # back to the positions of the prefix embed_prefix returned
                    cols1 = torch.gather(cols0, 1, cols1)
                if fillers:  # for the action expert: position P is a masked key (see pruned_denoise)
                    cols1 = torch.cat([cols1[:, :-fillers], cols1.new_full((batch, fillers), length)], dim=1)
            if i == anchor - 1:
                anchor_input = hidden
            hidden = layer(hidden, attention_mask=mask, position_ids=pos, past_key_values=cache, use_cache=True,
                           position_embeddings=(cos, sin))
            lengths.append(hidden.shape[1])
    hidden = final_norm(backbone.norm, hidden)
    setattr(cache, PRUNED_CACHE_ATTRIBUTE,
            PrunedPrefix(layer_cols=[cols0] * anchor + [cols1] * (depth - anchor), fillers=fillers))
    indices = _to_slot_columns(picked, layout, config.keep, tokens_per_view)
    record = config.record
    return PrefillResult(hidden=hidden, cache=cache, indices=indices,
                         attention=_to_slot_attention(attention, layout, tokens_per_view) if record else None,
                         query_mask=valid[:, vis:] if record else None, lengths=lengths)
