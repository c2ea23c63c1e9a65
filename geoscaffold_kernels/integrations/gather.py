"""Per-sample gathers along the token axis, shared by every integration (shape-static, no host sync).

They take what a decoder layer receives: a batch axis of 1 that broadcasts (rotary tables, ``[1, 1, S, S]``
masks) as well as a full one, and boolean as well as additive masks.
"""

from __future__ import annotations

from torch import Tensor


def gather_tokens(x: Tensor, cols: Tensor) -> Tensor:
    """``x[b, cols[b]]`` along dim 1 for ``x: [B or 1, S, ...]``, ``cols: [B, S']`` -> ``[B, S', ...]``."""
    x = x.expand(cols.shape[0], *x.shape[1:])
    index = cols.reshape(*cols.shape, *([1] * (x.dim() - 2))).expand(*cols.shape, *x.shape[2:])
    return x.gather(1, index)


def gather_mask(mask: Tensor, rows: Tensor | None, cols: Tensor) -> Tensor:
    """Gather a ``[B or 1, 1 or H, Q, S]`` mask (bool or additive) to ``[B, 1 or H, Q', S']``: its query
    axis by ``rows`` ``[B, Q']`` (None: keep every row) and its key axis by ``cols`` ``[B, S']``."""
    mask = mask.expand(cols.shape[0], *mask.shape[1:])
    if rows is not None:
        mask = mask.gather(2, rows[:, None, :, None].expand(-1, mask.shape[1], -1, mask.shape[3]))
    return mask.gather(3, cols[:, None, None, :].expand(-1, mask.shape[1], mask.shape[2], -1))
