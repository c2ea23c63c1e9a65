"""Kept-token layouts of chosen presets at one pruning ratio (the paper's Figure 1b).

Without --image, each preset is drawn on a bare patch grid; with --image FILE [FILE ...], over those
images (one row per image, each image is one camera view). The content-dependent presets need text-to-visual
attention: with --policy CHECKPOINT it is the attention of a real pi0 / pi0.5 checkpoint at the anchor layer
(prompt --task); otherwise a synthetic attention (a few Gaussian blobs, seeded by --seed) is used and the
picture says so. The first column shows that attention as a heatmap. Under every panel: its coverage radius.

Writes viz.png and viz.json (kept indices and coverage radius per preset and view) to --out (--name
changes the file names).
"""

from __future__ import annotations

import argparse

from geoscaffold_kernels.cli._common import (
    CLIError,
    add_layout_arguments,
    bounded_int,
    check_regions,
    checkpoint_dir,
    device_arg,
    existing_file,
    out_dir,
    presets_arg,
    ratio_arg,
    resolve_device,
    resolve_dtype,
    write_json,
)

DEFAULT_PRESETS = "geoscaffold,fastv,random,stride"
# Bounds, so that no argument asks for gigabytes of picture: the picture holds (presets + 1) x views panels
# of grid x cell^2 pixels each (the default: 5 panels of 352 x 352).
MAX_CELL = 64
MAX_IMAGES = 16
MAX_PICTURE_PIXELS = 40_000_000
MAX_LAYER = 1000


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--presets",
        type=presets_arg,
        default=None,
        metavar="NAME[,NAME..]|all",
        help=f"presets to draw, one column each (default {DEFAULT_PRESETS})",
    )
    p.add_argument(
        "--ratio",
        type=ratio_arg,
        default=0.875,
        metavar="R",
        help="pruning ratio, 0 <= R < 1 (default 0.875)",
    )
    p.add_argument(
        "--image",
        type=existing_file,
        nargs="+",
        default=None,
        metavar="FILE",
        help=f"camera images to draw over (one view each, at most {MAX_IMAGES}); default: a bare grid",
    )
    p.add_argument(
        "--policy",
        type=checkpoint_dir,
        default=None,
        metavar="CHECKPOINT",
        help="local pi0 / pi0.5 checkpoint folder: take the attention from it (needs --image)",
    )
    p.add_argument("--task", default="pick up the object", help="language prompt for --policy")
    p.add_argument(
        "--layer",
        type=bounded_int(1, MAX_LAYER),
        default=2,
        metavar="N",
        help="anchor layer K for --policy (default 2; below the checkpoint's decoder layers)",
    )
    add_layout_arguments(p, grid_default=None, grid_help="patch grid of a view (default 16x16, or the checkpoint's)")
    p.add_argument(
        "--cell",
        type=bounded_int(2, MAX_CELL),
        default=22,
        metavar="N",
        help=f"pixels per patch in the picture (default 22, at least 2, at most {MAX_CELL}; the whole "
        f"picture: at most {MAX_PICTURE_PIXELS} pixels)",
    )
    p.add_argument("--no-regions", action="store_true", help="do not draw the region bands")
    p.add_argument(
        "--device", type=device_arg, default="auto", help="device for --policy (auto, cpu, cuda, cuda:N)"
    )
    p.add_argument(
        "--dtype", default="auto", choices=("auto", "float32", "bfloat16"), help="dtype for --policy"
    )
    p.add_argument("--out", default="geoscaffold-out", help="output folder (default ./geoscaffold-out)")
    p.add_argument("--name", default="viz", help="base name of the PNG and JSON written (default viz)")


def check_picture_size(panels: int, grid: tuple[int, int], cell: int) -> None:
    """Raise if ``panels`` panels of ``grid`` cells of ``cell`` pixels exceed ``MAX_PICTURE_PIXELS``."""
    pixels = panels * grid[0] * grid[1] * cell * cell
    if pixels > MAX_PICTURE_PIXELS:
        raise CLIError(
            f"the picture would have {pixels} pixels ({panels} panels of {grid[0]}x{grid[1]} cells of {cell} "
            f"pixels); at most {MAX_PICTURE_PIXELS}: use a smaller --cell, grid, fewer presets or images"
        )


def draw_layouts(
    kept: dict[str, list[list[int]]],
    grid: tuple[int, int],
    *,
    ratio: float,
    keep: int,
    images=None,
    attention=None,
    attention_label: str = "attention",
    radius: dict[str, list[float]] | None = None,
    regions: tuple[int, int] | None = (4, 4),
    row_titles: list[str] | None = None,
    title: str | None = None,
    footer: str | None = None,
    cell: int = 22,
):
    """The figure: rows = views, columns = [attention heatmap] + presets.

    kept[preset][view]: view-local kept token ids; attention[view]: [h*w] scores or None;
    radius[preset][view]: coverage radius shown under the panel."""
    from geoscaffold_kernels.viz import compose, draw_heatmap, draw_tokens

    names = list(kept)
    views = len(next(iter(kept.values())))
    cols, panels, caps = [], [], []
    if attention is not None:
        cols.append(attention_label)
    cols += names
    for v in range(views):
        img = images[v] if images is not None else None
        row, cap = [], []
        if attention is not None:
            row.append(draw_heatmap(attention[v], grid, image=img, cell=cell))
            cap.append("")
        for n in names:
            region_lines = (
                regions
                if (regions and (n == "geoscaffold" or n.startswith(("region_", "stratified"))))
                else None
            )
            row.append(draw_tokens(kept[n][v], grid, image=img, cell=cell, regions=region_lines))
            cap.append(f"radius {radius[n][v]:.2f}" if radius else "")
        panels.append(row)
        caps.append(cap)
    h, w = grid
    return compose(
        panels,
        col_titles=cols,
        row_titles=row_titles or ([] if views == 1 else [f"view {v}" for v in range(views)]),
        title=title or f"Kept tokens at R = {ratio:g}: {keep} of {h * w} per view",
        captions=caps,
        footer=footer,
    )


