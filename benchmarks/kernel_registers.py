"""Registers and spills of the fused kernel per preset, shape and launch setting, on a CPU (no GPU needed).

    python benchmarks/kernel_registers.py [--arch 90] [--methods geoscaffold fastv]

The constexprs come from the launcher's own plan (``launch._launch_plan``) for each shape, so the kernel
compiled here is the one a launch on a 132-SM card would run, with the same
int specializations (ones, multiples of 16) Triton makes for contiguous bf16 attention of that shape. Registers per thread decide how many
programs an SM holds (65536 registers per SM), which is what the memory-streaming phase 1 lives on;
occupancy below is that bound alone (programs of ``num_warps`` warps per SM, at most 64 warps).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
os.environ.pop("TRITON_INTERPRET", None)  # the compiler cannot take interpreter kernels

from benchmarks.offline import compile_ptx, register_report
from geoscaffold_kernels import keep_count, launch
from geoscaffold_kernels.launch_config import config_for
from geoscaffold_kernels.presets import PRESETS

SHAPES = [(1, 3, 200, (16, 16)), (64, 3, 200, (16, 16)), (64, 3, 200, (24, 24))]
SETTINGS = [(w, t, u) for t in (8192, 4096, 2048) for u in (False, True) for w in (4, 8)]  # (warps, tile, unrolled heads)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arch", type=int, default=90)
    parser.add_argument("--methods", nargs="+", default=["geoscaffold", "fastv", "stride"])
    parser.add_argument("--sms", type=int, default=132, help="SM count the launch plan assumes")
    args = parser.parse_args()
    print("method        B  V   Tq  grid   warps  tile unroll   S  BLOCK_H/Q  regs  spill st/ld  programs/SM  SASS")
    for method in args.methods:
        for B, V, Tq, grid in SHAPES:
            T = grid[0] * grid[1]
            M = 16 if PRESETS[method].regional else 1
            for warps, tile, unrolled in SETTINGS:
                config = dataclasses.replace(config_for(f"sm_{args.arch}"), num_warps=warps, tile_elements=tile,
                                             large_grid_tile_elements=tile, unroll_heads=unrolled)
                S, qc, constexprs = launch._launch_plan(method, B, 8, Tq, T, V, M, True, args.sms, config)
                constexprs = dict(constexprs)
                num_warps = constexprs.pop("num_warps")
                ints = {"stride_b": 8 * Tq * V * T, "stride_h": Tq * V * T, "stride_q": V * T, "stride_mb": Tq,
                        "H": 8, "Tq": Tq, "T": T, "V": V, "keep": keep_count(T, 0.8), "M": M, "S": S, "QC": qc}
                report = register_report(compile_ptx(
                    {**constexprs, "stride_t": 1, "stride_mq": 1}, arch=args.arch, num_warps=num_warps,
                    divisible_by_16={name for name, value in ints.items() if value % 16 == 0}))
                per_sm = min(65536 // max(1, report["registers"] * 32 * num_warps), 64 // num_warps)
                print(f"{method:12s} {B:3d} {V:2d} {Tq:4d}  {grid[0]}x{grid[1]}  {num_warps:5d} {tile:5d} {int(unrolled):6d} {S:3d}  "
                      f"{constexprs['BLOCK_H']:3d}/{constexprs['BLOCK_Q']:<3d}  {report['registers']:5d}  "
                      f"{report['spill_stores']:5d}/{report['spill_loads']:<5d}  {per_sm:5d}  {report['sass_instructions']:6d}",
                      flush=True)


if __name__ == "__main__":
    main()
