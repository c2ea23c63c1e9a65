"""The pruned prefill: the live backbone's own decoder layers, run full below the anchor and pruned from it.

Layout of a pi0 / pi0.5 prefix (``embed_prefix``): ``V`` camera slots of ``T`` visual tokens each, then
``L`` language tokens: ``[view 0 | view 1 | ... | view V-1 | text]``, length ``P = V*T + L``.

Layers ``0 .. K-1`` run on all ``P`` tokens. After layer ``K-1`` the text -> visual attention of that layer
is recomputed from its rotated text queries and cached keys (``torch.ops.geoscaffold.text_visual_attention``,
which works under eager and SDPA alike), ``geoscaffold_kernels.select`` picks ``keep`` tokens per view,
and layers ``K ..`` run on ``V*keep + L`` tokens: hidden states, both axes of the additive mask, the
position ids (kept tokens keep their original positions) and the rotary ``cos``/``sin`` are gathered, so
those layers' KV-cache entries are physically shorter. That length is rounded up to a multiple of
``PruningConfig.length_multiple`` with *fillers*: copies of the last prefix token whose keys are masked
for every query (prefix and action expert), so they change no output. Nothing here syncs with the host except the
optional ``drop_padding`` step, and that one is skipped when the caller passes a ``DropPlan``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

# Rounding unit of the drop_padding length: bounds the number of distinct shapes (recompiles, graphs).
PAD_MULTIPLE = 32

# Default rounding unit of the length layers >= K run on (masked filler tokens make up the difference).
# bfloat16 GEMMs over the sequence axis (eager attention's scores @ values) need rows of a multiple of 8
# elements (16 bytes) for their fast kernels: on the H200, 275 kept tokens ran slower than 296.
LENGTH_MULTIPLE = 8

# Resolved once by load_dependencies() outside any traced region: an import statement inside a function
# that torch.compile traces is a graph break (transformers' modules are lazy proxies dynamo refuses).
_DEPS: dict[str, Any] = {}


def load_dependencies() -> None:
    """Import transformers / the selection op (lazily, so importing this package stays lerobot-free)."""
    if _DEPS:
        return
    from transformers.cache_utils import DynamicCache
    from transformers.models.gemma.modeling_gemma import apply_rotary_pos_emb

    from geoscaffold_kernels import keep_count, select
    from geoscaffold_kernels.text_visual_attention import text_visual_attention

    _DEPS.update(DynamicCache=DynamicCache, apply_rotary_pos_emb=apply_rotary_pos_emb, keep_count=keep_count,
                 select=select, text_visual_attention=text_visual_attention)


@dataclass(frozen=True)
class PruningConfig:
    """What to prune; ``keep`` or ``ratio`` (resolved against T at call time via ``keep_count``)."""

    layer: int = 2
    keep: int | None = None
    ratio: float | None = None
    method: str = "geoscaffold"
    regions: tuple[int, int] = (4, 4)
    rho: float = 0.2
    drop_padding: bool = False
    record: bool = False
    generator: torch.Generator | None = None
    attn_implementation: str | None = None
    length_multiple: int = LENGTH_MULTIPLE

    def keep_for(self, tokens_per_view: int) -> int:
        keep = self.keep if self.keep is not None else _DEPS["keep_count"](tokens_per_view, self.ratio)
        if not 1 <= keep <= tokens_per_view:
            raise ValueError(f"keep={keep} must lie in 1..{tokens_per_view} (the tokens of one view)")
        return keep


@dataclass
class PrefillResult:
    """What the pruned prefill leaves behind.

    Attributes:
        hidden: ``[B, P_last, D]`` final-norm hidden states of the tokens the last layer ran on.
        cache: the ``DynamicCache``; layer ``l`` holds ``[B, Hkv, P_l, d]`` keys / values.
        layer_cols: per decoder layer, ``[B, P_l]`` int64 prefix positions (in the original, unpruned
            prefix) whose KV the layer holds, ascending; None where the layer holds all ``P``. Fillers
            (see ``fillers``) are the last columns and hold ``P``, one past the prefix: a masked key.
        indices: ``[B, V_run*keep]`` kept visual tokens as columns of the original visual axis ``v*T + t``.
        attention: ``[B, Tq, V*T]`` head-averaged anchor-layer text -> visual attention (``record=True``).
        query_mask: ``[B, Tq]`` valid text queries of ``attention``.
        lengths: per decoder layer, the prefix length it ran on.
        drop_plan: the ``drop_padding`` plan used (None without ``drop_padding``).
        plan_fits: ``[]`` bool on the device when a given plan was used: whether the batch fit it.
        fillers: masked filler tokens appended from layer K on (``length_multiple`` rounding).
    """

    hidden: Tensor
    cache: Any
    layer_cols: list[Tensor | None]
    indices: Tensor
    attention: Tensor | None = None
    query_mask: Tensor | None = None
    lengths: list[int] = field(default_factory=list)
    drop_plan: DropPlan | None = None
    plan_fits: Tensor | None = None
    fillers: int = 0


@contextlib.contextmanager
def attn_implementation(config: Any, name: str | None) -> Iterator[None]:
    """Run the block with ``config._attn_implementation = name`` (None: leave it as it is)."""
    if name is None:
        yield
        return
    saved = config._attn_implementation
    config._attn_implementation = name
    try:
        yield
    finally:
        config._attn_implementation = saved


def _first_weight_dtype(layers: Any) -> torch.dtype:
    return layers[0].self_attn.q_proj.weight.dtype


def input_dtype(layers: Any, hidden: Tensor) -> Tensor:
    """PiGemmaModel casts its input to bfloat16 when the first layer is bfloat16; do the same."""
    if len(layers) > 0 and _first_weight_dtype(layers) == torch.bfloat16:
        return hidden.to(torch.bfloat16)
    return hidden


def mask_for(implementation: str, mask: Tensor, hidden: Tensor) -> Tensor:
    """SDPA wants a float mask of the query dtype; eager adds lerobot's float32 mask as it is."""
    if implementation != "eager" and mask.dtype != hidden.dtype:
        return mask.to(hidden.dtype)
    return mask


