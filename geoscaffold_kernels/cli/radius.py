"""Coverage radius of every selection preset over a range of pruning ratios.

The coverage radius of a kept set S is the largest distance (in patches) from any cell of the view grid to
its nearest kept token (SPEC "Coverage radius"): small means no part of the image is far from a kept token.

Content-dependent presets (geoscaffold, fastv, region_*) need attention: they get a synthetic one, a few
Gaussian "objects" per sample at random places (--attention blobs, default) or flat attention
(--attention uniform). Every preset runs on --seeds samples; the random presets draw from a generator
seeded with --seed. The table shows the mean over samples; the JSON also has std, min and max.

Look at stride vs random between R = 0.85 and 0.875: on a 16 x 16 grid, keep = 32 makes the 1-D stride
step exactly 8, so stride keeps only columns 0 and 8 and its radius jumps above random's.

Writes radius.json and radius.png to --out.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from geoscaffold_kernels.cli._common import (
    MAX_RATIOS,
    CLIError,
    add_layout_arguments,
    bounded_int,
    check_regions,
    format_table,
    out_dir,
    presets_arg,
    ratios_arg,
    write_json,
)

DEFAULT_RATIOS = "0.7:0.95:0.025"
MAX_SEEDS = 4096
# Bounds of one run, so that no argument makes it take minutes or gigabytes: selections computed
# (presets x ratios x seeds x grid cells; the default run is 10 x 11 x 32 x 256 = 901120), and the synthetic
# attention held (seeds x grid cells, 16 queries of float32 each: 128 MiB at the bound).
MAX_WORK = 2**23
MAX_SAMPLE_CELLS = 2**21


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.epilog = (
        f"Bounds: presets x ratios x --seeds x grid cells at most {MAX_WORK} (the default run: 901120),\n"
        f"and --seeds x grid cells at most {MAX_SAMPLE_CELLS}, so that no argument makes a run take minutes\n"
        "or gigabytes."
    )
    p.add_argument(
        "--ratios",
        type=ratios_arg,
        default=ratios_arg(DEFAULT_RATIOS),
        metavar="R[,R..]|START:STOP:STEP",
        help=f"pruning ratios (default {DEFAULT_RATIOS}, stop included; at most {MAX_RATIOS} values)",
    )
    p.add_argument(
        "--presets",
        type=presets_arg,
        default=None,
        metavar="NAME[,NAME..]|all",
        help="presets to compare (default all)",
    )
    p.add_argument(
        "--seeds",
        type=bounded_int(1, MAX_SEEDS),
        default=32,
        metavar="N",
        help=f"samples per preset and ratio (default 32, at most {MAX_SEEDS}; see the work bound below)",
    )
    add_layout_arguments(p, grid_default=(16, 16), grid_help="patch grid of a view (default 16x16)")
    p.add_argument(
        "--attention",
        choices=("blobs", "uniform"),
        default="blobs",
        help="synthetic attention for the content-dependent presets (default blobs)",
    )
    p.add_argument("--out", default="geoscaffold-out", help="output folder (default ./geoscaffold-out)")
    p.add_argument("--no-plot", action="store_true", help="do not write radius.png")


def synthetic_attention(
    batch: int, grid: tuple[int, int], *, queries: int = 16, kind: str = "blobs", seed: int = 0
):
    """Text-to-visual attention ``[batch, queries, h*w]`` with a few Gaussian blobs per sample.

    A quarter of the queries look at the blobs (high variance over tokens), the rest are near flat, so the
    semantic query selection has something to select. Rows sum to 0.5 (the other half of the softmax mass
    would sit on text keys)."""
    import torch

    h, w = grid
    T = h * w
    if kind == "uniform":
        return torch.full((batch, queries, T), 0.5 / T)
    g = torch.Generator().manual_seed(seed)
    ys = torch.arange(h, dtype=torch.float32).repeat_interleave(w)
    xs = torch.arange(w, dtype=torch.float32).repeat(h)
    logits = torch.zeros(batch, T)
    for _ in range(3):
        cy = torch.rand(batch, 1, generator=g) * (h - 1)
        cx = torch.rand(batch, 1, generator=g) * (w - 1)
        sig = 1.0 + torch.rand(batch, 1, generator=g) * max(1.0, min(h, w) / 6)
        amp = 2.0 + 3.0 * torch.rand(batch, 1, generator=g)
        logits = logits + amp * torch.exp(-((ys - cy) ** 2 + (xs - cx) ** 2) / (2 * sig**2))
    focused = max(1, queries // 4)
    temp = torch.ones(queries)
    temp[focused:] = 0.05
    noise = 0.3 * torch.randn(batch, queries, T, generator=g)
    a = torch.softmax(logits[:, None, :] * temp[None, :, None] + noise, dim=-1)
    return 0.5 * a


def compute(
    ratios: list[float],
    presets: list[str],
    *,
    seeds: int,
    seed: int,
    grid: tuple[int, int],
    regions: tuple[int, int],
    rho: float,
    attention: str,
    progress: bool = True,
) -> dict:
    """Coverage radius ``[seeds]`` per preset and ratio; returns the JSON-ready summary."""
    import torch

    from geoscaffold_kernels import coverage_radius, keep_count, select
    from geoscaffold_kernels.cli.progress import Progress
    from geoscaffold_kernels.presets import PRESETS

    T = grid[0] * grid[1]
    attn = synthetic_attention(seeds, grid, kind=attention, seed=seed)
    keeps = [keep_count(T, r) for r in ratios]
    out: dict = {name: {"mean": [], "std": [], "min": [], "max": []} for name in presets}
    with Progress("coverage radius", total=len(presets) * len(ratios)) if progress else _Null() as bar:
        for name in presets:
            gen = torch.Generator().manual_seed(seed)
            for keep in keeps:
                idx = select(
                    attn,
                    keep=keep,
                    grid=grid,
                    num_views=1,
                    method=name,
                    regions=regions,
                    rho=rho,
                    generator=gen,
                )
                rad = coverage_radius(idx, grid=grid, num_views=1).reshape(-1).double()
                out[name]["mean"].append(round(rad.mean().item(), 4))
                out[name]["std"].append(round(rad.std(unbiased=False).item(), 4))
                out[name]["min"].append(round(rad.min().item(), 4))
                out[name]["max"].append(round(rad.max().item(), 4))
                bar.update()
    return {
        "grid": list(grid),
        "tokens_per_view": T,
        "regions": list(regions),
        "rho": rho,
        "samples": seeds,
        "seed": seed,
        "attention": attention,
        "ratios": ratios,
        "keep": keeps,
        "presets": {n: {"random": PRESETS[n].random, **v} for n, v in out.items()},
    }


class _Null:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return None

    def update(self, *a, **k):
        return None


def reversal(result: dict, a: str = "stride", b: str = "random") -> list[dict]:
    """Ratios where the order of presets a and b flips between consecutive ratios."""
    p = result["presets"]
    if a not in p or b not in p:
        return []
    flips = []
    r = result["ratios"]
    for i in range(len(r) - 1):
        d0 = p[a]["mean"][i] - p[b]["mean"][i]
        d1 = p[a]["mean"][i + 1] - p[b]["mean"][i + 1]
        if (d0 < 0) != (d1 < 0):
            flips.append(
                {
                    "from": r[i],
                    "to": r[i + 1],
                    a: [p[a]["mean"][i], p[a]["mean"][i + 1]],
                    b: [p[b]["mean"][i], p[b]["mean"][i + 1]],
                }
            )
    return flips


def stride_random_note(result: dict, at: tuple[float, float] = (0.85, 0.875)) -> str | None:
    """One line on the stride / random order at the two ratios of the paper's reversal."""
    p, r = result["presets"], result["ratios"]
    if "stride" not in p or "random" not in p:
        return None
    idx = [next((i for i, x in enumerate(r) if math.isclose(x, a)), None) for a in at]
    if None in idx:
        return None
    parts = []
    for a, i in zip(at, idx):
        s, m = p["stride"]["mean"][i], p["random"]["mean"][i]
        parts.append(f"R={a:g}: stride {s:.2f} {'<' if s < m else '>' if s > m else '='} random {m:.2f}")
    return "stride vs random: " + "; ".join(parts)


