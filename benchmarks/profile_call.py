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
    python benchmarks/profile_call.py --out OUT --stages --methods geoscaffold@0.8+drop_padding  # whole vs stages
    python benchmarks/profile_call.py --out OUT --dump-graph     # + each graph's nodes that are not kernels
    python benchmarks/profile_call.py --out OUT --engine compile:max-autotune   # lerobot's compiled call

``--stages`` also profiles each method's stages as ``bench_e2e`` times them (each its own CUDA graph, recorded as
the whole call was) and lists the kernels whose time differs most between the whole call and its stages: where a
row's total exceeds its stage sum (the ``drop_padding`` rows by 0.6-1.1 ms, sessions 47-49) it says whether the
extra time is kernels, and which, or gaps between them (wall against busy time).

On a GPU each side also gets its idle gaps between kernels (:func:`gap_summary`: the summed gap per call and the
(kernel before, kernel after) pairs with the most), and each graph its replay timed alone (``replay_alone_ms``: the
call less its host work before the launch). Every method after the first lists the kernels it launches a
different number of times than the first (``launched_vs_first``: pruning's own kernels against ``unpruned``).
Every method's timings without a profiler (``alone_ms``, ``host_ms``, ``replay_alone_ms``, its stages' two) are
taken before the process's first profiler session (:func:`time_method`). torch keeps CUPTI attached after a
profiler session where CUDA graphs run (its teardown used to crash them), which can slow every later launch; until
session 53 the methods after the first were timed so, and the pruned replay holding the host 5-7 ms against 0.4 ms
unpruned (sessions 51-53) was measured so, while session 51's probe outside that sequence saw 0.65-1.25 ms.

``--engine compile:<mode>`` profiles lerobot's own ``compile_model=True`` call instead (no stages, no graph dump):
one policy per method, each compiled in ``<mode>`` at its first call (minutes at full size) with pruning enabled for
the whole run, all of them before any method is timed. It answers what the compile rows' totals cannot (they have
no per-stage split): GeoScaffold R = 0.8 saved 0.97 ms of lerobot's ``"max-autotune"`` call on an H200 (session 59)
where the same prefill saves 3.4 ms in our graph. Cold, one full-size ``"reduce-overhead"`` compile takes 4-8
minutes and ``"max-autotune"`` more than 530 s, so two methods fit one device call only from warm inductor caches
(``TORCHINDUCTOR_CACHE_DIR`` / ``TRITON_CACHE_DIR``, inductor's own variables; the methods' graphs differ, so one
dir holds both).

``--dump-graph`` keeps each whole-call graph's nodes (``CUDAGraph.enable_debug_mode``), writes them to
``OUT/graph_<method>.dot.gz`` and lists the nodes that are not kernels (copy-engine memcpys and memsets, host
and event nodes) with the kernels around each (:mod:`graph_dot`): session 51 found the pruned graph with two
device-to-device ``Memcpy`` where the unpruned one has two ``memcpy128`` kernels, and its launch holding the host.

Environment: ``GEOSCAFFOLD_PROFILE_HOST=N`` runs Python's cProfile over the host-timed calls (a call made on an
idle GPU) and prints its N slowest functions: where ``host_ms`` goes.

On a CPU nothing is captured: it profiles the eager call's aten ops (the same classes), which is what the CI
test runs. Writes ``<out>/profile_<card>.json`` and prints the same numbers as tables.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import cProfile
import gzip
import json
import os
import pstats
import statistics
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_e2e import (
    GRAPH_ENGINES,
    SHAPES,
    _build,
    _dynamo_snapshot,
    _inputs,
    _parse_method,
    _since,
    graph_options,
)

