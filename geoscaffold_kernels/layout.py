"""Static geometry of a view: region partition and FPS order tables.

Everything here depends only on the grid shape and the region split, never on data, so it is computed
once on the CPU, cached, and copied to each device once (``device_cache``). The vectorized PyTorch path
reads ``ViewLayout``; the Triton kernel reads the same tables packed as ``kernel_table``; the oracle in
``reference/`` recomputes them its own way.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch

from .device_cache import device_copies


def band_edges(size: int, bands: int) -> list[int]:
    """Cut points ``floor(i * size / bands)`` for ``i = 0..bands`` (SPEC step 2; bands may differ in size)."""
    return [(i * size) // bands for i in range(bands + 1)]


def _fps_order(rows: int, cols: int, seed_local: int) -> list[int]:
    """Farthest point sampling order over a ``rows x cols`` block of cells, seeded at ``seed_local``.

    Squared integer distances, ties to the lower row-major index (``argmax`` returns the first maximum).
    Vectorized over cells so a 32x32 global order stays fast.
    """
    n = rows * cols
    ys = torch.arange(n) // cols
    xs = torch.arange(n) % cols
    order = [seed_local]
    nearest = (ys - ys[seed_local]) ** 2 + (xs - xs[seed_local]) ** 2
    chosen = torch.zeros(n, dtype=torch.bool)
    chosen[seed_local] = True
    for _ in range(n - 1):
        # chosen cells have distance 0; -1 keeps them out even when every open cell is at distance 0
        candidate = torch.where(chosen, torch.tensor(-1), nearest)
        pick = int(torch.argmax(candidate))
        order.append(pick)
        chosen[pick] = True
        nearest = torch.minimum(nearest, (ys - ys[pick]) ** 2 + (xs - xs[pick]) ** 2)
    return order


def center_seed(rows: int, cols: int) -> int:
    """Local row-major index of the cell nearest the block's centroid (doubled coordinates, ties lower)."""
    best, best_d = 0, None
    for i in range(rows):
        for j in range(cols):
            d = (2 * i - (rows - 1)) ** 2 + (2 * j - (cols - 1)) ** 2
            if best_d is None or d < best_d:
                best, best_d = i * cols + j, d
    return best


@functools.cache
def fps_order_table(rows: int, cols: int, seed: str = "center") -> tuple[int, ...]:
    """FPS order of a ``rows x cols`` region as local row-major indices; ``seed`` is "center" or "corner"."""
    if seed == "center":
        start = center_seed(rows, cols)
    elif seed == "corner":
        start = 0
    else:
        raise ValueError(f"seed must be 'center' or 'corner', got {seed!r}")
    return tuple(_fps_order(rows, cols, start))


@dataclass(frozen=True)
class ViewLayout:
    """Tables of one view grid split into regions. ``T = h*w`` tokens, ``M = nr*nc`` regions.

    Per token (``[T]``, int64): ``region`` (region id), ``local`` (row-major index inside its region),
    ``center_rank`` / ``corner_rank`` (position in the region's center/corner-seeded FPS order),
    ``global_rank`` (position in the whole-view center-seeded FPS order).
    Per region (``[M]``): ``capacity`` (cells), ``seed_local`` (local index of the center seed),
    ``start`` (first slot of the region in ``members``). ``members`` ``[M, Cmax]``: the region's token ids in
    row-major order, padded with ``T`` (a slot callers point at a zero).
    """

    grid: tuple[int, int]
    regions: tuple[int, int]
    region: torch.Tensor
    local: torch.Tensor
    center_rank: torch.Tensor
    corner_rank: torch.Tensor
    global_rank: torch.Tensor
    capacity: torch.Tensor
    seed_local: torch.Tensor
    members: torch.Tensor

    @property
    def tokens(self) -> int:
        return self.grid[0] * self.grid[1]

    @property
    def num_regions(self) -> int:
        return self.regions[0] * self.regions[1]

    def to(self, device: torch.device) -> ViewLayout:
        fields = {k: getattr(self, k) for k in self.__dataclass_fields__}
        for k, v in fields.items():
            if isinstance(v, torch.Tensor):
                fields[k] = v.to(device)
        return ViewLayout(**fields)


