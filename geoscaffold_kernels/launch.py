"""Launcher of the fused selection kernel: workspaces, grid and block sizes, the launch itself.

Imported lazily (it imports triton). ``TRITON_INTERPRET=1`` must be set before this module is first
imported for the kernel to run on CPU tensors in Triton's interpreter. The tables come ready from
``layout``, the tunable sizes from a ``launch_config.LaunchConfig``.
"""

from __future__ import annotations

import functools

import torch

from .device_cache import cached_on_device, device_copies
from .kernels.select_kernel import geoscaffold_select_kernel
from .launch_config import LaunchConfig, current_config
from .layout import kernel_table_on, query_keep_table_on
from .presets import PRESETS, Preset, Scores, Within
from .torch_path import head_scale

# Elements of the [BLOCK_M, REGION_CHUNK] region-sum tile: small on purpose (register pressure, see the kernel);
# 4096 sums 16 regions of a 16x16 grid in one tile.
REGION_TILE_ELEMENTS = 4096

# Elements of a radix-select count tile [2^bits, n]. The finishing program runs the search once per view, on
# its critical path: each pass costs ~8 instructions per tile element and thread plus a cross-warp reduction,
# so 4096 (4 bits a pass over 256 queries: 8 passes of 32 elements a thread) issues ~30% fewer instructions
# than 8192 (5 bits: 7 passes of 64), per the SASS of the pi0.5 shape.
RADIX_TILE_ELEMENTS = 4096


def kernel_switches(preset: Preset) -> dict[str, int]:
    """The kernel's constexpr switches of ``preset``: its record fields as ints (a compiled variant each)."""
    return {"SCORES": int(preset.scores), "ALLOCATION": int(preset.allocation), "WITHIN": int(preset.within),
            "SEED": int(preset.seed)}


def _arrival_counters(device: torch.device, size: int) -> torch.Tensor:
    """Zeroed int32 counters, one per (sample, view); the kernel leaves them zeroed again.

    One buffer per (device, stream, capacity), so launches on different streams never share counters. A
    workspace the kernel writes, not a derived table, hence not a ``device_copies`` table; made outside
    CUDA-graph pools like one (``device_cache.cached_on_device``). A capture on a stream that never ran the
    kernel before gets counters of its own instead, inside the graph (zeroed by a captured fill at every
    replay): PyTorch's documented recipe warms up on a side stream and then captures on
    ``torch.cuda.graph``'s own stream, which has no buffer yet and must not get a cached one made there.
    """
    stream = torch.cuda.current_stream(device).cuda_stream if device.type == "cuda" else 0
    capacity = 1 << max(max(size, 1024) - 1, 0).bit_length()

    def zeroed() -> torch.Tensor:
        return torch.zeros(capacity, dtype=torch.int32, device=device)

    return cached_on_device(("arrival_counters", stream, capacity), zeroed, device, in_capture=zeroed)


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


