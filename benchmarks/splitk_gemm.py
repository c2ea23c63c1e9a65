"""A split-K Triton GEMM for few-row projections: a prototype timed by ``bench_expert_gemms.py``, not used by the package.

At 50 rows (pi0.5's action chunk at B = 1) a projection ``x @ weight^T`` reads a weight matrix of 4-16 MB and
does little arithmetic, so it is as fast as it keeps every SM reading. With one output tile per program along
``N`` alone, a 1024 x 2048 weight gives 32-64 programs on a 132-SM card; splitting the reduction over ``K`` into
``split`` slices multiplies the programs, and a second launch (``torch.sum`` over the slices, float32) adds the
partial sums in a fixed order, so the result does not depend on scheduling (no atomics).

If a configuration here beats cuBLAS's pick by enough on the GPU (``gpu_session.sh OUT gemms``), it moves into
``geoscaffold_kernels/kernels/`` with its launcher apart and the whole-call graph routes the expert's Linears to it;
until then it stays a measurement.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl
from torch import Tensor

# (BLOCK_N, split) pairs the benchmark tries per shape; BLOCK_M covers the 50 rows of a B = 1 chunk in one tile
CONFIGS = ((32, 1), (32, 2), (32, 4), (64, 1), (64, 2), (64, 4), (64, 8))
BLOCK_M = 64
BLOCK_K = 64


@triton.jit
def splitk_partial_kernel(x_ptr, weight_ptr, partial_ptr, M, N, K, stride_xm, stride_wn, k_per_split,
                          BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_K: tl.constexpr):
    """One ``[BLOCK_M, BLOCK_N]`` tile of one K slice: ``partial[s, m, n] = sum_{k in slice s} x[m, k] w[n, k]``."""
    pid_n = tl.program_id(0)
    pid_s = tl.program_id(1)
    pid_m = tl.program_id(2)
    offs_m = pid_m * BLOCK_M + tl.arange(0, BLOCK_M)
    offs_n = pid_n * BLOCK_N + tl.arange(0, BLOCK_N)
    acc = tl.zeros((BLOCK_M, BLOCK_N), dtype=tl.float32)
    k_start = pid_s * k_per_split
    for k in range(k_start, k_start + k_per_split, BLOCK_K):
        offs_k = k + tl.arange(0, BLOCK_K)
        x = tl.load(x_ptr + offs_m[:, None] * stride_xm + offs_k[None, :],
                    mask=(offs_m[:, None] < M) & (offs_k[None, :] < K), other=0.0)
        w = tl.load(weight_ptr + offs_n[None, :] * stride_wn + offs_k[:, None],
                    mask=(offs_n[None, :] < N) & (offs_k[:, None] < K), other=0.0)
        acc += tl.dot(x, w)
    tl.store(partial_ptr + pid_s * M * N + offs_m[:, None] * N + offs_n[None, :], acc,
             mask=(offs_m[:, None] < M) & (offs_n[None, :] < N))


@triton.jit
def read_partial_sums_kernel(x_ptr, partial_ptr, numel, BLOCK: tl.constexpr):
    """``partial[p] = sum(x[p*BLOCK : (p+1)*BLOCK])`` in float32: every byte of ``x`` read once, one float
    written per ``BLOCK`` elements (the read floor of a weight-bound GEMM)."""
    offsets = tl.program_id(0).to(tl.int64) * BLOCK + tl.arange(0, BLOCK)
    values = tl.load(x_ptr + offsets, mask=offsets < numel, other=0.0)
    tl.store(partial_ptr + tl.program_id(0), tl.sum(values.to(tl.float32), axis=0))


def read_partial_sums(x: Tensor, partial: Tensor, block: int = 8192) -> Tensor:
    """Launch :func:`read_partial_sums_kernel` over contiguous ``x`` into ``partial``
    (``[cdiv(x.numel(), block)]`` float32, allocated once by the caller so a timed loop only reads)."""
    if not x.is_contiguous():
        raise ValueError("x must be contiguous")
    programs = triton.cdiv(x.numel(), block)
    if partial.numel() < programs or partial.dtype != torch.float32:
        raise ValueError(f"partial must be float32 with at least {programs} elements")
    read_partial_sums_kernel[(programs,)](x, partial, x.numel(), BLOCK=block, num_warps=8)
    return partial


def splitk_linear(x: Tensor, weight: Tensor, block_n: int = 64, split: int = 2) -> Tensor:
    """``x @ weight^T`` by :func:`splitk_partial_kernel` and a float32 sum over the slices.

    Args:
        x: ``[M, K]``, rows contiguous.
        weight: ``[N, K]``, rows contiguous (``nn.Linear.weight``).
        block_n: output features per program.
        split: K slices; ``K`` is cut at multiples of ``BLOCK_K``, the last slice may be shorter.

    Returns: ``[M, N]`` in ``x``'s dtype.
    """
    if x.dim() != 2 or weight.dim() != 2 or x.shape[1] != weight.shape[1]:
        raise ValueError(f"x [M, K] and weight [N, K] expected, got x {tuple(x.shape)}, weight {tuple(weight.shape)}")
    if x.stride(1) != 1 or weight.stride(1) != 1:
        raise ValueError("x and weight must have contiguous rows")
    rows, depth = x.shape
    features = weight.shape[0]
    k_per_split = triton.cdiv(triton.cdiv(depth, split), BLOCK_K) * BLOCK_K
    slices = triton.cdiv(depth, k_per_split)
    partial = torch.empty(slices, rows, features, device=x.device, dtype=torch.float32)
    grid = (triton.cdiv(features, block_n), slices, triton.cdiv(rows, BLOCK_M))
    splitk_partial_kernel[grid](x, weight, partial, rows, features, depth, x.stride(0), weight.stride(0), k_per_split,
                                BLOCK_M=BLOCK_M, BLOCK_N=block_n, BLOCK_K=BLOCK_K)
    return (partial[0] if slices == 1 else partial.sum(0)).to(x.dtype)