@functools.cache
def view_layout(grid: tuple[int, int], regions: tuple[int, int]) -> ViewLayout:
    """The (CPU) layout tables of a grid ``(h, w)`` split into ``(nr, nc)`` regions; cached."""
    h, w = grid
    nr, nc = regions
    row_edges, col_edges = band_edges(h, nr), band_edges(w, nc)
    T, M = h * w, nr * nc
    region = torch.empty(T, dtype=torch.long)
    local = torch.empty(T, dtype=torch.long)
    center_rank = torch.empty(T, dtype=torch.long)
    corner_rank = torch.empty(T, dtype=torch.long)
    capacity = torch.empty(M, dtype=torch.long)
    seed_local = torch.empty(M, dtype=torch.long)
    cmax = max(
        (row_edges[i + 1] - row_edges[i]) * (col_edges[j + 1] - col_edges[j]) for i in range(nr) for j in range(nc)
    )
    members = torch.full((M, cmax), T, dtype=torch.long)
    for bi in range(nr):
        for bj in range(nc):
            r = bi * nc + bj
            r0, r1, c0, c1 = row_edges[bi], row_edges[bi + 1], col_edges[bj], col_edges[bj + 1]
            rows, cols = r1 - r0, c1 - c0
            capacity[r] = rows * cols
            seed_local[r] = center_seed(rows, cols)
            tokens = torch.tensor([(r0 + i) * w + (c0 + j) for i in range(rows) for j in range(cols)])
            members[r, : rows * cols] = tokens
            region[tokens] = r
            local[tokens] = torch.arange(rows * cols)
            center_rank[tokens[list(fps_order_table(rows, cols, "center"))]] = torch.arange(rows * cols)
            corner_rank[tokens[list(fps_order_table(rows, cols, "corner"))]] = torch.arange(rows * cols)
    global_rank = torch.empty(T, dtype=torch.long)
    global_rank[list(fps_order_table(h, w, "center"))] = torch.arange(T)
    return ViewLayout(
        grid=(h, w),
        regions=(nr, nc),
        region=region,
        local=local,
        center_rank=center_rank,
        corner_rank=corner_rank,
        global_rank=global_rank,
        capacity=capacity,
        seed_local=seed_local,
        members=members,
    )


# view_layout_on(grid, regions, device): ``view_layout`` on ``device``, copied once
view_layout_on = device_copies(view_layout)

# rows of ``kernel_table``, in the order the kernel reads them
KERNEL_TABLE_ROWS = ("region", "center_rank", "corner_rank", "local", "capacity", "seed_local", "global_rank")


@device_copies
def kernel_table_on(grid: tuple[int, int], regions: tuple[int, int]) -> torch.Tensor:
    """int32 [8, T]: the layout packed for the fused kernel, per token the rows ``KERNEL_TABLE_ROWS``
    (per-region values, capacity and seed, at each token of the region), then row 7: the capacity of region
    r at entry r (r < M <= T; the rest 0). Called as ``kernel_table_on(grid, regions, device)``: a copy on
    ``device``, made once."""
    layout = view_layout(grid, regions)
    per_region_as_token = {"capacity": layout.capacity, "seed_local": layout.seed_local}
    rows = []
    for name in KERNEL_TABLE_ROWS:
        if name in per_region_as_token:
            rows.append(per_region_as_token[name][layout.region])
        else:
            rows.append(getattr(layout, name))
    region_capacity = torch.zeros_like(rows[0])
    region_capacity[: layout.capacity.numel()] = layout.capacity
    rows.append(region_capacity)
    return torch.stack(rows).to(torch.int32).contiguous()


@functools.cache
def query_keep_table(rho: float, max_queries: int, dtype: torch.dtype = torch.long) -> torch.Tensor:
    """``m(n) = max(1, floor(rho * n + 1e-9))`` for ``n = 0..max_queries``: ``[max_queries + 1]`` (int64; the
    kernel reads int32).

    Tabulated on the host in float64 so every path (torch, Triton, oracle) uses the same integer ``m``
    rather than each rounding ``rho * n`` in its own precision.
    """
    return torch.tensor([max(1, int(rho * n + 1e-9)) for n in range(max_queries + 1)], dtype=dtype)


# query_keep_table_on(rho, max_queries, dtype, device): ``query_keep_table`` on ``device``, copied once
query_keep_table_on = device_copies(query_keep_table)
