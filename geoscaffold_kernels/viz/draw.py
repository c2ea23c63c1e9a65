"""Drawing: kept tokens over camera images (or a bare grid), attention heatmaps and the figure layout.
Pillow only (no matplotlib).

All functions take plain Python / numpy / torch data and return ``PIL.Image.Image`` objects; saving is the
caller's business (``img.save(path)``).

Token ``t`` of a view sits at row ``t // w``, column ``t % w`` of its ``h x w`` patch grid (SPEC "Terms").
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from functools import cache

from PIL import Image, ImageDraw, ImageFont

from geoscaffold_kernels.layout import band_edges

# Tableau 10: distinguishable, and readable on white.
PALETTE = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
]
KEPT = (255, 255, 255)  # inner outline of a kept cell over an image
KEPT_FILL = (230, 120, 20)  # fill of a kept cell on a bare grid
EMPTY_FILL = (236, 236, 236)
GRID_LINE = (200, 200, 200)
REGION_LINE = (40, 90, 200)
TEXT = (20, 20, 20)
MUTED = (90, 90, 90)


@cache
def font(size: int = 14) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    """Pillow's bundled scalable font at ``size`` px (falls back to the bitmap font without FreeType)."""
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError, ImportError):  # pragma: no cover - Pillow without FreeType
        return ImageFont.load_default()


def text_size(draw: ImageDraw.ImageDraw, text: str, f) -> tuple[int, int]:
    x0, y0, x1, y1 = draw.textbbox((0, 0), text, font=f)
    return x1 - x0, y1 - y0


def to_pil(image) -> Image.Image:
    """A camera image as RGB ``PIL.Image``: accepts PIL images, ``[3, H, W]`` / ``[H, W, 3]`` tensors or
    arrays in [0, 1] (float) or [0, 255] (uint8), and [-1, 1] floats (SigLIP-normalized)."""
    if isinstance(image, Image.Image):
        return image.convert("RGB")
    import numpy as np

    a = image.detach().float().cpu().numpy() if hasattr(image, "detach") else np.asarray(image)
    while a.ndim > 3 and a.shape[0] == 1:  # [1, 3, H, W]
        a = a[0]
    if a.ndim == 3 and a.shape[0] in (1, 3) and a.shape[-1] not in (1, 3):
        a = a.transpose(1, 2, 0)
    if a.ndim == 2:
        a = a[..., None]
    if a.shape[-1] == 1:
        a = a.repeat(3, axis=-1)
    if a.dtype != np.uint8:
        a = a.astype(np.float32)
        if a.min() < -1e-3:  # [-1, 1]
            a = (a + 1.0) / 2.0
        if a.max() <= 1.0 + 1e-3:
            a = a * 255.0
        a = np.clip(a, 0, 255).round().astype(np.uint8)
    return Image.fromarray(np.ascontiguousarray(a[..., :3]), "RGB")


