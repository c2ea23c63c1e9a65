"""Where one whole action call's time goes, kernel by kernel (a diagnostic: no targets, nothing in the README).

At B = 1 the whole-call graph with compiled blocks and the batched encode (``graph+blocks+images``) spends about
17 of 26.5 ms of a pruned pi0.5 call in the denoise loop (H200, session 44), where 10 steps of the 300M action
expert move few bytes and do few FLOPs: the loop is bound by how many kernels it runs and how long each small
one takes. Which kernels to merge next (one GEMM for q / k / v, one for gate / up, ...) is a question for a
profile, not a guess. This script captures the call as the benchmark does, profiles ``--replays`` replays with
``torch.profiler``, and sorts the device kernels into classes by name (:func:`kernel_class`): per replay, how
many of each and how long they ran, against the replay's wall time (the rest is the gaps between kernels), and
the kernels that take longest.

    python benchmarks/profile_call.py --out OUT                                 # GPU: full pi0.5, B = 1, 3 slots
    python benchmarks/profile_call.py --size tiny --device cpu --out /tmp/x     # CPU smoke: the eager call's ops

On a CPU nothing is captured: it profiles the eager call's aten ops (the same classes), which is what the CI
test runs. Writes ``<out>/profile_<card>.json`` and prints the same numbers as tables.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_e2e import GRAPH_ENGINES, SHAPES, _build, _inputs, _parse_method, graph_options
from bench_policy import _slug

# (class, name fragments), first match wins: cuBLAS / CUTLASS kernel names and the aten ops that call them,
# inductor's generated kernels, attention, and data movement (the KV cache's concatenations, copies, gathers)
# (cuBLAS 13's own GEMM kernels are named ``nvjet_*``; attention's CUTLASS kernels are attention, not GEMMs)
KERNEL_CLASSES = (
    ("attention", ("flash", "fmha", "attention", "softmax")),
    ("gemm", ("gemm", "nvjet", "cutlass", "xmma", "cublas", "gemv", "splitk", "aten::mm", "aten::addmm",
              "aten::bmm", "aten::linear", "aten::matmul")),
    ("inductor", ("triton_", "compiledfunction", "torch-compiled region")),
    ("selection", ("geoscaffold", "select_kernel")),
    ("copy", ("cat", "copy", "memcpy", "memset", "index", "gather", "scatter", "clone")),
)


def kernel_class(name: str) -> str:
    """The class of a device kernel (or, on a CPU, an aten op) by its name: one of :data:`KERNEL_CLASSES`'
    names, else ``"other"`` (elementwise, reductions)."""
    lowered = name.lower()
    for label, fragments in KERNEL_CLASSES:
        if any(fragment in lowered for fragment in fragments):
            return label
    return "other"


def summarize(events: list[tuple[str, float, int]], replays: int, wall_ms: float, top: int = 25) -> dict[str, Any]:
    """Per-replay numbers from profiler ``events`` (name, total device microseconds, count) of ``replays``
    replays that took ``wall_ms`` each: kernels, their summed time, the share of the wall time they cover, each
    class's count and time, and the ``top`` kernels by time."""
    classes: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0.0])
    for name, us, count in events:
        entry = classes[kernel_class(name)]
        entry[0] += count / replays
        entry[1] += us / replays / 1000.0
    busy_ms = sum(ms for _, ms in classes.values())
    ranked = sorted(events, key=lambda e: -e[1])[:top]
    return {
        "wall_ms": round(wall_ms, 3),
        "kernels": round(sum(count for count, _ in classes.values()), 1),
        "busy_ms": round(busy_ms, 3),
        "busy_share": round(busy_ms / wall_ms, 3) if wall_ms > 0 else None,
        "classes": {label: {"count": round(count, 1), "ms": round(ms, 3)}
                    for label, (count, ms) in sorted(classes.items(), key=lambda kv: -kv[1][1])},
        "top": [{"name": name[:120], "count": round(count / replays, 1), "us": round(us / replays, 1),
                 "mean_us": round(us / count, 2) if count else None} for name, us, count in ranked],
    }


def _events(prof: Any, cuda: bool) -> list[tuple[str, float, int]]:
    """(name, device-or-CPU microseconds in all, count) per kernel (CUDA) or aten op (CPU) of a profile."""
    from torch.autograd import DeviceType

    out = []
    for event in prof.key_averages():
        if cuda:
            if event.device_type != DeviceType.CUDA or event.device_time_total <= 0:
                continue
            out.append((event.key, float(event.device_time_total), int(event.count)))
        elif event.key.startswith("aten::"):
            out.append((event.key, float(event.self_cpu_time_total), int(event.count)))
    return out


