"""The coverage-radius plot (``geoscaffold radius``): radius against pruning ratio, one line per preset."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from PIL import Image, ImageDraw

from .draw import MUTED, PALETTE, TEXT, font, text_size


def _nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    if hi <= lo:
        hi = lo + 1.0
    raw = (hi - lo) / max(1, n)
    mag = 10 ** math.floor(math.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=10 * mag)
    start = math.floor(lo / step) * step
    ticks = []
    t = start
    while t <= hi + 1e-9 * step:
        ticks.append(round(t, 10))
        t += step
    return ticks


def radius_plot(
    ratios: Sequence[float],
    series: Mapping[str, Sequence[float]],
    *,
    spread: Mapping[str, tuple[Sequence[float], Sequence[float]]] | None = None,
    title: str = "Coverage radius vs pruning ratio",
    subtitle: str | None = None,
    xlabel: str = "pruning ratio R",
    ylabel: str = "coverage radius (patches)",
    mark_x: Sequence[float] = (),
    emphasize: Sequence[str] = (),
    size: tuple[int, int] = (1000, 620),
) -> Image.Image:
    """Line plot of one curve per preset. ``spread[name] = (low, high)`` draws a shaded band (e.g. the
    min..max over seeds of a random preset). ``mark_x`` draws dashed vertical guides; the curves named in
    ``emphasize`` are drawn thicker."""
    W, H = size
    fig = Image.new("RGB", (W, H), (255, 255, 255))
    d = ImageDraw.Draw(fig, "RGBA")
    f_title, f_sub, f_lab, f_tick, f_leg = font(22), font(14), font(16), font(13), font(14)
    names = list(series)
    leg_w = max((text_size(d, n, f_leg)[0] for n in names), default=0) + 48
    left, right = 78, leg_w + 24
    top = (
        22
        + text_size(d, title, f_title)[1]
        + 12
        + ((text_size(d, subtitle, f_sub)[1] + 8) if subtitle else 0)
    )
    top += 20 if mark_x else 0
    bottom = 64
    x0, x1, y0, y1 = left, W - right, top, H - bottom  # plot box (y0 top)
    d.text((left, 18), title, fill=TEXT, font=f_title)
    if subtitle:
        d.text((left, 18 + text_size(d, title, f_title)[1] + 10), subtitle, fill=MUTED, font=f_sub)

    xs = [float(r) for r in ratios]
    vals = [float(v) for s in series.values() for v in s if math.isfinite(float(v))]
    if spread:
        for lo, hi in spread.values():
            vals += [float(v) for v in (*lo, *hi) if math.isfinite(float(v))]
    ymin, ymax = 0.0, (max(vals) if vals else 1.0) * 1.08
    xmin, xmax = (min(xs), max(xs)) if xs else (0.0, 1.0)
    if xmax <= xmin:
        xmin, xmax = xmin - 0.01, xmax + 0.01
    padx = (xmax - xmin) * 0.03
    xmin, xmax = xmin - padx, xmax + padx

    def X(v: float) -> float:
        return x0 + (v - xmin) / (xmax - xmin) * (x1 - x0)

    def Y(v: float) -> float:
        return y1 - (v - ymin) / (ymax - ymin) * (y1 - y0)

    # axes, grid, ticks
    for t in _nice_ticks(ymin, ymax, 6):
        if t > ymax:
            continue
        d.line([(x0, Y(t)), (x1, Y(t))], fill=(230, 230, 230), width=1)
        d.text((x0 - 8, Y(t)), f"{t:g}", fill=MUTED, font=f_tick, anchor="rm")
    for r in xs:
        d.line([(X(r), y1), (X(r), y1 + 5)], fill=MUTED, width=1)
    step = max(1, len(xs) // 6 + (1 if len(xs) > 12 else 0))
    for i, r in enumerate(xs):
        if i % step == 0 or i == len(xs) - 1:
            d.text((X(r), y1 + 8), f"{r:g}", fill=MUTED, font=f_tick, anchor="ma")
    for mx in mark_x:
        if xmin <= mx <= xmax:
            yy = y0
            while yy < y1:
                d.line([(X(mx), yy), (X(mx), min(y1, yy + 6))], fill=(120, 120, 120), width=1)
                yy += 11
            d.text((X(mx), y0 - 2), f"R={mx:g}", fill=MUTED, font=f_tick, anchor="md")
    d.rectangle([x0, y0, x1, y1], outline=(120, 120, 120), width=1)
    d.text(((x0 + x1) / 2, H - 22), xlabel, fill=TEXT, font=f_lab, anchor="ms")
    # rotated y label
    lw, lh = text_size(d, ylabel, f_lab)
    lab = Image.new("RGBA", (lw + 6, lh + 8), (255, 255, 255, 0))
    ImageDraw.Draw(lab).text((3, 0), ylabel, fill=TEXT, font=f_lab)
    lab = lab.rotate(90, expand=True)
    fig.paste(lab, (12, int((y0 + y1) / 2 - lab.height / 2)), lab)

    # bands, then lines
    for i, name in enumerate(names):
        col = PALETTE[i % len(PALETTE)]
        if spread and name in spread:
            lo, hi = spread[name]
            poly = [(X(x), Y(float(v))) for x, v in zip(xs, hi)] + [
                (X(x), Y(float(v))) for x, v in reversed(list(zip(xs, lo)))
            ]
            if len(poly) >= 3:
                d.polygon(poly, fill=(*col, 45))
    # emphasized curves last, so that they stay visible where curves coincide
    order = sorted(range(len(names)), key=lambda i: names[i] in emphasize)
    for i in order:
        name = names[i]
        col = PALETTE[i % len(PALETTE)]
        width = 4 if name in emphasize else 2
        pts = [(X(x), Y(float(v))) for x, v in zip(xs, series[name]) if math.isfinite(float(v))]
        if len(pts) >= 2:
            d.line(pts, fill=col, width=width, joint="curve")
        rad = 4 if name in emphasize else 3
        for px, py in pts:
            d.ellipse([px - rad, py - rad, px + rad, py + rad], fill=col)

    # legend
    lx, ly = x1 + 16, y0 + 4
    for i, name in enumerate(names):
        col = PALETTE[i % len(PALETTE)]
        width = 4 if name in emphasize else 2
        d.line([(lx, ly + 8), (lx + 26, ly + 8)], fill=col, width=width)
        d.ellipse([lx + 10, ly + 5, lx + 16, ly + 11], fill=col)
        d.text((lx + 34, ly + 8), name, fill=TEXT, font=f_leg, anchor="lm")
        ly += 24
    return fig
