"""The action expert's projections alone: how far cuBLAS's pick for a 50-row GEMM is from reading the weights once.

A diagnostic for the B = 1 denoise loop (no targets, nothing in issue 15's tables). Session 47's H100 profile of the
fastest whole-call graph (``benchmarks/results/profile_h100.json``) spends about 9 ms of a 28 ms call on the action
expert's small GEMMs: 50 action tokens against 1024-wide weights, 7 kernels per layer and step, 180 of each a call.
At 50 rows a projection is bound by reading its weight matrix (4-16 MB), yet the kernels take 4.9-8.9 us where
reading the weights at the H100's nominal 3.35 TB/s would take 1.3-5 us: a cost every call pays, pruned or not, so
what it gives back raises the speedup of pruning too. This times each projection of pi0.5's expert (Gemma 300M: width 1024, 8 query heads and
1 key/value head of 256, MLP 4096; lerobot's q / k / v, o, gate / up, down and the stacks of ``merge_projections``)
in these forms, replayed from a CUDA graph like the whole-call graph replays them:

- ``linear``: ``F.linear(x, weight)``, as lerobot's ``nn.Linear`` runs it (cuBLAS's heuristic pick);
- ``swapped``: ``(weight @ x^T)^T`` as one ``torch.mm`` with the operands swapped (the same dot products; cuBLAS
  then sees a tall-skinny problem and may pick another kernel), plus the copy back to row-major;
- ``transposed``: ``x @ weight_t`` against a ``[K, N]`` copy of the weight made once (cuBLAS's "NN" problem
  instead of "TN": other kernels; a layout a model could hold its weights in);
- ``autotuned`` (``--autotune``, GPU only): ``F.linear`` compiled by inductor in ``"max-autotune-no-cudagraphs"``,
  which times its Triton GEMM templates against cuBLAS and keeps the fastest;
- ``splitk``: the split-K Triton prototype of ``benchmarks/splitk_gemm.py``, the fastest of its ``CONFIGS``
  (``splitk_config`` says which; on a CPU only under ``TRITON_INTERPRET=1``);
- ``floor``: a device copy of the weight's bytes (read and written: twice a GEMM's weight traffic);
- ``read``: the weight's bytes read once and nothing written (a Triton kernel of wide loads summed per block):
  the floor of a kernel whose only traffic is the weights. Added in session 49; that session's files have
  ``torch.sum`` there, which is below bandwidth at these sizes (their notes say so).

``--model vlm`` times the prefill language model's projections instead (Gemma 2B), at ``--rows`` row counts
(a pruned prefill's prefix: 150 rows for 2 cameras at R = 0.8, 162 for 3 slots with ``drop_padding``).

Every form runs over ``--copies`` different weight matrices of the shape in turn (default 18, the expert's depth)
and its time is per matrix: one matrix replayed alone would be read from L2, not from device memory as in the
call. Files from before session 48 timed one matrix (``copies`` absent there).

For each form it gives the median time and the largest difference to ``linear`` (summation order only).

    python benchmarks/bench_expert_gemms.py --out OUT [--autotune]     # GPU, bf16
    python benchmarks/bench_expert_gemms.py --model vlm --rows 150,560 --out OUT        # the prefill's GEMMs
    python benchmarks/bench_expert_gemms.py --device cpu --out /tmp/x  # CPU smoke (float32, timed eagerly)

Writes ``<out>/gemms_<card>.json`` (CPU: ``gemms_cpu.json``), rendered by ``benchmarks/report.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_denoise_attention import median_us
from bench_policy import _slug
from splitk_gemm import CONFIGS, read_partial_sums, splitk_linear

# (name, in_features, out_features) of pi0.5's action expert; the *_merged rows are merge_projections' stacks
PROJECTIONS = (
    ("q", 1024, 2048), ("k", 1024, 256), ("v", 1024, 256), ("qkv_merged", 1024, 2560), ("o", 2048, 1024),
    ("gate", 1024, 4096), ("up", 1024, 4096), ("gate_up_merged", 1024, 8192), ("down", 4096, 1024),
)
# the same for the prefill's language model (PaliGemma's Gemma 2B: width 2048, 8 query heads and 1 key/value
# head of 256, MLP 16384): at a pruned prefix (~150-350 rows) these read 8-128 MB of weights for little arithmetic
VLM_PROJECTIONS = (
    ("q", 2048, 2048), ("k", 2048, 256), ("v", 2048, 256), ("qkv_merged", 2048, 2560), ("o", 2048, 2048),
    ("gate", 2048, 16384), ("up", 2048, 16384), ("gate_up_merged", 2048, 32768), ("down", 16384, 2048),
)
MODELS = {"expert": PROJECTIONS, "vlm": VLM_PROJECTIONS}
FORMS = ("linear", "swapped", "transposed", "autotuned", "splitk", "floor", "read")


def linear(x: Tensor, weight: Tensor) -> Tensor:
    """``x: [M, K]``, ``weight: [N, K]`` -> ``[M, N]``, as ``nn.Linear`` without a bias (lerobot's expert has none)."""
    return F.linear(x, weight)


def swapped(x: Tensor, weight: Tensor) -> Tensor:
    """The same product as :func:`linear` computed as ``weight @ x^T`` and copied back to ``[M, N]`` row-major."""
    return torch.mm(weight, x.t()).t().contiguous()


def projection_inputs(rows: int, in_features: int, out_features: int, dtype: torch.dtype, device: torch.device,
                      seed: int = 0) -> tuple[Tensor, Tensor]:
    """``x: [rows, in_features]`` and ``weight: [out_features, in_features]`` at the scale of a trained layer.

    Drawn on ``device`` (a CPU generator would spend seconds on each of the 18 copies of a 128 MB prefill weight)."""
    generator = torch.Generator(device=device).manual_seed(seed)
    x = torch.randn(rows, in_features, generator=generator, device=device)
    weight = torch.randn(out_features, in_features, generator=generator, device=device) / in_features ** 0.5
    return x.to(dtype), weight.to(dtype)


def weight_floor(weights: list[Tensor]) -> Callable[[], None]:
    """A copy of as many bytes as ``weights`` hold: the time to read the weights once (and write them, so an upper
    estimate of a pure read; on the GPU both run at the copy engine's bandwidth)."""
    target = torch.empty_like(weights[0])

    def copy_all() -> None:
        for weight in weights:
            target.copy_(weight)

    return copy_all


def weight_read(weights: list[Tensor], block: int = 8192) -> Callable[[], None]:
    """Each weight read once and written nowhere: the floor of a kernel whose only traffic is the weights
    (:func:`weight_floor`'s copy also writes them). On a GPU (or under ``TRITON_INTERPRET=1``) one Triton
    launch per weight of wide loads summed per block (``splitk_gemm.read_partial_sums``); elsewhere
    ``torch.sum``. Session 49's first ``read`` column was ``torch.sum`` on the GPU too, which runs below the card's
    bandwidth at these sizes (2.3 TB/s at 67 MB on an H100)."""
    device = weights[0].device
    if device.type == "cuda" or os.environ.get("TRITON_INTERPRET") == "1":
        partial = torch.empty(-(-weights[0].numel() // block), device=device, dtype=torch.float32)

        def read_all() -> None:
            for weight in weights:
                read_partial_sums(weight, partial, block)

        return read_all
    total = torch.empty((), device=device, dtype=torch.float32)

    def sum_all() -> None:
        for weight in weights:
            torch.sum(weight, dim=(0, 1), dtype=torch.float32, out=total)

    return sum_all


def per_weight_us(fn: Callable[[Tensor, Tensor], Tensor], x: Tensor, weights: list[Tensor], device: torch.device,
                  rep: int) -> float:
    """Median microseconds of ``fn(x, weight)`` per weight, timed as one call over every weight in turn (each a
    different matrix, like the expert's layers, so the weights come from device memory and not from L2)."""
    def every_weight() -> None:
        for weight in weights:
            fn(x, weight)

    return median_us(every_weight, device, rep) / len(weights)


def measure(rows: int, in_features: int, out_features: int, args: argparse.Namespace, dtype: torch.dtype,
            device: torch.device) -> dict[str, Any]:
    """Every form over one projection shape: ``{form: {"us", "max_diff"}}`` (``floor``: no output to compare).

    Each form is timed over ``args.copies`` weight matrices of the shape (different values), one after the
    other: a single matrix replayed again and again would stay in L2 (50 MB on an H100), where the whole call
    reads 18 layers' worth of them (about 600 MB a denoise step) from device memory."""
    x, weight = projection_inputs(rows, in_features, out_features, dtype, device)
    weights = [weight] + [projection_inputs(rows, in_features, out_features, dtype, device, seed=seed)[1]
                          for seed in range(1, args.copies)]
    reference = linear(x, weight)
    row: dict[str, Any] = {"M": rows, "K": in_features, "N": out_features,
                           "weight_mb": round(weight.numel() * weight.element_size() / 2**20, 2)}
    transposed = {id(w): w.t().contiguous() for w in weights}
    functions: dict[str, Callable[[Tensor, Tensor], Tensor]] = {
        "linear": linear, "swapped": swapped, "transposed": lambda x, w: torch.mm(x, transposed[id(w)])}
    if args.autotune and device.type == "cuda":
        # one dynamo entry per shape of the one code object: 18 shapes pass dynamo's default limit of 8, past which
        # the compiled call would silently run eagerly and time cuBLAS again
        torch._dynamo.config.recompile_limit = max(64, torch._dynamo.config.recompile_limit)
        functions["autotuned"] = torch.compile(linear, mode="max-autotune-no-cudagraphs", dynamic=False)
    for form in FORMS:
        if form in ("floor", "read"):
            bytes_fn = weight_floor if form == "floor" else weight_read
            row[form] = {"us": round(median_us(bytes_fn(weights), device, args.rep) / len(weights), 2),
                         "max_diff": None}
            continue
        if form == "splitk":
            row[form], row["splitk_config"] = splitk_best(x, weights, reference, args, device)
            continue
        fn = functions.get(form)
        if fn is None:
            row[form] = {"us": None, "max_diff": None}
            continue
        out = fn(x, weight)
        row[form] = {"us": round(per_weight_us(fn, x, weights, device, args.rep), 2),
                     "max_diff": float((out.float() - reference.float()).abs().max())}
    return row


def splitk_best(x: Tensor, weights: list[Tensor], reference: Tensor, args: argparse.Namespace,
                device: torch.device) -> tuple[dict[str, Any], list[int] | None]:
    """The fastest of ``--splitk-configs`` (default ``splitk_gemm.CONFIGS``) on this shape, and its
    ``[block_n, split]``; ``reference`` is ``linear(x, weights[0])``. No time where Triton cannot run (a CPU
    without ``TRITON_INTERPRET=1``)."""
    if device.type != "cuda" and os.environ.get("TRITON_INTERPRET") != "1":
        return {"us": None, "max_diff": None}, None
    best: tuple[float, list[int], float] | None = None
    for block_n, split in args.splitk_configs:
        def form(x: Tensor, weight: Tensor, block_n: int = block_n, split: int = split) -> Tensor:
            return splitk_linear(x, weight, block_n, split)

        out = form(x, weights[0])
        us = per_weight_us(form, x, weights, device, args.rep)
        diff = float((out.float() - reference.float()).abs().max())
        if best is None or us < best[0]:
            best = (us, [block_n, split], diff)
    return {"us": round(best[0], 2), "max_diff": best[2]}, best[1]


def results_table(results: list[dict[str, Any]]) -> dict[str, Any]:
    """``columns`` / ``rows`` of the results, as ``benchmarks/report.py`` renders a results file."""
    columns = ["projection", "M", "K", "N", "weight MB"] + [f"{form} us" for form in FORMS] + [
        "splitk block_n x split"] + [f"{form} diff" for form in FORMS if form not in ("floor", "read")]
    rows = [[r["projection"], r["M"], r["K"], r["N"], r["weight_mb"],
             *(r[form]["us"] for form in FORMS),
             "-" if r.get("splitk_config") is None else "x".join(map(str, r["splitk_config"])),
             *(None if r[form]["max_diff"] is None else float(f"{r[form]['max_diff']:.2g}")
               for form in FORMS if form not in ("floor", "read"))] for r in results]
    return {"columns": columns, "rows": rows}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--model", choices=sorted(MODELS), default="expert",
                        help="whose projections: the action expert's (default) or the prefill's language model's "
                             "(writes gemms_vlm_<card>.json)")
    parser.add_argument("--projections", default="",
                        help="comma-separated projection names to time (default: every one of --model)")
    parser.add_argument("--rows", default="",
                        help="comma-separated row counts, instead of --batches x --suffix (e.g. the prefix "
                             "lengths of a pruned prefill: 150,353)")
    parser.add_argument("--batches", default="1,8", help="batch sizes; rows = batch x --suffix")
    parser.add_argument("--suffix", type=int, default=50, help="action tokens per sample (pi0.5's chunk)")
    parser.add_argument("--scale", type=int, default=1, help="divide every width by this (CPU smoke tests)")
    parser.add_argument("--autotune", action="store_true",
                        help="also time inductor's max-autotune pick (GPU; compiles and tunes each shape)")
    parser.add_argument("--rep", type=int, default=200, help="milliseconds of replays per form (GPU)")
    parser.add_argument("--copies", type=int, default=18,
                        help="weight matrices per shape timed in turn (the expert's 18 layers: weights from device "
                             "memory, not L2)")
    parser.add_argument("--splitk-configs", default=",".join(f"{n}x{s}" for n, s in CONFIGS),
                        help="BLOCK_NxSPLIT pairs of the split-K prototype to try per shape")
    args = parser.parse_args(argv)
    args.splitk_configs = [tuple(int(v) for v in pair.split("x")) for pair in args.splitk_configs.split(",")]
    device = torch.device(args.device)
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    from geoscaffold_kernels.provenance import provenance

    header = provenance(device, command=["python", "benchmarks/bench_expert_gemms.py",
                                         *(argv if argv is not None else sys.argv[1:])])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    card = _slug(header["card"]) if device.type == "cuda" else "cpu"
    path = out / (f"gemms_{card}.json" if args.model == "expert" else f"gemms_{args.model}_{card}.json")
    projections = MODELS[args.model]
    if args.projections:
        wanted = args.projections.split(",")
        unknown = sorted(set(wanted) - {name for name, _, _ in projections})
        if unknown:
            parser.error(f"--projections: unknown {unknown} for --model {args.model}")
        projections = tuple(p for p in projections if p[0] in wanted)
    # (batch or None, rows): --rows gives row counts directly (a prefix length is not a batch of chunks)
    sizes = ([(None, int(r)) for r in args.rows.split(",")] if args.rows
             else [(int(b), int(b) * args.suffix) for b in args.batches.split(",")])
    whose = "the action expert's" if args.model == "expert" else "the prefill language model's"
    results = []
    for batch, rows in sizes:
        for name, in_features, out_features in projections:
            row = measure(rows, in_features // args.scale, out_features // args.scale, args, dtype, device)
            results.append({"projection": name, "batch": batch, **row})
            print(f"B={batch} {name:15s} M={row['M']:4d} K={row['K']:5d} N={row['N']:5d} "
                  + " ".join(f"{form}={row[form]['us']}us" for form in FORMS), flush=True)
            # after every shape, so a step cut short by its time limit still leaves what it measured
            path.write_text(json.dumps({
                "title": f"{whose} projections alone, by form (median us per call; max |diff| to linear)",
                **header, "model": args.model, "dtype": str(dtype).removeprefix("torch."), "copies": args.copies,
                "forms": list(FORMS), "results": results, **results_table(results)}, indent=1))
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
