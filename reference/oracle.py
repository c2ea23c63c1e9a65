"""Loop-based, float64, CPU oracle of SPEC.md: readable first, fast never.

Written straight from the spec, independently of ``geoscaffold_kernels`` (it shares no code with it),
so that the tests compare two implementations rather than one with itself. Allocation runs in exact
rational arithmetic (``fractions.Fraction``) on the float64 weights, so its rounding is the spec's.
"""

from __future__ import annotations

import functools
import math
from fractions import Fraction

import torch

PRESETS = (
    "geoscaffold",
    "fastv",
    "random",
    "stride",
    "global_fps",
    "stratified_random",
    "region_semantic",
    "region_stride",
    "region_stride_center",
    "region_fps_corner",
)


# ---------------------------------------------------------------------------------------------- geometry
def regions_of(h: int, w: int, nr: int, nc: int) -> list[tuple[tuple[int, int], ...]]:
    """Cells (row, col) of every region, region ``bi*nc + bj``, cells in row-major order."""
    rows = [(i * h) // nr for i in range(nr + 1)]
    cols = [(j * w) // nc for j in range(nc + 1)]
    out = []
    for bi in range(nr):
        for bj in range(nc):
            out.append(tuple((y, x) for y in range(rows[bi], rows[bi + 1]) for x in range(cols[bj], cols[bj + 1])))
    return out


@functools.cache
def fps(cells: tuple[tuple[int, int], ...], seed: str) -> tuple[int, ...]:
    """FPS order (positions into ``cells``) over row-major ``cells`` of one rectangle.

    Center seed: nearest to the centroid, compared in doubled integer coordinates. Then repeatedly the
    cell farthest from its nearest chosen cell (squared integer distances). Every tie: lower index.
    """
    if seed == "center":
        r0 = min(y for y, _ in cells)
        r1 = max(y for y, _ in cells) + 1
        c0 = min(x for _, x in cells)
        c1 = max(x for _, x in cells) + 1
        cy2, cx2 = r0 + r1 - 1, c0 + c1 - 1  # twice the centroid
        start = min(range(len(cells)), key=lambda i: ((2 * cells[i][0] - cy2) ** 2 + (2 * cells[i][1] - cx2) ** 2, i))
    else:
        start = 0
    order = [start]
    chosen = {start}
    # nearest[i]: squared distance from cell i to its nearest chosen cell
    nearest = [(y - cells[start][0]) ** 2 + (x - cells[start][1]) ** 2 for y, x in cells]
    while len(order) < len(cells):
        best, best_d = None, -1
        for i in range(len(cells)):
            if i not in chosen and nearest[i] > best_d:
                best, best_d = i, nearest[i]
        order.append(best)
        chosen.add(best)
        by, bx = cells[best]
        nearest = [min(d, (y - by) ** 2 + (x - bx) ** 2) for d, (y, x) in zip(nearest, cells)]
    return tuple(order)


# ------------------------------------------------------------------------------------------------ scores
def _clean(x: float) -> float:
    return x if math.isfinite(x) else 0.0


def view_rows(attn: list, b: int, v: int, T: int) -> list[list[float]]:
    """``A[q, t]`` (head mean, float64) of sample ``b``, view ``v``: Tq rows of T values; non-finite reads 0.

    ``attn`` is the input as nested lists (``tensor.double().tolist()``): [B][H][Tq][V*T] or [B][Tq][V*T].
    """
    sample = attn[b]
    if not isinstance(sample[0][0], list):  # already head-averaged: [Tq][V*T]
        return [[_clean(row[v * T + t]) for t in range(T)] for row in sample]
    H, Tq = len(sample), len(sample[0])
    rows = []
    for q in range(Tq):
        row = []
        for t in range(T):
            total = 0.0
            for h in range(H):
                total += sample[h][q][v * T + t]
            row.append(_clean(total / H))
        rows.append(row)
    return rows


def semantic_scores(rows: list[list[float]], valid: list[bool], rho: float) -> list[float]:
    T = len(rows[0])
    n = sum(valid)
    if n == 0:
        return [0.0] * T
    variance = {}
    for q, row in enumerate(rows):
        if valid[q]:
            mean = sum(row) / T
            variance[q] = sum((a - mean) ** 2 for a in row) / T
    m = max(1, math.floor(rho * n + 1e-9))
    kept = sorted(variance, key=lambda q: (-variance[q], q))[:m]
    return [_clean(sum(rows[q][t] for q in kept) / m) for t in range(T)]


def all_query_scores(rows: list[list[float]], valid: list[bool]) -> list[float]:
    T = len(rows[0])
    n = sum(valid)
    if n == 0:
        return [0.0] * T
    return [_clean(sum(rows[q][t] for q in range(len(rows)) if valid[q]) / n) for t in range(T)]


# ------------------------------------------------------------------------------------------- allocation
def split(weights: list[Fraction], caps: list[int], budget: int, open_: list[bool]) -> list[int]:
    """Floor of the proportional shares over open regions, then largest fractional parts (ties lower)."""
    total = sum(w for w, o in zip(weights, open_) if o)
    if total > 0:
        share = [w / total * budget if o else Fraction(0) for w, o in zip(weights, open_)]
    else:
        cap_total = sum(c for c, o in zip(caps, open_) if o)
        share = [Fraction(c, cap_total) * budget if o else Fraction(0) for c, o in zip(caps, open_)]
    add = [math.floor(x) for x in share]
    missing = budget - sum(add)
    by_fraction = sorted((r for r in range(len(caps)) if open_[r]), key=lambda r: (-(share[r] - add[r]), r))
    for r in by_fraction[:missing]:
        add[r] += 1
    return add


def allocate(weights: list[float], caps: list[int], keep: int) -> list[int]:
    M = len(caps)
    w = [Fraction(x) if math.isfinite(x) and x > 0 else Fraction(0) for x in weights]
    if keep < M:
        top = sorted(range(M), key=lambda r: (-w[r], r))[:keep]
        return [1 if r in top else 0 for r in range(M)]
    n = [1 + a for a in split(w, caps, keep - M, [True] * M)]
    while any(n[r] > caps[r] for r in range(M)):
        excess = sum(max(0, n[r] - caps[r]) for r in range(M))
        n = [min(n[r], caps[r]) for r in range(M)]
        open_ = [n[r] < caps[r] for r in range(M)]
        n = [a + b for a, b in zip(n, split(w, caps, excess, open_))]
    return n


# ---------------------------------------------------------------------------------------------- presets
def _pick_in_region(method: str, cells_tokens: list[int], cells: tuple[tuple[int, int], ...], count: int,
                    scores: list[float], keys: list[float] | None) -> list[int]:
    c = len(cells)
    if count == 0:
        return []
    if method == "geoscaffold":
        local = fps(cells, "center")[:count]
    elif method == "region_fps_corner":
        local = fps(cells, "corner")[:count]
    elif method == "region_semantic":
        local = sorted(range(c), key=lambda j: (-scores[cells_tokens[j]], j))[:count]
    elif method == "stratified_random":
        local = sorted(range(c), key=lambda j: (keys[cells_tokens[j]], j))[:count]
    elif method == "region_stride":
        local = [(i * c) // count for i in range(count)]
    elif method == "region_stride_center":
        j0 = fps(cells, "center")[0]
        local = [(j0 + (i * c) // count) % c for i in range(count)]
    else:
        raise ValueError(method)
    return [cells_tokens[j] for j in local]


def select(attn: torch.Tensor, *, keep: int, grid: tuple[int, int], num_views: int = 1,
           method: str = "geoscaffold", regions: tuple[int, int] = (4, 4), rho: float = 0.2,
           query_mask: torch.Tensor | None = None, random_keys: torch.Tensor | None = None) -> torch.Tensor:
    """Oracle of ``geoscaffold_kernels.select``. attn: [B, H, Tq, V*T] or [B, Tq, V*T] -> [B, V*keep].

    random_keys: [B, V, T] in [0, 1) for the random presets: a view keeps its smallest keys
    (``random``) or each region its smallest keys (``stratified_random``), ties to the lower token.
    """
    h, w = grid
    T = h * w
    B, Tq = attn.shape[0], attn.shape[-2]
    values = attn.double().tolist()
    out = []
    for b in range(B):
        valid = [True] * Tq if query_mask is None else [bool(query_mask[b, q]) for q in range(Tq)]
        sample = []
        for v in range(num_views):
            keys = None if random_keys is None else [float(random_keys[b, v, t]) for t in range(T)]
            if method == "stride":
                kept = [(i * T) // keep for i in range(keep)]
            elif method == "random":
                kept = sorted(range(T), key=lambda t: (keys[t], t))[:keep]
            elif method == "global_fps":
                cells = tuple((t // w, t % w) for t in range(T))
                kept = fps(cells, "center")[:keep]
            elif method == "fastv":
                s = all_query_scores(view_rows(values, b, v, T), valid)
                kept = sorted(range(T), key=lambda t: (-s[t], t))[:keep]
            else:
                parts = regions_of(h, w, *regions)
                tokens = [[y * w + x for y, x in cells] for cells in parts]
                caps = [len(cells) for cells in parts]
                if method == "stratified_random":
                    s = [0.0] * T
                    weights = [float(c) for c in caps]
                else:
                    s = semantic_scores(view_rows(values, b, v, T), valid, rho)
                    weights = [sum(s[t] for t in toks) for toks in tokens]
                n = allocate(weights, caps, keep)
                kept = []
                for r, cells in enumerate(parts):
                    kept += _pick_in_region(method, tokens[r], cells, n[r], s, keys)
            sample += [v * T + t for t in sorted(kept)]
        out.append(sample)
    return torch.tensor(out, dtype=torch.long).reshape(B, num_views * keep)


def coverage_radius(indices: torch.Tensor, *, grid: tuple[int, int], num_views: int = 1) -> torch.Tensor:
    """max over cells of the distance to the nearest kept cell, per sample and view: [B, V] float64."""
    h, w = grid
    T = h * w
    B = indices.shape[0]
    keep = indices.shape[1] // num_views
    out = torch.zeros(B, num_views, dtype=torch.float64)
    for b in range(B):
        for v in range(num_views):
            kept = [int(i) - v * T for i in indices[b, v * keep:(v + 1) * keep]]
            worst = 0.0
            for t in range(T):
                near = min(math.hypot(t // w - s // w, t % w - s % w) for s in kept)
                worst = max(worst, near)
            out[b, v] = worst
    return out
