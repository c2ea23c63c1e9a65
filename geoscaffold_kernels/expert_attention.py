"""Attention of pi0.5's action expert over ``[prefix cache, suffix]`` keys: argument checks, launch, reference.

``expert_attention`` computes transformers' ``eager_attention_forward`` (Gemma) over the keys and values
``cat([prefix, suffix], dim=-2)`` without building the concatenation: the Triton kernels of
``kernels/expert_attention_kernel.py`` on CUDA (or on CPU under ``TRITON_INTERPRET=1``), the PyTorch
``expert_attention_reference`` elsewhere. Importing this module does not import triton.
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor

from .backend import triton_interpreter_enabled

FLOAT_DTYPES = (torch.float32, torch.bfloat16, torch.float16)
DEFAULT_BLOCK_M = 64
DEFAULT_BLOCK_N = 32
# elements of the combine kernel's [BLOCK_R, HEAD_DIM] float32 tile
COMBINE_TILE_ELEMENTS = 4096


def expert_attention_reference(query: Tensor, prefix_key: Tensor, prefix_value: Tensor, key: Tensor, value: Tensor,
                               mask: Tensor | None, scaling: float) -> Tensor:
    """Plain PyTorch attention over the concatenated keys: the oracle of the kernels and their CPU path.

    Args:
        query: [B, H, S, D].
        prefix_key, prefix_value: [B, Hkv, P, D] (the prefix cache; P may be 0).
        key, value: [B, Hkv, Sk, D] (the suffix).
        mask: additive, [B, 1 or H, S, P + Sk], float32 or the query dtype (added in float32), or None.
        scaling: multiplies ``query @ key^T`` (rounded to the query dtype first, as eager's matmul returns it).

    Returns: [B, S, H, D] contiguous, in the query dtype. Head ``h`` reads kv head ``h // (H // Hkv)``.
    """
    groups = query.shape[1] // key.shape[1]
    keys = torch.cat([prefix_key, key], dim=-2).repeat_interleave(groups, dim=1)
    values = torch.cat([prefix_value, value], dim=-2).repeat_interleave(groups, dim=1)
    scores = torch.matmul(query, keys.transpose(-1, -2)).float() * scaling
    if mask is not None:
        scores = scores + mask.float()
    weights = torch.softmax(scores, dim=-1)
    # eager casts the float32 weights back to the query dtype before the value matmul
    out = torch.matmul(weights.to(query.dtype), values)
    return out.transpose(1, 2).contiguous()


def _pow2(n: int) -> int:
    """Next power of two >= n (plain Python, no triton import)."""
    return 1 << max(n - 1, 0).bit_length()


def _cdiv(a: int, b: int) -> int:
    return -(-a // b)


def _is_pow2(n: int) -> bool:
    return n > 0 and n & (n - 1) == 0


@functools.cache
def _multiprocessors(device: torch.device) -> int:
    if device.type == "cuda":
        return torch.cuda.get_device_properties(device).multi_processor_count
    return 132  # interpreter: plan as for an H100, so CPU tests see the GPU's split counts


def _check_arguments(query: Tensor, prefix_key: Tensor, prefix_value: Tensor, key: Tensor, value: Tensor,
                     mask: Tensor | None) -> None:
    named = {"query": query, "prefix_key": prefix_key, "prefix_value": prefix_value, "key": key, "value": value}
    for name, t in named.items():
        if not isinstance(t, Tensor):
            raise TypeError(f"{name} must be a Tensor, got {type(t).__name__}")
        if t.dim() != 4:
            raise ValueError(f"{name} must have rank 4, got shape {tuple(t.shape)}")
        if t.dtype not in FLOAT_DTYPES:
            raise TypeError(f"{name} must be float32, bfloat16 or float16, got {t.dtype}")
        if t.dtype != query.dtype:
            raise TypeError(f"{name} has dtype {t.dtype}, query has {query.dtype}")
        if t.device != query.device:
            raise ValueError(f"{name} is on {t.device}, query is on {query.device}")
        # an empty prefix never is read, whatever its strides
        if t.numel() > 0 and t.stride(-1) != 1:
            raise ValueError(f"{name} must have a contiguous last dim (stride 1), got strides {t.stride()}")
    B, H, S, D = query.shape
    if not _is_pow2(D) or D < 16:
        raise ValueError(f"query's head dim must be a power of two >= 16, got {D}")
    Hkv, Sk = key.shape[1], key.shape[2]
    if Hkv == 0 or H % Hkv != 0:
        raise ValueError(f"key's {Hkv} heads must divide query's {H} heads")
    P = prefix_key.shape[2]
    expected = {"prefix_key": (B, Hkv, P, D), "prefix_value": (B, Hkv, P, D), "key": (B, Hkv, Sk, D),
                "value": (B, Hkv, Sk, D)}
    for name, shape in expected.items():
        if tuple(named[name].shape) != shape:
            raise ValueError(f"{name} must have shape [B, Hkv, *, D] = {list(shape)}, got {list(named[name].shape)}")
    if mask is None:
        return
    if not isinstance(mask, Tensor):
        raise TypeError(f"mask must be a Tensor or None, got {type(mask).__name__}")
    if mask.dtype not in (torch.float32, query.dtype):
        raise TypeError(f"mask must be float32 or the query dtype {query.dtype}, got {mask.dtype}")
    if mask.device != query.device:
        raise ValueError(f"mask is on {mask.device}, query is on {query.device}")
    if mask.dim() != 4 or mask.shape[0] != B or mask.shape[1] not in (1, H) or tuple(mask.shape[2:]) != (S, P + Sk):
        raise ValueError(f"mask must have shape [B, 1 or H, S, P + Sk] = [{B}, 1 or {H}, {S}, {P + Sk}], "
                         f"got {list(mask.shape)}")
    if mask.numel() > 0 and mask.stride(-1) != 1:
        raise ValueError(f"mask must have a contiguous last dim (stride 1), got strides {mask.stride()}")


def _block_sizes(rows: int, block_m: int | None, block_n: int | None) -> tuple[int, int]:
    if block_m is None:
        block_m = max(16, min(DEFAULT_BLOCK_M, _pow2(rows)))
    if block_n is None:
        block_n = DEFAULT_BLOCK_N
    for name, value in (("block_m", block_m), ("block_n", block_n)):
        if not isinstance(value, int) or not _is_pow2(value) or value < 16:
            raise ValueError(f"{name} must be a power of two >= 16 (tl.dot's minimum), got {value!r}")
    return block_m, block_n


def _split_plan(keys: int, block_n: int, programs: int, sms: int, splits: int | None) -> tuple[int, int]:
    """(splits, keys_per_split), host arithmetic only. ``programs``: row tiles times B * Hkv.

    By default, about two programs per SM, but no split shorter than 4 key tiles (each split costs a
    query-tile load and a partial write-back). A forced ``splits`` is clamped to one split per key tile.
    """
    if splits is None:
        splits = min(_cdiv(keys, 4 * block_n), _cdiv(2 * sms, programs))
    elif not isinstance(splits, int) or splits < 1:
        raise ValueError(f"splits must be a positive int or None, got {splits!r}")
    splits = max(1, min(splits, _cdiv(keys, block_n)))
    keys_per_split = _cdiv(_cdiv(keys, splits), block_n) * block_n
    return _cdiv(keys, keys_per_split), keys_per_split


def expert_attention(query: Tensor, prefix_key: Tensor, prefix_value: Tensor, key: Tensor, value: Tensor,
                     mask: Tensor | None, scaling: float, *, block_m: int | None = None, block_n: int | None = None,
                     splits: int | None = None, num_warps: int | None = None, value_split: int = 1) -> Tensor:
    """``eager_attention_forward`` over ``cat([prefix_key, key])`` / ``cat([prefix_value, value])``, fused.

    Args:
        query: [B, H, S, D], any strides with stride(-1) == 1 (e.g. ``x.view(B, S, H, D).transpose(1, 2)``).
        prefix_key, prefix_value: [B, Hkv, P, D] (P may be 0); key, value: [B, Hkv, Sk, D]; same dtype and
            device as query, stride(-1) == 1. D: a power of two >= 16; H divisible by Hkv.
        mask: additive, [B, 1 or H, S, P + Sk], float32 or the query dtype, stride(-1) == 1; or None.
        scaling: multiplies ``query @ key^T`` after its rounding to the query dtype.
        block_m: rows (heads x queries of one kv head) per program; default 64, at least 16, at most the
            next power of two of ``(H // Hkv) * S``.
        block_n: keys per tile (default 32).
        splits: key splits (default: a host-only heuristic from the SM count); clamped to the key tiles. One
            split writes the output from the partial kernel (one launch instead of two).
        num_warps: warps of the partial kernel (default 4 up to D = 64, else 8).
        value_split: programs sharing one row tile's value columns (1, 2, 4, ...; D / value_split >= 16): each
            holds a ``[block_m, D / value_split]`` accumulator and recomputes the scores.

    Returns: [B, S, H, D] contiguous, in the query dtype (eager's ``attn_output``).
    Runs the Triton kernels on CUDA tensors or under ``TRITON_INTERPRET=1``, else the reference.
    """
    _check_arguments(query, prefix_key, prefix_value, key, value, mask)
    B, H, S, D = query.shape
    Hkv, Sk = key.shape[1], key.shape[2]
    P = prefix_key.shape[2]
    G = H // Hkv
    keys = P + Sk
    block_m, block_n = _block_sizes(G * S, block_m, block_n)
    if num_warps is not None and num_warps not in (1, 2, 4, 8, 16):
        raise ValueError(f"num_warps must be 1, 2, 4, 8 or 16, got {num_warps!r}")
    if (isinstance(value_split, bool) or not isinstance(value_split, int) or not _is_pow2(value_split)
            or query.shape[-1] // value_split < 16):
        raise ValueError(f"value_split must be a power of two with head dim / value_split >= 16, got {value_split!r}")
    device = query.device
    if device.type != "cuda" and not (device.type == "cpu" and triton_interpreter_enabled()):
        return expert_attention_reference(query, prefix_key, prefix_value, key, value, mask, float(scaling))
    if B * H * S == 0 or keys == 0:
        # softmax over no keys: eager's product with an empty value matrix is zeros
        return query.new_zeros(B, S, H, D)

    from .kernels.expert_attention_kernel import (
        expert_attention_combine_kernel,
        expert_attention_partial_kernel,
    )

    m_blocks = _cdiv(G * S, block_m)
    n_splits, keys_per_split = _split_plan(keys, block_n, m_blocks * B * Hkv * value_split, _multiprocessors(device),
                                           splits)
    total_rows = B * H * S
    out = torch.empty(B, S, H, D, dtype=query.dtype, device=device)
    direct = n_splits == 1  # every key in one split: the partial kernel writes the output, no combine launch
    parts = (1, 1, 1) if direct else (n_splits, total_rows, D)  # (never read when direct)
    m_part = torch.empty(parts[:2], dtype=torch.float32, device=device)
    l_part = torch.empty(parts[:2], dtype=torch.float32, device=device)
    acc_part = torch.empty(parts, dtype=torch.float32, device=device)
    if mask is not None:
        mask_arg = mask
        mask_strides = (mask.stride(0), mask.stride(1) if mask.shape[1] > 1 else 0, mask.stride(2))
    else:
        mask_arg, mask_strides = m_part, (0, 0, 0)  # never read (HAS_MASK=False)
    # a simple rule: 4 warps cover the [BLOCK_M, D] float32 accumulator up to D = 64, wider heads need 8;
    # two stages of key / value tiles keep D = 256's shared memory (2 x 32 KB + the query tile) under the
    # ~99 KB an RTX 4090 (sm_89) gives a program
    if num_warps is None:
        num_warps = 4 if D <= 64 else 8
    num_stages = 2

    expert_attention_partial_kernel[(m_blocks, n_splits, B * Hkv * value_split)](
        query, *query.stride()[:3],
        prefix_key, *prefix_key.stride()[:3],
        prefix_value, *prefix_value.stride()[:3],
        key, *key.stride()[:3],
        value, *value.stride()[:3],
        mask_arg, *mask_strides,
        m_part, l_part, acc_part,
        out, out.stride(0), out.stride(1), out.stride(2),
        Hkv, G, S, P, Sk, keys_per_split, total_rows, float(scaling),
        HAS_MASK=mask is not None, HEAD_DIM=D, BLOCK_M=block_m, BLOCK_N=block_n, DIRECT=direct,
        BLOCK_DV=D // value_split,
        num_warps=num_warps, num_stages=num_stages,
    )
    if direct:
        return out
    block_r = max(1, min(_pow2(total_rows), COMBINE_TILE_ELEMENTS // D))
    expert_attention_combine_kernel[(_cdiv(total_rows, block_r),)](
        m_part, l_part, acc_part,
        out, out.stride(0), out.stride(1), out.stride(2),
        Hkv, G, S, n_splits, total_rows,
        HEAD_DIM=D, BLOCK_R=block_r, num_warps=4,
    )
    return out
