"""The public selection API: ``select`` and ``keep_count``."""

from __future__ import annotations

import math

import torch

from . import ops  # registers torch.ops.geoscaffold.select
from .backend import choose_backend
from .presets import PRESETS
from .validation import check_finite_attention, check_ratio, check_select_args, is_int, sync_checks_allowed


def keep_count(tokens_per_view: int, ratio: float) -> int:
    """Tokens kept per view at pruning ratio ``ratio`` in [0, 1): ``max(1, floor(T * (1 - ratio) + 1e-9))``.

    For T = 256: 0.8 -> 51, 0.85 -> 38, 0.875 -> 32, 0.9 -> 25.
    """
    if not is_int(tokens_per_view) or tokens_per_view < 1:
        raise ValueError(f"tokens_per_view must be a positive int, got {tokens_per_view!r}")
    tokens_per_view = int(tokens_per_view)
    ratio = check_ratio(ratio)
    return max(1, math.floor(tokens_per_view * (1.0 - ratio) + 1e-9))


def select(
    attn: torch.Tensor,
    *,
    keep: int,
    grid: tuple[int, int],
    num_views: int = 1,
    method: str = "geoscaffold",
    regions: tuple[int, int] = (4, 4),
    rho: float = 0.2,
    query_mask: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    check_finite: bool = True,
    backend: str = "auto",
) -> torch.Tensor:
    """Pick ``keep`` visual tokens per view (SPEC.md).

    attn: [B, H, Tq, V*T] per-head or [B, Tq, V*T] head-averaged text-query -> visual-token attention
        (float32/bfloat16/float16/float64, any strides); view v owns columns [v*T, (v+1)*T),
        T = grid[0]*grid[1].
    keep: tokens kept per view, 1 <= keep <= T (see ``keep_count``).
    grid: (h, w) patch grid of every view, row-major.
    method: one of ``METHODS``; regions: (nr, nc) split of the grid; rho: fraction of queries kept.
    query_mask: [B, Tq] bool, True for valid text queries (default: all valid).
    generator: RNG of the random presets ("random", "stratified_random"), on attn's device.
    check_finite: raise on NaN/Inf attention, and on ``|attn| > 2**50`` (beyond it float32 sums could
        overflow; docs/spec-notes.md item 13). One host sync; skipped automatically where a host read is
        impossible (``torch.compile``, CUDA-graph capture, fake / meta tensors, ``torch.vmap``), and there
        non-finite entries read as 0.
    backend: "auto" (fused Triton kernel on CUDA, PyTorch path elsewhere), "triton" (the kernel; on CPU
        tensors needs ``TRITON_INTERPRET=1``) or "torch" (the vectorized PyTorch path).

    Returns [B, V*keep] int64: per sample, view 0's kept indices ascending, then view 1's, ... .
    """
    (h, w), (nr, nc) = check_select_args(
        attn, keep=keep, grid=grid, num_views=num_views, method=method, regions=regions, rho=rho,
        query_mask=query_mask, generator=generator, backend=backend,
    )
    keep, num_views, rho = int(keep), int(num_views), float(rho)  # numpy scalars -> the op schema's types
    backend = choose_backend(attn, method=method, grid=(h, w), regions=(nr, nc), backend=backend)
    if check_finite and sync_checks_allowed(attn):
        check_finite_attention(attn)
    random_keys = None
    if PRESETS[method].random:
        random_keys = torch.rand(
            attn.shape[0], num_views, h * w, generator=generator, device=attn.device, dtype=torch.float32
        )
    args = (attn, query_mask, random_keys, keep, h, w, num_views, method, nr, nc, rho, backend)
    if ops.dispatcher_can_be_skipped(attn, query_mask, random_keys):
        return ops._run(*args)  # eager: the op's own implementation, without the dispatcher's overhead
    return torch.ops.geoscaffold.select(*args)