# lerobot's own compile_model=True, per compile_mode (--engine compile:<mode>)
COMPILE_ENGINES = tuple(f"compile:{mode}" for mode in
                        ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs"))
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


def _timings(call: Any, replays: int, device: torch.device) -> tuple[float, float]:
    """``call``'s median milliseconds timed alone as the benchmark times them (start event, call, end event, wait:
    any host work before the GPU's first kernel counts) and its median host milliseconds until a call made on an
    idle GPU returns. Run before any ``torch.profiler`` session of the process: torch may leave CUPTI attached
    after one (module docstring), and sessions 51-53 timed the pruned method's host after the unpruned one's
    profile: 5-7 ms against 0.4."""
    from geoscaffold_kernels.lerobot_tools.timing import measure

    cuda = device.type == "cuda"
    for _ in range(3):  # capture (CUDA), then warm replays
        call()
    alone_ms = measure(call, device=device, warmup=1, iters=max(replays, 5))
    host = []  # how long the host takes to return from a call made on an idle GPU (its launch work, and any wait)
    python_profile = cProfile.Profile() if os.environ.get("GEOSCAFFOLD_PROFILE_HOST") else None
    for _ in range(max(replays, 5)):
        if cuda:
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        if python_profile is not None:
            python_profile.enable()
        call()
        if python_profile is not None:
            python_profile.disable()
        host.append((time.perf_counter() - t0) * 1000.0)
    if python_profile is not None:  # where those host milliseconds go (GEOSCAFFOLD_PROFILE_HOST=N)
        pstats.Stats(python_profile).sort_stats("tottime").print_stats(int(os.environ["GEOSCAFFOLD_PROFILE_HOST"]))
    if cuda:
        torch.cuda.synchronize(device)
    return alone_ms, statistics.median(host)


def _profile(call: Any, replays: int, device: torch.device
             ) -> tuple[list[tuple[str, float, int]], float, dict[str, Any] | None]:
    """``replays`` calls of ``call`` under ``torch.profiler`` (after warm calls): its events, the wall
    milliseconds per call back to back (queued behind each other) and (CUDA) the device's idle gaps
    (:func:`gap_summary`)."""
    from torch.profiler import ProfilerActivity, profile

    cuda = device.type == "cuda"
    for _ in range(3):  # capture (CUDA), then warm replays
        call()
    if cuda:
        torch.cuda.synchronize(device)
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
    gaps = gap_summary(_kernel_spans(prof), replays) if cuda else None
    return _events(prof, cuda), wall_ms, gaps


def _kernel_spans(prof: Any) -> list[tuple[float, float, str]]:
    """(start, end microseconds, name) of every device kernel / copy of a CUDA profile, in start order."""
    from torch.autograd import DeviceType

    spans = [(e.time_range.start, e.time_range.end, e.name) for e in prof.events()
             if e.device_type == DeviceType.CUDA and e.time_range.end > e.time_range.start]
    return sorted(spans)


def gap_summary(spans: list[tuple[float, float, str]], replays: int, top: int = 15) -> dict[str, Any]:
    """Where the device idles between kernels: the summed gap per call and the ``top`` (kernel before, kernel
    after) pairs by summed gap per call (overlapping kernels count no gap). Whole call against stages: two
    profiles with the same kernels and busy time but different wall times differ here."""
    pairs: dict[tuple[str, str], list[float]] = collections.defaultdict(lambda: [0.0, 0.0])
    total = 0.0
    end = None
    previous = ""
    for start, stop, name in spans:
        if end is not None and start > end:
            gap = start - end
            total += gap
            entry = pairs[(previous[:60], name[:60])]
            entry[0] += gap
            entry[1] += 1
        if end is None or stop >= end:
            end, previous = stop, name
    ranked = sorted(pairs.items(), key=lambda kv: -kv[1][0])[:top]
    return {"gap_us": round(total / replays, 1),
            "largest": [{"before": b, "after": a, "us": round(us / replays, 1), "count": round(n / replays, 1)}
                        for (b, a), (us, n) in ranked]}


def kernel_differences(whole: list[tuple[str, float, int]], stages: list[tuple[str, float, int]], replays: int,
                       top: int = 25, sides: tuple[str, str] = ("whole", "stages"),
                       counts_only: bool = False) -> list[dict[str, Any]]:
    """Per kernel name, its count and microseconds per call in the whole call and in its stages, the ``top``
    names whose time differs most first (``delta_us``: whole minus stages). Where the whole call's total exceeds
    its stages' sum, these say whether the extra time is kernels (which) or gaps between them. ``sides`` names
    the two profiles in the rows' keys (``count_<side>``, ``us_<side>``); ``counts_only`` keeps the kernels
    whose count per call differs (what one call launches and the other does not)."""
    first, second = sides
    table: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0.0, 0.0, 0.0])
    for events, offset in ((whole, 0), (stages, 2)):
        for name, us, count in events:
            table[name][offset] += count / replays
            table[name][offset + 1] += us / replays
    rows = [{"name": name[:120], "class": kernel_class(name), f"count_{first}": round(cw, 1),
             f"count_{second}": round(cs, 1), f"us_{first}": round(uw, 1), f"us_{second}": round(us, 1),
             "delta_us": round(uw - us, 1)}
            for name, (cw, uw, cs, us) in table.items() if not counts_only or round(cw, 1) != round(cs, 1)]
    return sorted(rows, key=lambda row: (-abs(row["delta_us"]), row["name"]))[:top]