def profile_method(policy: Any, inputs: dict[str, Any], method: str, engine: str, num_steps: int, replays: int,
                   device: torch.device) -> dict[str, Any]:
    """Capture ``method``'s call in ``engine`` (a CUDA device) or run it eagerly (CPU), then profile ``replays``
    calls; the :func:`summarize` numbers."""
    from torch.profiler import ProfilerActivity, profile

    from geoscaffold_kernels.integrations.lerobot import capture_sample_actions, enable_pruning

    model = policy.model
    name, ratio, drop = _parse_method(method)
    handle = enable_pruning(policy, ratio=ratio, method=name, drop_padding=drop) if name != "unpruned" else None
    cuda = device.type == "cuda"
    graphs = None
    try:
        with torch.no_grad():
            if drop:  # pin the plan one eager call reads, as a user does before a capture
                model.sample_actions(**inputs, num_steps=num_steps)
                handle.pin_drop_plan(handle.last_drop_plan)
            if cuda:
                graphs = capture_sample_actions(policy, **graph_options(engine))
            call = lambda: model.sample_actions(**inputs, num_steps=num_steps)
            for _ in range(3):  # capture (CUDA), then warm replays
                call()
            if graphs is not None and graphs.failures:
                raise RuntimeError(f"capture failed: {graphs.failures}")
            activities = [ProfilerActivity.CPU, ProfilerActivity.CUDA] if cuda else [ProfilerActivity.CPU]
            with profile(activities=activities) as prof:
                if cuda:
                    torch.cuda.synchronize(device)
                t0 = time.perf_counter()
                for _ in range(replays):
                    call()
                if cuda:
                    torch.cuda.synchronize(device)
                wall_ms = (time.perf_counter() - t0) * 1000.0 / replays
    finally:
        if graphs is not None:
            graphs.disable()
        if handle is not None:
            handle.disable()
    result = {"method": method, **summarize(_events(prof, cuda), replays, wall_ms)}
    if not result["kernels"]:  # CUPTI reports a graph's kernels on recent drivers; say so where it did not
        result["note"] = "no kernels in the profile: the profiler did not see inside the graph replays"
    return result


def report_tables(results: list[dict[str, Any]], top: int = 12) -> list[dict[str, Any]]:
    """The results as ``benchmarks/report.py`` tables: per method, its kernel classes, then its ``top`` kernels."""
    tables = []
    for result in results:
        head = (f"{result['method']}: {result['wall_ms']} ms a call (profiled), {result['kernels']} kernels, "
                f"busy {result['busy_ms']} ms")
        tables.append({"title": f"Kernels by class, {head}", "columns": ["class", "kernels a call", "ms a call"],
                       "rows": [[label, e["count"], e["ms"]] for label, e in result["classes"].items()]})
        tables.append({"title": f"Longest kernels, {result['method']}",
                       "columns": ["kernel", "class", "a call", "us a call", "us each"],
                       "rows": [[e["name"][:80], kernel_class(e["name"]), e["count"], e["us"], e["mean_us"]]
                                for e in result["top"][:top]]})
    return tables


def print_summary(result: dict[str, Any]) -> None:
    print(f"\n== {result['method']}: {result['wall_ms']} ms a call (profiled), {result['kernels']} kernels a call, "
          f"busy {result['busy_ms']} ms ({result['busy_share']} of the wall time)")
    if "note" in result:
        print(f"   {result['note']}")
    print("| class | kernels a call | ms a call |\n|---|---:|---:|")
    for label, entry in result["classes"].items():
        print(f"| {label} | {entry['count']} | {entry['ms']} |")
    print("| kernel | a call | us a call | us each |\n|---|---:|---:|---:|")
    for entry in result["top"]:
        print(f"| `{entry['name'][:90]}` | {entry['count']} | {entry['us']} | {entry['mean_us']} |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--size", default="full", choices=["tiny", "small", "full"])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--engine", default="graph+blocks+images", choices=GRAPH_ENGINES)
    parser.add_argument("--shape", default="slots3_text200", choices=sorted(SHAPES))
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--methods", default="unpruned,geoscaffold@0.8")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--replays", type=int, default=5)
    args = parser.parse_args(argv)
    if args.replays < 1:
        parser.error(f"--replays must be at least 1, got {args.replays}")
    device = torch.device(args.device)
    if device.type == "cuda":
        torch.set_float32_matmul_precision("high")  # as bench_e2e's graph engines (lerobot's compile sets it)
    dtype = "bfloat16" if device.type == "cuda" else "float32"
    policy = _build(args, args.shape, dtype, device, None)
    inputs, _ = _inputs(policy, args.shape, args.batch, None)
    from geoscaffold_kernels.provenance import provenance

    header = provenance(device, command=["python", "benchmarks/profile_call.py",
                                         *(argv if argv is not None else sys.argv[1:])])
    results = []
    for method in args.methods.split(","):
        results.append(profile_method(policy, inputs, method, args.engine, args.steps, args.replays, device))
        print_summary(results[-1])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"profile_{_slug(header['card']) if device.type == 'cuda' else 'cpu'}.json"
    path.write_text(json.dumps({
        "title": "one whole action call, profiled: device kernels by class (CPU: the eager call's aten ops)",
        **header, "engine": args.engine if device.type == "cuda" else "eager", "shape": args.shape, "batch": args.batch,
        "size": args.size, "steps": args.steps, "replays": args.replays, "results": results,
        "tables": report_tables(results)}, indent=1))
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
