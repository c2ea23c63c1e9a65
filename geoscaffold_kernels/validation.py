"""Argument checks of the public API: every bad argument gets an error that names it.

All checks here read shapes, dtypes and Python values only (no host sync), so they also run inside
``torch.compile`` graphs and during CUDA-graph capture; ``check_op_args`` runs them for the custom op and
its fake. The one data check (non-finite or too large attention) is ``check_finite_attention`` and is
skipped where a sync is impossible (``sync_checks_allowed``).
"""

from __future__ import annotations

import math
import numbers

import torch

from .backend import BACKENDS, choose_backend
from .presets import METHODS, PRESETS

# Attention dtypes the PyTorch path and the kernel read (float64 is read in float64 by the PyTorch path).
ATTN_DTYPES = (torch.float32, torch.bfloat16, torch.float16, torch.float64)
# Largest |attn| with an exact float32 answer, and the most tokens per view it holds for: spec-notes item 13.
MAX_ABS_ATTENTION = 2.0**50
MAX_TOKENS_PER_VIEW = 2**24


def is_int(x: object) -> bool:
    """A Python or numpy integer, not a bool (``numbers.Integral`` covers ``np.int64`` & co.)."""
    return isinstance(x, numbers.Integral) and not isinstance(x, bool)


def _is_real(x: object) -> bool:
    """A Python or numpy real number (``np.float32`` included), not a bool."""
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def check_pair(name: str, value: object) -> tuple[int, int]:
    if not (isinstance(value, (tuple, list)) and len(value) == 2 and all(is_int(v) for v in value)):
        raise TypeError(f"{name} must be a pair of ints (rows, cols), got {value!r}")
    a, b = int(value[0]), int(value[1])
    if a < 1 or b < 1:
        raise ValueError(f"{name} must be positive, got {value!r}")
    return a, b


def check_ratio(ratio: object) -> float:
    if not _is_real(ratio):
        raise TypeError(f"ratio must be a float in [0, 1), got {ratio!r}")
    if not 0.0 <= float(ratio) < 1.0:
        raise ValueError(f"ratio must be in [0, 1), got {ratio!r}")
    return float(ratio)


def check_rho(rho: object) -> float:
    if not _is_real(rho):
        raise TypeError(f"rho must be a float in (0, 1], got {type(rho).__name__} {rho!r}")
    if not 0.0 < float(rho) <= 1.0:
        raise ValueError(f"rho must be a float in (0, 1], got {rho!r}")
    return float(rho)


def check_positive_int(name: str, value: object) -> int:
    if not is_int(value):
        raise TypeError(f"{name} must be a positive int, got {type(value).__name__} {value!r}")
    if value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return int(value)


def check_attn_dtype(attn: torch.Tensor) -> None:
    """float32 / bfloat16 / float16 / float64 only: float8 & co. have no arithmetic the paths could use."""
    if attn.dtype not in ATTN_DTYPES:
        raise TypeError(f"attn must be a float32, bfloat16, float16 or float64 tensor, got {attn.dtype}")


def check_tokens_per_view(h: int, w: int) -> int:
    """``T = h * w``, at most ``MAX_TOKENS_PER_VIEW`` (the bound under which float32 sums cannot overflow)."""
    T = h * w
    if T > MAX_TOKENS_PER_VIEW:
        raise ValueError(f"grid {h}x{w} has {T} tokens per view; at most {MAX_TOKENS_PER_VIEW} are supported")
    return T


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
    check_attn_dtype(attn)
    if attn.dim() not in (3, 4):
        raise ValueError(f"attn must be [B, H, Tq, V*T] or [B, Tq, V*T], got rank {attn.dim()} {tuple(attn.shape)}")
    if attn.shape[0] < 1 or attn.shape[-2] < 1 or (attn.dim() == 4 and attn.shape[1] < 1):
        raise ValueError(f"attn must have at least one sample, head and query, got shape {tuple(attn.shape)}")
    check_positive_int("num_views", num_views)
    h, w = check_pair("grid", grid)
    T = check_tokens_per_view(h, w)
    if attn.shape[-1] != num_views * T:
        raise ValueError(
            f"grid {h}x{w} with num_views={num_views} means {num_views * T} visual tokens, "
            f"but attn's last axis has {attn.shape[-1]}"
        )
    if not is_int(keep):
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


