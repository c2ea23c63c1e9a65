"""Shape-static tensor helpers of the pruned prefill and the pruned denoise (no host sync anywhere); the token
and mask gathers are the integrations' shared ones (``integrations/gather.py``)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import torch
from torch import Tensor

from ..gather import gather_mask, gather_tokens

__all__ = ["attn_implementation", "final_norm", "gather_mask", "gather_tokens", "input_dtype", "mask_for",
           "valid_tokens"]


def valid_tokens(mask: Tensor) -> Tensor:
    """``[B, P]`` bool pad mask of a prefix from its additive ``[B, 1, P, P]`` mask: its diagonal.

    lerobot's 2-D prefix mask is ``pad_i & pad_j & (block order)``; on the diagonal the block order always
    holds, so ``mask[b, 0, j, j] == 0`` exactly when token ``j`` is valid.
    """
    return torch.diagonal(mask[:, 0], dim1=-2, dim2=-1) == 0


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


def input_dtype(layers: Any, hidden: Tensor) -> Tensor:
    """PiGemmaModel casts its input to bfloat16 when the first layer is bfloat16; do the same."""
    if len(layers) > 0 and layers[0].self_attn.q_proj.weight.dtype == torch.bfloat16:
        return hidden.to(torch.bfloat16)
    return hidden


def mask_for(implementation: str, mask: Tensor, hidden: Tensor) -> Tensor:
    """SDPA wants a float mask of the query dtype; eager (and our fused expert attention, which computes the
    scores in float32) adds lerobot's float32 mask as it is."""
    from .fused_attention import ATTENTION_NAME

    if implementation not in ("eager", ATTENTION_NAME) and mask.dtype != hidden.dtype:
        return mask.to(hidden.dtype)
    return mask


def final_norm(norm: Any, hidden: Tensor, *args: Any) -> Tensor:
    """Apply a (Pi)Gemma RMSNorm; PiGemmaRMSNorm returns ``(normed, gate)``."""
    out = norm(hidden, *args)
    return out[0] if isinstance(out, tuple) else out