def _gather_tokens(x: Tensor, cols: Tensor) -> Tensor:
    """``x[b, cols[b]]`` along dim 1 for ``x: [B, P, ...]``, ``cols: [B, P']`` (no host sync)."""
    index = cols.reshape(*cols.shape, *([1] * (x.dim() - 2))).expand(*cols.shape, *x.shape[2:])
    return torch.gather(x, 1, index)


def gather_mask(mask: Tensor, rows: Tensor | None, cols: Tensor) -> Tensor:
    """Gather an additive ``[B, 1, Q, S]`` mask's query axis by ``rows`` ``[B, Q']`` (None: all) and its
    key axis by ``cols`` ``[B, S']``."""
    if rows is not None:
        mask = torch.gather(mask, 2, rows[:, None, :, None].expand(-1, mask.shape[1], -1, mask.shape[3]))
    return torch.gather(mask, 3, cols[:, None, None, :].expand(-1, mask.shape[1], mask.shape[2], -1))


def _norm(norm: Any, hidden: Tensor) -> Tensor:
    out = norm(hidden)
    return out[0] if isinstance(out, tuple) else out  # PiGemmaRMSNorm returns (normed, gate)


def _text_queries(layer: Any, hidden: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotated queries ``[B, H, Tq, d]`` of ``layer`` for the text rows ``hidden: [B, Tq, D]``.

    The decoder layer does not expose its queries, so recompute them with its own input norm, ``q_proj``
    and transformers' rotary function (queries are per token, so only the text rows are computed).
    """
    attn = layer.self_attn
    normed = _norm(layer.input_layernorm, hidden)
    query = attn.q_proj(normed).view(*hidden.shape[:-1], -1, attn.head_dim).transpose(1, 2)
    query, _ = _DEPS["apply_rotary_pos_emb"](query, query, cos, sin)
    return query


@dataclass(frozen=True)
class DropPlan:
    """What ``drop_padding`` keeps before layer 0: the camera slots run, and the text length kept.

    The shapes of the whole pruned prefill follow from it, so a CUDA graph captured under one plan is valid
    for every batch that fits it (see :meth:`fits` and ``PruningHandle.pin_drop_plan``).
    """

    views: tuple[int, ...]
    text_keep: int

    def fits(self, pad_masks: Tensor, num_views: int, tokens_per_view: int) -> Tensor:
        """``[]`` bool on the device, no host read: does dropping by this plan lose nothing of this batch?
        (every camera slot it drops is masked for the whole batch, every sample's valid text fits)."""
        batch = pad_masks.shape[0]
        vis = num_views * tokens_per_view
        fits = pad_masks.new_ones((), dtype=torch.bool)  # a fill, not a host-to-device copy: capturable
        dropped = [v for v in range(num_views) if v not in self.views]
        if dropped:
            view_valid = pad_masks[:, :vis].reshape(batch, num_views, tokens_per_view).any(dim=2).any(dim=0)
            fits = fits & ~torch.stack([view_valid[v] for v in dropped]).any()
        if pad_masks.shape[1] > vis:
            fits = fits & (pad_masks[:, vis:].sum(dim=1).max() <= self.text_keep)
        return fits


def drop_padding_plan(pad_masks: Tensor, num_views: int, tokens_per_view: int) -> DropPlan:
    """The plan ``drop_padding`` uses for this batch (**one host read**).

    Drops camera slots whose tokens are masked in every sample and per-sample language padding, keeping
    the longest prompt's valid tokens and padding the kept length up to a multiple of ``PAD_MULTIPLE``
    with (still masked) language tokens.
    """
    batch, length = pad_masks.shape
    vis = num_views * tokens_per_view
    text_len = length - vis
    view_valid = pad_masks[:, :vis].reshape(batch, num_views, tokens_per_view).any(dim=2).any(dim=0)
    text_valid = pad_masks[:, vis:]
    most_text = text_valid.sum(dim=1).max() if text_len > 0 else pad_masks.new_zeros((), dtype=torch.long)
    # The one host read: which views survive and how many text tokens the longest prompt has.
    flags = torch.cat([view_valid.long(), most_text.long().reshape(1)]).tolist()
    views = [v for v in range(num_views) if flags[v]] or [0]  # all-masked batch: keep one (masked) view
    run_vis = len(views) * tokens_per_view
    rounded = -(-(run_vis + max(int(flags[-1]), 1)) // PAD_MULTIPLE) * PAD_MULTIPLE
    text_keep = max(1, min(text_len, rounded - run_vis)) if text_len > 0 else 0
    return DropPlan(tuple(views), text_keep)


def drop_padding_cols(pad_masks: Tensor, plan: DropPlan, num_views: int, tokens_per_view: int) -> Tensor:
    """``[B, P0]`` prefix columns kept by ``plan``, ascending per sample (device only, no host read):
    the plan's camera slots, then each sample's valid text tokens in order, then its padding to fill
    ``plan.text_keep``."""
    batch = pad_masks.shape[0]
    vis = num_views * tokens_per_view
    device = pad_masks.device
    view_cols = torch.cat([torch.arange(v * tokens_per_view, (v + 1) * tokens_per_view, device=device)
                           for v in plan.views])
    parts = [view_cols[None, :].expand(batch, -1)]
    if plan.text_keep > 0:
        # Valid tokens first (stable, so in order), then padding to fill the rounded length.
        order = torch.argsort((~pad_masks[:, vis:]).to(torch.int8), dim=1, stable=True)[:, : plan.text_keep]
        parts.append(vis + order.sort(dim=1).values)
    return torch.cat(parts, dim=1)


def pruned_prefill(backbone: Any, inputs_embeds: Tensor, attention_mask: Tensor, position_ids: Tensor,
                   pad_masks: Tensor, *, num_views: int, grid: tuple[int, int],
                   config: PruningConfig, text_len: int | None = None,
                   drop_plan: DropPlan | None = None) -> PrefillResult:
    """Prefill the prefix through ``backbone``'s own layers, pruning visual tokens at ``config.layer``.

    Args:
        backbone: the live ``PiGemmaModel`` (``paligemma.model.language_model``): its ``layers``,
            ``rotary_emb``, ``norm`` and ``config`` are used as they are.
        inputs_embeds: ``[B, P, D]`` prefix embeddings from ``embed_prefix``, P = V*T + L.
        attention_mask: ``[B, 1, P, P]`` additive mask (``prepare_attention_masks_4d``).
        position_ids: ``[B, P]`` (``cumsum(pad_masks) - 1``).
        pad_masks: ``[B, P]`` bool, True for valid tokens.
        num_views: V; ``grid``: ``(h, w)`` of each view with ``h * w == T``.
        config: the pruning settings.
        text_len: L, if known: checked against ``P - V*h*w`` so that a grid that does not match the
            images (another resolution or patch size) fails loudly instead of pruning the wrong tokens.
        drop_plan: with ``config.drop_padding``, use this plan instead of reading one from the batch
            (no host read: capturable). The caller vouches that the batch fits it; the result's
            ``plan_fits`` says on the device whether it did.

    Returns: a :class:`PrefillResult` (its cache is what lerobot's denoising loop consumes).
    """
    load_dependencies()
    select, text_visual_attention = _DEPS["select"], _DEPS["text_visual_attention"]
    layers = backbone.layers
    depth = len(layers)
    anchor = config.layer
    if not 1 <= anchor < depth:
        raise ValueError(f"layer must lie in 1..{depth - 1} (the backbone has {depth} decoder layers), got {anchor}")
    batch, length, _ = inputs_embeds.shape
    tokens_per_view = grid[0] * grid[1]
    vis = num_views * tokens_per_view
    if vis >= length:
        raise ValueError(f"prefix of {length} tokens cannot hold {num_views} views of {tokens_per_view} "
                         "tokens plus text")
    if text_len is not None and length - vis != text_len:
        raise ValueError(f"the prefix has {length - text_len} visual tokens for {num_views} views, but the "
                         f"vision config's grid {grid[0]}x{grid[1]} gives {tokens_per_view} per view")
    keep = config.keep_for(tokens_per_view)
    implementation = config.attn_implementation or backbone.config._attn_implementation
    if implementation not in ("eager", "sdpa"):
        raise ValueError(f"attn_implementation must be 'eager' or 'sdpa', got {implementation!r} "
                         "(flash attention cannot take pi0's additive prefix mask)")

    hidden = input_dtype(layers, inputs_embeds)
    mask = mask_for(implementation, attention_mask, hidden)
    pos = position_ids
    cos, sin = backbone.rotary_emb(hidden, pos)

    cols0: Tensor | None = None
    views = list(range(num_views))
    plan_fits = None
    if config.drop_padding:
        if drop_plan is None:
            drop_plan = drop_padding_plan(pad_masks, num_views, tokens_per_view)
        else:
            plan_fits = drop_plan.fits(pad_masks, num_views, tokens_per_view)
        views = list(drop_plan.views)
        cols0 = drop_padding_cols(pad_masks, drop_plan, num_views, tokens_per_view)
        hidden, pos = _gather_tokens(hidden, cols0), torch.gather(pos, 1, cols0)
        cos, sin = _gather_tokens(cos, cols0), _gather_tokens(sin, cols0)
        mask = gather_mask(mask, cols0, cols0)
        pad_masks = torch.gather(pad_masks, 1, cols0)
    run_views = len(views)
    run_vis = run_views * tokens_per_view
    run_len = hidden.shape[1]

    cache = _DEPS["DynamicCache"]()
    layer_cols: list[Tensor | None] = []
    lengths: list[int] = []
    indices = attention = query_mask = None
    fillers = 0
    anchor_input = hidden
    with attn_implementation(backbone.config, config.attn_implementation):
        for i, layer in enumerate(layers):
            if i == anchor:
                # Scores: layer K-1's text queries against its (just cached) keys, visual columns only.
                text = slice(run_vis, run_len)
                query = _text_queries(layers[i - 1], anchor_input[:, text], cos[:, text], sin[:, text])
                keys = cache.layers[i - 1].keys
                attn = text_visual_attention(query, keys, mask[:, :, text, :], layers[i - 1].self_attn.scaling,
                                             0, run_vis, True)  # [B, Tq, V_run*T] float32
                query_mask = pad_masks[:, run_vis:]
                picked = select(attn, keep=keep, grid=grid, num_views=run_views, method=config.method,
                                regions=config.regions, rho=config.rho, query_mask=query_mask,
                                generator=config.generator,
                                # softmax output is finite; the check would cost a host sync per call
                                check_finite=False)  # [B, V_run*keep], columns of the run's axis
                text_cols = torch.arange(run_vis, run_len, device=picked.device).expand(batch, -1)
                cols1 = torch.cat([picked, text_cols], dim=1)  # [B, P1] ascending
                fillers = -cols1.shape[1] % config.length_multiple
                if fillers:  # copies of the last token; their keys are masked below
                    cols1 = torch.cat([cols1, cols1[:, -1:].expand(-1, fillers)], dim=1)
                hidden, pos = _gather_tokens(hidden, cols1), torch.gather(pos, 1, cols1)
                cos, sin = _gather_tokens(cos, cols1), _gather_tokens(sin, cols1)
                mask = gather_mask(mask, cols1, cols1)
                if fillers:
                    mask[..., -fillers:] = torch.finfo(mask.dtype).min  # a fresh gather: not the caller's
                if cols0 is not None:  # back to the original prefix's positions
                    cols1 = torch.gather(cols0, 1, cols1)
                    picked = cols1[:, : run_views * keep]
                if fillers:  # for the action expert: position P is a masked key (see pruned_denoise)
                    cols1 = torch.cat([cols1[:, :-fillers], cols1.new_full((batch, fillers), length)], dim=1)
                indices = picked
                if config.record:
                    attention = attn
                    if cols0 is not None and run_views != num_views:  # dropped views attended nothing
                        full = attn.new_zeros(batch, attn.shape[1], vis)
                        attention = full.index_copy(2, cols0[0, :run_vis], attn)
                layer_cols = [cols0] * anchor
            if i == anchor - 1:
                anchor_input = hidden
            hidden = layer(hidden, attention_mask=mask, position_ids=pos, past_key_values=cache, use_cache=True,
                           position_embeddings=(cos, sin))
            lengths.append(hidden.shape[1])
        layer_cols += [cols1] * (depth - anchor)
    hidden = _norm(backbone.norm, hidden)
    return PrefillResult(hidden=hidden, cache=cache, layer_cols=layer_cols, indices=indices,
                         attention=attention, query_mask=query_mask if config.record else None,
                         lengths=lengths, drop_plan=drop_plan, plan_fits=plan_fits, fillers=fillers)