def _launch_shape(H: int, T: int, Tq: int, programs: int, sms: int, tile: int,
                  programs_per_sm: int) -> tuple[int, int, int, int]:
    """(BLOCK_H, BLOCK_Q, queries per chunk QC, chunks S): ~``programs_per_sm`` programs per SM, tiles of
    ~``tile`` elements."""
    block_t = _pow2(T)
    block_h = max(1, min(_pow2(H), tile // block_t))
    block_q = max(1, min(tile // (block_t * block_h), _pow2(Tq)))
    want_chunks = max(1, _cdiv(programs_per_sm * sms, programs))
    qc = max(block_q, _cdiv(_cdiv(Tq, want_chunks), block_q) * block_q)
    return block_h, block_q, qc, _cdiv(Tq, qc)


def _radix_bits(n: int) -> int:
    """Bits per radix-select pass over ``n`` keys: a [2^bits, n] count tile of at most RADIX_TILE_ELEMENTS."""
    return max(1, min(5, (RADIX_TILE_ELEMENTS // n).bit_length() - 1))


@functools.lru_cache(maxsize=512)
def _launch_plan(method: str, B: int, H: int, Tq: int, T: int, V: int, M: int, has_mask: bool, sms: int,
                 config: LaunchConfig) -> tuple[int, int, dict]:
    """(chunks S, queries per chunk QC, the kernel's constexpr keywords) for one launch.

    Cached: this arithmetic was most of the launch path's host time. Everything it reads is in the key
    (``config`` included), so the cached plan is always the plan of the configuration that launches.
    """
    reads_attn = PRESETS[method].reads_attention
    block_t, block_tq = _pow2(T), _pow2(Tq)
    tile = config.tile_for(block_t)
    block_h, block_q, qc, S = (_launch_shape(H, T, Tq, B * V, sms, tile, config.programs_per_sm) if reads_attn
                               else (1, 1, Tq, 1))
    constexprs = dict(
        **kernel_switches(PRESETS[method]), HAS_MASK=has_mask,
        BLOCK_T=block_t, BLOCK_H=block_h, BLOCK_Q=block_q, BLOCK_TQ=block_tq, BLOCK_M=max(2, _pow2(M)),
        BLOCK_SEL=max(1, min(block_tq, tile // block_t)),
        CHUNK=max(1, min(64, tile // block_t)),
        REGION_CHUNK=max(1, min(block_t, REGION_TILE_ELEMENTS // max(2, _pow2(M)))),
        RADIX_BITS_Q=_radix_bits(block_tq), RADIX_BITS_T=_radix_bits(block_t),
        UNROLL_HEADS=config.unroll_heads, num_warps=config.num_warps,
    )
    return S, qc, constexprs


@device_copies
def _dummy() -> torch.Tensor:
    """A 1-element float32 tensor passed for the workspaces a preset does not use (never read)."""
    return torch.zeros(1, dtype=torch.float32)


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
    config: LaunchConfig | None = None,
) -> torch.Tensor:
    """Run the fused kernel. attn: [B, H, Tq, V*T] or [B, Tq, V*T]; query_mask: [B, Tq] bool or None.

    out: optional preallocated [B, V*keep] int64 buffer (tests poison it to prove every slot is written).
    config: the launch configuration (default ``launch_config.current_config(device)``).
    Returns [B, V*keep] int64 (contract of ``api.select``). The configuration must be one that
    ``backend.choose_backend`` gives to the kernel (a deterministic preset within the kernel's limits).
    """
    preset = PRESETS[method]
    device = attn.device
    if attn.dim() == 3:
        B, Tq, _ = attn.shape
        H, strides = 1, (attn.stride(0), 0, attn.stride(1), attn.stride(2))
    else:
        B, H, Tq, _ = attn.shape
        strides = attn.stride()
    V = num_views
    T = grid[0] * grid[1]
    region_split = regions if preset.regional else (1, 1)
    M = region_split[0] * region_split[1]
    tables = kernel_table_on(grid, region_split, device)
    qkeep = query_keep_table_on(rho, Tq, torch.int32, device)
    S, qc, constexprs = _launch_plan(method, B, H, Tq, T, V, M, query_mask is not None,
                                     _multiprocessors(device), config or current_config(device))
    dummy = _dummy(device)
    semantic = preset.scores is Scores.SEMANTIC
    f32 = torch.float32
    nu = torch.empty(B * V * Tq, dtype=f32, device=device) if semantic else dummy
    chosen = torch.empty(B * V * Tq, dtype=torch.int32, device=device) if semantic else dummy
    rows = torch.empty(B * V * Tq * T, dtype=f32, device=device) if semantic else dummy
    all_queries = preset.scores is Scores.ALL_QUERIES
    part = torch.empty(B * V * S * T, dtype=f32, device=device) if all_queries else dummy
    regional = preset.regional
    scores = torch.empty(B * V * T, dtype=f32, device=device) if regional else dummy
    ranks_needed = regional and preset.within is Within.TOP_SCORE
    ranks = torch.empty(B * V * T, dtype=torch.int32, device=device) if ranks_needed else dummy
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
