"""Fused Triton kernel == oracle == PyTorch path, exact indices.

Without a GPU the kernel runs in Triton's interpreter (``TRITON_INTERPRET=1``, set by conftest); with a
GPU it runs on CUDA over the whole covering sweep; the interpreter takes a deterministic subset of it
(see ``_kernel_cases``).
The output buffer is poisoned with -1 before every call and every slot is checked.
"""

from __future__ import annotations

import os

import pytest
import torch
from sweep import Case, cases, make_inputs

import reference
from geoscaffold_kernels import select
from geoscaffold_kernels.presets import KERNEL_METHODS

CUDA = torch.cuda.is_available()
DEVICE = "cuda" if CUDA else "cpu"


def _kernel_cases() -> list:
    # On the GPU the whole design runs (~530 distinct kernel specializations: run it with pytest-xdist,
    # ``-n 12``, as benchmarks/gpu_session.sh does). In the interpreter, where each program runs in Python,
    # every 4th case still covers every preset, grid, region split and keep regime (4 is co-prime with the
    # keep-list length).
    chosen = cases(KERNEL_METHODS, budget="ci")[:: 1 if CUDA else 4]
    return [pytest.param(c, id=c.id) for c in chosen]


def _launch_poisoned(attn, query_mask, case):
    from geoscaffold_kernels.launch import select_triton

    out = torch.full((case.B, case.V * case.keep), -1, dtype=torch.long, device=attn.device)
    select_triton(attn, query_mask, keep=case.keep, grid=case.grid, num_views=case.V, method=case.method,
                  regions=case.regions, rho=case.rho, out=out)
    return out


def assert_valid(indices: torch.Tensor, *, keep: int, T: int, V: int) -> None:
    """Sorted, unique, in range, exactly ``keep`` per view inside the view's columns; no slot left at -1."""
    assert indices.dtype == torch.long
    per_view = indices.reshape(indices.shape[0], V, keep).cpu()
    lo = (torch.arange(V) * T)[None, :, None]
    assert bool((per_view >= lo).all()) and bool((per_view < lo + T).all()), "index outside its view"
    assert bool((per_view[..., 1:] > per_view[..., :-1]).all()), "not strictly ascending within a view"


@pytest.mark.parametrize("case", _kernel_cases())
def test_kernel_matches_oracle_and_torch_path(case):
    attn, query_mask = make_inputs(case, seed=0)
    expected = reference.select(attn, query_mask=query_mask, **case.select_kwargs())
    attn_d = attn.to(DEVICE)
    mask_d = None if query_mask is None else query_mask.to(DEVICE)
    got = _launch_poisoned(attn_d, mask_d, case)
    assert_valid(got, keep=case.keep, T=case.T, V=case.V)
    assert torch.equal(got.cpu(), expected)
    torch_path = select(attn_d, query_mask=mask_d, backend="torch", **case.select_kwargs())
    assert torch.equal(torch_path.cpu(), expected)


def _check_case(case) -> None:
    attn, query_mask = make_inputs(case, seed=0)
    expected = reference.select(attn, query_mask=query_mask, **case.select_kwargs())
    got = _launch_poisoned(attn.to(DEVICE), None if query_mask is None else query_mask.to(DEVICE), case)
    assert_valid(got, keep=case.keep, T=case.T, V=case.V)
    assert torch.equal(got.cpu(), expected)


@pytest.mark.parametrize("unroll_heads", [False, True], ids=["head_tile", "unrolled_heads"])
@pytest.mark.parametrize("method", ["geoscaffold", "fastv"])
def test_kernel_both_head_loops(method, unroll_heads):
    """Phase 1 sums heads either as one 3-D tile or as unrolled 2-D loads (``LaunchConfig.unroll_heads``):
    whichever is the default, the other stays exact too (H = 8 and H = 3, which does not fill the tile)."""
    import dataclasses

    from geoscaffold_kernels.launch_config import current_config, use_config

    config = dataclasses.replace(current_config(torch.device(DEVICE)), unroll_heads=unroll_heads)
    with use_config(config):
        for H in (8, 3):
            _check_case(Case(method=method, grid=(16, 16), regions=(4, 4), keep=51, B=2, V=2, H=H, Tq=9,
                             mask="ragged", dtype="bfloat16"))


@pytest.mark.parametrize(
    "grid, regions", [((16, 16), (4, 4)), ((24, 24), (4, 4)), ((5, 7), (2, 5))],
    ids=["budgets_in_registers_16x16", "budgets_via_scratch_24x24", "budgets_in_registers_5x7"])
@pytest.mark.parametrize("method", ["geoscaffold", "region_stride_center", "region_semantic"])
def test_kernel_budget_gather_paths(method, grid, regions):
    """The per-token budget gather runs from registers where [BLOCK_M, BLOCK_T] is small (16x16 with 4x4
    regions is the largest) and through scratch above that: both exact, with keep above and below M."""
    M = regions[0] * regions[1]
    for keep in (M - 1, 3 * M + 5):
        _check_case(Case(method=method, grid=grid, regions=regions, keep=keep, B=2, V=2, H=2, Tq=7))


