"""Fused expert attention == its PyTorch reference == transformers' eager attention over concatenated keys.

Without a GPU the kernels run in Triton's interpreter (``TRITON_INTERPRET=1``, set by conftest and again
here before anything imports triton, for a run of this file alone); shapes stay small because every program
runs in Python there.
"""

from __future__ import annotations

import os
import subprocess
import sys
import types
from pathlib import Path

import torch

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

import pytest

from geoscaffold_kernels.expert_attention import expert_attention, expert_attention_reference

DEVICE = "cuda" if torch.cuda.is_available() else "cpu"
NEG = torch.finfo(torch.float32).min


def _inputs(B, H, Hkv, S, Sk, P, D, *, dtype=torch.float32, mask_heads=1, seed=0):
    gen = torch.Generator().manual_seed(seed)

    def randn(*shape):
        return torch.randn(*shape, generator=gen).to(device=DEVICE, dtype=dtype)

    # the query as transformers builds it: projected [B, S, H*D], viewed and transposed (non-contiguous)
    query = randn(B, S, H * D).view(B, S, H, D).transpose(1, 2)
    prefix_key, prefix_value = randn(B, Hkv, P, D), randn(B, Hkv, P, D)
    key, value = randn(B, Hkv, Sk, D), randn(B, Hkv, Sk, D)
    mask = None
    if mask_heads:
        # random masked columns (finfo.min, as transformers masks), but every row keeps one suffix key
        keep = torch.rand(B, mask_heads, S, P + Sk, generator=gen) > 0.3
        if Sk:
            keep[:, :, torch.arange(S), P + torch.arange(S) % Sk] = True
        mask = torch.where(keep, 0.0, NEG).to(DEVICE)
    return query, prefix_key, prefix_value, key, value, mask


def _check(args, scaling, **launch):
    out = expert_attention(*args, scaling, **launch)
    ref = expert_attention_reference(*args, scaling)
    assert out.shape == ref.shape and out.dtype == ref.dtype and out.is_contiguous()
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)


SHAPES = [  # (B, H, Hkv, S, Sk, P, D)
    (1, 1, 1, 5, 5, 37, 16),
    (2, 4, 1, 5, 5, 70, 16),
    (1, 4, 2, 3, 7, 1, 32),
    (2, 2, 2, 5, 5, 0, 16),
    (1, 4, 1, 3, 7, 0, 32),
    (1, 2, 1, 6, 6, 33, 16),
]


def _id(shape):
    B, H, Hkv, S, Sk, P, D = shape
    return f"B{B}-H{H}-Hkv{Hkv}-S{S}-Sk{Sk}-P{P}-D{D}"


@pytest.mark.parametrize("mask_heads", [0, 1, "H"], ids=["no-mask", "mask-bcast", "mask-per-head"])
@pytest.mark.parametrize("shape", [pytest.param(s, id=_id(s)) for s in SHAPES])
def test_kernel_matches_reference(shape, mask_heads):
    H = shape[1]
    args = _inputs(*shape, mask_heads=H if mask_heads == "H" else mask_heads)
    _check(args, shape[-1] ** -0.5)


@pytest.mark.parametrize("splits", [1, 2, 3, 50], ids=lambda s: f"splits{s}")
def test_forced_splits(splits):
    # 70 + 5 keys = 5 tiles of 16: 50 splits clamps to 5
    args = _inputs(1, 2, 1, 5, 5, 70, 16)
    _check(args, 0.25, block_m=16, block_n=16, splits=splits)


@pytest.mark.parametrize("splits", [1, 3], ids=lambda s: f"splits{s}")
@pytest.mark.parametrize("value_split", [2, 4], ids=lambda v: f"dv{v}")
def test_value_columns_split_between_programs(value_split, splits):
    # D = 64 in 2 / 4 column blocks; with one split each program writes its own output columns
    args = _inputs(2, 4, 2, 5, 7, 37, 64)
    _check(args, 0.125, block_m=16, block_n=16, splits=splits, value_split=value_split)