def table(result: dict) -> str:
    cols = ["preset", *(f"{r:g}" for r in result["ratios"])]
    rows = [["keep/view", *result["keep"]]]
    for name, v in result["presets"].items():
        rows.append([name + (" *" if v["random"] else ""), *v["mean"]])
    return format_table(cols, rows, floatfmt=".2f")


def check_work(presets: list[str], ratios: list[float], seeds: int, grid: tuple[int, int]) -> None:
    """Raise if the run would exceed ``MAX_WORK`` or ``MAX_SAMPLE_CELLS`` (named in --help)."""
    cells = grid[0] * grid[1]
    if seeds * cells > MAX_SAMPLE_CELLS:
        raise CLIError(
            f"--seeds {seeds} x --grid {grid[0]}x{grid[1]} = {seeds * cells} sample cells; at most "
            f"{MAX_SAMPLE_CELLS}: use fewer seeds or a smaller grid"
        )
    work = len(presets) * len(ratios) * seeds * cells
    if work > MAX_WORK:
        raise CLIError(
            f"{len(presets)} preset(s) x {len(ratios)} ratio(s) x --seeds {seeds} x {cells} grid cells = "
            f"{work} token-samples; at most {MAX_WORK}: use fewer presets, ratios or seeds, or a smaller grid"
        )


