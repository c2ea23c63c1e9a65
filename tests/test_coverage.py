"""``coverage_radius`` equals the oracle's on random kept sets, and hand-derived values."""

from __future__ import annotations

import math

import pytest
import torch

import reference
from geoscaffold_kernels import coverage_radius, select


def random_kept(B: int, V: int, grid: tuple[int, int], keep: int, seed: int, *, sort: bool) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    T = grid[0] * grid[1]
    views = []
    for v in range(V):
        picks = torch.stack([torch.randperm(T, generator=g)[:keep] for _ in range(B)])
        if sort:
            picks = picks.sort(-1).values
        views.append(picks + v * T)
    return torch.cat(views, dim=-1)


@pytest.mark.parametrize("grid", [(16, 16), (24, 24), (14, 18), (5, 7), (1, 9), (1, 1)],
                         ids=lambda g: f"g{g[0]}x{g[1]}")
@pytest.mark.parametrize("V", [1, 3], ids=lambda v: f"V{v}")
@pytest.mark.parametrize("sort", [True, False], ids=["sorted", "unsorted"])
def test_matches_oracle_on_random_kept_sets(grid, V: int, sort: bool) -> None:
    T = grid[0] * grid[1]
    for seed, keep in enumerate(sorted({1, 2, max(1, T // 5), T})):
        idx = random_kept(3, V, grid, keep, seed, sort=sort)
        got = coverage_radius(idx, grid=grid, num_views=V)
        expected = reference.coverage_radius(idx, grid=grid, num_views=V)
        assert got.shape == (3, V)
        assert got.dtype == torch.float32
        torch.testing.assert_close(got.double(), expected, rtol=0, atol=1e-5)


@pytest.mark.parametrize("method", ["geoscaffold", "stride", "global_fps", "fastv", "region_fps_corner"])
def test_matches_oracle_on_select_output(method: str) -> None:
    g = torch.Generator().manual_seed(0)
    attn = torch.softmax(torch.randn(2, 3, 4, 3 * 252, generator=g), -1)
    idx = select(attn, keep=25, grid=(14, 18), num_views=3, method=method, regions=(3, 3))
    torch.testing.assert_close(coverage_radius(idx, grid=(14, 18), num_views=3).double(),
                               reference.coverage_radius(idx, grid=(14, 18), num_views=3), rtol=0, atol=1e-5)


def test_hand_derived_values() -> None:
    # one token in the corner of a 16x16 view: the far corner is sqrt(15^2 + 15^2) away
    assert coverage_radius(torch.tensor([[0]]), grid=(16, 16)).item() == pytest.approx(15 * math.sqrt(2))
    # every token kept: radius 0; the center of a 5x7 view: the corners are sqrt(2^2 + 3^2) away
    assert coverage_radius(torch.arange(35)[None], grid=(5, 7)).item() == 0.0
    assert coverage_radius(torch.tensor([[17]]), grid=(5, 7)).item() == pytest.approx(math.sqrt(13))
    # per view: view 1's token (global 35 + 17) is view-local cell 17, not cell 52
    out = coverage_radius(torch.tensor([[0, 52], [17, 35]]), grid=(5, 7), num_views=2)
    expected = torch.tensor([[math.hypot(4, 6), math.sqrt(13)], [math.sqrt(13), math.hypot(4, 6)]])
    torch.testing.assert_close(out, expected.float())


def test_errors_name_the_argument() -> None:
    with pytest.raises(TypeError, match="indices"):
        coverage_radius(torch.zeros(1, 2), grid=(4, 4))
    with pytest.raises(ValueError, match="indices"):
        coverage_radius(torch.zeros(2, dtype=torch.long), grid=(4, 4))
    with pytest.raises(ValueError, match="num_views"):
        coverage_radius(torch.zeros(1, 3, dtype=torch.long), grid=(4, 4), num_views=2)
    with pytest.raises((TypeError, ValueError), match="grid"):
        coverage_radius(torch.zeros(1, 3, dtype=torch.long), grid=(4,))


def test_repeats_and_any_order_are_a_set() -> None:
    idx = torch.tensor([[5, 0, 5, 0]])
    as_set = coverage_radius(torch.tensor([[0, 5]]), grid=(3, 3))
    assert torch.equal(coverage_radius(idx, grid=(3, 3)), as_set)


@pytest.mark.parametrize("grid", [(1, 200), (200, 1), (3, 40), (40, 3)], ids=lambda g: f"g{g[0]}x{g[1]}")
def test_thin_grids_match_the_oracle(grid) -> None:
    """Both orientations of the separable transform (it runs its second pass along the short side)."""
    g = torch.Generator().manual_seed(1)
    T = grid[0] * grid[1]
    idx = torch.stack([torch.randperm(T, generator=g)[:7] for _ in range(3)])
    torch.testing.assert_close(coverage_radius(idx, grid=grid).double(),
                               reference.coverage_radius(idx, grid=grid), rtol=0, atol=1e-5)