@contextlib.contextmanager
def _graphs_kept_for_dumps() -> Iterator[None]:
    """Inside the block every ``torch.cuda.CUDAGraph`` made keeps its nodes for ``debug_dump``: ``keep_graph=True``
    (debug mode alone no longer keeps them in torch 2.11: session 52's dump found none) and debug mode. Such a graph
    is instantiated at its first replay instead of at the end of its capture."""
    real = torch.cuda.CUDAGraph

    class DumpableGraph(real):  # type: ignore[misc, valid-type]
        def __new__(cls, keep_graph: bool = False) -> Any:
            return super().__new__(cls, True)

        def __init__(self, keep_graph: bool = False) -> None:
            super().__init__(True)
            self.enable_debug_mode()

    torch.cuda.CUDAGraph = DumpableGraph
    try:
        yield
    finally:
        torch.cuda.CUDAGraph = real


def _dump_graph(graphs: Any, path: Path) -> dict[str, Any]:
    """The whole-call graph's DOT dump gzipped to ``path`` (``.dot.gz``) and its :func:`graph_dot.summarize_dot`."""
    from graph_dot import summarize_dot

    (captured,) = graphs._graphs.values()
    dot = path.with_suffix("")
    captured.graph.debug_dump(str(dot))
    if not dot.exists():  # torch only warns when the graph kept no nodes
        return {"error": "debug_dump wrote no file (the graph kept no nodes)"}
    text = dot.read_text(errors="replace")
    path.write_bytes(gzip.compress(text.encode()))
    dot.unlink()
    return summarize_dot(text)


@contextlib.contextmanager
def method_call(policy: Any, inputs: dict[str, Any], method: str, engine: str, num_steps: int,
                 device: torch.device, dumping: bool = False) -> Iterator[tuple[Any, Any]]:
    """``method``'s call (its pruning enabled, a ``drop_padding`` plan pinned; on CUDA captured in ``engine`` at the
    first call, its graph kept for a dump with ``dumping``) and the ``WholeCallGraph`` (None on a CPU); undone
    after."""
    from geoscaffold_kernels.integrations.lerobot import capture_sample_actions, enable_pruning

    model = policy.model
    if engine in COMPILE_ENGINES:  # (its pruning was enabled once, by compiled_policy: toggling it re-guards the call)
        with torch.no_grad():
            yield (lambda: model.sample_actions(**inputs, num_steps=num_steps)), None
        return
    name, ratio, drop = _parse_method(method)
    handle = enable_pruning(policy, ratio=ratio, method=name, drop_padding=drop) if name != "unpruned" else None
    graphs = None
    try:
        with torch.no_grad():
            if drop:  # pin the plan one eager call reads, as a user does before a capture
                model.sample_actions(**inputs, num_steps=num_steps)
                handle.pin_drop_plan(handle.last_drop_plan)
            if device.type == "cuda":
                graphs = capture_sample_actions(policy, **graph_options(engine))
            with _graphs_kept_for_dumps() if dumping and graphs is not None else contextlib.nullcontext():
                yield (lambda: model.sample_actions(**inputs, num_steps=num_steps)), graphs
            if graphs is not None and graphs.failures:
                raise RuntimeError(f"capture failed: {graphs.failures}")
    finally:
        if graphs is not None:
            graphs.disable()
        if handle is not None:
            handle.disable()


