"""``torch.ops.geoscaffold.text_visual_attention``: registered by ``import geoscaffold_kernels``, boolean
masks mean "True = attend" (they were added as 0/1), and mismatched arguments get errors naming them."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

import geoscaffold_kernels  # noqa: F401  (registers both ops)

op = torch.ops.geoscaffold.text_visual_attention


def _qk(batch=2, heads=4, kv_heads=2, num_q=3, num_k=12, dim=8, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(batch, heads, num_q, dim, generator=g).to(dtype),
        torch.randn(batch, kv_heads, num_k, dim, generator=g).to(dtype),
    )


def test_registered_by_the_package_import() -> None:
    code = "import torch, geoscaffold_kernels; print(hasattr(torch.ops.geoscaffold, 'text_visual_attention'))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"


def test_bool_mask_means_attend_and_equals_its_additive_form() -> None:
    query, key = _qk()
    allowed = torch.rand(2, 1, 3, 12, generator=torch.Generator().manual_seed(1)) < 0.6
    allowed[..., 0] = True
    additive = torch.where(allowed, 0.0, torch.finfo(torch.float32).min)
    got = op(query, key, allowed, 0.35, 0, 12, False)
    torch.testing.assert_close(got, op(query, key, additive, 0.35, 0, 12, False), rtol=0, atol=0)
    assert bool((got[~allowed.expand_as(got)] == 0).all())  # masked keys get no probability
    torch.testing.assert_close(got.sum(-1), torch.ones(2, 4, 3))


def test_fully_masked_bool_row_is_uniform_not_nan() -> None:
    query, key = _qk()
    allowed = torch.ones(2, 1, 3, 12, dtype=torch.bool)
    allowed[1, :, 2] = False
    got = op(query, key, allowed, 0.35, 0, 12, True)
    assert bool(torch.isfinite(got).all())
    torch.testing.assert_close(got[1, 2], torch.full((12,), 1 / 12))


@pytest.mark.parametrize(
    "change, exc, pattern",
    [
        ({"key_dtype": torch.float64}, TypeError, r"key has dtype torch.float64 but query"),
        ({"query_dtype": torch.int64}, TypeError, r"query must be a float"),
        ({"mask": torch.zeros(2, 1, 3, 11)}, ValueError, r"attention_mask of shape \(2, 1, 3, 11\)"),
        ({"mask": torch.zeros(3, 1, 3, 12)}, ValueError, r"attention_mask of shape"),
        ({"mask": torch.zeros(2, 3, 3, 12)}, ValueError, r"attention_mask of shape"),
        ({"mask": torch.zeros(2, 1, 4, 12)}, ValueError, r"attention_mask of shape"),
        ({"mask": torch.zeros(2, 1, 3, 12, dtype=torch.int32)}, TypeError, r"attention_mask must be"),
        ({"mask": torch.zeros(1, 3, 12)}, ValueError, r"attention_mask must be 4-D"),
        ({"mask": torch.zeros(2, 1, 3, 12, device="meta")}, ValueError, r"attention_mask is on meta"),
        ({"key_shape": (2, 2, 12, 7)}, ValueError, r"key .* does not match query"),
        ({"key_shape": (1, 2, 12, 8)}, ValueError, r"key .* does not match query"),
        ({"key_shape": (2, 3, 12, 8)}, ValueError, r"multiple of Hkv"),
        ({"key_shape": (2, 0, 12, 8)}, ValueError, r"key .* does not match query"),
        ({"query_shape": (2, 4, 8)}, ValueError, r"query must be 4-D"),
        ({"scaling": float("nan")}, ValueError, r"scaling"),
    ],
    ids=[
        "key-dtype",
        "query-int",
        "mask-keys",
        "mask-batch",
        "mask-heads",
        "mask-queries",
        "mask-int",
        "mask-rank",
        "mask-device",
        "key-dim",
        "key-batch",
        "key-heads",
        "key-no-heads",
        "query-rank",
        "scaling-nan",
    ],
)
def test_mismatched_arguments_are_named(change, exc, pattern) -> None:
    query, key = _qk()
    if "key_dtype" in change:
        key = key.to(change["key_dtype"])
    if "query_dtype" in change:
        query = query.to(change["query_dtype"])
    if "key_shape" in change:
        key = torch.randn(change["key_shape"])
    if "query_shape" in change:
        query = torch.randn(change["query_shape"])
    with pytest.raises(exc, match=pattern):
        op(query, key, change.get("mask"), change.get("scaling", 0.35), 0, 12, True)


def test_broadcast_masks_are_accepted() -> None:
    query, key = _qk()
    full = torch.zeros(2, 4, 3, 12)
    full[..., 5] = -1e9
    for mask in (full, full[:1, :1, :1]):
        got = op(query, key, mask, 0.35, 0, 12, False)
        assert got.shape == (2, 4, 3, 12) and bool((got[..., 5] == 0).all())


def test_compile_trace_raises_the_same_check() -> None:
    query, key = _qk()
    torch._dynamo.reset()
    fn = torch.compile(lambda q, k: op(q, k, torch.zeros(2, 1, 3, 11), 0.35, 0, 12, True), backend="eager")
    with pytest.raises(Exception, match=r"ValueError.*attention_mask of shape"):  # Dynamo wraps it
        fn(query, key)
