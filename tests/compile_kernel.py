"""Compile the fused kernel for one GPU architecture without a GPU: ``python compile_kernel.py 80``.

Run as a subprocess by test_kernel_compiles.py, because under ``TRITON_INTERPRET=1`` (the test session's
setting on CPU) kernels are interpreter objects that the compiler cannot take. Prints one JSON line.
"""

import json
import sys

from benchmarks.offline import compile_ptx
from geoscaffold_kernels.launch import kernel_switches
from geoscaffold_kernels.presets import KERNEL_METHODS, PRESETS

# Triton turns every int argument equal to 1 into a constant (stride_t is 1 for contiguous attention);
# "ones" compiles the corner where all the sizes that can be 1 at once are (keep = M = 1, one query, ...).
SPECIALIZED = {"generic": {"stride_t": 1}, "unrolled_heads": {"stride_t": 1, "UNROLL_HEADS": True},
               "ones": {"stride_t": 1, "H": 1, "Tq": 1, "V": 1, "keep": 1, "M": 1, "S": 1, "QC": 1}}


def compile_one(method: str, arch: int, variant: str = "generic") -> str:
    constexprs = dict(**kernel_switches(PRESETS[method]), HAS_MASK=True, BLOCK_T=256, BLOCK_H=8, BLOCK_Q=4,
                      BLOCK_TQ=256, BLOCK_M=16, BLOCK_SEL=32, CHUNK=32, REGION_CHUNK=128, RADIX_BITS_Q=5,
                      RADIX_BITS_T=5, UNROLL_HEADS=False)
    constexprs.update(SPECIALIZED[variant])
    return compile_ptx(constexprs, arch=arch, num_warps=4)


if __name__ == "__main__":
    arch = int(sys.argv[1])
    report = {}
    for method in KERNEL_METHODS:
        results = []
        for variant in SPECIALIZED:
            try:
                ptx = compile_one(method, arch, variant)
                results.append("ok" if f".target sm_{arch}" in ptx else f"{variant}: wrong target")
            except Exception as exc:  # noqa: BLE001  (report every failing preset and variant, not just the first)
                lines = [line for line in str(exc).splitlines() if line.strip().strip("^")]
                results.append(f"{variant}: {type(exc).__name__}: {lines[-1] if lines else ''}")
        report[method] = "ok" if all(r == "ok" for r in results) else "; ".join(r for r in results if r != "ok")
    print(json.dumps(report))
