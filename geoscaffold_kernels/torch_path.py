"""Vectorized PyTorch implementation of every preset (CPU and any other device).

No host sync, no Python loop over tokens or regions at call time (the only loop is the fixed
``M``-round capacity redistribution in ``allocation.allocate``), output shape from the arguments alone.
Arguments are assumed validated by ``geoscaffold_kernels.api``.
"""

from __future__ import annotations

import torch

from .allocation import allocate
from .layout import ViewLayout, query_keep_table_on, view_layout_on
from .presets import PRESETS, Allocation, Scores, Seed, Within


def head_scale(heads: int) -> float:
    """2^-ceil(log2 heads): heads scaled by it sum without overflow for any finite float32 input, and, a
    power of two, the scaled sum divided by ``heads * head_scale`` is the head mean bit for bit."""
    return 2.0 ** -((heads - 1).bit_length())


def head_average(attn: torch.Tensor, num_views: int) -> torch.Tensor:
    """attn: [B, H, Tq, V*T] or [B, Tq, V*T] -> A: [B, V, Tq, T] float32 (float64 stays float64).

    Non-finite entries read as 0 (SPEC change notes), so garbage input still yields valid indices. The head
    sum runs on heads scaled by ``head_scale(H)`` (a power of two), so it cannot overflow for finite input
    and, divided back, is the plain head mean bit for bit; the kernel does the same.
    """
    dtype = torch.float64 if attn.dtype == torch.float64 else torch.float32
    a = attn.to(dtype)
    if a.dim() == 4:
        scale = head_scale(a.shape[1])
        scaled = a.mul_(scale) if a is not attn else a * scale  # in place on the cast's own copy
        a = scaled.sum(1) / (a.shape[1] * scale)
    a = torch.where(torch.isfinite(a), a, torch.zeros((), dtype=dtype, device=a.device))
    B, Tq, VT = a.shape
    return a.reshape(B, Tq, num_views, VT // num_views).permute(0, 2, 1, 3)


def _finite_or_zero(x: torch.Tensor) -> torch.Tensor:
    return torch.where(torch.isfinite(x), x, torch.zeros((), dtype=x.dtype, device=x.device))


def semantic_scores(a: torch.Tensor, query_mask: torch.Tensor, rho: float) -> torch.Tensor:
    """SPEC step 1. a: [B, V, Tq, T]; query_mask: [B, Tq] bool -> s: [B, V, T].

    Per (sample, view): the ``m(n)`` valid queries of largest population variance (ties: lower query),
    then the mean of their rows. No valid query gives s = 0.
    """
    mean = a.mean(-1, keepdim=True)
    variance = ((a - mean) ** 2).mean(-1)  # [B, V, Tq]
    valid = query_mask.unsqueeze(1).expand_as(variance)
    key = torch.where(valid, variance, torch.full_like(variance, float("-inf")))
    order = torch.sort(key, dim=-1, descending=True, stable=True).indices
    rank = torch.empty_like(order).scatter_(
        -1, order, torch.arange(order.shape[-1], device=a.device).expand_as(order)
    )
    table = query_keep_table_on(rho, query_mask.shape[1], torch.long, a.device)
    m = table[query_mask.sum(-1)]  # [B]
    chosen = (rank < m[:, None, None]) & valid
    total = torch.matmul(chosen.to(a.dtype).unsqueeze(-2), a).squeeze(-2)  # [B, V, T]
    return _finite_or_zero(total / m[:, None, None].to(a.dtype))


def all_query_scores(a: torch.Tensor, query_mask: torch.Tensor) -> torch.Tensor:
    """FastV's ``s'``: mean over all valid queries. a: [B, V, Tq, T] -> [B, V, T] (0 without queries)."""
    weight = query_mask.to(a.dtype)[:, None, None, :]  # [B, 1, 1, Tq]
    total = torch.matmul(weight, a).squeeze(-2)
    n = query_mask.sum(-1).clamp(min=1).to(a.dtype)[:, None, None]
    return _finite_or_zero(total / n)


def region_weights(scores: torch.Tensor, layout: ViewLayout) -> torch.Tensor:
    """scores: [B, V, T] -> w: [B, V, M], summed in a fixed order (no atomics, deterministic)."""
    padded = torch.cat([scores, scores.new_zeros(scores.shape[:-1] + (1,))], dim=-1)
    return padded[..., layout.members].sum(-1)


def rank_within_region(key: torch.Tensor, layout: ViewLayout) -> torch.Tensor:
    """Rank of each token inside its region by ``key`` descending, ties to the lower token.

    key: [B, V, T] -> [B, V, T] int64.
    """
    by_key = torch.sort(key, dim=-1, descending=True, stable=True).indices
    by_region = torch.sort(layout.region[by_key], dim=-1, stable=True).indices
    order = by_key.gather(-1, by_region)  # tokens grouped by region, best first
    T = key.shape[-1]
    region_start = torch.cumsum(layout.capacity, 0) - layout.capacity
    position = torch.arange(T, device=key.device)
    rank_sorted = position - region_start[layout.region[order]]
    return torch.empty_like(order).scatter_(-1, order, rank_sorted)


def _linspace_hit(local: torch.Tensor, capacity: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
    """Is local index ``j`` one of ``floor(i * c / n)``, ``i < n``? All int64, broadcast together.

    The map ``i -> floor(i*c/n)`` is injective for ``n <= c``, so ``j`` is hit iff its only candidate
    ``i = ceil(j*n/c)`` maps back onto it.
    """
    i = (local * count + capacity - 1) // capacity
    return (count > 0) & (i < count) & ((i * capacity) // count.clamp(min=1) == local)


def _valid_queries(a: torch.Tensor, query_mask: torch.Tensor | None) -> torch.Tensor:
    """query_mask, or all-True [B, Tq] when absent."""
    if query_mask is not None:
        return query_mask
    return torch.ones(a.shape[0], a.shape[2], dtype=torch.bool, device=a.device)


def _compact(mask: torch.Tensor, keep: int) -> torch.Tensor:
    """mask: [B, V, T] bool with ``keep`` True per view -> their token ids ascending: [B, V, keep]."""
    T = mask.shape[-1]
    token = torch.arange(T, device=mask.device)
    key = torch.where(mask, token, token + T)
    return torch.sort(key, dim=-1).values[..., :keep]


def select_torch(
    attn: torch.Tensor,
    query_mask: torch.Tensor | None,
    random_keys: torch.Tensor | None,
    *,
    keep: int,
    grid: tuple[int, int],
    num_views: int,
    method: str,
    regions: tuple[int, int],
    rho: float,
) -> torch.Tensor:
    """The PyTorch path of ``select`` (see ``api.select`` for the contract).

    attn: [B, H, Tq, V*T] or [B, Tq, V*T]; query_mask: [B, Tq] bool or None;
    random_keys: [B, V, T] float in [0, 1) for random presets (smallest keys win), else None.
    Returns [B, V*keep] int64.
    """
    device = attn.device
    B = attn.shape[0]
    V = num_views
    T = grid[0] * grid[1]
    preset = PRESETS[method]
    # presets without allocation treat the whole view as one region holding all of keep
    layout = view_layout_on(grid, regions if preset.regional else (1, 1), device)
    scores = None
    if preset.reads_attention:
        a = head_average(attn, V)
        valid = _valid_queries(a, query_mask)
        semantic = preset.scores is Scores.SEMANTIC
        scores = semantic_scores(a, valid, rho) if semantic else all_query_scores(a, valid)
    if preset.regional:
        if preset.allocation is Allocation.SEMANTIC:
            weights = region_weights(scores, layout)
        else:  # uniform: capacities as weights
            weights = torch.zeros(B, V, layout.num_regions, device=device)
        uniform = preset.allocation is Allocation.UNIFORM
        n = allocate(weights, layout.capacity, keep, uniform=uniform)  # [B, V, M]
        budget = n[..., layout.region]  # [B, V, T] tokens allowed in each token's region
    else:
        budget = layout.capacity.new_full((), keep)
    if preset.within is Within.FPS:
        mask = (layout.center_rank if preset.seed is Seed.CENTER else layout.corner_rank) < budget
    elif preset.within is Within.TOP_SCORE:
        mask = rank_within_region(scores, layout) < budget
    elif preset.within is Within.RANDOM:
        mask = rank_within_region(-random_keys, layout) < budget  # smallest keys win
    else:  # linspace from the region's top-left cell, or from its FPS seed cell
        local = layout.local
        cap = layout.capacity[layout.region]
        if preset.seed is Seed.CENTER:
            local = (local - layout.seed_local[layout.region]) % cap
        mask = _linspace_hit(local, cap, budget)
    picked = _compact(mask.expand(B, V, T), keep)
    offset = (torch.arange(V, device=device) * T)[None, :, None]
    return (picked + offset).reshape(B, V * keep)
