"""Pictures of kept tokens, Pillow only: ``draw`` (tokens over images, heatmaps, figure layout), ``plots``
(the coverage-radius plot), ``scenes`` (a drawn tabletop stand-in for a camera image).

All functions take plain Python / numpy / torch data and return ``PIL.Image.Image`` objects; saving is the
caller's business (``img.save(path)``).
"""

from .draw import PALETTE, compose, draw_heatmap, draw_tokens, font, to_pil
from .plots import radius_plot
from .scenes import synthetic_scene

__all__ = [
    "PALETTE", "compose", "draw_heatmap", "draw_tokens", "font", "radius_plot", "synthetic_scene", "to_pil",
]
