"""``coverage_radius`` rejects indices that do not fit its ``grid`` / ``num_views``, and needs memory linear
in the grid (it allocated a [T, keep] distance table: 6.9 GB at 256x256)."""

from __future__ import annotations

import math
import resource

import numpy as np
import pytest
import torch

from geoscaffold_kernels import coverage_radius, select


def test_forgotten_num_views_raises_and_says_so() -> None:
    attn = torch.rand(2, 3, 5, 3 * 16).softmax(-1)
    idx = select(attn, keep=4, grid=(4, 4), num_views=3)
    with pytest.raises(ValueError, match=r"indices.*outside view 0.*pass num_views"):
        coverage_radius(idx, grid=(4, 4))
    assert coverage_radius(idx, grid=(4, 4), num_views=3).shape == (2, 3)


@pytest.mark.parametrize(
    "indices, grid, num_views",
    [
        ([[0, 16]], (4, 4), 1),  # one past the grid
        ([[-1, 3]], (4, 4), 1),  # negative
        ([[3, 5]], (4, 4), 2),  # view 1's entry in view 0's columns
        ([[0, 32]], (4, 4), 2),  # view 1's entry past its columns
        ([[0, 20]], (3, 5), 1),
    ],
    ids=["past-grid", "negative", "view1-in-view0", "view1-past", "g3x5"],
)
def test_index_outside_its_view_raises(indices, grid, num_views) -> None:
    with pytest.raises(ValueError, match=r"indices\[0, \d\] = -?\d+ is outside view \d"):
        coverage_radius(torch.tensor(indices), grid=grid, num_views=num_views)


@pytest.mark.parametrize("num_views", [True, 1.0, "1", None], ids=["bool", "float", "str", "none"])
def test_num_views_of_the_wrong_type(num_views) -> None:
    with pytest.raises(TypeError, match="num_views"):
        coverage_radius(torch.tensor([[1, 3]]), grid=(4, 4), num_views=num_views)


def test_numpy_integers_are_python_integers() -> None:
    idx = torch.tensor([[0, 17]])
    expected = coverage_radius(idx, grid=(4, 4), num_views=2)
    got = coverage_radius(idx, grid=(np.int64(4), np.int32(4)), num_views=np.int64(2))
    assert torch.equal(got, expected)


def test_large_grid_needs_little_memory() -> None:
    g = torch.Generator().manual_seed(0)
    idx = torch.stack([torch.randperm(256 * 256, generator=g)[:6553] for _ in range(2)])
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    got = coverage_radius(idx, grid=(256, 256))
    grown_mib = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mib < 500, f"coverage_radius grew the peak memory by {grown_mib:.0f} MiB"
    # one kept corner: the far corner is sqrt(255^2 + 255^2) away
    assert coverage_radius(torch.tensor([[0]]), grid=(256, 256)).item() == pytest.approx(255 * math.sqrt(2))
    assert got.shape == (2, 1) and bool((got > 0).all())


def test_under_fake_tensors_it_gives_the_shape() -> None:
    from torch._subclasses.fake_tensor import FakeTensorMode

    with FakeTensorMode() as mode:
        idx = mode.from_tensor(torch.tensor([[0, 99]]))
        assert coverage_radius(idx, grid=(4, 4), num_views=2).shape == (1, 2)
