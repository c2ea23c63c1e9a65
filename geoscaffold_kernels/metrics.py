"""Geometry metrics of a kept set."""

from __future__ import annotations

import torch

from .validation import check_pair


def coverage_radius(indices: torch.Tensor, *, grid: tuple[int, int], num_views: int = 1) -> torch.Tensor:
    """Coverage radius of kept sets (SPEC "Coverage radius"), in patch units.

    indices: [B, num_views*keep] int64 as returned by ``select`` (view v's entries in ``[v*T, (v+1)*T)``).
    Returns [B, num_views] float32: ``max_x min_{s in S} ||x - s||`` over every cell x of the view grid.
    """
    if not isinstance(indices, torch.Tensor):
        raise TypeError(f"indices must be a torch.Tensor, got {type(indices).__name__}")
    if indices.dtype.is_floating_point or indices.dtype == torch.bool or indices.is_complex():
        raise TypeError(f"indices must be an integer tensor, got {indices.dtype}")
    if indices.dim() != 2:
        raise ValueError(f"indices must be [B, num_views*keep], got rank {indices.dim()}")
    if not isinstance(num_views, int) or num_views < 1:
        raise ValueError(f"num_views must be a positive int, got {num_views!r}")
    if indices.shape[1] % num_views or indices.shape[1] == 0:
        raise ValueError(f"indices' second axis ({indices.shape[1]}) must be a positive multiple of num_views={num_views}")
    h, w = check_pair("grid", grid)
    T = h * w
    B = indices.shape[0]
    keep = indices.shape[1] // num_views
    local = indices.reshape(B, num_views, keep).long() - (torch.arange(num_views, device=indices.device) * T)[:, None]
    cell = torch.arange(T, device=indices.device)
    dy = (cell // w)[:, None] - (local // w)[..., None, :]  # [B, V, T, keep]
    dx = (cell % w)[:, None] - (local % w)[..., None, :]
    nearest = (dy * dy + dx * dx).amin(-1)  # [B, V, T]
    return nearest.amax(-1).to(torch.float32).sqrt()
