"""Compile the fused kernel for one GPU architecture without a GPU: ``python compile_kernel.py 80``.

Run as a subprocess by test_kernel_compiles.py, because under ``TRITON_INTERPRET=1`` (the test session's
setting on CPU) kernels are interpreter objects that the compiler cannot take. Prints one JSON line.
"""

import json
import sys

import triton
from triton.backends.compiler import GPUTarget
from triton.compiler import ASTSource

from geoscaffold_kernels.kernels.select_kernel import geoscaffold_select_kernel as kernel
from geoscaffold_kernels.presets import KERNEL_METHODS, method_id

POINTERS = {
    "attn_ptr": "*bf16", "mask_ptr": "*u8", "tables_ptr": "*i32", "qkeep_ptr": "*i32", "nu_ptr": "*fp32",
    "sel_ptr": "*i32", "a_ptr": "*fp32", "part_ptr": "*fp32", "score_ptr": "*fp32", "rank_ptr": "*i32",
    "counter_ptr": "*i32", "out_ptr": "*i64",
}


def compile_one(method: str, arch: int) -> str:
    constexprs = dict(METHOD=method_id(method), HAS_MASK=True, BLOCK_T=256, BLOCK_H=8, BLOCK_Q=4, BLOCK_TQ=256,
                      BLOCK_M=16, BLOCK_SEL=32, CHUNK=32, RADIX_BITS_Q=5, RADIX_BITS_T=5)
    names = kernel.arg_names
    signature = {n: "constexpr" if n in constexprs else POINTERS.get(n, "i32") for n in names}
    source = ASTSource(fn=kernel, signature=signature,
                       constexprs={(names.index(n),): v for n, v in constexprs.items()})
    compiled = triton.compile(source, target=GPUTarget("cuda", arch, 32), options=dict(num_warps=4))
    return compiled.asm["ptx"]


if __name__ == "__main__":
    arch = int(sys.argv[1])
    report = {}
    for method in KERNEL_METHODS:
        try:
            ptx = compile_one(method, arch)
            report[method] = "ok" if f".target sm_{arch}" in ptx else "wrong target"
        except Exception as exc:  # report every failing preset, not just the first
            report[method] = f"{type(exc).__name__}: {str(exc).splitlines()[-1] if str(exc) else ''}"
    print(json.dumps(report))