def compiled_policy(args: argparse.Namespace, method: str, device: torch.device, dtype: str,
                    stack: contextlib.ExitStack) -> tuple[Any, dict[str, Any]]:
    """A policy built with lerobot's ``compile_model=True`` in ``args.engine``'s mode, ``method``'s pruning enabled on
    it until ``stack`` closes (a ``drop_padding`` plan pinned from one uncompiled call, as ``bench_e2e.py`` does), its
    inputs, and its first call made: the compile."""
    from geoscaffold_kernels.integrations.lerobot import enable_pruning

    mode = args.engine.partition(":")[2]
    # (no torch._dynamo.reset() between the builds: it would drop the policies compiled before this one, which
    # would then compile again while being timed; each instance compiles its own entry under dynamo's guards)
    policy = _build(args, args.shape, dtype, device, mode)
    inputs, _ = _inputs(policy, args.shape, args.batch, mode)
    model = policy.model
    name, ratio, drop = _parse_method(method)
    if name != "unpruned":
        handle = enable_pruning(policy, ratio=ratio, method=name, drop_padding=drop)
        stack.callback(handle.disable)
        if drop:  # (the class's method: the instance attribute is lerobot's compiled wrapper)
            with torch.no_grad():
                type(model).sample_actions(model, **inputs, num_steps=args.steps)
            handle.pin_drop_plan(handle.last_drop_plan)
    t0 = time.perf_counter()
    with torch.no_grad():
        model.sample_actions(**inputs, num_steps=args.steps)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    print(f"-- {method}: compiled in {time.perf_counter() - t0:.1f} s ({args.engine})", flush=True)
    return policy, inputs


@contextlib.contextmanager
def _stages_call(policy: Any, inputs: dict[str, Any], method: str, engine: str, num_steps: int,
                 device: torch.device) -> Iterator[Any]:
    """``method``'s three stages as ``bench_e2e`` times them, one call: on CUDA each its own graph recorded as the
    whole call in ``engine`` was (replayed back to back), on a CPU the eager stages."""
    from bench_e2e import record_stage_graphs, stage_options

    from geoscaffold_kernels.lerobot_tools.timing import StageRunner

    model = policy.model
    recorded = None
    with method_call(policy, inputs, method, engine, num_steps, device) as (_, graphs), torch.no_grad():
        if graphs is not None:
            options = stage_options(graphs, pruned=method != "unpruned")
            graphs.disable()  # the stages record with the whole call's options, not under its capture
            recorded = record_stage_graphs(model, inputs, num_steps, device, **options)
            try:
                yield recorded.replay_call
            finally:
                recorded.undo()
        else:
            runner = StageRunner(model, inputs, num_steps)

            def call() -> torch.Tensor:
                prefix = runner.encode()
                return runner.denoise(prefix[1], runner.prefill(prefix))

            yield call


def time_method(policy: Any, inputs: dict[str, Any], method: str, engine: str, num_steps: int, replays: int,
                device: torch.device, stages: bool = False) -> dict[str, Any]:
    """``method``'s timings outside any profiler (:func:`_timings`): ``alone_ms`` and ``host_ms`` of the whole call,
    ``replay_alone_ms`` of its graph (CUDA: no host work before the launch) and with ``stages`` the same two of its
    stages. main() takes them for every method before it profiles any."""
    from geoscaffold_kernels.lerobot_tools.timing import measure

    with method_call(policy, inputs, method, engine, num_steps, device) as (call, graphs):
        alone_ms, host_ms = _timings(call, replays, device)
        timings: dict[str, Any] = {"alone_ms": round(alone_ms, 3), "host_ms": round(host_ms, 3)}
        if graphs is not None and len(graphs._graphs) == 1:
            (captured,) = graphs._graphs.values()
            timings["replay_alone_ms"] = round(measure(captured.graph.replay, device=device, warmup=2,
                                                       iters=max(replays, 10)), 3)
    if stages:
        with _stages_call(policy, inputs, method, engine, num_steps, device) as call:
            stage_alone, stage_host = _timings(call, replays, device)
        timings["stages"] = {"alone_ms": round(stage_alone, 3), "host_ms": round(stage_host, 3)}
    return timings


