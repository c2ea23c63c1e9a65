"""Sweep the fused kernel's launch knobs (warps, tile size, programs per SM) on a GPU and pick one setting.

    python benchmarks/tune_kernel.py --out OUT [--budget-s 110]

For every setting of ``launch.NUM_WARPS`` x ``launch.TILE_ELEMENTS`` x ``launch.PROGRAMS_PER_SM`` it checks
the kernel against the PyTorch path (a setting that changes any index is discarded) and takes the
CUDA-graph-replayed median of GeoScaffold's selection on the shapes that matter (pi0.5 at B = 1, 8, 64 and a
24x24 grid at B = 64). The winner minimizes the geometric mean over those shapes. Writes
``OUT/tune.json`` (every measurement, registers and spills of each compiled variant) and ``OUT/best.env``
(``export GEOSCAFFOLD_...`` lines, to run bench_kernel.py with the winner before adopting it as the default).

First, at the default knobs, it decomposes the kernel's time by preset on the same shapes: ``stride`` reads
no attention (launch + a trivial finish: the floor), ``fastv`` streams the attention without writing the
head-averaged rows, ``region_stride`` adds those rows, the query top-m and the allocation, and ``geoscaffold``
differs from it only by the order-table lookup.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import pathlib
import sys
import time

import torch
from triton.testing import do_bench_cudagraph

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from geoscaffold_kernels import keep_count, launch, select
from geoscaffold_kernels.kernels.select_kernel import geoscaffold_select_kernel

SHAPES = [(1, 3, 200, (16, 16)), (8, 3, 200, (16, 16)), (64, 3, 200, (16, 16)), (64, 3, 200, (24, 24))]
WARPS = (4, 8, 2)
TILES = (2048, 4096, 8192, 16384)
PROGRAMS_PER_SM = (4, 2, 8, 1)


def sweep_order(default: tuple[int, int, int]) -> list[tuple[int, int, int]]:
    """(warps, tile, programs per SM) settings, the default first, then every warps x tile pair at the
    default programs per SM (the knobs registers and tile shapes depend on), then the rest: a sweep cut
    short by its budget has still covered the settings most likely to matter."""
    first = [(w, t, default[2]) for t in TILES for w in WARPS]
    rest = list(itertools.product(WARPS, TILES, PROGRAMS_PER_SM))
    ordered = [default] + first + rest
    return list(dict.fromkeys(ordered))


def graph_us(fn) -> float:
    """CUDA-graph-replayed median of ``fn()`` in microseconds."""
    return round(do_bench_cudagraph(fn, rep=20, return_mode="median") * 1e3, 2)


def compiled_variants() -> list[dict]:
    """Registers, spills and shared memory of every compiled specialization (best effort across versions)."""
    found = []
    try:
        for cache in geoscaffold_select_kernel.device_caches.values():
            for key, kernel in cache[0].items():
                found.append({"key": str(key)[:200], "n_regs": getattr(kernel, "n_regs", None),
                              "n_spills": getattr(kernel, "n_spills", None),
                              "shared": getattr(kernel.metadata, "shared", None),
                              "num_warps": getattr(kernel.metadata, "num_warps", None)})
    except Exception as exc:  # noqa: BLE001  (introspection only)
        found.append({"error": f"{type(exc).__name__}: {exc}"})
    return found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument("--budget-s", type=float, default=110.0, help="stop sweeping after this many seconds")
    args = parser.parse_args()
    started = time.perf_counter()
    inputs = []
    for B, V, Tq, grid in SHAPES:
        g = torch.Generator(device="cuda").manual_seed(0)
        T = grid[0] * grid[1]
        attn = torch.randn(B, 8, Tq, V * T, device="cuda", generator=g).softmax(-1).to(torch.bfloat16)
        qmask = torch.ones(B, Tq, dtype=torch.bool, device="cuda")
        qmask[:, Tq * 3 // 4:] = False
        kw = {"keep": keep_count(T, 0.8), "grid": grid, "num_views": V, "query_mask": qmask, "check_finite": False}
        inputs.append((attn, kw, select(attn, backend="torch", **kw)))
    decomposition = {}
    for method in ("stride", "fastv", "region_stride", "geoscaffold"):
        decomposition[method] = [
            graph_us(lambda attn=attn, kw=kw, method=method: select(attn, backend="triton", method=method, **kw))
            for attn, kw, _ in inputs]
        print(f"decomposition {method:14s} {decomposition[method]} us", flush=True)
    results = []
    default = (launch.NUM_WARPS, launch.TILE_ELEMENTS, launch.PROGRAMS_PER_SM)
    settings = sweep_order(default)
    for warps, tile, pps in settings:
        if time.perf_counter() - started > args.budget_s:
            print(f"budget reached after {len(results)} settings", flush=True)
            break
        launch.NUM_WARPS, launch.TILE_ELEMENTS, launch.PROGRAMS_PER_SM = warps, tile, pps
        row = {"num_warps": warps, "tile_elements": tile, "programs_per_sm": pps, "us": [], "exact": True}
        try:
            for attn, kw, expected in inputs:
                fn = lambda attn=attn, kw=kw: select(attn, backend="triton", **kw)
                row["exact"] &= bool(torch.equal(fn(), expected))
                row["us"].append(graph_us(fn))
        except Exception as exc:  # noqa: BLE001  (a setting that fails to compile or launch is skipped)
            row["error"] = f"{type(exc).__name__}: {str(exc)[:200]}"
        results.append(row)
        print(row, flush=True)
    launch.NUM_WARPS, launch.TILE_ELEMENTS, launch.PROGRAMS_PER_SM = default
    ok = [r for r in results if r["exact"] and "error" not in r and len(r["us"]) == len(SHAPES)]
    for r in ok:
        r["geomean_us"] = round(math.exp(sum(math.log(u) for u in r["us"]) / len(r["us"])), 2)
    best = min(ok, key=lambda r: r["geomean_us"]) if ok else None
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = {"card": torch.cuda.get_device_name(), "torch": torch.__version__, "shapes": [list(s) for s in SHAPES],
              "default": dict(zip(("num_warps", "tile_elements", "programs_per_sm"), default)), "best": best,
              "decomposition_us": decomposition, "results": results, "compiled": compiled_variants()}
    (out / "tune.json").write_text(json.dumps(report, indent=1))
    if best is not None:
        (out / "best.env").write_text(f"export GEOSCAFFOLD_NUM_WARPS={best['num_warps']} "
                                      f"GEOSCAFFOLD_TILE_ELEMENTS={best['tile_elements']} "
                                      f"GEOSCAFFOLD_PROGRAMS_PER_SM={best['programs_per_sm']}\n")
    print("default:", next((r for r in results if (r["num_warps"], r["tile_elements"], r["programs_per_sm"])
                            == default), None))
    print("best:", best)
    for variant in report["compiled"]:
        print(variant)


if __name__ == "__main__":
    main()
