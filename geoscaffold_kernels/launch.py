"""Launcher of the fused selection kernel: tables, workspaces, grid and block sizes.

Imported lazily (it imports triton). ``TRITON_INTERPRET=1`` must be set before this module is first
imported for the kernel to run on CPU tensors in Triton's interpreter.
"""

from __future__ import annotations

import functools
import os

import torch

from .kernels.select_kernel import geoscaffold_select_kernel
from .layout import query_keep_table, view_layout
from .presets import KERNEL_METHODS, METHODS, REGION_METHODS, SEMANTIC_ALLOCATION, method_id
from .torch_path import head_scale

# Kernel limits: token and region vectors live in registers of one program.
MAX_TOKENS = 1024  # grids up to 32x32
MAX_REGIONS = 64
MAX_QUERIES = 4096  # also keeps the packed 16-bit running counts of the top-m compaction exact (< 2^16)

# Tuning knobs, read at every launch (benchmarks/tune_kernel.py sweeps them); each has an environment
# override for experiments. The defaults are the sweep's winner on an H100 (2026-12-15,
# benchmarks/results/raw/2026-12-15_h100/tune_first_run.json: geometric mean over the pi0.5 shapes 45.2 us
# vs 50.0 for the earlier 4 warps / 4 programs per SM / 3-D head tile; B = 1 graph replay 11.6 vs 14.5 us).
# GEOSCAFFOLD_NUM_WARPS: warps per program (default 8).
NUM_WARPS = int(os.environ.get("GEOSCAFFOLD_NUM_WARPS", "8"))
# GEOSCAFFOLD_TILE_ELEMENTS: elements per [BLOCK_Q, BLOCK_H, BLOCK_T] attention load and per phase-2 work
# tile (default 8192: enough bytes in flight per program without register spills).
TILE_ELEMENTS = int(os.environ.get("GEOSCAFFOLD_TILE_ELEMENTS", "8192"))
# GEOSCAFFOLD_LARGE_GRID_TILE_ELEMENTS: the same for grids of more than 256 tokens (default 16384: at 24x24,
# B = 64 the H100 sweep took 198 us with it against 252 us with 8192, which stays best at 16x16).
LARGE_GRID_TILE_ELEMENTS = int(os.environ.get("GEOSCAFFOLD_LARGE_GRID_TILE_ELEMENTS", "16384"))
# GEOSCAFFOLD_PROGRAMS_PER_SM: phase-1 programs aimed at per SM when splitting each view's queries into
# chunks (default 2).
PROGRAMS_PER_SM = int(os.environ.get("GEOSCAFFOLD_PROGRAMS_PER_SM", "2"))
# GEOSCAFFOLD_UNROLL_HEADS: 1 sums the heads of phase 1 as unrolled 2-D loads, 0 as one 3-D tile (default 1).
UNROLL_HEADS = os.environ.get("GEOSCAFFOLD_UNROLL_HEADS", "1") == "1"
# Elements of the [BLOCK_M, REGION_CHUNK] region-sum tile: small on purpose (register pressure, see the kernel);
# 4096 sums 16 regions of a 16x16 grid in one tile.
REGION_TILE_ELEMENTS = 4096

# Elements of a radix-select count tile [2^bits, n]. The finishing program runs the search once per view, on
# its critical path: each pass costs ~8 instructions per tile element and thread plus a cross-warp reduction,
# so 4096 (4 bits a pass over 256 queries: 8 passes of 32 elements a thread) issues ~30% fewer instructions
# than 8192 (5 bits: 7 passes of 64), per the SASS of the pi0.5 shape.
RADIX_TILE_ELEMENTS = 4096

_TABLE_ROWS = ("region", "center_rank", "corner_rank", "local", "capacity", "seed_local", "global_rank")


def kernel_supports(*, grid: tuple[int, int], regions: tuple[int, int], num_queries: int, method: str) -> bool:
    """Whether the fused kernel handles this configuration (else "auto" uses the PyTorch path)."""
    M = regions[0] * regions[1] if method in REGION_METHODS else 1
    return (
        method in KERNEL_METHODS
        and grid[0] * grid[1] <= MAX_TOKENS
        and M <= MAX_REGIONS
        and num_queries <= MAX_QUERIES
    )


