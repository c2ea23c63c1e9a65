"""Compile the fused kernel without a GPU: PTX for any architecture, and ptxas's register report.

Development tooling, kept out of the wheel (it needs the ptxas / cuobjdump that ship with Triton). Used by
``tests/compile_kernel.py`` (every preset compiles for sm_80 / sm_89 / sm_90 in CI) and by
``benchmarks/kernel_registers.py`` (registers and spills per preset and launch setting, the first thing that
decides occupancy, checked on a CPU box before spending GPU time). Must run with
``TRITON_INTERPRET`` unset: under the interpreter kernels are not compilable objects.
"""

from __future__ import annotations

import pathlib
import re
import subprocess
import tempfile

import triton
from triton.backends.compiler import GPUTarget
from triton.compiler import ASTSource

from geoscaffold_kernels.kernels.select_kernel import geoscaffold_select_kernel as kernel

POINTER_TYPES = {
    "attn_ptr": "*bf16", "mask_ptr": "*u8", "tables_ptr": "*i32", "qkeep_ptr": "*i32", "nu_ptr": "*fp32",
    "sel_ptr": "*i32", "a_ptr": "*fp32", "part_ptr": "*fp32", "score_ptr": "*fp32", "rank_ptr": "*i32",
    "budget_ptr": "*i32", "counter_ptr": "*i32", "out_ptr": "*i64",
}

SCALAR_TYPES = {"head_scale": "fp32"}  # every other non-constexpr argument is an i32


def compile_ptx(constexprs: dict[str, int | bool], *, arch: int, num_warps: int = 4,
                divisible_by_16: frozenset[str] | set[str] = frozenset()) -> str:
    """PTX of the kernel with ``constexprs`` fixed (constexpr parameters, and any int argument Triton would
    specialize, e.g. ``stride_t=1``); every other int argument is an i32, pointers as ``POINTER_TYPES``.

    ``divisible_by_16``: int arguments a real launch would mark as multiples of 16 (Triton does so for every
    int and pointer argument that is one). Pointers are always marked (torch allocations are aligned). These
    facts decide vector loads and thus registers: leave them out and the report is pessimistic.
    """
    names = kernel.arg_names
    signature = {n: "constexpr" if n in constexprs else POINTER_TYPES.get(n, SCALAR_TYPES.get(n, "i32"))
                 for n in names}
    attrs = {(i,): [["tt.divisibility", 16]] for i, n in enumerate(names)
             if n not in constexprs and (n in POINTER_TYPES or n in divisible_by_16)}
    source = ASTSource(fn=kernel, signature=signature,
                       constexprs={(names.index(n),): v for n, v in constexprs.items()}, attrs=attrs)
    compiled = triton.compile(source, target=GPUTarget("cuda", arch, 32), options={"num_warps": num_warps})
    return compiled.asm["ptx"]


def register_report(ptx: str) -> dict[str, int]:
    """Registers per thread, spill bytes and SASS instruction count of ``ptx``, from the ptxas and cuobjdump
    that ship with Triton. The instruction count matters because the finishing program runs its code once
    per launch: straight-line code there costs instruction fetches, not arithmetic."""
    target = re.search(r"\.target (sm_\w+)", ptx).group(1)
    tools = pathlib.Path(triton.__file__).parent / "backends" / "nvidia" / "bin"
    with tempfile.TemporaryDirectory() as tmp:
        source = pathlib.Path(tmp) / "kernel.ptx"
        source.write_text(ptx)
        cubin = source.with_suffix(".o")
        done = subprocess.run([str(tools / "ptxas"), "-v", f"-arch={target}", str(source), "-o", str(cubin)],
                              capture_output=True, text=True, check=True)
        sass = subprocess.run([str(tools / "cuobjdump"), "-sass", str(cubin)], capture_output=True, text=True,
                              check=False)  # a missing cuobjdump only loses the SASS listing
    text = done.stdout + done.stderr
    registers = re.search(r"Used (\d+) registers", text)
    stores = re.search(r"(\d+) bytes spill stores", text)
    loads = re.search(r"(\d+) bytes spill loads", text)
    instructions = len(re.findall(r"/\*[0-9a-f]{4,6}\*/\s+\S", sass.stdout)) if sass.returncode == 0 else -1
    return {"registers": int(registers.group(1)) if registers else -1,
            "spill_stores": int(stores.group(1)) if stores else 0,
            "spill_loads": int(loads.group(1)) if loads else 0,
            "sass_instructions": instructions}