@pytest.mark.parametrize("method", KERNEL_METHODS)
@pytest.mark.parametrize("kind", ["nan", "inf", "zeros", "one_hot", "negative"])
def test_kernel_degenerate_inputs_give_valid_indices(method, kind):
    B, H, Tq, V, grid, keep = 2, 2, 9, 2, (6, 10), 17
    T = grid[0] * grid[1]
    g = torch.Generator().manual_seed(7)
    attn = torch.rand(B, H, Tq, V * T, generator=g)
    if kind == "nan":
        attn[0, :, 2:5, 3:40] = float("nan")
        attn[1] = float("nan")
    elif kind == "inf":
        attn[0, 0, 1, 7] = float("inf")
        attn[1, 1, :, :50] = float("-inf")
    elif kind == "zeros":
        attn.zero_()
    elif kind == "one_hot":
        attn.zero_()
        attn[:, :, :, 5] = 1.0
    else:
        attn = attn - 0.7
    attn = attn.to(DEVICE)
    case = type("C", (), {"B": B, "V": V, "keep": keep, "grid": grid, "method": method, "regions": (3, 4), "rho": 0.2})
    got = _launch_poisoned(attn, None, case)
    assert_valid(got, keep=keep, T=T, V=V)
    if kind in ("zeros", "one_hot"):  # exact ties everywhere: tie rules must agree too
        expected = reference.select(attn.cpu(), keep=keep, grid=grid, num_views=V, method=method, regions=(3, 4))
        assert torch.equal(got.cpu(), expected)


@pytest.mark.parametrize("method", ["geoscaffold", "region_semantic"])
def test_kernel_query_variance_ties_cut_by_the_query_budget(method):
    """Query q repeats distinct row q % 14 (3 copies for q % 14 < 12, else 2), so variances tie bit for bit in
    each implementation, and the top-m set (m = 8 of 40, 7 of the 35 valid) always ends inside a tie group:
    the "lower query index first" rule must agree between kernel, oracle and PyTorch path."""
    g = torch.Generator().manual_seed(11)
    B, H, Tq, V, grid, keep = 2, 2, 40, 2, (8, 8), 12
    distinct = torch.rand(B, H, 14, V * 64, generator=g).softmax(-1)
    attn = distinct[:, :, torch.arange(Tq) % 14].contiguous()
    query_mask = torch.ones(B, Tq, dtype=torch.bool)
    query_mask[1, :5] = False
    kw = {"keep": keep, "grid": grid, "num_views": V, "method": method, "regions": (2, 3)}
    expected = reference.select(attn, query_mask=query_mask, **kw)
    case = type("C", (), {"B": B, "V": V, "keep": keep, "grid": grid, "method": method, "regions": (2, 3), "rho": 0.2})
    got = _launch_poisoned(attn.to(DEVICE), query_mask.to(DEVICE), case)
    assert_valid(got, keep=keep, T=64, V=V)
    assert torch.equal(got.cpu(), expected)
    torch_path = select(attn.to(DEVICE), query_mask=query_mask.to(DEVICE), backend="torch", **kw)
    assert torch.equal(torch_path.cpu(), expected)


def test_kernel_strided_and_3d_inputs():
    g = torch.Generator().manual_seed(3)
    base = torch.rand(2, 20, 4, 2 * 64, generator=g).softmax(-1)  # [B, Tq, H, V*T] in memory
    attn = base.permute(0, 2, 1, 3).to(DEVICE)  # non-contiguous [B, H, Tq, V*T]
    mask = (torch.rand(2, 20, generator=g) < 0.7).to(DEVICE)
    kw = {"keep": 13, "grid": (8, 8), "num_views": 2, "regions": (3, 3)}
    expected = reference.select(attn.cpu(), query_mask=mask.cpu(), **kw)
    assert torch.equal(select(attn, query_mask=mask, backend="triton", **kw).cpu(), expected)
    averaged = attn.mean(1)[:, ::1, :]
    expected3 = reference.select(averaged.cpu(), query_mask=mask.cpu(), **kw)
    assert torch.equal(select(averaged, query_mask=mask, backend="triton", **kw).cpu(), expected3)


def test_counters_are_reset_between_launches():
    """The arrival counters are reused across launches: a second call on new data must still be right."""
    g = torch.Generator().manual_seed(11)
    kw = {"keep": 20, "grid": (10, 10), "num_views": 3, "regions": (4, 4)}
    for _ in range(3):
        attn = torch.rand(2, 3, 40, 300, generator=g).softmax(-1)
        expected = reference.select(attn, **kw)
        assert torch.equal(select(attn.to(DEVICE), backend="triton", **kw).cpu(), expected)


@pytest.mark.parametrize("method", ["geoscaffold", "fastv", "region_semantic"])
def test_kernel_at_its_limits_32x32_grid_4_views_64_regions(method):
    """The issue's largest shapes: grids up to 32x32, up to 4 views (and the kernel's 64-region limit)."""
    g = torch.Generator().manual_seed(21)
    grid, V, regions = (32, 32), 4, (8, 8)
    attn = torch.randn(1, 2, 6, V * 1024, generator=g).softmax(-1)
    kw = {"keep": 205, "grid": grid, "num_views": V, "method": method, "regions": regions}
    expected = reference.select(attn, **kw)
    assert torch.equal(select(attn.to(DEVICE), backend="triton", **kw).cpu(), expected)


def test_auto_backend_falls_back_beyond_kernel_limits():
    """More than 64 regions: "auto" takes the PyTorch path, "triton" says why it cannot."""
    attn = torch.rand(1, 3, 2 * 100).to(DEVICE)
    kw = {"keep": 90, "grid": (10, 10), "num_views": 2, "regions": (9, 9)}
    expected = reference.select(attn.cpu(), **kw)
    assert torch.equal(select(attn, backend="auto", **kw).cpu(), expected)
    if CUDA or os.environ.get("TRITON_INTERPRET") == "1":
        with pytest.raises(ValueError, match="64 regions"):
            select(attn, backend="triton", **kw)
