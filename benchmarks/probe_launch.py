"""Where a whole-call graph's replay spends host time: its launch, per captured segment, against its GPU time.

A diagnostic for the pruned B = 1 call's extra idle time (benchmarks/NOTES.md, sessions 51-53): under the profiler a
pruned graph's ``CUDAGraph.replay()`` held the host ~7 ms against ~0.4 ms unpruned, and the device waited at every
memset node of the image encode meanwhile. Per method (``--methods``) and engine (``--engines``, any of
``bench_e2e.GRAPH_ENGINES``; a ``+split`` engine replays three graphs, each launched and timed apart) this captures
the call, then over ``--iters`` replays on an idle GPU, medians of:

- ``launch_ms``: host milliseconds inside ``replay()`` (per segment for a split engine);
- ``replay_ms``: CUDA-event milliseconds of the replay alone (no host work before its launch);
- ``queued_replay_ms``: the same for a replay launched while the previous one still runs: its launch's host work
  overlaps that replay, so where it is below ``replay_ms`` the device waits on the launch of an idle-GPU replay;
- ``call_ms``: ``sample_actions`` as ``bench_e2e.py`` times it (input copies, replay, checks);
- ``before_launch_ms`` / ``after_launch_ms``: host milliseconds of that call from its entry to the replay's
  ``replay()`` and from its return to the call's (at B = 1 the GPU idles until the launch, so the first adds to
  the call's time one for one; the second overlaps the GPU unless the call waits on it);
- ``pre_launch_parts_ms``: the host work before the launch piece by piece (each part run alone, ``iters`` times,
  median): why the call would run eagerly (``eager_reason``), the pruning state (``pruning_key``), the shape key
  (``key``: the arguments flattened, the math settings) and the input copies (``copies``);
- ``threads``: the Python threads alive after the capture (a thread that wants the GIL while ``replay()`` has
  released it delays that call's return, not its launch).

``--blas default,cublaslt`` probes every method and engine once per listed ``torch.backends.cuda.preferred_blas_library``
(``default``: torch's own; the library is set before each capture, so the graph records its kernels): the image
encode's TF32 GEMMs run cuBLAS's segment-K kernel with a 4-byte memset of its workspace before each (27 memset
nodes a graph, the device's largest idle gaps under the profiler), which cuBLASLt's kernels may not need.

Writes ``OUT/launch_<card>[_label].json``. Environment variables that change what the driver does are the caller's to set
(e.g. ``CUDA_MODULE_LOADING=EAGER``); the file records ``CUDA_MODULE_LOADING`` and ``CUBLAS_WORKSPACE_CONFIG``.
Usage: ``python benchmarks/probe_launch.py --out OUT [--shape cams2_text48] [--methods ...] [--engines ...]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import threading
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_e2e import GRAPH_ENGINES, SHAPES, _build, _inputs
from bench_policy import _slug
from profile_call import method_call

DEFAULT_ENGINES = "graph+blocks+images+time+merged_all+cat,graph+blocks+images+time+merged_all+cat+split"
DEFAULT_METHODS = "unpruned,geoscaffold@0.8,fastv@0.8,geoscaffold@0.8+drop_padding"


def segments_of(graph: Any) -> list[Any]:
    """The CUDA graphs one replay launches, in order (a ``SegmentedGraph``'s, or the graph itself)."""
    return list(getattr(graph, "graphs", [graph]))


def launch_times(segments: list[Any], device: torch.device, iters: int) -> list[float]:
    """Per segment, the median host milliseconds of its ``replay()`` call, each replay started on an idle GPU
    after the segments before it were launched (as a replay runs them)."""
    samples: list[list[float]] = [[] for _ in segments]
    for _ in range(iters):
        torch.cuda.synchronize(device)
        for index, segment in enumerate(segments):
            t0 = time.perf_counter()
            segment.replay()
            samples[index].append((time.perf_counter() - t0) * 1000.0)
    torch.cuda.synchronize(device)
    return [round(statistics.median(s), 3) for s in samples]


class TimedReplay:
    """Stands in for a ``WholeCallGraph``'s captured graph: replays it and records when each ``replay()`` started
    and returned (``perf_counter`` seconds)."""

    def __init__(self, graph: Any) -> None:
        self.graph = graph
        self.spans: list[tuple[float, float]] = []

    def replay(self) -> None:
        started = time.perf_counter()
        self.graph.replay()
        self.spans.append((started, time.perf_counter()))


def queued_replay_ms(replay: Any, device: torch.device, iters: int) -> float:
    """Median CUDA-event milliseconds of a ``replay()`` launched while the one before it still runs (its host
    launch overlaps that replay's device work)."""
    samples = []
    for _ in range(iters):
        torch.cuda.synchronize(device)
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        replay()  # keeps the device busy while the timed replay is launched
        start.record()
        replay()
        end.record()
        end.synchronize()
        samples.append(start.elapsed_time(end))
    return round(statistics.median(samples), 3)


def pre_launch_parts(graphs: Any, captured: Any, kwargs: dict[str, Any], device: torch.device,
                     iters: int) -> dict[str, float]:
    """Median host milliseconds of each part of ``WholeCallGraph.__call__`` before its replay (``kwargs``: the
    call's keyword arguments; the graph's own private steps, called as it calls them)."""
    from geoscaffold_kernels.integrations.lerobot.graphs import _arithmetic_key, _flatten

    def key() -> None:
        tensors: list[Any] = []
        _flatten((), tensors), _flatten(sorted(kwargs.items()), tensors), _arithmetic_key()

    tensors: list[Any] = []
    _flatten(sorted(kwargs.items()), tensors)
    parts = {"eager_reason": lambda: graphs._eager_reason((), kwargs),
             "pruning_key": lambda: graphs._pruning_key((), kwargs), "key": key,
             "copies": lambda: torch._foreach_copy_(captured.inputs, tensors)}
    times: dict[str, float] = {}
    for name, part in parts.items():
        samples = []
        for _ in range(iters):
            torch.cuda.synchronize(device)
            t0 = time.perf_counter()
            part()
            samples.append((time.perf_counter() - t0) * 1000.0)
        times[name] = round(statistics.median(samples), 4)
    torch.cuda.synchronize(device)
    return times


def call_phases(call: Any, timed: TimedReplay, device: torch.device, iters: int) -> dict[str, float]:
    """Median host milliseconds of ``call()`` on an idle GPU before its replay's launch, inside it, and after it
    returned (``timed`` must be the graph the call replays, once a call)."""
    phases: dict[str, list[float]] = {"before_launch_ms": [], "launch_in_call_ms": [], "after_launch_ms": []}
    for _ in range(iters):
        torch.cuda.synchronize(device)
        del timed.spans[:]
        entered = time.perf_counter()
        call()
        returned = time.perf_counter()
        if len(timed.spans) != 1:
            raise RuntimeError(f"the call replayed its graph {len(timed.spans)} times, not once")
        (started, ended), = timed.spans
        for name, seconds in (("before_launch_ms", started - entered), ("launch_in_call_ms", ended - started),
                              ("after_launch_ms", returned - ended)):
            phases[name].append(seconds * 1000.0)
    torch.cuda.synchronize(device)
    return {name: round(statistics.median(values), 3) for name, values in phases.items()}


def probe_method(policy: Any, inputs: dict[str, Any], method: str, engine: str, num_steps: int, iters: int,
                 device: torch.device) -> dict[str, Any]:
    """Capture ``method``'s call under ``engine`` and time its launch, its replay and the call."""
    from geoscaffold_kernels.lerobot_tools.timing import measure

    with method_call(policy, inputs, method, engine, num_steps, device) as (call, graphs):
        t0 = time.perf_counter()
        call()
        torch.cuda.synchronize(device)
        capture_s = time.perf_counter() - t0
        if graphs.failures or len(graphs._graphs) != 1:
            raise RuntimeError(f"no single captured graph: {graphs.failures or len(graphs._graphs)}")
        (captured,) = graphs._graphs.values()
        segments = segments_of(captured.graph)
        call_ms = measure(call, device=device, warmup=2, iters=iters)
        replay_ms = measure(captured.graph.replay, device=device, warmup=2, iters=iters)
        queued_ms = queued_replay_ms(captured.graph.replay, device, iters)
        launch_ms = launch_times(segments, device, iters)
        call_again_ms = measure(call, device=device, warmup=1, iters=iters)  # drift check
        timed = TimedReplay(captured.graph)
        captured.graph = timed
        try:
            phases = call_phases(call, timed, device, iters)
        finally:
            captured.graph = timed.graph
        parts = pre_launch_parts(graphs, captured, {**inputs, "num_steps": num_steps}, device, iters)
        threads = sorted(t.name for t in threading.enumerate() if t is not threading.main_thread())
    result = {"engine": engine, "method": method, "segments": len(segments), "capture_s": round(capture_s, 2),
              "launch_ms": launch_ms, "launch_total_ms": round(sum(launch_ms), 3),
              "replay_ms": round(replay_ms, 3), "queued_replay_ms": queued_ms, "call_ms": round(call_ms, 3), "call_again_ms": round(call_again_ms, 3),
              **phases, "pre_launch_parts_ms": parts, "threads": threads}
    print(f"-- {engine} {method}: launch {launch_ms} ms, replay {result['replay_ms']} / queued {queued_ms} ms, call {result['call_ms']} / "
          f"{result['call_again_ms']} ms, host before / in / after the launch {phases['before_launch_ms']} / "
          f"{phases['launch_in_call_ms']} / {phases['after_launch_ms']} ms (before: {parts}), {len(threads)} other threads {threads[:6]}", flush=True)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--size", default="full", choices=["tiny", "small", "full"])
    parser.add_argument("--shape", default="cams2_text48", choices=sorted(SHAPES))
    parser.add_argument("--engines", default=DEFAULT_ENGINES, help=f"comma list of {', '.join(GRAPH_ENGINES)}")
    parser.add_argument("--methods", default=DEFAULT_METHODS)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument("--blas", default="default",
                        help="comma list of preferred BLAS libraries to capture under: default, cublas, cublaslt")
    parser.add_argument("--label", default="", help="a name for this run in the file (e.g. the environment tried)")
    args = parser.parse_args(argv)
    engines = args.engines.split(",")
    unknown = [e for e in engines if e not in GRAPH_ENGINES]
    if unknown:
        parser.error(f"unknown engines {unknown}; choose from {', '.join(GRAPH_ENGINES)}")
    libraries = args.blas.split(",")
    unknown = [b for b in libraries if b not in ("default", "cublas", "cublaslt")]
    if unknown:
        parser.error(f"unknown --blas {unknown}; choose from default, cublas, cublaslt")
    if not torch.cuda.is_available():
        parser.error("probe_launch.py times CUDA-graph launches: it needs a GPU")
    device = torch.device("cuda")
    torch.set_float32_matmul_precision("high")  # as bench_e2e's graph engines
    policy = _build(args, args.shape, "bfloat16", device, None)
    inputs, _ = _inputs(policy, args.shape, 1, None)
    from geoscaffold_kernels.provenance import provenance

    header = provenance(device, command=["python", "benchmarks/probe_launch.py",
                                         *(argv if argv is not None else sys.argv[1:])])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"launch_{_slug(header['card'])}{'_' + args.label if args.label else ''}.json"
    results: list[dict[str, Any]] = []

    def save() -> None:  # after every row: a step cut short keeps what it measured
        path.write_text(json.dumps({
            "title": "whole-call graph launches: host time inside replay() per segment, replay and call time",
            **header, "label": args.label, "blas": libraries, "shape": args.shape, "steps": args.steps,
            "iters": args.iters,
            "environment": {name: os.environ.get(name) for name in ("CUDA_MODULE_LOADING", "CUBLAS_WORKSPACE_CONFIG")},
            "results": results}, indent=1))

    torch_default = torch.backends.cuda.preferred_blas_library()
    for library in libraries:
        torch.backends.cuda.preferred_blas_library(torch_default if library == "default" else library)
        blas = str(torch.backends.cuda.preferred_blas_library())
        for engine in engines:
            for method in args.methods.split(","):
                print(f"== blas {library} ({blas})", flush=True)
                results.append({"blas": library, **probe_method(policy, inputs, method, engine, args.steps,
                                                                 args.iters, device)})
                save()
    torch.backends.cuda.preferred_blas_library(torch_default)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
