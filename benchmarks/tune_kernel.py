"""Sweep the fused kernel's launch configuration (warps, tile size, programs per SM, head loop) on a GPU.

    python benchmarks/tune_kernel.py --out OUT [--budget-s 110]

For every ``LaunchConfig`` of num_warps x tile_elements x programs_per_sm x unroll_heads it checks the kernel
against the PyTorch path (a configuration that changes any index is discarded) and takes the
CUDA-graph-replayed median of GeoScaffold's selection on the shapes that matter (pi0.5 at B = 1, 8, 64 and a
24x24 grid at B = 64; tile_elements applies to grids of at most 256 tokens, the 24x24 shape runs with the
default's large_grid_tile_elements throughout). The winner minimizes the geometric mean over those shapes.
Writes ``OUT/tune.json`` (every measurement, registers and spills of each compiled variant) and
``OUT/best_config.json`` (the winner's fields: ``bench_kernel.py --config OUT/best_config.json`` measures it
before it is adopted in ``geoscaffold_kernels/launch_configs.json``).

First, at the default knobs, it decomposes the kernel's time by preset on the same shapes: ``stride`` reads
no attention (launch + a trivial finish: the floor), ``fastv`` streams the attention without writing the
head-averaged rows, ``region_stride`` adds those rows, the query top-m and the allocation, and ``geoscaffold``
differs from it only by the order-table lookup.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import pathlib
import sys
import time

import torch
from triton.testing import do_bench_cudagraph

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from geoscaffold_kernels import keep_count, select
from geoscaffold_kernels.kernels.select_kernel import geoscaffold_select_kernel
from geoscaffold_kernels.launch_config import LaunchConfig, current_config, use_config
from geoscaffold_kernels.provenance import provenance

SHAPES = [(1, 3, 200, (16, 16)), (8, 3, 200, (16, 16)), (64, 3, 200, (16, 16)), (64, 3, 200, (24, 24))]
# 2 warps never won on the H100 (2026-12-15) and 16 was not tried; small tiles lost everywhere, so last
WARPS = (4, 8, 16)
TILES = (8192, 16384, 4096, 2048)
PROGRAMS_PER_SM = (4, 2, 8, 1)
UNROLL_HEADS = (False, True)
# the swept LaunchConfig fields, in the order of a setting tuple
KNOBS = ("num_warps", "tile_elements", "programs_per_sm", "unroll_heads")
Setting = tuple[int, int, int, bool]


def sweep_order(default: Setting) -> list[Setting]:
    """Settings, the default first, then every tile x head loop x warps at the default programs per SM (the
    knobs registers and tile shapes depend on), then the rest: a sweep cut short by its budget has still
    covered the settings most likely to matter."""
    first = [(w, t, default[2], u) for t in TILES for u in UNROLL_HEADS for w in WARPS]
    rest = list(itertools.product(WARPS, TILES, PROGRAMS_PER_SM, UNROLL_HEADS))
    return list(dict.fromkeys([default] + first + rest))


def setting_of(config: LaunchConfig) -> Setting:
    return tuple(getattr(config, name) for name in KNOBS)


def config_of(setting: Setting, base: LaunchConfig) -> LaunchConfig:
    return dataclasses.replace(base, **dict(zip(KNOBS, setting)))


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
    base = current_config(torch.device("cuda"))
    default = setting_of(base)
    names = list(KNOBS)
    for setting in sweep_order(default):
        if time.perf_counter() - started > args.budget_s:
            print(f"budget reached after {len(results)} settings", flush=True)
            break
        row = {**dict(zip(names, setting)), "us": [], "exact": True}
        try:
            with use_config(config_of(setting, base)):
                for attn, kw, expected in inputs:
                    fn = lambda attn=attn, kw=kw: select(attn, backend="triton", **kw)
                    row["exact"] &= bool(torch.equal(fn(), expected))
                    row["us"].append(graph_us(fn))
        except Exception as exc:  # noqa: BLE001  (a setting that fails to compile or launch is skipped)
            row["error"] = f"{type(exc).__name__}: {str(exc)[:200]}"
        results.append(row)
        print(row, flush=True)
    ok = [r for r in results if r["exact"] and "error" not in r and len(r["us"]) == len(SHAPES)]
    for r in ok:
        r["geomean_us"] = round(math.exp(sum(math.log(u) for u in r["us"]) / len(r["us"])), 2)
    best = min(ok, key=lambda r: r["geomean_us"]) if ok else None
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = {**provenance("cuda"), "shapes": [list(s) for s in SHAPES],
              "default": base.as_dict(), "best": best,
              "decomposition_us": decomposition, "results": results, "compiled": compiled_variants()}
    (out / "tune.json").write_text(json.dumps(report, indent=1))
    if best is not None:
        winner = config_of(tuple(best[n] for n in names), base)
        (out / "best_config.json").write_text(json.dumps(winner.as_dict(), indent=1) + "\n")
    print("default:", next((r for r in results if tuple(r[n] for n in names) == default), None))
    print("best:", best)
    for variant in report["compiled"]:
        print(variant)


if __name__ == "__main__":
    main()