def run(args: argparse.Namespace) -> int:
    if not 0 < args.rho <= 1:
        raise CLIError(f"--rho {args.rho} is out of range (0, 1]")
    check_regions(args.regions, args.grid)
    presets = args.presets or presets_arg("all")
    check_work(presets, args.ratios, args.seeds, args.grid)
    out = out_dir(args.out)
    res = compute(
        args.ratios,
        presets,
        seeds=args.seeds,
        seed=args.seed,
        grid=args.grid,
        regions=args.regions,
        rho=args.rho,
        attention=args.attention,
    )
    res["reversals"] = {"stride_vs_random": reversal(res)}
    h, w = args.grid
    print(
        f"Coverage radius in patches (grid {h}x{w}, regions {args.regions[0]}x{args.regions[1]}, "
        f"{args.seeds} samples, {args.attention} attention; * = random preset, mean over samples)"
    )
    print(table(res))
    note = stride_random_note(res)
    if note:
        print(note)
    json_path = Path(out) / "radius.json"
    write_json(json_path, res)
    print(f"wrote {json_path}")
    if not args.no_plot:
        from geoscaffold_kernels.viz import radius_plot

        series = {n: v["mean"] for n, v in res["presets"].items()}
        spread = {
            n: ([m - s for m, s in zip(v["mean"], v["std"])], [m + s for m, s in zip(v["mean"], v["std"])])
            for n, v in res["presets"].items()
            if v["random"]
        }
        marks = [x for x in (0.85, 0.875) if any(math.isclose(x, r) for r in args.ratios)]
        img = radius_plot(
            args.ratios,
            series,
            spread=spread,
            title="Coverage radius vs pruning ratio",
            subtitle=f"{h}x{w} grid, {args.regions[0]}x{args.regions[1]} regions, "
            f"mean of {args.seeds} samples "
            f"(bands: random presets +-1 std), {args.attention} attention",
            mark_x=marks,
            emphasize=[n for n in ("geoscaffold", "stride", "random") if n in series],
        )
        png = Path(out) / "radius.png"
        img.save(png)
        print(f"wrote {png}")
    return 0
