"""Layout tables (``geoscaffold_kernels.layout``) against the oracle and SPEC step 2 / step 4 by hand."""

from __future__ import annotations

import pytest
import torch

import reference
from geoscaffold_kernels.layout import band_edges, center_seed, fps_order_table, view_layout
from reference.oracle import regions_of

SHAPES = [(1, 1), (1, 5), (4, 1), (2, 2), (3, 3), (4, 4), (3, 5), (4, 6), (5, 7), (6, 6), (7, 9), (16, 16)]


@pytest.mark.parametrize("seed", ["center", "corner"])
@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_fps_order_table_matches_oracle(shape: tuple[int, int], seed: str) -> None:
    rows, cols = shape
    cells = tuple((y, x) for y in range(rows) for x in range(cols))
    order = fps_order_table(rows, cols, seed)
    assert order == reference.fps(cells, seed)
    assert sorted(order) == list(range(rows * cols))
    if seed == "corner":
        assert order[0] == 0


def test_fps_order_is_translation_invariant_in_the_oracle() -> None:
    # the order depends only on the region's shape (SPEC step 4): an offset 3x5 block orders like one at 0
    block = tuple((y, x) for y in range(10, 13) for x in range(4, 9))
    assert reference.fps(block, "center") == fps_order_table(3, 5, "center")


@pytest.mark.parametrize("shape,seed", [((4, 4), 5), ((3, 3), 4), ((2, 2), 0), ((1, 5), 2), ((2, 5), 2),
                                        ((4, 6), 8), ((5, 7), 17)], ids=lambda x: str(x))
def test_center_seed_by_hand(shape, seed) -> None:
    # nearest cell to ((rows-1)/2, (cols-1)/2), ties to the lower row-major index
    assert center_seed(*shape) == seed
    assert fps_order_table(*shape, "center")[0] == seed


def test_unknown_seed_is_rejected() -> None:
    with pytest.raises(ValueError, match="seed"):
        fps_order_table(3, 3, "middle")


def test_band_edges_by_hand() -> None:
    assert band_edges(16, 4) == [0, 4, 8, 12, 16]
    assert band_edges(14, 4) == [0, 3, 7, 10, 14]  # uneven: 3, 4, 3, 4
    assert band_edges(18, 4) == [0, 4, 9, 13, 18]  # 4, 5, 4, 5
    assert band_edges(7, 5) == [0, 1, 2, 4, 5, 7]
    assert band_edges(5, 1) == [0, 5]
    assert band_edges(3, 3) == [0, 1, 2, 3]


@pytest.mark.parametrize("grid,regions", [((14, 18), (4, 4)), ((5, 7), (2, 5)), ((24, 24), (3, 3)),
                                          ((16, 16), (4, 4)), ((5, 7), (4, 4)), ((3, 3), (3, 3)),
                                          ((8, 8), (1, 1))],
                         ids=lambda x: "x".join(map(str, x)))
def test_view_layout_matches_oracle_regions(grid, regions) -> None:
    h, w = grid
    layout = view_layout(grid, regions)
    parts = regions_of(h, w, *regions)
    T, M = h * w, len(parts)
    assert layout.tokens == T and layout.num_regions == M
    assert layout.capacity.tolist() == [len(p) for p in parts]
    assert int(layout.capacity.sum()) == T
    for r, cells in enumerate(parts):
        tokens = [y * w + x for y, x in cells]
        assert layout.region[tokens].tolist() == [r] * len(tokens)
        assert layout.local[tokens].tolist() == list(range(len(tokens)))
        members = layout.members[r]
        assert members[: len(tokens)].tolist() == tokens and bool((members[len(tokens):] == T).all())
        center = reference.fps(cells, "center")
        corner = reference.fps(cells, "corner")
        assert [int(layout.center_rank[tokens[j]]) for j in center] == list(range(len(cells)))
        assert [int(layout.corner_rank[tokens[j]]) for j in corner] == list(range(len(cells)))
        assert int(layout.seed_local[r]) == center[0]
    whole = reference.fps(tuple((t // w, t % w) for t in range(T)), "center")
    assert [int(layout.global_rank[t]) for t in whole] == list(range(T))


def test_uneven_regions_on_14x18() -> None:
    layout = view_layout((14, 18), (4, 4))
    rows, cols = [3, 4, 3, 4], [4, 5, 4, 5]
    assert layout.capacity.tolist() == [r * c for r in rows for c in cols]
    assert len(set(layout.capacity.tolist())) > 1
    # token (2, 3) is in region 0, token (3, 4) (first row and column of the second bands) in region 5
    assert int(layout.region[2 * 18 + 3]) == 0 and int(layout.region[3 * 18 + 4]) == 5


def test_layout_on_device_copies_and_caches() -> None:
    from geoscaffold_kernels.layout import view_layout_on

    a = view_layout_on((5, 7), (2, 5), torch.device("cpu"))
    assert a is view_layout_on((5, 7), (2, 5), "cpu")
    assert torch.equal(a.region, view_layout((5, 7), (2, 5)).region)


def test_device_copies_builds_once_and_copies_once_per_device() -> None:
    from geoscaffold_kernels.device_cache import device_copies

    built = []

    @device_copies
    def table(n: int) -> torch.Tensor:
        built.append(n)
        return torch.arange(n)

    a = table(3, "cpu")
    assert a is table(3, torch.device("cpu")) and torch.equal(a, torch.arange(3))
    table(4, "cpu")
    assert built == [3, 4]
    assert table(3, "meta").device.type == "meta" and built == [3, 4]  # another device: a copy, no rebuild


def test_kernel_table_packs_the_layout() -> None:
    from geoscaffold_kernels.layout import KERNEL_TABLE_ROWS, kernel_table_on

    layout = view_layout((5, 7), (2, 3))
    table = kernel_table_on((5, 7), (2, 3), "cpu")
    assert table.dtype == torch.int32 and table.shape == (8, 35)
    assert torch.equal(table[KERNEL_TABLE_ROWS.index("center_rank")].long(), layout.center_rank)
    assert torch.equal(table[KERNEL_TABLE_ROWS.index("capacity")].long(), layout.capacity[layout.region])
    assert torch.equal(table[KERNEL_TABLE_ROWS.index("seed_local")].long(), layout.seed_local[layout.region])
    assert torch.equal(table[7, :6].long(), layout.capacity) and not table[7, 6:].any()
    assert kernel_table_on((5, 7), (2, 3), torch.device("cpu")) is table
