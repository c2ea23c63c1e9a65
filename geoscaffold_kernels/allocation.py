"""Vectorized budget allocation over regions (SPEC step 3), batched over samples and views.

Fixed trip counts and masks instead of data-dependent loops: no host sync, static shapes, any device.
"""

from __future__ import annotations

import torch


def _rank_descending(key: torch.Tensor) -> torch.Tensor:
    """Rank of each entry along the last axis by ``key`` descending; ties go to the lower index."""
    order = torch.sort(key, dim=-1, descending=True, stable=True).indices
    arange = torch.arange(key.shape[-1], device=key.device).expand_as(order)
    return torch.empty_like(order).scatter_(-1, order, arange)


def proportional_split(
    weights: torch.Tensor, capacity: torch.Tensor, budget: torch.Tensor, open_: torch.Tensor
) -> torch.Tensor:
    """Split an integer ``budget`` over the open regions in proportion to ``weights``.

    ``floor(w_r / sum_open(w) * budget)`` each, then one more to the regions with the largest
    fractional parts (ties: lower region index). When the open weights sum to zero (or are not
    finite) the open capacities are the weights, in exact integer arithmetic so that every
    implementation rounds the same way.

    weights: [..., M] float (finite, >= 0); capacity: [M] int64; budget: [...] int64; open_: [..., M] bool.
    Returns [..., M] int64, zero on closed regions, summing to ``budget`` where any region is open.
    """
    w = torch.where(open_, weights, torch.zeros((), dtype=weights.dtype, device=weights.device))
    total = w.sum(-1, keepdim=True)
    # an overflowed (infinite) sum would zero every share: fall back to capacities as for a zero sum
    use_weights = (total > 0) & torch.isfinite(total)
    b = budget.unsqueeze(-1)
    x = w / torch.where(use_weights, total, torch.ones_like(total)) * b.to(w.dtype)
    floor_w = torch.floor(x)
    frac_w = x - floor_w
    cap = torch.where(open_, capacity, torch.zeros_like(capacity))
    cap_total = cap.sum(-1, keepdim=True).clamp(min=1)
    floor_c = (cap * b) // cap_total
    # same denominator within a (sample, view): the remainder orders the fractional parts exactly
    frac_c = ((cap * b) % cap_total).to(w.dtype)
    base = torch.where(use_weights, floor_w.to(torch.long), floor_c)
    frac = torch.where(use_weights, frac_w, frac_c)
    frac = torch.where(open_, frac, torch.full_like(frac, -1.0))
    missing = (b - base.sum(-1, keepdim=True)).clamp(min=0)
    bonus = (_rank_descending(frac) < missing) & open_
    return base + bonus.to(torch.long)


def allocate(weights: torch.Tensor, capacity: torch.Tensor, keep: int, *, uniform: bool = False) -> torch.Tensor:
    """Tokens per region for a per-view budget ``keep`` (SPEC step 3, capacity redistribution included).

    weights: [B, V, M] float region weights (non-finite or negative entries read as 0); capacity: [M] int64.
    ``uniform=True`` allocates with ``w_r = c_r`` (stratified presets) in exact integer arithmetic.
    Returns n: [B, V, M] int64 with ``0 <= n_r <= c_r`` and ``sum_r n_r == keep``.
    """
    M = capacity.shape[0]
    w = torch.where(torch.isfinite(weights), weights, torch.zeros_like(weights)).clamp(min=0)
    if uniform:
        # zero weights route every split through the exact capacity branch
        w = torch.zeros_like(w)
    batch = w.shape[:-1]
    if keep < M:
        key = capacity.to(w.dtype).expand_as(w) if uniform else w
        return (_rank_descending(key) < keep).to(torch.long)
    all_open = torch.ones_like(w, dtype=torch.bool)
    spare = torch.full(batch, keep - M, dtype=torch.long, device=w.device)
    n = 1 + proportional_split(w, capacity, spare, all_open)
    # each round closes every clipped region, so M rounds always suffice; idle rounds change nothing
    for _ in range(M):
        excess = (n - capacity).clamp(min=0).sum(-1)
        n = torch.minimum(n, capacity)
        open_ = n < capacity
        n = n + proportional_split(w, capacity, excess, open_)
    return n
