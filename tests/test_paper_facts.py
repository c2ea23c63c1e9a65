"""Facts of the paper's geometry (pi0.5: 16 x 16 patches, T = 256), derived by hand from SPEC.md."""

from __future__ import annotations

import math

import pytest
import torch

import reference
from geoscaffold_kernels import coverage_radius, keep_count, select
from geoscaffold_kernels.allocation import allocate
from geoscaffold_kernels.layout import fps_order_table

GRID = (16, 16)
T = 256


@pytest.mark.parametrize("ratio,keep", [(0.0, 256), (0.8, 51), (0.85, 38), (0.875, 32), (0.9, 25)])
def test_keep_count_at_the_paper_ratios(ratio: float, keep: int) -> None:
    assert keep_count(T, ratio) == keep


def test_keep_count_never_below_one() -> None:
    assert keep_count(256, 0.999) == 1  # floor(0.256) = 0 -> clamped to 1
    assert keep_count(1, 0.5) == 1
    assert keep_count(35, 0.8) == 7  # 35 * 0.2 = 7.000000000000001 in floats, floor 7


def _attn(B: int = 1, V: int = 1, Tq: int = 4, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.softmax(torch.randn(B, 2, Tq, V * T, generator=g), -1)


def test_stride_at_32_collapses_onto_two_columns_with_radius_7() -> None:
    out = select(_attn(), keep=32, grid=GRID, method="stride")
    # t_i = floor(i * 256 / 32) = 8 i: column 8 i mod 16 in {0, 8}, rows 0..15
    assert out.tolist() == [[8 * i for i in range(32)]]
    assert set((out % 16).flatten().tolist()) == {0, 8}
    # column 15 is 7 from column 8 and nothing is farther from {0, 8}
    assert coverage_radius(out, grid=GRID).item() == 7.0
    assert reference.coverage_radius(out, grid=GRID).item() == 7.0


def test_stride_at_38_covers_better_than_random_on_average() -> None:
    attn = _attn()
    stride = coverage_radius(select(attn, keep=38, grid=GRID, method="stride"), grid=GRID).item()
    radii = []
    for seed in range(200):
        out = select(attn, keep=38, grid=GRID, method="random", generator=torch.Generator().manual_seed(seed))
        radii.append(coverage_radius(out, grid=GRID).item())
    mean_random = sum(radii) / len(radii)
    assert stride < mean_random, (stride, mean_random)
    oracle = reference.coverage_radius(select(attn, keep=38, grid=GRID, method="stride"), grid=GRID).item()
    assert stride == pytest.approx(oracle, abs=1e-6)


def test_center_seeded_fps_of_a_4x4_region() -> None:
    # centroid (1.5, 1.5): the four middle cells tie at squared (doubled) distance 2 -> lowest index
    # 5 = (1, 1);
    # farthest from (1, 1) is (3, 3) = 15; then (0, 3) = 3 and (3, 0) = 12 tie at 5 -> 3, then 12
    assert fps_order_table(4, 4, "center")[:4] == (5, 15, 3, 12)
    cells = tuple((y, x) for y in range(4) for x in range(4))
    assert reference.fps(cells, "center")[:4] == (5, 15, 3, 12)
    # and select on a 4x4 view with a single region keeps exactly that prefix
    attn = torch.rand(1, 3, 16)
    for keep, prefix in [(1, [5]), (2, [5, 15]), (3, [3, 5, 15]), (4, [3, 5, 12, 15])]:
        assert select(attn, keep=keep, grid=(4, 4), regions=(1, 1)).tolist() == [prefix]


def test_keep_equal_to_regions_gives_every_region_its_center_seed() -> None:
    # keep = M = 16 on 16x16 with 4x4 regions: K' = 0, one token per region, each the seed (local (1, 1))
    expected = sorted((4 * i + 1) * 16 + 4 * j + 1 for i in range(4) for j in range(4))
    for seed in range(3):
        assert select(_attn(seed=seed), keep=16, grid=GRID).tolist() == [expected]


def _concentrated_on_region(region: int, B: int = 1) -> torch.Tensor:
    """Every query puts all its mass on region ``region`` of the 4x4 split (exactly 0 elsewhere)."""
    g = torch.Generator().manual_seed(3)
    bi, bj = divmod(region, 4)
    attn = torch.zeros(B, 2, 5, T)
    inside = torch.zeros(16, 16, dtype=torch.bool)
    inside[4 * bi:4 * bi + 4, 4 * bj:4 * bj + 4] = True
    values = torch.rand(B, 2, 5, 16, generator=g) + 0.1
    attn[..., inside.flatten()] = values / values.sum(-1, keepdim=True)
    return attn


def _expected_spill(region: int) -> list[int]:
    # SPEC step 3 by hand: n_region = 1 + floor(35) = 36 > 16 -> clip to 16, excess 20 to the 15 open regions
    # whose weights are all 0 -> capacities (all 16) as weights: 20/15 = 1.33 -> 1 each, the 5 missing go
    # to the 5 lowest-index open regions (equal fractional parts).
    n = [1] * 16
    n[region] = 16
    others = [r for r in range(16) if r != region]
    for r in others:
        n[r] += 1
    for r in others[:5]:
        n[r] += 1
    assert sum(n) == 51
    return n


@pytest.mark.parametrize("region", [0, 5, 15])
def test_allocation_spills_a_full_region_to_the_others(region: int) -> None:
    capacity = torch.full((16,), 16, dtype=torch.long)
    weights = torch.zeros(2, 1, 16, dtype=torch.float32)
    weights[:, :, region] = 1.0
    weights[1, :, region] = 123.0  # the scale of the weight does not matter
    n = allocate(weights, capacity, 51)
    assert n.shape == (2, 1, 16)
    for b in range(2):
        assert n[b, 0].tolist() == _expected_spill(region)
    # small but positive weights elsewhere: the region is still full, every other region >= 1, total 51
    weights = torch.full((1, 1, 16), 1e-3)
    weights[..., region] = 1.0
    n = allocate(weights, capacity, 51)[0, 0]
    assert n[region] == 16 and bool((n >= 1).all()) and int(n.sum()) == 51 and bool((n <= 16).all())


@pytest.mark.parametrize("region", [0, 5, 15])
@pytest.mark.parametrize("method", ["geoscaffold", "region_semantic", "region_stride", "region_fps_corner"])
def test_select_fills_the_attended_region_and_spills(region: int, method: str) -> None:
    attn = _concentrated_on_region(region)
    out = select(attn, keep=51, grid=GRID, method=method)
    rows, cols = out[0] // 16, out[0] % 16
    per_region = torch.bincount((rows // 4) * 4 + cols // 4, minlength=16)
    assert per_region.tolist() == _expected_spill(region)
    assert per_region[region] == 16 and bool((per_region >= 1).all()) and int(per_region.sum()) == 51
    assert torch.equal(out, reference.select(attn, keep=51, grid=GRID, method=method))


def test_coverage_radius_of_the_geoscaffold_scaffold_is_small() -> None:
    # 16 center seeds (keep = M): every cell is within sqrt(2^2 + 2^2) of the seed at local (1, 1)
    # of its 4x4 block
    out = select(_attn(), keep=16, grid=GRID)
    assert coverage_radius(out, grid=GRID).item() == pytest.approx(math.sqrt(8))
