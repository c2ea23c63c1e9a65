"""Which implementation runs a ``select`` call: the one place that decides, once per call.

``api.select`` decides after validating and hands the decision ("triton" or "torch") to the op; the op
decides itself only when called directly with "auto". Importing this module does not import triton.
"""

from __future__ import annotations

import os
from typing import Literal

import torch

from .presets import KERNEL_METHODS, PRESETS

BACKENDS = ("auto", "torch", "triton")

# Limits of the fused kernel: token and region vectors live in registers of one program.
MAX_TOKENS = 1024  # grids up to 32x32
MAX_REGIONS = 64
MAX_QUERIES = 4096  # also keeps the packed 16-bit running counts of the top-m compaction exact (< 2^16)


def triton_interpreter_enabled() -> bool:
    """``TRITON_INTERPRET=1``: Triton kernels run in its CPU interpreter (how CI checks them)."""
    return os.environ.get("TRITON_INTERPRET", "0") not in ("", "0")


def kernel_supports(*, grid: tuple[int, int], regions: tuple[int, int], num_queries: int,
                    method: str) -> bool:
    """Whether the fused kernel handles this configuration (else "auto" uses the PyTorch path)."""
    M = regions[0] * regions[1] if PRESETS[method].regional else 1
    return (
        method in KERNEL_METHODS
        and grid[0] * grid[1] <= MAX_TOKENS
        and M <= MAX_REGIONS
        and num_queries <= MAX_QUERIES
    )


def choose_backend(
    attn: torch.Tensor, *, method: str, grid: tuple[int, int], regions: tuple[int, int], backend: str
) -> Literal["triton", "torch"]:
    """The implementation of one call, from validated arguments. attn: [B, H, Tq, V*T] or [B, Tq, V*T].

    "auto": the fused kernel for a deterministic preset on a CUDA tensor within the kernel's limits, else
    the PyTorch path. "triton": the kernel, or a ValueError saying why it cannot run this call. "torch":
    the PyTorch path.
    """
    if backend == "torch":
        return "torch"
    fits = kernel_supports(grid=grid, regions=regions, num_queries=attn.shape[-2], method=method)
    if backend == "auto":
        return "triton" if fits and attn.device.type == "cuda" else "torch"
    if PRESETS[method].random:
        raise ValueError(f"backend='triton' does not run the random preset {method!r}; use 'auto' or 'torch'")
    if attn.device.type != "cuda" and not triton_interpreter_enabled():
        raise ValueError(
            "backend='triton' needs CUDA tensors, or TRITON_INTERPRET=1 set before import to run the kernel "
            f"in Triton's interpreter on {attn.device.type} tensors"
        )
    if not fits:
        raise ValueError(
            f"the Triton kernel supports grids up to {MAX_TOKENS} tokens, {MAX_REGIONS} regions, "
            f"{MAX_QUERIES} queries and the presets {', '.join(KERNEL_METHODS)}; got grid={grid}, "
            f"regions={regions}, Tq={attn.shape[-2]}, method={method!r}"
        )
    return "triton"