@pytest.mark.parametrize("fill", [NEG, float("-inf")], ids=["finfo-min", "minus-inf"])
def test_fully_masked_columns(fill):
    # 44 keys in 3 splits of one 16-key tile: columns 16..31 are the whole middle split
    B, H, Hkv, S, Sk, P, D = 1, 2, 1, 4, 4, 40, 16
    query, pk, pv, k, v, _ = _inputs(B, H, Hkv, S, Sk, P, D, mask_heads=0)
    mask = torch.zeros(B, H, S, P + Sk, device=DEVICE)
    mask[..., 3:8] = fill
    mask[..., 16:32] = fill
    args = (query, pk, pv, k, v, mask)
    out = expert_attention(*args, 0.25, block_m=16, block_n=16, splits=3)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, expert_attention_reference(*args, 0.25), atol=1e-5, rtol=1e-5)


def test_fully_masked_row_is_uniform():
    B, H, Hkv, S, Sk, P, D = 1, 2, 1, 4, 4, 40, 16
    query, pk, pv, k, v, mask = _inputs(B, H, Hkv, S, Sk, P, D, mask_heads=H)
    mask[:, 1, 2, :] = NEG  # eager: every score equals finfo.min, so the weights are uniform
    args = (query, pk, pv, k, v, mask)
    out = expert_attention(*args, 0.25, block_m=16, block_n=16, splits=2)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, expert_attention_reference(*args, 0.25), atol=1e-5, rtol=1e-5)
    uniform = torch.cat([pv, v], dim=-2)[0, 0].mean(0)
    torch.testing.assert_close(out[0, 2, 1], uniform, atol=1e-5, rtol=1e-5)


def test_wide_blocks():
    args = _inputs(1, 4, 2, 5, 5, 21, 16)
    _check(args, 0.3, block_m=32, block_n=32)


def _close_half(args, scaling, **launch):
    out = expert_attention(*args, scaling, **launch)
    ref = expert_attention_reference(*args, scaling)
    assert out.dtype == args[0].dtype
    # the kernel rounds the unnormalized probabilities to the value dtype, eager the normalized weights
    torch.testing.assert_close(out.float(), ref.float(), atol=2e-2, rtol=2e-2)


@pytest.mark.parametrize("mask_dtype", [torch.float32, torch.float16], ids=["mask-f32", "mask-f16"])
def test_float16(mask_dtype):
    # bfloat16 is checked on the GPU only: triton 3.6's interpreter multiplies bf16 tl.dot operands as raw
    # uint16 bits (interpreter.create_dot), so its bf16 results are garbage
    args = list(_inputs(2, 4, 1, 5, 5, 37, 32, dtype=torch.float16))
    args[5] = args[5].to(mask_dtype)
    _close_half(args, 32**-0.5)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("P", [150, 1050], ids=lambda p: f"P{p}")
@pytest.mark.parametrize("B", [1, 8], ids=lambda b: f"B{b}")
def test_bfloat16_pi05_shapes(B, P):
    args = _inputs(B, 8, 1, 50, 50, P, 256, dtype=torch.bfloat16)
    _close_half(args, 256**-0.5)