def profile_method(policy: Any, inputs: dict[str, Any], method: str, engine: str, num_steps: int, replays: int,
                   device: torch.device, stages: bool = False, dump_dir: Path | None = None,
                   timings: dict[str, Any] | None = None) -> dict[str, Any]:
    """Capture ``method``'s call in ``engine`` (a CUDA device) or run it eagerly (CPU), then profile ``replays``
    calls; the :func:`summarize` numbers, with ``timings`` (:func:`time_method`, measured before any profiler ran)
    merged in. With ``stages`` also its three stages as the benchmark times them (each its own CUDA graph recorded
    as the whole call was, replayed back to back; on a CPU the eager stages) and the kernels that differ between
    the two (:func:`kernel_differences`). With ``dump_dir`` (CUDA) the whole-call graph's nodes go to
    ``<dump_dir>/graph_<method>.dot.gz`` and their summary to ``result["graph"]``."""
    timings = dict(timings or {})
    staged_timings = timings.pop("stages", {})
    with method_call(policy, inputs, method, engine, num_steps, device, dumping=dump_dir is not None) as (call, graphs):
        events, wall_ms, gaps = _profile(call, replays, device)
        result = {"method": method, **summarize(events, replays, wall_ms), **timings, "_events": events}
        if gaps is not None:
            result["gaps"] = gaps
        if dump_dir is not None and graphs is not None and len(graphs._graphs) == 1:
            result["graph"] = _dump_graph(graphs, dump_dir / f"graph_{_slug(method)}.dot.gz")
    if stages:
        with _stages_call(policy, inputs, method, engine, num_steps, device) as call:
            stage_events, stage_wall, stage_gaps = _profile(call, replays, device)
        result["stages"] = {**summarize(stage_events, replays, stage_wall), **staged_timings}
        if stage_gaps is not None:
            result["stages"]["gaps"] = stage_gaps
        result["differences"] = kernel_differences(events, stage_events, replays)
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
        if "stages" in result:
            staged = result["stages"]
            tables.append({
                "title": f"Whole call against its stages, {result['method']}: {result['alone_ms']} against "
                         f"{staged['alone_ms']} ms timed alone, busy {result['busy_ms']} against {staged['busy_ms']} ms, "
                         f"{result['kernels']} against {staged['kernels']} kernels",
                "columns": ["kernel", "class", "a call (whole)", "a call (stages)", "us (whole)", "us (stages)",
                            "us more in the whole call"],
                "rows": [[e["name"][:80], e["class"], e["count_whole"], e["count_stages"], e["us_whole"],
                          e["us_stages"], e["delta_us"]] for e in result["differences"][:top]]})
        if "launched_vs_first" in result:
            first = results[0]["method"]
            tables.append({
                "title": f"Kernels launched a different number of times, {result['method']} against {first}",
                "columns": ["kernel", "class", f"a call ({result['method']})", f"a call ({first})",
                            f"us ({result['method']})", f"us ({first})", "us more"],
                "rows": [[e["name"][:80], e["class"], e["count_method"], e["count_first"], e["us_method"],
                          e["us_first"], e["delta_us"]] for e in result["launched_vs_first"][:top]]})
    return tables


