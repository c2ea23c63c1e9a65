"""What happens at the anchor: scores from layer K-1, the kept columns, and the shortened layer inputs.

A transformers decoder (``LlamaModel``, ``Qwen2Model``, ``GemmaModel``, ...) runs
``for layer in layers: hidden = layer(hidden, attention_mask=mask, position_embeddings=(cos, sin),
position_ids=..., past_key_values=cache, ...)`` and then ``norm``. The handle (``patch.py``) shadows the
``forward`` of layers ``K-1 ..`` and of ``norm``; this module holds the computations they call:

- :func:`anchor_scores`: layer ``K-1``'s head-averaged text -> visual attention ``[B, Tq, V*T]``,
  recomputed from its rotated text queries and its keys (``text_visual_attention``: no ``S x S`` matrix,
  so eager and SDPA alike);
- :func:`kept_columns`: the ``[B, S']`` positions layers ``>= K`` run on (every non-visual token, then
  ``keep`` visual tokens per view), ascending, so causal order and original positions survive;
- :class:`ForwardState`: the per-forward gathers of the mask / rotary tables / position ids, computed
  once at layer K and reused by every later layer that receives the same tensors.

Every step reads shapes and Python values only: no host sync, static shapes (CUDA-graph capturable).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from geoscaffold_kernels.api import keep_count
from geoscaffold_kernels.text_visual_attention import text_visual_attention

from ..gather import gather_mask, gather_tokens

# A mask entry at or below this is "masked" when reading query validity off an additive mask's diagonal
# (transformers uses finfo(dtype).min, other code -inf or -1e9; fp16's min is -65504).
MASKED_BELOW = -1e4


@dataclass(frozen=True)
class PruningConfig:
    """What to prune: the visual span ``[visual_start, visual_start + V*h*w)`` and the budget."""

    visual_start: int
    num_views: int
    grid: tuple[int, int]
    layer: int = 2
    keep: int | None = None
    ratio: float | None = None
    method: str = "geoscaffold"
    regions: tuple[int, int] = (4, 4)
    rho: float = 0.2
    queries: tuple[int | None, int | None] | None = None
    record: bool = False
    generator: torch.Generator | None = None

    @property
    def tokens_per_view(self) -> int:
        return self.grid[0] * self.grid[1]

    @property
    def visual_end(self) -> int:
        return self.visual_start + self.num_views * self.tokens_per_view

    def keep_per_view(self) -> int:
        return self.keep if self.keep is not None else keep_count(self.tokens_per_view, self.ratio)

    def query_range(self, length: int) -> tuple[int, int]:
        """The text query rows ``[q0, q1)`` of a length-``length`` sequence (Python slice semantics)."""
        start, stop = self.queries if self.queries is not None else (self.visual_end, None)
        q0, q1 = _position(start, length, 0), _position(stop, length, length)
        if q1 <= q0:
            raise ValueError(f"queries={self.queries!r} selects no position of a {length}-token sequence")
        if q0 < self.visual_end and q1 > self.visual_start:
            raise ValueError(f"queries={self.queries!r} gives rows [{q0}, {q1}), which overlap the visual span "
                             f"[{self.visual_start}, {self.visual_end})")
        return q0, q1


def _position(index: int | None, length: int, default: int) -> int:
    """``index`` as a slice bound of a length-``length`` axis (``slice.indices``, which dynamo cannot trace)."""
    if index is None:
        return default
    return max(0, min(length, index + length if index < 0 else index))


def _score_mask(mask: Tensor | None, q0: int, q1: int, length: int, dtype: torch.dtype, causal: bool,
                device: torch.device) -> Tensor | None:
    """Additive ``[B or 1, 1 or H, Tq, S]`` mask of the query rows, as the layer's attention applies it.

    A boolean mask (SDPA: True = attend) becomes 0 / ``finfo.min``; no mask means the attention module's
    own rule (causal when ``is_causal``, else full), which SDPA applies without a mask tensor.
    """
    if mask is None:
        if not causal:
            return None
        future = torch.arange(length, device=device)[None, :] > torch.arange(q0, q1, device=device)[:, None]
        return torch.zeros(future.shape, dtype=dtype, device=device).masked_fill(future, torch.finfo(dtype).min)[
            None, None]
    rows = mask[:, :, q0:q1, :length]
    if rows.dtype == torch.bool:
        return torch.zeros(rows.shape, dtype=dtype, device=device).masked_fill(~rows, torch.finfo(dtype).min)
    return rows


def query_validity(mask: Tensor | None, q0: int, q1: int, batch: int) -> Tensor | None:
    """``[B, Tq]`` bool: the query rows whose own key is attended (the mask's diagonal); None if no mask.

    Padding is masked on the key axis, so a padded token's diagonal entry is masked while a valid token
    always sees itself (causal or not).
    """
    if mask is None:
        return None
    diagonal = mask[:, 0].diagonal(dim1=-2, dim2=-1)[:, q0:q1]
    valid = diagonal if diagonal.dtype == torch.bool else diagonal > MASKED_BELOW
    return valid.expand(batch, -1)


def _text_queries(layer: Any, hidden: Tensor, cos: Tensor, sin: Tensor, rotate: Any) -> Tensor:
    """Rotated queries ``[B, H, Tq, d]`` of ``layer`` for ``hidden: [B, Tq, D]`` (its own input norm,
    ``q_proj``, optional ``q_norm`` and its module's ``apply_rotary_pos_emb``; queries are per token, so
    only the query rows are computed)."""
    attn = layer.self_attn
    normed = layer.input_layernorm(hidden)
    if isinstance(normed, tuple):  # lerobot's PiGemmaRMSNorm returns (normed, gate)
        normed = normed[0]
    query = attn.q_proj(normed).view(*hidden.shape[:-1], -1, attn.head_dim)
    q_norm = getattr(attn, "q_norm", None)
    if q_norm is not None:  # Qwen3 / Gemma3 normalise per head before the rotation
        query = q_norm(query)
    query = query.transpose(1, 2)
    query, _ = rotate(query, query, cos, sin)
    return query


def anchor_scores(config: PruningConfig, layer: Any, rotate: Any, hidden: Tensor, keys: Tensor,
                  mask: Tensor | None, position_embeddings: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor | None]:
    """Layer ``K-1``'s text -> visual attention.

    Args:
        layer: the live decoder layer ``K-1``; ``rotate``: its module's ``apply_rotary_pos_emb``.
        hidden: ``[B, S, D]`` the input of layer ``K-1``.
        keys: ``[B, Hkv, S, d]`` its rotated keys (from the cache, or recorded during its forward).
        mask: the ``[B or 1, 1 or H, S, S]`` mask it received (bool or additive), or None.
        position_embeddings: its ``(cos, sin)``, each ``[B or 1, S, d]``.

    Returns: ``attn`` float32 ``[B, Tq, V*T]`` (head-averaged) and ``query_mask`` ``[B, Tq]`` or None.
    """
    batch, length = hidden.shape[:2]
    q0, q1 = config.query_range(length)
    cos, sin = position_embeddings
    query = _text_queries(layer, hidden[:, q0:q1], cos[:, q0:q1], sin[:, q0:q1], rotate)
    causal = bool(getattr(layer.self_attn, "is_causal", True))
    rows = _score_mask(mask, q0, q1, length, query.dtype, causal, query.device)
    vis = config.num_views * config.tokens_per_view
    attn = text_visual_attention(query, keys, rows, float(layer.self_attn.scaling), config.visual_start, vis, True)
    return attn, query_validity(mask, q0, q1, batch)


def kept_columns(picked: Tensor, config: PruningConfig, length: int) -> Tensor:
    """``[B, S']`` ascending positions layers ``>= K`` run on: ``[0, visual_start)``, the kept visual
    tokens (``picked``: ``[B, V*keep]`` columns of the visual axis), then ``[visual_end, length)``."""
    batch, device = picked.shape[0], picked.device
    before = torch.arange(0, config.visual_start, device=device).expand(batch, -1)
    after = torch.arange(config.visual_end, length, device=device).expand(batch, -1)
    return torch.cat([before, picked + config.visual_start, after], dim=1)


@dataclass
class ForwardState:
    """The shortened inputs of layers ``>= K`` for one forward call.

    Pruned prefill: ``rows = cols`` (``[B, S']``), hidden states / masks / rotary tables / position ids are
    gathered; ``residual`` (layer K's ``[B, S, D]`` input) is where the final norm scatters the kept rows
    back, so pruned positions carry their anchor-layer state. Decode step over a pruned cache:
    ``rows = None`` and ``cols`` are the key columns ``[B, S'_cache + q]`` of the mask (kept prefill
    positions, then every later token); nothing else changes.
    """

    cols: Tensor
    rows: Tensor | None
    run_len: int
    residual: Tensor | None = None
    _memo: dict[str, tuple[Any, Any]] = field(default_factory=dict)

    def _gathered(self, name: str, value: Any, gather: Any) -> Any:
        # Layers receive the very same mask / rotary tensors: gather once per forward, not per layer.
        seen = self._memo.get(name)
        if seen is not None and seen[0] is value:
            return seen[1]
        out = gather(value)
        self._memo[name] = (value, out)
        return out

    def layer_inputs(self, kwargs: dict[str, Any]) -> dict[str, Any]:
        """A decoder layer's keyword arguments with the mask (and, when pruning, the per-token tensors)
        gathered to the kept tokens."""
        out = dict(kwargs)
        mask = kwargs.get("attention_mask")
        if isinstance(mask, Tensor):
            out["attention_mask"] = self._gathered("mask", mask, lambda m: gather_mask(m, self.rows, self.cols))
        if self.rows is None:
            return out
        rows = self.rows
        table = kwargs.get("position_embeddings")
        if table is not None:
            out["position_embeddings"] = self._gathered(
                "rotary", table, lambda t: tuple(gather_tokens(x, rows) for x in t))
        positions = kwargs.get("position_ids")
        if isinstance(positions, Tensor) and positions.dim() == 2 and self.residual is not None \
                and positions.shape[1] == self.residual.shape[1]:
            out["position_ids"] = self._gathered("positions", positions, lambda p: gather_tokens(p, rows))
        return out

    def scatter_back(self, hidden: Tensor) -> Tensor:
        """``[B, S', D]`` kept rows -> ``[B, S, D]``: the kept rows written over layer K's input."""
        index = self.cols[..., None].expand(-1, -1, hidden.shape[-1])
        return self.residual.scatter(1, index, hidden)
