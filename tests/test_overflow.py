"""Finite inputs that overflow float32 sums: the head sum of both paths cannot overflow, and beyond the
documented bound (``|attn| <= 2**50``, docs/spec-notes.md item 13) the finite check raises.

The oracle (float64) is the ground truth: before the head-scaled sum, two heads of 3e38 summed to Inf in
float32, read as 0, and the token with the largest attention was dropped.
"""

from __future__ import annotations

import pytest
import torch
from test_kernel_parity import assert_valid

import reference
from geoscaffold_kernels import select
from geoscaffold_kernels.validation import MAX_ABS_ATTENTION

GRID = (8, 8)
T = 64
HUGE = 3.0e38  # finite float32 (max 3.4028e38); two of them sum to Inf


def _attention(H: int, Tq: int = 6, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.softmax(torch.randn(2, H, Tq, 2 * T, generator=g), -1)


@pytest.mark.parametrize("backend", ["torch", "triton"])
@pytest.mark.parametrize("method", ["geoscaffold", "fastv", "region_semantic"])
@pytest.mark.parametrize("H", [3, 4])
def test_huge_finite_heads_keep_the_largest_token(backend: str, method: str, H: int) -> None:
    attn = _attention(H)
    attn[0, :2, 0, 37] = HUGE  # sample 0, view 0: token 37 is by far the most attended
    attn[1, :, 2, T + 5] = HUGE  # sample 1, view 1: every head
    kwargs = {"keep": 5, "grid": GRID, "num_views": 2, "method": method, "regions": (2, 2)}
    got = select(attn, check_finite=False, backend=backend, **kwargs)
    assert_valid(got, keep=5, T=T, V=2)
    if method != "geoscaffold":  # (geoscaffold gives that token's region the budget, then FPS picks cells)
        assert 37 in got[0].tolist() and T + 5 in got[1].tolist()
    assert torch.equal(got, reference.select(attn, **kwargs))


@pytest.mark.parametrize("backend", ["torch", "triton"])
def test_bfloat16_heads_near_its_max(backend: str) -> None:
    attn = _attention(8).to(torch.bfloat16)
    attn[1, :, 0, 3] = torch.finfo(torch.bfloat16).max  # every head of one query
    kwargs = {"keep": 4, "grid": GRID, "num_views": 2, "method": "fastv", "regions": (1, 1)}
    got = select(attn, check_finite=False, backend=backend, **kwargs)
    assert 3 in got[1].tolist()
    assert torch.equal(got, reference.select(attn, **kwargs))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float64])
def test_finite_check_rejects_magnitudes_above_the_bound(dtype: torch.dtype) -> None:
    attn = _attention(2).to(dtype)
    attn[1, 0, 3, 7] = -MAX_ABS_ATTENTION * 2
    with pytest.raises(ValueError, match=r"attn.*2\*\*50.*check_finite"):
        select(attn, keep=5, grid=GRID, num_views=2)
    attn[1, 0, 3, 7] = -MAX_ABS_ATTENTION  # the bound itself is accepted
    assert select(attn, keep=5, grid=GRID, num_views=2).shape == (2, 10)


@pytest.mark.parametrize("backend", ["torch", "triton"])
@pytest.mark.parametrize("method", ["geoscaffold", "fastv"])
def test_entries_at_the_bound_give_the_oracle_answer(backend: str, method: str) -> None:
    """The worst case the bound allows on this grid: whole rows at +-2**50, every head, several queries."""
    attn = _attention(4, Tq=8) * MAX_ABS_ATTENTION
    signs = torch.where(torch.arange(2 * T) % 3 == 0, 1.0, -1.0)
    attn[0, :, 1] = MAX_ABS_ATTENTION * signs
    attn[0, :, 4, :T] = MAX_ABS_ATTENTION
    attn[1, :, :3, T + 9] = MAX_ABS_ATTENTION
    kwargs = {"keep": 9, "grid": GRID, "num_views": 2, "method": method, "regions": (2, 2), "rho": 0.5}
    got = select(attn, backend=backend, **kwargs)  # the finite check accepts it
    assert_valid(got, keep=9, T=T, V=2)
    assert torch.equal(got, reference.select(attn, **kwargs))


def test_non_finite_message_is_unchanged() -> None:
    attn = _attention(2)
    attn[0, 1, 2, 3] = float("nan")
    with pytest.raises(ValueError, match=r"NaN or Inf"):
        select(attn, keep=5, grid=GRID, num_views=2)