@functools.cache
def _tables_cpu(grid: tuple[int, int], regions: tuple[int, int]) -> torch.Tensor:
    """int32 [8, T] layout tables in the order the kernel reads them: the per-token rows ``_TABLE_ROWS``,
    then each region's capacity in the first M entries of row 7 (M <= T; the rest 0)."""
    layout = view_layout(grid, regions)
    per_region_as_token = {"capacity": layout.capacity, "seed_local": layout.seed_local}
    rows = []
    for name in _TABLE_ROWS:
        if name in per_region_as_token:
            rows.append(per_region_as_token[name][layout.region])
        else:
            rows.append(getattr(layout, name))
    region_capacity = torch.zeros_like(rows[0])
    region_capacity[: layout.capacity.numel()] = layout.capacity
    rows.append(region_capacity)
    return torch.stack(rows).to(torch.int32).contiguous()


_device_cache: dict[tuple, torch.Tensor] = {}


def _on_device(key: tuple, make, device: torch.device) -> torch.Tensor:
    """Copy a host table to ``device`` once (warm up before CUDA-graph capture: no copies during it)."""
    full_key = key + (device,)
    cached = _device_cache.get(full_key)
    if cached is None:
        cached = make().to(device)
        _device_cache[full_key] = cached
    return cached


_counters: dict[tuple[torch.device, int], torch.Tensor] = {}


def _arrival_counters(device: torch.device, size: int) -> torch.Tensor:
    """Zeroed int32 counters, one per (sample, view); the kernel leaves them zeroed again.

    One buffer per (device, stream), so launches on different streams never share counters. Grown
    (and zeroed) outside the hot path; size it by warming up before CUDA-graph capture.
    """
    stream = torch.cuda.current_stream(device).cuda_stream if device.type == "cuda" else 0
    key = (device, stream)
    buf = _counters.get(key)
    if buf is None or buf.numel() < size:
        buf = torch.zeros(max(size, 1024), dtype=torch.int32, device=device)
        _counters[key] = buf
    return buf


@functools.cache
def _multiprocessors(device: torch.device) -> int:
    if device.type == "cuda":
        return torch.cuda.get_device_properties(device).multi_processor_count
    return 8  # interpreter: still split queries over a few programs so CI exercises the arrival logic


def _pow2(n: int) -> int:
    """Next power of two >= n (plain Python: triton.next_power_of_2 is a constexpr function, ~4 us a call)."""
    return 1 << max(n - 1, 0).bit_length()