def under_dispatch_mode_or_transform() -> bool:
    """A Python dispatch mode (FakeTensorMode, ...) or a functorch transform (``torch.vmap``, ...) is active.

    Tensors seen there are fake or batched: reading their data on the host is impossible or wrong. If the
    private hooks moved in a future torch, this answers True (callers then take the conservative path).
    """
    try:
        from torch.utils._python_dispatch import _get_current_dispatch_mode

        transform = torch._C._functorch.peek_interpreter_stack()
        return _get_current_dispatch_mode() is not None or transform is not None
    except (ImportError, AttributeError):
        return True


def sync_checks_allowed(x: torch.Tensor) -> bool:
    """False wherever a host read of ``x`` is impossible: ``torch.compile`` tracing, CUDA-graph capture, fake
    and meta tensors, ``torch.vmap`` and other functorch transforms."""
    if torch.compiler.is_compiling():
        return False
    if x.device.type == "meta" or type(x) is not torch.Tensor and _is_fake(x):
        return False
    if x.device.type == "cuda" and torch.cuda.is_current_stream_capturing():
        return False
    return not under_dispatch_mode_or_transform()


def _is_fake(x: torch.Tensor) -> bool:
    try:
        from torch._subclasses.fake_tensor import is_fake

        return is_fake(x)
    except ImportError:
        return True


def check_finite_attention(attn: torch.Tensor) -> None:
    """Raise on NaN/Inf in ``attn``, or on ``|attn| > MAX_ABS_ATTENTION`` (one host sync: one reduction
    gives both answers); callers skip it where syncs are impossible."""
    largest = float(attn.detach().abs().amax())  # amax propagates NaN
    if not math.isfinite(largest):
        raise ValueError(
            "attn contains NaN or Inf; pass check_finite=False to select anyway "
            "(non-finite entries then read as 0)"
        )
    if largest > MAX_ABS_ATTENTION:
        raise ValueError(
            f"attn has entries of magnitude {largest:.4g}, above 2**50 = {MAX_ABS_ATTENTION:.4g}, where "
            "float32 sums of the selection could overflow; rescale attn (the selection is scale-invariant) "
            "or pass check_finite=False to select anyway (the indices stay valid, but need not be the "
            "exact answer)"
        )


def check_random_keys(random_keys: object, attn: torch.Tensor, method: str, num_views: int,
                      tokens: int) -> None:
    """``random_keys`` of the op: float [B, V, T] on attn's device, required by the random presets."""
    if random_keys is None:
        if PRESETS[method].random:
            raise ValueError(f"random_keys [B, V, T] are required by the random preset {method!r}")
        return
    if not isinstance(random_keys, torch.Tensor) or not random_keys.dtype.is_floating_point:
        raise TypeError(f"random_keys must be a floating tensor [B, V, T] or None, got {random_keys!r:.80}")
    expected = (attn.shape[0], num_views, tokens)
    if tuple(random_keys.shape) != expected:
        raise ValueError(
            f"random_keys must have shape [B, V, T] = {list(expected)}, got {list(random_keys.shape)}"
        )
    if random_keys.device != attn.device:
        raise ValueError(f"random_keys is on {random_keys.device} but attn is on {attn.device}")


def check_op_args(
    attn: object, query_mask: object, random_keys: object, keep: object, grid_h: object, grid_w: object,
    num_views: object, method: object, regions_h: object, regions_w: object, rho: object, backend: object,
) -> None:
    """The checks of ``select`` for ``torch.ops.geoscaffold.select``'s flat arguments (same messages).

    Shapes, dtypes and Python values only (no host sync): the op's fake runs them too, so a
    ``torch.compile`` trace raises them.
    """
    (h, w), _ = check_select_args(
        attn, keep=keep, grid=(grid_h, grid_w), num_views=num_views, method=method,
        regions=(regions_h, regions_w), rho=rho, query_mask=query_mask, generator=None, backend=backend,
    )
    if backend == "triton":  # select asks choose_backend; the op called directly must refuse the same calls
        choose_backend(attn, method=method, grid=(h, w), regions=(regions_h, regions_w), backend=backend)
    check_random_keys(random_keys, attn, method, num_views, h * w)  # type: ignore[arg-type]