def run(args: argparse.Namespace) -> int:
    import torch

    from geoscaffold_kernels import coverage_radius, keep_count, select
    from geoscaffold_kernels.cli.radius import synthetic_attention

    presets = args.presets or presets_arg(DEFAULT_PRESETS)
    if not 0 < args.rho <= 1:
        raise CLIError(f"--rho {args.rho} is out of range (0, 1]")
    if not args.name or any(c in args.name for c in "/\\\0") or args.name.startswith("."):
        raise CLIError(f"--name {args.name!r} must be a plain file name without folders")
    if args.image is not None and len(args.image) > MAX_IMAGES:
        raise CLIError(f"--image got {len(args.image)} files; at most {MAX_IMAGES}")
    if args.policy is not None and args.image is None:
        raise CLIError("--policy needs --image FILE [FILE ...]: the camera images to run the checkpoint on")
    if args.image:
        from geoscaffold_kernels.cli._policy import read_images  # lazy: PIL only when pictures are read

        images = read_images(args.image)
    else:
        images = None
    out = out_dir(args.out)

    if args.policy is not None:
        from geoscaffold_kernels.cli._policy import checkpoint_attention

        device = resolve_device(args.device)
        dtype = resolve_dtype(args.dtype, device)
        print(f"device {device}, dtype {dtype}")
        attn, grid, query_mask = checkpoint_attention(
            args.policy, images, task=args.task, layer=args.layer, device=device, dtype=dtype
        )
        if args.grid is not None and tuple(args.grid) != tuple(grid):
            raise CLIError(
                f"--grid {args.grid[0]}x{args.grid[1]} does not match the checkpoint's {grid[0]}x{grid[1]}"
            )
        source = f"attention of {args.policy.name}, layer {args.layer - 1}"
    else:
        grid = args.grid or (16, 16)
        query_mask = None
        views = len(images) if images else 1
        T = grid[0] * grid[1]
        per_view = [synthetic_attention(1, grid, seed=args.seed + v) for v in range(views)]
        attn = torch.cat(per_view, dim=-1)  # [1, Tq, V*T]
        source = "synthetic attention (no --policy)"
    check_regions(args.regions, grid)
    h, w = grid
    T = h * w
    views = attn.shape[-1] // T
    check_picture_size((len(presets) + 1) * views, grid, args.cell)
    keep = keep_count(T, args.ratio)

    head_avg = attn.float().mean(1) if attn.dim() == 4 else attn.float()  # [1, Tq, V*T]
    if query_mask is not None:
        qm = query_mask.to(head_avg.dtype)[..., None]
        att_map = (head_avg * qm).sum(1) / qm.sum(1).clamp_min(1)
    else:
        att_map = head_avg.mean(1)
    att_views = [att_map[0, v * T : (v + 1) * T].tolist() for v in range(views)]

    kept: dict[str, list[list[int]]] = {}
    radius: dict[str, list[float]] = {}
    for n in presets:
        gen = torch.Generator().manual_seed(args.seed)
        idx = select(
            attn,
            keep=keep,
            grid=grid,
            num_views=views,
            method=n,
            regions=args.regions,
            rho=args.rho,
            query_mask=query_mask,
            generator=gen,
        )
        rad = coverage_radius(idx, grid=grid, num_views=views)[0].tolist()
        ids = idx[0].tolist()
        kept[n] = [[t - v * T for t in ids[v * keep : (v + 1) * keep]] for v in range(views)]
        radius[n] = [round(r, 4) for r in rad]

    fig = draw_layouts(
        kept,
        grid,
        ratio=args.ratio,
        keep=keep,
        images=images,
        attention=att_views,
        attention_label="attention",
        radius=radius,
        regions=None if args.no_regions else args.regions,
        row_titles=[p.name for p in args.image] if args.image and views > 1 else None,
        footer=f"{source}; blue lines: {args.regions[0]}x{args.regions[1]} regions; "
        f"bright / filled cells: kept tokens",
        cell=args.cell,
    )
    png = out / f"{args.name}.png"
    fig.save(png)
    data = {
        "ratio": args.ratio,
        "keep": keep,
        "grid": [h, w],
        "regions": list(args.regions),
        "rho": args.rho,
        "views": views,
        "attention": source,
        "images": [str(p) for p in args.image] if args.image else None,
        "presets": {n: {"kept": kept[n], "coverage_radius": radius[n]} for n in presets},
    }
    write_json(out / f"{args.name}.json", data)
    print(f"R = {args.ratio:g}: keep {keep} of {T} tokens per view, {views} view(s); {source}")
    width = max(len(n) for n in presets)
    for n in presets:
        print(f"  {n.ljust(width)}  coverage radius " + ", ".join(f"{r:.2f}" for r in radius[n]))
    print(f"wrote {png}")
    print(f"wrote {out / (args.name + '.json')}")
    return 0
