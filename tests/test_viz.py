"""The drawing helpers: kept cells must be visibly different from dropped ones, figures must lay out."""

from __future__ import annotations

import pytest
from PIL import Image

from geoscaffold_kernels.viz import compose, draw_heatmap, draw_tokens, radius_plot, to_pil

GRID = (4, 6)  # deliberately not square
CELL = 10


def _center(t: int, w: int = GRID[1], cell: int = CELL) -> tuple[int, int]:
    r, c = divmod(t, w)
    return c * cell + cell // 2, r * cell + cell // 2


def test_bare_grid_fills_exactly_the_kept_cells():
    kept = [0, 7, 23]
    img = draw_tokens(kept, GRID, cell=CELL)
    assert img.size == (GRID[1] * CELL, GRID[0] * CELL)
    filled = {t for t in range(24) if img.getpixel(_center(t)) != img.getpixel(_center(1))}
    assert filled == set(kept)


def test_over_image_keeps_kept_cells_bright_and_dims_the_rest():
    white = Image.new("RGB", (123, 77), (255, 255, 255))  # odd size: resized to the grid
    img = draw_tokens([5, 12], GRID, image=white, cell=CELL)
    assert img.size == (60, 40)
    assert img.getpixel(_center(5)) == (255, 255, 255)
    assert img.getpixel(_center(12)) == (255, 255, 255)
    for t in (0, 6, 23):
        assert max(img.getpixel(_center(t))) < 150


@pytest.mark.parametrize("shape", [(3, 8, 8), (8, 8, 3)])
def test_to_pil_accepts_tensors_in_unit_range_and_signed_range(shape):
    torch = pytest.importorskip("torch")
    x = torch.zeros(shape)
    assert to_pil(x).getpixel((0, 0)) == (0, 0, 0)
    assert to_pil(x - 1).getpixel((0, 0)) == (0, 0, 0)  # [-1, 1] input: -1 is black
    assert to_pil(x + 1).getpixel((0, 0)) == (255, 255, 255)


def test_heatmap_orders_colors_by_value():
    vals = [0.0] * 24
    vals[3] = 1.0
    img = draw_heatmap(vals, GRID, cell=CELL)
    hot, cold = img.getpixel(_center(3)), img.getpixel(_center(0))
    assert sum(hot) > sum(cold) + 200


def test_compose_and_radius_plot_make_readable_figures():
    a = draw_tokens([1, 2], GRID, cell=CELL)
    fig = compose(
        [[a, a], [a, None]],
        col_titles=["x", "y"],
        row_titles=["view 0", "view 1"],
        title="T",
        captions=[["radius 1.00", ""], ["", ""]],
        footer="legend",
    )
    assert fig.width > 2 * a.width and fig.height > 2 * a.height
    plot = radius_plot(
        [0.7, 0.8, 0.9],
        {"a": [1.0, 2.0, 3.0], "b": [3.0, 2.0, 1.0]},
        spread={"a": ([0.5, 1.5, 2.5], [1.5, 2.5, 3.5])},
        mark_x=[0.8],
    )
    assert plot.size == (1000, 620)
    colors = {plot.getpixel((x, y)) for x in range(0, 1000, 7) for y in range(0, 620, 7)}
    assert len(colors) > 10  # curves, band, text were drawn
