"""``torch.ops.geoscaffold.text_visual_attention``: the text -> visual block of one layer's attention.

Under SDPA or flash attention no attention matrix is ever materialized, yet the pruning scores need the
anchor layer's attention probabilities from the text queries to the visual keys. This op recomputes
exactly that block from the layer's rotated queries (text rows only) and its cached keys, with the
layer's scaling and additive mask, as a ``[Tq, S]`` score block per head: never the ``[L, L]`` matrix.

It mirrors the eager attention of transformers' Gemma (``q @ k^T`` in the input dtype, times
``scaling``, plus the additive mask, softmax in float32 over *all* keys), so under eager attention it
agrees with the materialized weights; only the visual columns of the softmax are returned.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["text_visual_attention"]

_DTYPES = (torch.float32, torch.bfloat16, torch.float16, torch.float64)


def _check(query: Tensor, key: Tensor, attention_mask: Tensor | None, scaling: float, key_start: int,
           key_len: int) -> None:
    """Shapes, dtypes and devices only (no host sync): the fake runs it too, so a compile trace raises it."""
    for name, x in (("query", query), ("key", key)):
        if x.dim() != 4:
            raise ValueError(f"{name} must be 4-D ([B, H, Tq, D] / [B, Hkv, S, D]), got {tuple(x.shape)}")
        if x.dtype not in _DTYPES:
            raise TypeError(f"{name} must be a float32, bfloat16, float16 or float64 tensor, got {x.dtype}")
    batch, heads, num_q, head_dim = query.shape
    if key.dtype != query.dtype:
        raise TypeError(f"key has dtype {key.dtype} but query has {query.dtype}: they must match")
    if key.device != query.device:
        raise ValueError(f"key is on {key.device} but query is on {query.device}")
    if key.shape[0] != batch or key.shape[3] != head_dim or key.shape[1] < 1 or heads % key.shape[1] != 0:
        raise ValueError(f"key {tuple(key.shape)} does not match query {tuple(query.shape)} "
                         "(same B and D, and H must be a multiple of Hkv)")
    if not (0 <= key_start and key_len >= 1 and key_start + key_len <= key.shape[2]):
        raise ValueError(f"key_start={key_start}, key_len={key_len} fall outside the {key.shape[2]} keys")
    if not math.isfinite(scaling):
        raise ValueError(f"scaling must be finite, got {scaling}")
    if attention_mask is not None:
        _check_mask(attention_mask, query, (batch, heads, num_q, key.shape[2]))


def _check_mask(mask: Tensor, query: Tensor, scores_shape: tuple[int, int, int, int]) -> None:
    if mask.dim() != 4:
        raise ValueError(f"attention_mask must be 4-D [B, 1 or H, Tq, S], got {tuple(mask.shape)}")
    if mask.dtype != torch.bool and mask.dtype not in _DTYPES:
        raise TypeError(f"attention_mask must be an additive float mask or a bool mask (True = attend), "
                        f"got {mask.dtype}")
    broadcasts = all(m in (1, s) for m, s in zip(mask.shape[:3], scores_shape[:3], strict=True))
    if not broadcasts or mask.shape[3] != scores_shape[3]:
        b, h, q, k = scores_shape
        raise ValueError(f"attention_mask of shape {tuple(mask.shape)} does not fit the scores "
                         f"[B, H, Tq, S] = [{b}, {h}, {q}, {k}] (each of B, H, Tq may be 1)")
    if mask.device != query.device:
        raise ValueError(f"attention_mask is on {mask.device} but query is on {query.device}")


@torch.library.custom_op("geoscaffold::text_visual_attention", mutates_args=())
def text_visual_attention(query: Tensor, key: Tensor, attention_mask: Tensor | None, scaling: float,
                          key_start: int, key_len: int, average_heads: bool) -> Tensor:
    """Attention probabilities of text queries over the key columns ``[key_start, key_start + key_len)``.

    Args:
        query: ``[B, H, Tq, D]`` rotated (RoPE-applied) queries of the text rows only.
        key: ``[B, Hkv, S, D]`` rotated keys of all S keys (a layer's KV-cache entry); ``H % Hkv == 0``
            (grouped-query attention: query head ``h`` reads key head ``h // (H // Hkv)``).
        attention_mask: ``[B, 1 or H, Tq, S]`` (B and Tq may also be 1) for the same rows, or None: an
            additive float mask (0 = attend, large negative = masked), or a bool mask with SDPA's meaning
            (True = attend; False adds the dtype's most negative value, as transformers builds its additive
            masks, so a fully masked row is uniform rather than NaN).
        scaling: the layer's softmax scale (``head_dim ** -0.5`` for Gemma).
        key_start, key_len: the visual column range of the returned block.
        average_heads: return the mean over heads (in float32) instead of every head.

    Returns:
        float32 ``[B, H, Tq, key_len]`` (or ``[B, Tq, key_len]`` with ``average_heads``): rows of the
        softmax over all S keys, restricted to the visual columns, so a row need not sum to 1.
    """
    _check(query, key, attention_mask, scaling, key_start, key_len)
    batch, heads, _, head_dim = query.shape
    kv_heads, num_k = key.shape[1], key.shape[2]
    groups = heads // kv_heads
    # Expand keys to every query head exactly as transformers' repeat_kv does, so that the products
    # (and therefore the probabilities) match eager attention bit for bit in float32.
    key = key[:, :, None].expand(batch, kv_heads, groups, num_k, head_dim).reshape(batch, heads, num_k, head_dim)
    scores = torch.matmul(query, key.transpose(2, 3)) * scaling  # [B, H, Tq, S]: Tq x S, never S x S
    if attention_mask is not None and attention_mask.dtype == torch.bool:
        scores = scores.masked_fill(~attention_mask, torch.finfo(scores.dtype).min)
    elif attention_mask is not None:
        scores = scores + attention_mask
    probs = torch.softmax(scores, dim=-1, dtype=torch.float32)[..., key_start:key_start + key_len]
    return probs.mean(dim=1) if average_heads else probs.contiguous()


@text_visual_attention.register_fake
def _(query: Tensor, key: Tensor, attention_mask: Tensor | None, scaling: float, key_start: int,
      key_len: int, average_heads: bool) -> Tensor:
    _check(query, key, attention_mask, scaling, key_start, key_len)
    batch, heads, num_q, _ = query.shape
    shape = (batch, num_q, key_len) if average_heads else (batch, heads, num_q, key_len)
    return query.new_empty(shape, dtype=torch.float32)