def draw_tokens(
    kept: Sequence[int],
    grid: tuple[int, int],
    *,
    image=None,
    cell: int = 20,
    regions: tuple[int, int] | None = None,
    color: tuple[int, int, int] | None = None,
) -> Image.Image:
    """One view with its kept tokens highlighted.

    kept:    view-local token ids (0 <= t < h*w) that survive pruning.
    grid:    (h, w) patch grid.
    image:   optional camera image (anything :func:`to_pil` takes); it is resized to ``w*cell x h*cell``.
             Dropped cells are darkened and desaturated; kept cells stay bright with a coloured outline.
             Without an image, kept cells are filled on a light grid.
    regions: optional (nr, nc): draw the region bands of SPEC step 2 as blue lines.
    """
    h, w = grid
    W, H = w * cell, h * cell
    keep = {int(t) for t in kept}
    if image is not None:
        base = to_pil(image).resize((W, H), Image.BILINEAR)
        gray = base.convert("L").convert("RGB")
        dim = Image.blend(gray, Image.new("RGB", (W, H), (0, 0, 0)), 0.55)
        mask = Image.new("L", (W, H), 0)
        md = ImageDraw.Draw(mask)
        for t in keep:
            r, c = divmod(t, w)
            md.rectangle([c * cell, r * cell, (c + 1) * cell - 1, (r + 1) * cell - 1], fill=255)
        out = Image.composite(base, dim, mask)
        d = ImageDraw.Draw(out)
        for x in range(1, w):
            d.line([(x * cell, 0), (x * cell, H - 1)], fill=(70, 70, 70), width=1)
        for y in range(1, h):
            d.line([(0, y * cell), (W - 1, y * cell)], fill=(70, 70, 70), width=1)
        # two-tone outline (dark outside, light inside) stays visible over any image colour
        inner = color or KEPT
        lw = max(1, cell // 12)
        for t in keep:
            r, c = divmod(t, w)
            box = [c * cell, r * cell, (c + 1) * cell - 1, (r + 1) * cell - 1]
            d.rectangle(box, outline=(0, 0, 0), width=1)
            d.rectangle([box[0] + 1, box[1] + 1, box[2] - 1, box[3] - 1], outline=inner, width=lw)
    else:
        out = Image.new("RGB", (W, H), EMPTY_FILL)
        d = ImageDraw.Draw(out)
        fill = color or KEPT_FILL
        pad = max(1, cell // 12)
        for t in keep:
            r, c = divmod(t, w)
            d.rectangle(
                [c * cell + pad, r * cell + pad, (c + 1) * cell - 1 - pad, (r + 1) * cell - 1 - pad],
                fill=fill,
            )
        for x in range(w + 1):
            d.line([(min(x * cell, W - 1), 0), (min(x * cell, W - 1), H - 1)], fill=GRID_LINE, width=1)
        for y in range(h + 1):
            d.line([(0, min(y * cell, H - 1)), (W - 1, min(y * cell, H - 1))], fill=GRID_LINE, width=1)
    if regions is not None:
        lw = max(2, cell // 8)
        for y in band_edges(h, regions[0])[1:-1]:
            d.line([(0, y * cell), (W - 1, y * cell)], fill=REGION_LINE, width=lw)
        for x in band_edges(w, regions[1])[1:-1]:
            d.line([(x * cell, 0), (x * cell, H - 1)], fill=REGION_LINE, width=lw)
    return out


def _colormap(x: float) -> tuple[int, int, int]:
    """A perceptually ordered dark-blue -> teal -> yellow ramp (viridis-like), x in [0, 1]."""
    stops = [
        (0.0, (68, 1, 84)),
        (0.25, (59, 82, 139)),
        (0.5, (33, 145, 140)),
        (0.75, (94, 201, 98)),
        (1.0, (253, 231, 37)),
    ]
    x = min(1.0, max(0.0, x))
    for (x0, c0), (x1, c1) in itertools.pairwise(stops):
        if x <= x1:
            f = (x - x0) / (x1 - x0)
            return tuple(round(a + (b - a) * f) for a, b in zip(c0, c1))  # type: ignore[return-value]
    return stops[-1][1]


def draw_heatmap(
    values: Sequence[float], grid: tuple[int, int], *, image=None, cell: int = 20
) -> Image.Image:
    """Per-token scores (e.g. the text-to-visual attention of one view) as a heatmap, blended over the
    camera image when given. values: [h*w], any scale (min-max normalized for display)."""
    h, w = grid
    vals = [float(v) if math.isfinite(float(v)) else 0.0 for v in values]
    lo, hi = min(vals), max(vals)
    span = hi - lo if hi > lo else 1.0
    heat = Image.new("RGB", (w, h))
    heat.putdata([_colormap((v - lo) / span) for v in vals])
    heat = heat.resize((w * cell, h * cell), Image.NEAREST)
    if image is not None:
        base = to_pil(image).resize(heat.size, Image.BILINEAR)
        heat = Image.blend(base, heat, 0.6)
    return heat


def compose(
    panels: Sequence[Sequence[Image.Image | None]],
    *,
    col_titles: Sequence[str] = (),
    row_titles: Sequence[str] = (),
    title: str | None = None,
    subtitle: str | None = None,
    col_subtitles: Sequence[str] = (),
    captions: Sequence[Sequence[str | None]] | None = None,
    footer: str | None = None,
    gap: int = 14,
    margin: int = 18,
) -> Image.Image:
    """Lay ``panels[row][col]`` out as a figure on white, with a title, column titles (and optional second
    lines) above, row titles on the left, ``captions[row][col]`` under each panel (e.g. its coverage radius)
    and a footer line (e.g. a legend). ``None`` leaves a cell or caption empty."""
    rows = len(panels)
    cols = max((len(r) for r in panels), default=0)
    imgs = [p for r in panels for p in r if p is not None]
    if not imgs:
        raise ValueError("compose: no panel to draw")
    pw = max(i.width for i in imgs)
    ph = max(i.height for i in imgs)
    f_title, f_sub, f_col, f_row = font(22), font(15), font(17), font(16)
    probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    row_w = max((text_size(probe, t, f_row)[0] for t in row_titles), default=0)
    row_w = row_w + gap if row_w else 0
    col_h = (text_size(probe, "Ag", f_col)[1] + 8) if col_titles else 0
    col_h += (text_size(probe, "Ag", f_sub)[1] + 6) if col_subtitles else 0
    head_h = 0
    if title:
        head_h += text_size(probe, title, f_title)[1] + 10
    if subtitle:
        head_h += text_size(probe, subtitle, f_sub)[1] + 8
    head_h += 6 if head_h else 0
    cap_h = (text_size(probe, "Ag", f_sub)[1] + 8) if captions and any(c for r in captions for c in r) else 0
    foot_h = (text_size(probe, footer, f_sub)[1] + 12) if footer else 0
    W = margin * 2 + row_w + cols * pw + (cols - 1) * gap
    H = margin * 2 + head_h + col_h + rows * (ph + cap_h) + (rows - 1) * gap + foot_h
    if title:
        W = max(W, margin * 2 + text_size(probe, title, f_title)[0])
    if subtitle:
        W = max(W, margin * 2 + text_size(probe, subtitle, f_sub)[0])
    if footer:
        W = max(W, margin * 2 + text_size(probe, footer, f_sub)[0])
    fig = Image.new("RGB", (W, H), (255, 255, 255))
    d = ImageDraw.Draw(fig)
    y = margin
    if title:
        d.text((margin, y), title, fill=TEXT, font=f_title)
        y += text_size(d, title, f_title)[1] + 10
    if subtitle:
        d.text((margin, y), subtitle, fill=MUTED, font=f_sub)
        y += text_size(d, subtitle, f_sub)[1] + 8
    y0 = margin + head_h
    x0 = margin + row_w
    for c in range(cols):
        cx = x0 + c * (pw + gap) + pw // 2
        yy = y0
        if c < len(col_titles):
            d.text((cx, yy), col_titles[c], fill=TEXT, font=f_col, anchor="ma")
        if col_titles:
            yy += text_size(d, "Ag", f_col)[1] + 8
        if c < len(col_subtitles) and col_subtitles[c]:
            d.text((cx, yy), col_subtitles[c], fill=MUTED, font=f_sub, anchor="ma")
    for r, row in enumerate(panels):
        py = y0 + col_h + r * (ph + cap_h + gap)
        if r < len(row_titles):
            d.text((margin + row_w - gap, py + ph // 2), row_titles[r], fill=TEXT, font=f_row, anchor="rm")
        for c, p in enumerate(row):
            if p is None:
                continue
            px = x0 + c * (pw + gap)
            fig.paste(p, (px + (pw - p.width) // 2, py + (ph - p.height) // 2))
            d.rectangle([px - 1, py - 1, px + p.width, py + p.height], outline=(160, 160, 160))
            if captions and r < len(captions) and c < len(captions[r]) and captions[r][c]:
                d.text((px + pw // 2, py + ph + 5), captions[r][c], fill=MUTED, font=f_sub, anchor="ma")
    if footer:
        d.text((margin, H - margin - foot_h + 10), footer, fill=MUTED, font=f_sub)
    return fig