def _cdiv(a: int, b: int) -> int:
    return -(-a // b)


def _tile_elements(block_t: int, knobs: tuple[int, int, int, bool, int]) -> int:
    """Work-tile size for a grid padded to ``block_t`` tokens: ``TILE_ELEMENTS`` up to 256 tokens, else
    ``LARGE_GRID_TILE_ELEMENTS``."""
    return knobs[1] if block_t <= 256 else knobs[4]


def _launch_shape(H: int, T: int, Tq: int, programs: int, sms: int, tile: int) -> tuple[int, int, int, int]:
    """(BLOCK_H, BLOCK_Q, queries per chunk QC, chunks S): ~PROGRAMS_PER_SM programs per SM, tiles of
    ~``tile`` elements."""
    block_t = _pow2(T)
    block_h = max(1, min(_pow2(H), tile // block_t))
    block_q = max(1, min(tile // (block_t * block_h), _pow2(Tq)))
    want_chunks = max(1, _cdiv(PROGRAMS_PER_SM * sms, programs))
    qc = max(block_q, _cdiv(_cdiv(Tq, want_chunks), block_q) * block_q)
    return block_h, block_q, qc, _cdiv(Tq, qc)


def _radix_bits(n: int) -> int:
    """Bits per radix-select pass over ``n`` keys: a [2^bits, n] count tile of at most RADIX_TILE_ELEMENTS."""
    return max(1, min(5, (RADIX_TILE_ELEMENTS // n).bit_length() - 1))


@functools.lru_cache(maxsize=512)
def _launch_plan(method: str, B: int, H: int, Tq: int, T: int, V: int, M: int, has_mask: bool, sms: int,
                 knobs: tuple[int, int, int, bool, int]) -> tuple[int, int, dict]:
    """(chunks S, queries per chunk QC, the kernel's constexpr keywords) for one configuration.

    Cached: this arithmetic was most of the launch path's host time. ``knobs`` (NUM_WARPS, TILE_ELEMENTS,
    PROGRAMS_PER_SM, UNROLL_HEADS, LARGE_GRID_TILE_ELEMENTS) is part of the key, so changing a knob takes
    effect at the next launch.
    """
    reads_attn = method in SEMANTIC_ALLOCATION or method == "fastv"
    block_t, block_tq = _pow2(T), _pow2(Tq)
    tile = _tile_elements(block_t, knobs)
    block_h, block_q, qc, S = _launch_shape(H, T, Tq, B * V, sms, tile) if reads_attn else (1, 1, Tq, 1)
    constexprs = dict(
        METHOD=method_id(method), HAS_MASK=has_mask,
        BLOCK_T=block_t, BLOCK_H=block_h, BLOCK_Q=block_q, BLOCK_TQ=block_tq, BLOCK_M=max(2, _pow2(M)),
        BLOCK_SEL=max(1, min(block_tq, tile // block_t)),
        CHUNK=max(1, min(64, tile // block_t)),
        REGION_CHUNK=max(1, min(block_t, REGION_TILE_ELEMENTS // max(2, _pow2(M)))),
        RADIX_BITS_Q=_radix_bits(block_tq), RADIX_BITS_T=_radix_bits(block_t), UNROLL_HEADS=knobs[3],
        num_warps=knobs[0],
    )
    return S, qc, constexprs


_dummies: dict[torch.device, torch.Tensor] = {}


def _dummy(device: torch.device) -> torch.Tensor:
    """A 1-element float32 tensor passed for the workspaces a preset does not use (never read)."""
    buf = _dummies.get(device)
    if buf is None:
        buf = _dummies[device] = torch.empty(1, dtype=torch.float32, device=device)
    return buf


def select_triton(
    attn: torch.Tensor,
    query_mask: torch.Tensor | None,
    *,
    keep: int,
    grid: tuple[int, int],
    num_views: int,
    method: str,
    regions: tuple[int, int],
    rho: float,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """Run the fused kernel. attn: [B, H, Tq, V*T] or [B, Tq, V*T]; query_mask: [B, Tq] bool or None.

    out: optional preallocated [B, V*keep] int64 buffer (tests poison it to prove every slot is written).
    Returns [B, V*keep] int64 (contract of ``api.select``).
    """
    if not kernel_supports(grid=grid, regions=regions, num_queries=attn.shape[-2], method=method):
        raise ValueError(
            f"the Triton kernel supports grids up to {MAX_TOKENS} tokens, {MAX_REGIONS} regions, "
            f"{MAX_QUERIES} queries and the presets {', '.join(KERNEL_METHODS)}; got grid={grid}, "
            f"regions={regions}, Tq={attn.shape[-2]}, method={method!r}"
        )
    assert METHODS[0] == "geoscaffold" and method_id("region_fps_corner") == 9  # ids mirrored in the kernel
    device = attn.device
    if attn.dim() == 3:
        B, Tq, _ = attn.shape
        H, strides = 1, (attn.stride(0), 0, attn.stride(1), attn.stride(2))
    else:
        B, H, Tq, _ = attn.shape
        strides = attn.stride()
    V = num_views
    T = grid[0] * grid[1]
    region_split = regions if method in REGION_METHODS else (1, 1)
    M = region_split[0] * region_split[1]
    tables = _on_device(("tables", grid, region_split), lambda: _tables_cpu(grid, region_split), device)
    qkeep = _on_device(("qkeep", rho, Tq), lambda: query_keep_table(rho, Tq).to(torch.int32), device)
    S, qc, constexprs = _launch_plan(method, B, H, Tq, T, V, M, query_mask is not None, _multiprocessors(device),
                                     (NUM_WARPS, TILE_ELEMENTS, PROGRAMS_PER_SM, UNROLL_HEADS,
                                      LARGE_GRID_TILE_ELEMENTS))
    dummy = _dummy(device)
    semantic = method in SEMANTIC_ALLOCATION
    f32 = torch.float32
    nu = torch.empty(B * V * Tq, dtype=f32, device=device) if semantic else dummy
    chosen = torch.empty(B * V * Tq, dtype=torch.int32, device=device) if semantic else dummy
    rows = torch.empty(B * V * Tq * T, dtype=f32, device=device) if semantic else dummy
    part = torch.empty(B * V * S * T, dtype=f32, device=device) if method == "fastv" else dummy
    regional = method in REGION_METHODS
    scores = torch.empty(B * V * T, dtype=f32, device=device) if regional else dummy
    ranks = torch.empty(B * V * T, dtype=torch.int32, device=device) if method == "region_semantic" else dummy
    budgets = torch.empty(B * V * M, dtype=torch.int32, device=device) if regional else dummy
    counters = _arrival_counters(device, B * V)
    if out is None:
        out = torch.empty(B, V * keep, dtype=torch.long, device=device)
    if query_mask is not None:
        mask = query_mask.view(torch.uint8)
        mask_strides = mask.stride()
    else:
        mask, mask_strides = dummy, (0, 0)
    geoscaffold_select_kernel[(B * V, S)](
        attn, *strides, mask, *mask_strides,
        tables, qkeep, nu, chosen, rows, part, scores, ranks, budgets, counters, out,
        H, Tq, T, V, keep, M, S, qc, head_scale(H),
        **constexprs,
    )
    return out