def print_summary(result: dict[str, Any], first: str = "") -> None:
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
    if "stages" in result:
        staged = result["stages"]
        if "replay_alone_ms" in result:
            print(f"\n   its graph's replay alone (no host work before the launch): {result['replay_alone_ms']} ms")
        print(f"\n   whole call {result['alone_ms']} ms timed alone, {result['wall_ms']} back to back, busy "
              f"{result['busy_ms']}, host {result['host_ms']}, {result['kernels']} kernels; its stages "
              f"{staged['alone_ms']} / {staged['wall_ms']} / {staged['busy_ms']} / {staged['host_ms']}, "
              f"{staged['kernels']} kernels")
        print("| kernel | whole: a call | stages: a call | whole us | stages us | delta us |\n|---|---:|---:|---:|---:|---:|")
        for entry in result["differences"]:
            print(f"| `{entry['name'][:80]}` | {entry['count_whole']} | {entry['count_stages']} | {entry['us_whole']} "
                  f"| {entry['us_stages']} | {entry['delta_us']} |")
    for side, entry in (("whole call", result), ("stages", result.get("stages") or {})):
        if "gaps" in entry:
            print(f"\n   {side}: {entry['gaps']['gap_us']} us a call between kernels (back to back); largest:")
            for gap in entry["gaps"]["largest"]:
                print(f"   {gap['us']:>8} us x{gap['count']}: {gap['before']} -> {gap['after']}")
    if "graph" in result:
        graph = result["graph"]
        print(f"\n   graph: {graph['nodes']} nodes, {graph['edges']} edges, kinds {graph['kinds']}, "
              f"{graph['forks']} forks, {graph['joins']} joins; nodes that are not kernels:")
        for node in graph["not_kernels"][:60]:
            print(f"   {node['label']}\n      after {node['before']}\n      before {node['after']}")
    if "launched_vs_first" in result:
        print(f"\n   kernels whose count a call differs from {first}'s:")
        print(f"| kernel | {result['method']}: a call | {first}: a call | us | {first} us | delta us |\n"
              "|---|---:|---:|---:|---:|---:|")
        for entry in result["launched_vs_first"]:
            print(f"| `{entry['name'][:80]}` | {entry['count_method']} | {entry['count_first']} | {entry['us_method']} "
                  f"| {entry['us_first']} | {entry['delta_us']} |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--size", default="full", choices=["tiny", "small", "full"])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--engine", default="graph+blocks+images", choices=(*GRAPH_ENGINES, *COMPILE_ENGINES))
    parser.add_argument("--shape", default="slots3_text200", choices=sorted(SHAPES))
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--methods", default="unpruned,geoscaffold@0.8")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--replays", type=int, default=5)
    parser.add_argument("--dump-graph", action="store_true",
                        help="(CUDA) dump each method's whole-call graph (OUT/graph_<method>.dot.gz) and list its "
                             "nodes that are not kernels (memcpys, memsets, ...) with their neighbours")
    parser.add_argument("--stages", action="store_true",
                        help="also profile each method's three stages as bench_e2e times them and list the kernels "
                             "that differ between the whole call and its stages")
    args = parser.parse_args(argv)
    if args.replays < 1:
        parser.error(f"--replays must be at least 1, got {args.replays}")
    compiled = args.engine in COMPILE_ENGINES
    if compiled and (args.stages or args.dump_graph):
        parser.error(f"--stages and --dump-graph need a graph engine, not --engine {args.engine}")
    device = torch.device(args.device)
    if device.type == "cuda":
        torch.set_float32_matmul_precision("high")  # as bench_e2e's graph engines (lerobot's compile sets it)
    dtype = "bfloat16" if device.type == "cuda" else "float32"
    methods = args.methods.split(",")
    stack = contextlib.ExitStack()
    if compiled:  # one compiled policy per method, all compiled before the first is timed (CUPTI: _timings)
        built = {method: compiled_policy(args, method, device, dtype, stack) for method in methods}
    else:
        policy = _build(args, args.shape, dtype, device, None)
        built = dict.fromkeys(methods, (policy, _inputs(policy, args.shape, args.batch, None)[0]))
    from geoscaffold_kernels.provenance import provenance

    header = provenance(device, command=["python", "benchmarks/profile_call.py",
                                         *(argv if argv is not None else sys.argv[1:])])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # every method's timings before the first profiler session: CUPTI stays attached after one (see _timings)
    before = _dynamo_snapshot()
    timings = [time_method(*built[method], method, args.engine, args.steps, args.replays, device, stages=args.stages)
               for method in methods]
    results = []
    for method, timed in zip(methods, timings, strict=True):
        results.append(profile_method(*built[method], method, args.engine, args.steps, args.replays, device,
                                      stages=args.stages, dump_dir=out if args.dump_graph else None, timings=timed))
        if len(results) > 1:  # what this method launches that the first does not (pruning's own kernels)
            results[-1]["launched_vs_first"] = kernel_differences(
                results[-1]["_events"], results[0]["_events"], args.replays, top=40, sides=("method", "first"),
                counts_only=True)
        print_summary(results[-1], first=results[0]["method"])
    # a compiled call that compiled again while timed or profiled would have measured its compile: say so in the file
    compiled_while_measured = _since(before) if compiled else None
    stack.close()
    for result in results:
        del result["_events"]
    path = out / f"profile_{_slug(header['card']) if device.type == 'cuda' else 'cpu'}.json"
    path.write_text(json.dumps({
        "title": "one whole action call, profiled: device kernels by class (CPU: the eager call's aten ops)",
        **header, "engine": args.engine if device.type == "cuda" or compiled else "eager", "shape": args.shape, "batch": args.batch,
        "size": args.size, "steps": args.steps, "replays": args.replays, "stages": args.stages,
        **({"compiled_while_measured": compiled_while_measured} if compiled else {}), "results": results,
        "tables": report_tables(results)}, indent=1))
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
