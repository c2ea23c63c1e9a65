"""Geometry metrics of a kept set."""

from __future__ import annotations

import torch

from .validation import check_pair, check_positive_int, sync_checks_allowed

# Elements of one [rows, w, w] tile of the distance transform's second pass (int64: 32 MiB).
_TILE_ELEMENTS = 1 << 22


def coverage_radius(indices: torch.Tensor, *, grid: tuple[int, int], num_views: int = 1) -> torch.Tensor:
    """Coverage radius of kept sets (SPEC "Coverage radius"), in patch units.

    indices: [B, num_views*keep] integer, as returned by ``select``: view v's entries in ``[v*T, (v+1)*T)``
        (any order, repeats allowed). An entry outside its view raises ``ValueError`` (one host sync; where
        a host read is impossible, under ``torch.compile`` or fake tensors, such entries are ignored).
    Returns [B, num_views] float32: ``max_x min_{s in S} ||x - s||`` over every cell x of the view grid.

    Exact Euclidean distance transform in two separable passes, O(T * min(h, w)) time and O(T) memory per
    view (the all-pairs [T, keep] distance table took 6.9 GB at 256x256).
    """
    if not isinstance(indices, torch.Tensor):
        raise TypeError(f"indices must be a torch.Tensor, got {type(indices).__name__}")
    if indices.dtype.is_floating_point or indices.dtype == torch.bool or indices.is_complex():
        raise TypeError(f"indices must be an integer tensor, got {indices.dtype}")
    if indices.dim() != 2:
        raise ValueError(f"indices must be [B, num_views*keep], got rank {indices.dim()}")
    num_views = check_positive_int("num_views", num_views)
    if indices.shape[1] % num_views or indices.shape[1] == 0:
        raise ValueError(
            f"indices' second axis ({indices.shape[1]}) must be a positive multiple of num_views={num_views}"
        )
    h, w = check_pair("grid", grid)
    T = h * w
    B, V = indices.shape[0], num_views
    keep = indices.shape[1] // V
    local = indices.reshape(B, V, keep).long() - (torch.arange(V, device=indices.device) * T)[:, None]
    inside = (local >= 0) & (local < T)
    if sync_checks_allowed(indices):
        _check_inside(indices, inside, T=T, V=V, grid=(h, w))
    kept = torch.zeros(B * V, T + 1, dtype=torch.bool, device=indices.device)
    kept.scatter_(1, torch.where(inside, local, T).reshape(B * V, keep), True)  # column T: ignored entries
    kept = kept[:, :T].reshape(B * V, h, w)
    if w > h:  # the second pass costs T * (short side): run it along the short side
        kept = kept.transpose(1, 2)
    nearest = _squared_distance_to_kept(kept)  # [B*V, rows, cols]
    return nearest.reshape(B, V, -1).amax(-1).to(torch.float32).sqrt()


def _check_inside(indices: torch.Tensor, inside: torch.Tensor, *, T: int, V: int,
                  grid: tuple[int, int]) -> None:
    """inside: [B, V, keep] bool; raise naming the first entry of ``indices`` outside its view."""
    if bool(inside.all()):
        return
    b, v, j = (int(i) for i in (~inside).nonzero()[0])
    column = v * inside.shape[-1] + j
    value = int(indices[b, column])
    hint = " (indices of several views: pass num_views)" if V == 1 and value >= T else ""
    raise ValueError(
        f"indices[{b}, {column}] = {value} is outside view {v}'s columns [{v * T}, {(v + 1) * T}) "
        f"of a {grid[0]}x{grid[1]} grid with num_views={V}{hint}"
    )


def _squared_distance_to_kept(kept: torch.Tensor) -> torch.Tensor:
    """kept: [N, h, w] bool, >= 1 True per image -> [N, h, w] int64 squared distance to the nearest True.

    Pass 1, per column: the row distance g to the nearest kept cell of that column (h + w if none).
    Pass 2, per row: ``min over columns c of (x - c)^2 + g(y, c)^2``, in tiles of ``_TILE_ELEMENTS``.
    """
    N, h, w = kept.shape
    far = h + w
    rows = torch.arange(h, device=kept.device)[None, :, None]
    above = torch.where(kept, rows, -far).cummax(1).values  # last kept row at or above y
    below = torch.where(kept, rows, 2 * far).flip(1).cummin(1).values.flip(1)  # first kept row at or below
    g = torch.minimum(rows - above, below - rows).clamp(max=far)
    g2 = (g * g).reshape(N * h, w)
    cols = torch.arange(w, device=kept.device)
    dx2 = (cols[:, None] - cols[None, :]) ** 2  # [x, c]
    step = max(1, _TILE_ELEMENTS // (w * w))
    out = torch.cat([(g2[i:i + step, None, :] + dx2).amin(-1) for i in range(0, N * h, step)])
    return out.reshape(N, h, w)