def test_empty_keys_give_zeros():
    query, _, _, _, _, _ = _inputs(1, 2, 1, 3, 0, 0, 16, mask_heads=0)
    empty = query.new_zeros(1, 1, 0, 16)
    out = expert_attention(query, empty, empty, empty, empty, None, 0.25)
    assert out.shape == (1, 3, 2, 16) and not out.any()


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["f32", "bf16"])
def test_reference_matches_eager(dtype):
    from transformers.models.gemma.modeling_gemma import eager_attention_forward

    B, H, Hkv, S, Sk, P, D = 2, 4, 2, 5, 5, 9, 16
    query, pk, pv, k, v, mask = _inputs(B, H, Hkv, S, Sk, P, D, dtype=dtype)
    module = types.SimpleNamespace(num_key_value_groups=H // Hkv, training=False)
    want, _ = eager_attention_forward(module, query, torch.cat([pk, k], dim=-2), torch.cat([pv, v], dim=-2),
                                      mask, scaling=D**-0.5)
    # D = 16: scaling 1/4 is a power of two, so eager's rounding of the scaled scores to bf16 is exact
    torch.testing.assert_close(expert_attention_reference(query, pk, pv, k, v, mask, D**-0.5), want,
                               atol=0, rtol=0)


def _good():
    return list(_inputs(1, 4, 2, 3, 4, 5, 16, mask_heads=1))


BAD = {
    "query-rank": (0, lambda a: a[0][0], ValueError, "query"),
    "prefix_key-rank": (1, lambda a: a[1][0], ValueError, "prefix_key"),
    "prefix_value-shape": (2, lambda a: a[2][:, :, :-1], ValueError, "prefix_value"),
    "key-dtype": (3, lambda a: a[3].double(), TypeError, "key"),
    "value-shape": (4, lambda a: a[4][..., :8], ValueError, "value"),
    "value-int": (4, lambda a: a[4].int(), TypeError, "value"),
    "key-heads": (3, lambda a: a[3].repeat(1, 2, 1, 1)[:, :3], ValueError, "key"),
    "query-dim": (0, lambda a: a[0][..., :12], ValueError, "query"),
    "key-stride": (3, lambda a: a[3].transpose(-1, -2).contiguous().transpose(-1, -2), ValueError, "key"),
    "mask-shape": (5, lambda a: a[5][..., :-1], ValueError, "mask"),
    "mask-heads": (5, lambda a: a[5].repeat(1, 2, 1, 1), ValueError, "mask"),
    "mask-dtype": (5, lambda a: a[5] == 0, TypeError, "mask"),
    "mask-stride": (5, lambda a: a[5].transpose(-1, -2).contiguous().transpose(-1, -2), ValueError, "mask"),
}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_argument_named(case):
    index, make, error, name = BAD[case]
    args = _good()
    args[index] = make(args)
    with pytest.raises(error, match=name):
        expert_attention(*args, 0.25)


@pytest.mark.parametrize(("option", "value"), [("block_m", 8), ("block_n", 24), ("splits", 0), ("num_warps", 3),
                                               ("value_split", 3), ("value_split", 64)])
def test_bad_option_named(option, value):
    with pytest.raises(ValueError, match=option):
        expert_attention(*_good(), 0.25, **{option: value})


def test_imports_without_triton_and_falls_back_to_reference():
    # a fresh interpreter where importing triton fails: the module imports, and CPU tensors without
    # TRITON_INTERPRET take the reference path
    code = (
        "import sys; sys.modules['triton'] = None\n"
        "import torch\n"
        "from geoscaffold_kernels.expert_attention import expert_attention, expert_attention_reference\n"
        "q, pk, k = torch.randn(1, 2, 3, 16), torch.randn(1, 1, 5, 16), torch.randn(1, 1, 4, 16)\n"
        "assert torch.equal(expert_attention(q, pk, pk, k, k, None, 0.25),\n"
        "                   expert_attention_reference(q, pk, pk, k, k, None, 0.25))\n"
    )
    env = {**os.environ, "TRITON_INTERPRET": "0", "CUDA_VISIBLE_DEVICES": ""}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env,
                          cwd=Path(__file__).resolve().parents[1], check=False)
    assert done.returncode == 0, done.stderr[-2000:]


@pytest.mark.parametrize("splits", [1, 2], ids=lambda s: f"splits{s}")
def test_one_split_writes_the_output_in_one_launch(splits, monkeypatch):
    """With every key in one split the partial kernel normalizes and writes the output; the combine launch runs
    only for two splits or more (and both give the reference's answer)."""
    from geoscaffold_kernels.kernels import expert_attention_kernel as kernels

    launched = []
    combine = kernels.expert_attention_combine_kernel

    class Counting:
        def __getitem__(self, grid):
            launched.append(grid)
            return combine[grid]

    monkeypatch.setattr(kernels, "expert_attention_combine_kernel", Counting())
    args = _inputs(1, 2, 1, 5, 5, 27, 16)
    _check(args, 0.25, block_m=16, block_n=16, splits=splits)
    assert len(launched) == (splits > 1)
