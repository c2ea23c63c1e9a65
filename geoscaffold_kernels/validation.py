"""Argument checks of the public API: every bad argument gets an error that names it.

All checks here read shapes, dtypes and Python values only (no host sync), so they also run inside
``torch.compile`` graphs and during CUDA-graph capture. The one data check (non-finite attention) is
``check_finite_attention`` and is skipped where a sync is impossible.
"""

from __future__ import annotations

import torch

from .backend import BACKENDS
from .presets import METHODS, PRESETS


def _is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def check_pair(name: str, value: object) -> tuple[int, int]:
    if not (isinstance(value, (tuple, list)) and len(value) == 2 and all(_is_int(v) for v in value)):
        raise TypeError(f"{name} must be a pair of ints (rows, cols), got {value!r}")
    a, b = int(value[0]), int(value[1])
    if a < 1 or b < 1:
        raise ValueError(f"{name} must be positive, got {value!r}")
    return a, b


def check_ratio(ratio: object) -> float:
    if not isinstance(ratio, (int, float)) or isinstance(ratio, bool):
        raise TypeError(f"ratio must be a float in [0, 1), got {ratio!r}")
    if not 0.0 <= float(ratio) < 1.0:
        raise ValueError(f"ratio must be in [0, 1), got {ratio!r}")
    return float(ratio)


def check_rho(rho: object) -> float:
    if not isinstance(rho, (int, float)) or isinstance(rho, bool) or not 0.0 < float(rho) <= 1.0:
        raise ValueError(f"rho must be a float in (0, 1], got {rho!r}")
    return float(rho)


def check_method(method: object) -> str:
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    return method  # type: ignore[return-value]


def check_select_args(
    attn: object,
    *,
    keep: object,
    grid: object,
    num_views: object,
    method: object,
    regions: object,
    rho: object,
    query_mask: object,
    generator: object,
    backend: object,
) -> tuple[tuple[int, int], tuple[int, int]]:
    """Validate ``select``'s arguments; returns the normalized ``(grid, regions)``."""
    if not isinstance(attn, torch.Tensor):
        raise TypeError(f"attn must be a torch.Tensor, got {type(attn).__name__}")
    if not attn.dtype.is_floating_point:
        raise TypeError(f"attn must be a floating tensor (float32, bfloat16, float16), got {attn.dtype}")
    if attn.dim() not in (3, 4):
        raise ValueError(f"attn must be [B, H, Tq, V*T] or [B, Tq, V*T], got rank {attn.dim()} {tuple(attn.shape)}")
    if attn.shape[0] < 1 or attn.shape[-2] < 1 or (attn.dim() == 4 and attn.shape[1] < 1):
        raise ValueError(f"attn must have at least one sample, head and query, got shape {tuple(attn.shape)}")
    if not _is_int(num_views) or num_views < 1:
        raise ValueError(f"num_views must be a positive int, got {num_views!r}")
    h, w = check_pair("grid", grid)
    T = h * w
    if attn.shape[-1] != num_views * T:
        raise ValueError(
            f"grid {h}x{w} with num_views={num_views} means {num_views * T} visual tokens, "
            f"but attn's last axis has {attn.shape[-1]}"
        )
    if not _is_int(keep):
        raise TypeError(f"keep must be an int, got {keep!r}")
    if not 1 <= keep <= T:
        raise ValueError(f"keep must be in [1, {T}] (tokens per view), got {keep}")
    check_method(method)
    nr, nc = check_pair("regions", regions)
    if nr > h or nc > w:
        raise ValueError(f"regions {nr}x{nc} is larger than the grid {h}x{w}")
    check_rho(rho)
    if query_mask is not None:
        if not isinstance(query_mask, torch.Tensor):
            raise TypeError(f"query_mask must be a bool tensor [B, Tq] or None, got {type(query_mask).__name__}")
        if query_mask.dtype != torch.bool:
            raise TypeError(f"query_mask must have dtype torch.bool, got {query_mask.dtype}")
        expected = (attn.shape[0], attn.shape[-2])
        if tuple(query_mask.shape) != expected:
            raise ValueError(f"query_mask must have shape [B, Tq] = {list(expected)}, got {list(query_mask.shape)}")
        if query_mask.device != attn.device:
            raise ValueError(f"query_mask is on {query_mask.device} but attn is on {attn.device}")
    if generator is not None:
        if not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
        if PRESETS[method].random and torch.device(generator.device).type != attn.device.type:
            raise ValueError(f"generator is on {generator.device} but attn is on {attn.device}")
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")
    return (h, w), (nr, nc)


def sync_checks_allowed(x: torch.Tensor) -> bool:
    """False under ``torch.compile`` tracing and CUDA-graph capture, where a host read is impossible."""
    if torch.compiler.is_compiling():
        return False
    if x.device.type == "cuda" and torch.cuda.is_current_stream_capturing():
        return False
    return True


def check_finite_attention(attn: torch.Tensor) -> None:
    """Raise on NaN/Inf in ``attn`` (one host sync); callers skip it where syncs are impossible."""
    if not bool(torch.isfinite(attn).all()):
        raise ValueError(
            "attn contains NaN or Inf; pass check_finite=False to select anyway "
            "(non-finite entries then read as 0)"
        )
