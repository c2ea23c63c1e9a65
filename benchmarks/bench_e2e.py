"""The whole pi0.5 action call, per stage, per engine and pruning method (the paper's Table 4, on our card).

Full-size pi0.5 (gemma_2b + gemma_300m + SigLIP-so400m), random weights, bfloat16, 10 denoise steps, noise
fixed per batch (so every row of a batch gets the same noise). Engines:

- ``eager``: lerobot as shipped (``sample_actions`` end to end; stages timed one by one);
- ``graph``: our whole-call CUDA graph (``capture_sample_actions``; its ``capture_s`` column); stages are
  each replayed from their own graph;
- ``graph+blocks``: the same with ``compile_blocks=True`` (inductor's SigLIP layers, Gemma MLPs and RMSNorms
  recorded in the graph; ``capture_s`` includes their compile, which inductor's on-disk cache may shorten);
- ``graph+blocks+images``: the same with ``encode_images_together=True`` too (the camera slots in one vision-tower
  pass instead of one per slot; ``integrations/lerobot/images_together.py``);
- ``+time`` (``graph+time``, ``graph+blocks+images+time``): with ``precompute_time_conditioning=True``, the
  default of ``capture_sample_actions`` since session 45 (pi0.5's step-constant time conditioning read from the
  warm-up's recording, ``integrations/lerobot/time_conditioning.py``); the engines without ``+time`` record it
  in the graph, as every graph row before session 45 did;
- ``+merged`` (``graph+blocks+images+time+merged``): with ``merge_projections=True`` too (the action expert's
  q / k / v and gate / up as one GEMM each; ``integrations/lerobot/merged_projections.py``);
- ``+merged_all`` (``graph+blocks+images+time+merged_all``): with ``merge_projections="all"`` (the prefill language
  model's q / k / v and gate / up stacked too: weight-bound GEMMs at a pruned prefix's row count);
- ``+kv`` (``graph+blocks+images+time+merged_all+kv``): with ``suffix_in_place=True`` too (each expert layer's
  ``[prefix, suffix]`` keys / values built once per call, later steps' suffix written into them;
  ``integrations/lerobot/suffix_in_place.py``);
- ``+split`` (``graph+blocks+images+time+merged_all+split``): ``merged_all`` captured with ``split_stages=True`` (three
  graphs split where the stages meet, replayed in order from one pool; ``integrations/lerobot/segments.py``);
- ``+cat`` (``graph+blocks+images+time+merged_all+cat``, ``...+cat+split``): with ``concat_prefix_in_one_kernel=True``
  (the prefix's image features and language embeddings concatenated by one kernel instead of one copy per input;
  ``integrations/lerobot/prefix_concat.py``);
- ``+layers`` (``graph+blocks+images+time+merged_all+layers``): with ``compile_layers=True`` (every Gemma decoder
  layer compiled whole but for its attention, so inductor fuses each gated residual into the norm after it;
  ``integrations/lerobot/blocks.py``);
- ``+autotune`` (``graph+blocks+images+time+merged+autotune``): the blocks compiled in
  ``"max-autotune-no-cudagraphs"`` (``compile_blocks="max-autotune-no-cudagraphs"``: inductor times its Triton
  GEMM templates against cuBLAS for every GEMM inside a compiled block and records the fastest; ``capture_s``
  includes that tuning);
- ``+attn`` (``graph+blocks+images+time+merged+attn``): with ``fuse_attention=True`` too (the action expert's
  attention as one fused Triton kernel over the prefix cache and the suffix, ``integrations/lerobot/fused_attention.py``);
- ``compile:<mode>``: lerobot's ``compile_model=True`` with ``compile_mode=<mode>`` (``--compile-modes``),
  its first call's time in ``compile_s`` (cold: inductor's caches are off for this engine); total only (stages
  inside one compiled graph are not separable).

Methods: unpruned, FastV and GeoScaffold at R = 0.8 / 0.875 / 0.9, GeoScaffold R = 0.8 with a pinned
``drop_padding`` plan (dead camera slots skip the vision tower). Shapes: 3 camera slots (1 masked) + 200
language tokens (60 valid), and 2 cameras + 48 tokens (40 valid); B = 1 and 8. ``max_diff`` is the largest
action difference to the same engine's unpruned call (same noise); ``diff_vs_eager`` the difference to the
eager call of the same method (the graph replays it exactly: 0 expected; ``graph+blocks``: inductor's rounding). ``cache_clone_ms`` (graph engine) is
what lerobot's per-step copy of the whole prefix KV cache (``clone_past_key_values``, 10 copies) costs on that
row's cache. Every graph row skips it: pruned rows read the prefix in place (``integrations/lerobot/denoise.py``),
and since session 42 unpruned graph rows too (``capture_sample_actions(prefix_in_place=True)``, the default), so
a pruned row's speedup is the shorter prefix alone. Graph rows measured before (sessions 28-41) paid it unpruned.

    python benchmarks/bench_e2e.py --out benchmarks/results                      # GPU, eager + graph
    python benchmarks/bench_e2e.py --out OUT --engines compile --compile-modes reduce-overhead --batches 1 \\
        --shapes slots3_text200 --methods unpruned,geoscaffold@0.8
    python benchmarks/bench_e2e.py --size tiny --device cpu --out /tmp/x --engines eager   # CPU smoke test

Float32 matmul precision: lerobot keeps SigLIP's tower (and projector) in float32, and its ``compile_model=True``
sets ``torch.set_float32_matmul_precision("high")`` (TF32) process-wide. Every group runs at one stated precision
(``--float32-matmul-precision``, default ``high`` like the compiled engine; the file records it per engine): at
torch's default (``highest``) the graph-replayed encode is full FP32, 44 of 91 ms (H200, B = 1, 3 slots).

Writes ``<out>/e2e_<card>.json`` after every row. ``--resume`` skips the (engine, shape, batch) groups whose rows
are all in it and reruns the other eager / graph groups whole, so an interrupted run goes on where it stopped;
compile groups resume row by row (each row is a cold compile of minutes, so a group cannot fit one device call),
in whichever order: the file keeps every compile row's actions (``reference_actions``) and works out max_diff
once a row and its unpruned row both have them. Each compile row also records what dynamo did
(``compile_checks``: frames, graphs and graph breaks of its first call, seconds per compile phase, and the graphs
a new observation of the same shapes compiled, 0 expected; ``wait_s`` / ``timing_s``: seconds spent waiting for the
rows compiling beside it and then timing; in a worker, ``build_s``, ``build_wait_s`` (its wave builds one model
at a time), ``autotune_benchmarks`` / ``autotune_benchmark_s`` / ``autotune_wait_s`` (inductor's autotuning
timings, taken one worker of the wave at a time: ``e2e_workers.exclusive_benchmarks``), ``side_by_side`` and, on a GPU, ``build_peak_reserved_gib`` / ``peak_reserved_gib`` (the most
memory it reserved building, then compiling and timing); ``run``: the process that
measured it, so that a compile-time ratio is read only between rows of one process, one host). Rows measured at another precision than asked for
are measured again. ``--parallel-compiles N`` compiles up to N compile rows side by side, one process each, and
times each alone (``e2e_workers.py``): a cold full-size compile takes 7-8 minutes, nearly all of it
single-threaded, so a group fits one device call only that way. ``--compile-cache DIR`` runs every compile row in
a worker with its own persistent inductor / Triton cache (``DIR/<mode>/<shape>_B<batch>_<method>``): lerobot's
``"max-autotune"`` autotunes GEMMs and kernels on top of that, longer than one call, and a row killed at the
deadline leaves its work there for the next ``--resume`` (session 59, H200: rows killed after 531 s cold compiled in
128.5 and 179.7 s from their caches; a cold compile longer than one call is timed whole by ``gpu_session.sh
e2e_compile_bg`` instead). Its ``compile_checks`` then record the cache's
``files_before`` and the killed ``earlier_attempts``; such a compile time is not a cold one (``e2e_table.py``).
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import json
import os
import signal
import socket
import statistics
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_policy import _slug

SHAPES = {  # name -> (camera slots, masked slots, valid prompt length, padded prompt length)
    "slots3_text200": (3, (2,), 60, 200),
    "cams2_text48": (2, (), 40, 48),
}
METHODS = ["unpruned", "fastv@0.8", "fastv@0.875", "fastv@0.9", "geoscaffold@0.8", "geoscaffold@0.875",
           "geoscaffold@0.9", "geoscaffold@0.8+drop_padding"]
# files written before bench_e2e recorded it: eager and graph at torch's default, compile at lerobot's 'high'
PRECISION_BEFORE_IT_WAS_RECORDED = {"eager": "highest", "graph": "highest", "compile": "high"}
# the whole-call graph: plain, with compile_blocks, and with compile_blocks and encode_images_together; "+time":
# with precompute_time_conditioning=True (capture_sample_actions' default since session 45; the engines without it
# pass False, so that their rows mean what they meant when recorded)
GRAPH_ENGINES = ("graph", "graph+blocks", "graph+blocks+images", "graph+time", "graph+blocks+images+time",
                 "graph+blocks+images+time+merged", "graph+blocks+images+time+merged+autotune",
                 "graph+blocks+images+time+merged+attn", "graph+blocks+images+time+merged_all",
                 "graph+blocks+images+time+merged_all+kv", "graph+blocks+images+time+merged_all+split",
                 "graph+blocks+images+time+merged_all+cat", "graph+blocks+images+time+merged_all+cat+split",
                 "graph+blocks+images+time+merged_all+layers")
# how each engine's unpruned denoise steps read the prefix cache: lerobot's per-step copy, or in place (the graph
# engines since session 42: capture_sample_actions(prefix_in_place=True)); files from before recorded nothing
PREFIX_CACHE = {"eager": "lerobot's copy", **dict.fromkeys(GRAPH_ENGINES, "in place"), "compile": "lerobot's copy"}
PREFIX_CACHE_BEFORE_IT_WAS_RECORDED = dict.fromkeys(PREFIX_CACHE, "lerobot's copy")
COLUMNS = ["shape", "batch", "engine", "method", "ratio", "encode_ms", "prefill_ms", "denoise_ms", "cache_clone_ms",
           "total_ms", "total_speedup", "prefill_speedup", "capture_s", "compile_s", "max_diff", "diff_vs_eager"]


def _parse_method(name: str) -> tuple[str, float | None, bool]:
    if name == "unpruned":
        return name, None, False
    body, _, extra = name.partition("+")
    method, _, ratio = body.partition("@")
    return method, float(ratio), extra == "drop_padding"


def graph_options(engine: str) -> dict[str, bool | str]:
    """``capture_sample_actions`` keyword arguments of one of :data:`GRAPH_ENGINES`."""
    blocks: bool | str = "max-autotune-no-cudagraphs" if "+autotune" in engine else "+blocks" in engine
    return {"compile_blocks": blocks, "encode_images_together": "+images" in engine,
            "precompute_time_conditioning": "+time" in engine,
            "merge_projections": "all" if "+merged_all" in engine else "+merged" in engine,
            "fuse_attention": "+attn" in engine, "suffix_in_place": "+kv" in engine,
            "split_stages": "+split" in engine, "concat_prefix_in_one_kernel": "+cat" in engine,
            "compile_layers": "+layers" in engine}


def _row_key(method: str) -> tuple[str, str]:
    name, ratio, drop = _parse_method(method)
    return name + ("+drop_padding" if drop else ""), str(ratio if ratio else "-")


def timed_calls(args: argparse.Namespace, engine: str) -> int:
    """Timed calls per total (and per stage) of one row: at least ``--graph-iters`` where a call is a graph replay
    or a compiled call (tens of ms: seconds a row), ``--iters`` for the host-bound eager engine. The compile rows
    were medians of 5 until session 61, where two pruned rows of identical shapes after the selection (GeoScaffold
    and FastV, 2 cameras, R = 0.9) came out 0.8 ms apart."""
    if engine in GRAPH_ENGINES or engine.startswith("compile"):
        return max(args.iters, args.graph_iters)
    return args.iters


def _median_ms(fn: Any, device: torch.device, iters: int, warmup: int = 1) -> float:
    from geoscaffold_kernels.lerobot_tools.timing import measure

    return measure(fn, device=device, warmup=warmup, iters=iters)


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":  # the compile engine also runs on CPU (a smoke test of the path)
        torch.cuda.synchronize(device)


# inductor / dynamo phases worth a line in a compile row's ``compile_checks`` (seconds, summed over its frames)
COMPILE_PHASES = ("bytecode_tracing", "create_aot_dispatcher_function", "_recursive_joint_graph_passes",
                  "_recursive_post_grad_passes", "Scheduler.__init__", "Scheduler.codegen", "async_compile.wait",
                  "build_guards")


def _dynamo_snapshot() -> dict[str, float]:
    """Process-wide dynamo counters and compile-phase times so far; the difference of two is what happened in
    between (frames traced, graphs compiled, graph breaks, seconds per phase)."""
    from torch._dynamo.utils import compilation_time_metrics, counters

    snapshot = {"frames": float(counters["frames"]["total"]), "graphs": float(counters["stats"]["unique_graphs"]),
                "graph_breaks": float(sum(counters["graph_break"].values()))}
    snapshot.update({f"{phase}_s": float(sum(compilation_time_metrics.get(phase, ()))) for phase in COMPILE_PHASES})
    return snapshot


def _since(before: dict[str, float]) -> dict[str, float]:
    return {k: round(v - before[k], 1) if k.endswith("_s") else int(v - before[k])
            for k, v in _dynamo_snapshot().items()}


class StageGraphs:
    """The three stages of one row's call, each captured in its own CUDA graph (:func:`record_stage_graphs`),
    and lerobot's per-step prefix cache copy on the row's cache (``clone``); ``keep``: what the graphs read
    (constants, static outputs). ``undo()`` un-stacks the merged projections the recording stacked. (A plain
    class: tests load this script without registering it in ``sys.modules``, which a dataclass needs.)"""

    def __init__(self, encode: Any, prefill: Any, denoise: Any, clone: Any, keep: list[Any],
                 projections: Any = None) -> None:
        self.encode, self.prefill, self.denoise, self.clone = encode, prefill, denoise, clone
        self.keep, self.projections = keep, projections

    def replay_call(self) -> None:
        """The three stages back to back: what the row's whole call runs, as separate graphs."""
        self.encode.replay()
        self.prefill.replay()
        self.denoise.replay()

    def undo(self) -> None:
        if self.projections is not None:
            self.projections.undo()
            self.projections = None


def record_stage_graphs(model: Any, inputs: dict[str, Any], num_steps: int, device: torch.device,
                        blocks: Any = None, in_place: bool = False, images_together: bool = False,
                        time_table: bool = False, merged: bool | str = False, fused: bool = False,
                        suffix: bool = False) -> StageGraphs:
    """Each stage of ``sample_actions`` captured in its own CUDA graph (encode, prefill, denoise), recorded
    with ``blocks`` (a ``CompiledBlocks``) active when given, an unpruned denoise reading the prefix cache in
    place with ``in_place`` (as the row's whole-call graph recorded it: ``prefix_in_place``), the encode as
    one vision-tower pass with ``images_together`` (``encode_images_together``), and the denoise stage reading
    the recorded time conditioning with ``time_table`` (``precompute_time_conditioning``) and the action expert's
    projections stacked with ``merged`` (``merge_projections``; stacked until ``undo()``) and its
    attention fused with ``fused`` (``fuse_attention``) and the suffix written in place with ``suffix``
    (``suffix_in_place``)."""
    from lerobot.policies.common.vla_utils import clone_past_key_values

    from geoscaffold_kernels.integrations.lerobot.fused_attention import FusedExpertAttention
    from geoscaffold_kernels.integrations.lerobot.graphs import encoded_views, record_graph
    from geoscaffold_kernels.integrations.lerobot.images_together import images_encoded_together
    from geoscaffold_kernels.integrations.lerobot.merged_projections import MergedProjections
    from geoscaffold_kernels.integrations.lerobot.prefix_in_place import prefix_read_in_place
    from geoscaffold_kernels.integrations.lerobot.seam import pruning_handle
    from geoscaffold_kernels.integrations.lerobot.suffix_in_place import suffix_written_in_place
    from geoscaffold_kernels.integrations.lerobot.time_conditioning import TimeConditioningTable
    from geoscaffold_kernels.lerobot_tools.timing import StageRunner

    runner = StageRunner(model, inputs, num_steps)
    handle = pruning_handle(model)
    views = encoded_views(handle, handle.pinned_drop_plan) if handle is not None else None
    projections = MergedProjections(model, scope="expert" if merged is True else merged) if merged else None
    with (blocks.active() if blocks is not None else contextlib.nullcontext(),
          projections.active() if projections is not None else contextlib.nullcontext(),
          FusedExpertAttention(model).active() if fused else contextlib.nullcontext()):
        with images_encoded_together(model, views) if images_together else contextlib.nullcontext():
            encode, prefix, _, keep_a = record_graph(runner.encode, device)
        prefill, cache, _, keep_b = record_graph(lambda: runner.prefill(prefix), device)
        with (prefix_read_in_place(model) if in_place else contextlib.nullcontext(),
              suffix_written_in_place() if suffix else contextlib.nullcontext()):
            table = TimeConditioningTable(model) if time_table else None
            denoise, _, _, keep_c = record_graph(lambda: runner.denoise(prefix[1], cache), device,
                                                 time_table=table if table is not None and table.linears else None)
    # lerobot clones the whole prefix cache in every denoise step (clone_past_key_values): what that copy costs
    # on this row's cache, which a pruned denoise step (and an unpruned graph's, with prefix_in_place) skips
    clone, _, _, keep_d = record_graph(lambda: clone_past_key_values(cache), device)
    return StageGraphs(encode, prefill, denoise, clone, [keep_a, keep_b, keep_c, keep_d, prefix, cache],
                       projections)


def _stage_graphs(model: Any, inputs: dict[str, Any], num_steps: int, device: torch.device,
                  iters: int, **options: Any) -> dict[str, float]:
    """Each stage's median milliseconds, replayed from its own CUDA graph (:func:`record_stage_graphs` with
    ``options``), and ``cache_clone_ms``: lerobot's per-step prefix cache copy times ``num_steps``."""
    stages = record_stage_graphs(model, inputs, num_steps, device, **options)
    try:
        return {"encode_ms": _median_ms(stages.encode.replay, device, iters),
                "prefill_ms": _median_ms(stages.prefill.replay, device, max(iters, 20)),
                "denoise_ms": _median_ms(stages.denoise.replay, device, iters),
                "cache_clone_ms": _median_ms(stages.clone.replay, device, max(iters, 20)) * num_steps}
    finally:
        stages.undo()


def stage_options(graphs: Any, pruned: bool) -> dict[str, Any]:
    """:func:`record_stage_graphs` options that record the stages as ``graphs`` (a ``WholeCallGraph``) recorded
    its whole call (``pruned``: a pruning handle is enabled)."""
    return {"blocks": graphs.blocks, "in_place": not pruned and graphs.prefix_in_place,
            "images_together": graphs.encode_images_together, "time_table": graphs.precompute_time_conditioning,
            "merged": graphs.merge_projections, "fused": graphs.fuse_attention, "suffix": graphs.suffix_in_place}


def _run_row(policy: Any, inputs: dict[str, Any], engine: str, method: str, num_steps: int, device: torch.device,
             iters: int, warmup: int = 1, new_inputs: dict[str, Any] | None = None,
             before_timing: Callable[[], Any] | None = None) -> tuple[dict[str, Any], torch.Tensor]:
    """One row's timings and its actions. A compile row also gets ``compile_checks``: what dynamo did in its
    first call (frames, graphs, graph breaks, seconds per phase) and on ``new_inputs``, a new observation of the
    same shapes (``graphs`` there must be 0: no recompilation). ``before_timing`` runs between a compile row's
    first call and its timing (a worker waits there for the rows compiling beside it: ``e2e_workers.py``). A
    graph row's ``compile_checks`` has ``capture``: the same counters and phases over its capturing call."""
    from geoscaffold_kernels.integrations.lerobot import capture_sample_actions, enable_pruning
    from geoscaffold_kernels.lerobot_tools.timing import time_stages

    model = policy.model
    name, ratio, drop = _parse_method(method)
    handle = None
    if name != "unpruned":
        handle = enable_pruning(policy, ratio=ratio, method=name, drop_padding=drop)
    row: dict[str, Any] = {"method": name + ("+drop_padding" if drop else ""), "ratio": ratio if ratio else "-"}
    try:
        with torch.no_grad():
            if drop:  # one eager call reads the plan; pin it (what a user does before capture or compile)
                # the class's method, not the instance attribute: under compile:<mode> that attribute is
                # lerobot's compiled wrapper, and compiling the unpinned plan here would leave compile_s only
                # the recompile after pinning
                type(model).sample_actions(model, **inputs, num_steps=num_steps)
                handle.pin_drop_plan(handle.last_drop_plan)
            if engine == "eager":
                row.update(time_stages(policy, inputs, num_steps=num_steps, warmup=warmup, iters=iters))
                actions = model.sample_actions(**inputs, num_steps=num_steps)
            elif engine in GRAPH_ENGINES:
                graphs = capture_sample_actions(policy, **graph_options(engine))
                try:
                    before = _dynamo_snapshot()
                    t0 = time.perf_counter()
                    actions = model.sample_actions(**inputs, num_steps=num_steps)
                    torch.cuda.synchronize(device)
                    row["capture_s"] = round(time.perf_counter() - t0, 2)
                    # where a capture's seconds went: the compiled blocks' dynamo / inductor phases (a process's
                    # first capture also pays inductor's start-up; later shapes reuse its in-memory caches)
                    row["compile_checks"] = {"capture": _since(before)}
                    if graphs.failures:
                        raise RuntimeError(f"capture failed: {graphs.failures}")
                    replayed = model.sample_actions(**inputs, num_steps=num_steps)
                    row["diff_vs_eager"] = float((replayed - graphs._eager(**inputs, num_steps=num_steps))
                                                 .abs().max())
                    row["total_ms"] = _median_ms(lambda: model.sample_actions(**inputs, num_steps=num_steps),
                                                 device, iters)
                    actions = replayed
                finally:
                    graphs.disable()
                row.update(_stage_graphs(model, inputs, num_steps, device, iters,
                                         **stage_options(graphs, pruned=handle is not None)))
            else:  # compile:<mode>: model.sample_actions is lerobot's torch.compile'd attribute
                before = _dynamo_snapshot()
                t0 = time.perf_counter()
                actions = model.sample_actions(**inputs, num_steps=num_steps)
                _synchronize(device)
                row["compile_s"] = round(time.perf_counter() - t0, 1)
                checks: dict[str, Any] = {"first_call": _since(before)}
                t0 = time.perf_counter()
                if before_timing is not None:
                    before_timing()
                # seconds this row waited for the rows compiling beside it, then took to time (how much of a
                # device call a row needs beyond its compile: what --parallel-compiles has to leave room for)
                checks["wait_s"] = round(time.perf_counter() - t0, 1)
                t0 = time.perf_counter()
                model.sample_actions(**inputs, num_steps=num_steps)
                row["total_ms"] = _median_ms(lambda: model.sample_actions(**inputs, num_steps=num_steps).clone(),
                                             device, iters)
                actions = model.sample_actions(**inputs, num_steps=num_steps).clone()
                if new_inputs is not None:
                    before = _dynamo_snapshot()
                    other = model.sample_actions(**new_inputs, num_steps=num_steps)
                    _synchronize(device)
                    checks["new_observation"] = {**{k: v for k, v in _since(before).items() if not k.endswith("_s")},
                                                 "finite": bool(torch.isfinite(other).all())}
                checks["timing_s"] = round(time.perf_counter() - t0, 1)
                row["compile_checks"] = checks
    finally:
        if handle is not None:
            handle.disable()
    return row, actions.float()


def _encode_actions(actions: torch.Tensor) -> dict[str, Any]:
    array = actions.detach().float().cpu().contiguous()
    return {"shape": list(array.shape), "float32_base64": base64.b64encode(array.numpy().tobytes()).decode()}


def _decode_actions(stored: dict[str, Any]) -> torch.Tensor:
    raw = bytearray(base64.b64decode(stored["float32_base64"]))
    return torch.frombuffer(raw, dtype=torch.float32).reshape(stored["shape"])


def _try_row(policy: Any, inputs: dict[str, Any], label: str, engine: str, method: str, device: torch.device,
             args: argparse.Namespace, iters: int, warmup: int = 1, new_inputs: dict[str, Any] | None = None,
             before_timing: Callable[[], Any] | None = None) -> tuple[dict[str, Any] | None, torch.Tensor | None]:
    print(f"-- {label} {method}", flush=True)
    try:
        return _run_row(policy, inputs, engine, method, args.steps, device, iters, warmup, new_inputs,
                        before_timing)
    except Exception:  # noqa: BLE001 - one failed row must not stop the others
        traceback.print_exc()
        return None, None


def _in_workers(args: argparse.Namespace) -> bool:
    """Whether compile rows run one process each: side by side, with their own persistent caches (a row's cache
    dir is its process's, so no row reuses what another compiled in memory), or under a deadline
    (``--time-budget-s``), even one at a time: a row still compiling there is then killed by this process and
    recorded with its seconds so far, where in this process it would be lost with the run."""
    return (args.parallel_compiles > 1 or bool(getattr(args, "compile_cache", None))
            or getattr(args, "deadline", None) is not None)


def row_cache_dir(root: str | Path, mode: str, shape: str, batch: int, method: str) -> Path:
    """One compile row's own persistent inductor / Triton cache (``--compile-cache``)."""
    return Path(root).resolve() / mode / f"{shape}_B{batch}_{method}"


def _measure(policy: Any, inputs: dict[str, Any], shape: str, batch: int, engine: str, methods: list[str],
             device: torch.device, args: argparse.Namespace, new_inputs: dict[str, Any] | None = None
             ) -> Iterator[tuple[str, dict[str, Any] | None, torch.Tensor | None]]:
    """``(method, row, actions)`` per method, ``row=None`` where it failed. The eager engine is host-bound and its
    host's speed drifts (its unpruned call took 469 ms on one H200 host, 291 ms on another): its methods are
    measured in ``--eager-rounds`` interleaved rounds, each stage's median over the rounds, so that a slow phase
    of the host falls on every method alike rather than on whichever row it met."""
    label = f"{engine} {shape} B={batch}"
    if engine.startswith("compile:") and _in_workers(args):  # one worker process per row
        from e2e_workers import run_workers

        mode = engine.partition(":")[2]
        worker_argv = ["--size", args.size, "--device", args.device, "--engines", "compile", "--compile-modes",
                       mode, "--shapes", shape, "--batches", str(batch), "--steps",
                       str(args.steps), "--iters", str(timed_calls(args, engine)), "--out",
                       str(Path(args.out) / "workers")]
        cache_dirs = None
        if args.compile_cache:
            worker_argv += ["--compile-cache", args.compile_cache]
            cache_dirs = {m: row_cache_dir(args.compile_cache, mode, shape, batch, m) for m in methods}
        workdir = Path(tempfile.mkdtemp(prefix="e2e_workers_"))
        yield from run_workers(Path(__file__).resolve(), worker_argv, methods, workdir, args.parallel_compiles,
                               args.deadline, cache_dirs)
        return
    rounds = args.eager_rounds if engine == "eager" else 1
    if rounds <= 1:
        iters = timed_calls(args, engine)
        for method in methods:
            yield method, *_try_row(policy, inputs, label, engine, method, device, args, iters,
                                    new_inputs=new_inputs)
        return
    # about the device time of one --iters run per method: the first round warms up, later ones only time
    iters = max(1, round(args.iters / rounds))
    samples: dict[str, list[dict[str, Any]]] = {m: [] for m in methods}
    actions: dict[str, torch.Tensor] = {}
    failed: set[str] = set()
    for round_ in range(rounds):
        for method in methods:
            if method in failed:
                continue
            row, out = _try_row(policy, inputs, label, engine, method, device, args, iters, int(round_ == 0))
            if row is None:
                failed.add(method)
                continue
            samples[method].append(row)
            actions[method] = out  # the same inputs and noise every round: the same actions
    for method in methods:
        if method in failed:
            yield method, None, None
            continue
        merged = dict(samples[method][0])
        for key, value in merged.items():
            if isinstance(value, float):
                merged[key] = statistics.median(r[key] for r in samples[method])
        yield method, merged, actions[method]


def _actions_key(group: tuple[str, int, str], label: str, ratio: Any) -> str:
    """``reference_actions`` key of one compile row: ``engine|shape|batch|method|ratio``."""
    shape, batch, engine = group
    return f"{engine}|{shape}|{batch}|{label}|{ratio}"


def _after_attempts(record: dict[str, Any], previous: dict[str, Any] | None) -> dict[str, Any]:
    """A compile row's checks ``record``, with the attempts killed at earlier deadlines (``previous`` and what it
    carried) as ``earlier_attempts``, oldest first: with ``--compile-cache`` they filled the cache it compiled
    from, so its compile_s is not the cold compile, and their seconds say how long that one took at least."""
    if not previous or "unfinished_after_s" not in previous:
        return record
    earlier = [*previous.get("earlier_attempts", []),
               {k: v for k, v in previous.items() if k != "earlier_attempts"}]
    return {**record, "earlier_attempts": earlier}


def _run_group(policy: Any, inputs: dict[str, Any], shape: str, batch: int, engine: str, methods: list[str],
               rows: list[dict[str, Any]], reference: dict[str, Any], checks: dict[str, Any], save: Any,
               device: torch.device, args: argparse.Namespace, new_inputs: dict[str, Any] | None = None) -> None:
    """One (engine, shape, batch) group: speedups and max_diff compare with its unpruned row (same noise).

    eager / graph groups run whole in one process (their rows are seconds each). A compile row is a cold compile
    of several minutes (436 s unpruned on an H200), so a group of them cannot fit one device call: compile rows
    resume row by row, and the file keeps every compile row's actions (``reference``), so that max_diff is
    worked out whenever both a row's and its unpruned row's actions are there, in whichever order they came.
    A kept unpruned row whose actions are missing (a file from before they were stored) is measured again after
    the group's missing pruned rows: those are the rows nothing else can stand in for. Replaces or adds the
    group's rows in ``rows``; ``save()`` after every row; a compile row's ``compile_checks`` go to ``checks``."""
    group = (shape, batch, engine)
    per_row = engine.startswith("compile:")
    run = getattr(args, "run", None)  # (main's process label; tests drive a group without main's args)
    kept = {(r["method"], str(r["ratio"])): r for r in rows if (r["shape"], r["batch"], r["engine"]) == group}
    if not per_row:
        kept = {}
    rows[:] = [r for r in rows if (r["shape"], r["batch"], r["engine"]) != group]
    todo = [m for m in methods if _row_key(m) not in kept]
    base_key = _actions_key(group, "unpruned", "-")
    if per_row and ("unpruned", "-") in kept and base_key not in reference and "unpruned" in methods:
        todo.append("unpruned")  # last; its kept timing stays the base until the new one replaces it
    elif "unpruned" in todo:
        todo = ["unpruned"] + [m for m in todo if m != "unpruned"]  # the base of the speedups comes first
    group_rows = list(kept.values())

    def relate() -> None:  # speedups and max_diff of every row against the group's unpruned row
        base = next((r for r in group_rows if r["method"] == "unpruned"), None)
        if base is None or not isinstance(base.get("total_ms"), float):
            return
        base_actions = actions_of.get(("unpruned", "-"))
        for row in group_rows:
            if not isinstance(row.get("total_ms"), float):
                continue
            row["total_speedup"] = round(base["total_ms"] / row["total_ms"], 3)
            if isinstance(row.get("prefill_ms"), float) and isinstance(base.get("prefill_ms"), float):
                row["prefill_speedup"] = round(base["prefill_ms"] / row["prefill_ms"], 3)
            mine = actions_of.get((row["method"], str(row["ratio"])))
            if base_actions is not None and mine is not None:
                row["max_diff"] = float((mine - base_actions).abs().max())

    actions_of: dict[tuple[str, str], torch.Tensor] = {}
    if per_row:
        for r in group_rows:
            stored = reference.get(_actions_key(group, r["method"], r["ratio"]))
            if stored is not None:
                actions_of[(r["method"], str(r["ratio"]))] = _decode_actions(stored)
    for method, row, actions in _measure(policy, inputs, shape, batch, engine, todo, device, args, new_inputs):
        name, ratio, drop = _parse_method(method)
        label, ratio_cell = name + ("+drop_padding" if drop else ""), ratio if ratio else "-"
        if row is not None and "unfinished_after_s" in row:  # a compile worker killed at the deadline
            # no row (so --resume compiles it again), but its lower bound on compile_s for e2e_table's `compiles`
            key = _actions_key(group, label, ratio_cell)
            checks[key] = _after_attempts({**row, "run": run}, checks.get(key))
            rows[:] = [r for r in rows if (r["shape"], r["batch"], r["engine"]) != group] + group_rows
            save()
            continue
        if row is None:
            if (label, str(ratio_cell)) not in kept:  # a kept row stays rather than become a FAILED one
                group_rows.append({"shape": shape, "batch": batch, "engine": engine, "method": label,
                                   "ratio": ratio_cell, "total_ms": "FAILED"})
        else:
            group_rows = [r for r in group_rows if (r["method"], str(r["ratio"])) != (label, str(ratio_cell))]
            row = {"shape": shape, "batch": batch, "engine": engine, **row}
            if "compile_checks" in row:
                key = _actions_key(group, label, ratio_cell)
                checks[key] = _after_attempts({**row.pop("compile_checks"), "run": run}, checks.get(key))
            for key in ("encode_ms", "prefill_ms", "denoise_ms", "cache_clone_ms", "total_ms"):
                if isinstance(row.get(key), float):
                    row[key] = round(row[key], 3)
            actions_of[(label, str(ratio_cell))] = actions.cpu()
            if per_row:
                reference[_actions_key(group, label, ratio_cell)] = _encode_actions(actions)
            group_rows.append(row)
            relate()
        rows[:] = [r for r in rows if (r["shape"], r["batch"], r["engine"]) != group] + group_rows
        save()
        if row is not None:
            print("   " + ", ".join(f"{k}={row.get(k)}" for k in COLUMNS if row.get(k) is not None), flush=True)
    rows[:] = [r for r in rows if (r["shape"], r["batch"], r["engine"]) != group] + group_rows


def _build(args: argparse.Namespace, shape: str, dtype: str, device: torch.device, compile_mode: str | None) -> Any:
    from geoscaffold_kernels.lerobot_tools.build import build_pi05

    return build_pi05(args.size, dtype=dtype, device=str(device), num_cameras=SHAPES[shape][0],
                      compile_model=compile_mode is not None, compile_mode=compile_mode or "max-autotune")


def _inputs(policy: Any, shape: str, batch: int, compile_mode: str | None
            ) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """The group's inputs (seeded by the batch size, so every process makes the same ones) and, for a compile
    row, another observation of the same shapes (its no-recompilation check)."""
    from geoscaffold_kernels.lerobot_tools.inputs import make_batch

    cameras, masked, valid, max_length = SHAPES[shape]
    inputs = make_batch(policy, batch, cameras, masked, (valid,) * batch, seed=batch,
                        max_length=max_length)["model_inputs"]
    new_inputs = make_batch(policy, batch, cameras, masked, (valid,) * batch, seed=batch + 1000,
                            max_length=max_length)["model_inputs"] if compile_mode else None
    return inputs, new_inputs


def _worker(args: argparse.Namespace, device: torch.device, dtype: str) -> int:
    """One compile row in its own process (``--worker``, started by ``e2e_workers.run_workers``): build, compile,
    wait for the rows compiling beside it, time holding the lock, hand the row and actions to the parent."""
    from e2e_workers import build_lock, exclusive_benchmarks, mark_compiling, wait_then_lock, write_result

    workdir, mode, shape, batch = Path(args.worker_dir), args.compile_modes, args.shapes, int(args.batches)
    held = []
    row = actions = None
    try:
        t0 = time.perf_counter()
        with build_lock(workdir):
            t1 = time.perf_counter()
            policy = _build(args, shape, dtype, device, mode)
            build_peak_gib = None
            if device.type == "cuda":
                torch.cuda.empty_cache()  # the float32 init's blocks, for the workers building after this one
                build_peak_gib = round(torch.cuda.max_memory_reserved() / 2**30, 2)
                torch.cuda.reset_peak_memory_stats()  # (peak_reserved_gib: compiling and timing only)
        build_s, build_wait_s = round(time.perf_counter() - t1, 1), round(t1 - t0, 1)
        inputs, new_inputs = _inputs(policy, shape, batch, mode)
        if device.type == "cuda":
            torch.set_float32_matmul_precision("high")  # (lerobot's constructor set it already: stated here)
        mark_compiling(workdir, args.worker)  # (the row's first call compiles: the parent's clock at its deadline)
        with exclusive_benchmarks(workdir) as autotune:
            row, actions = _try_row(policy, inputs, f"compile:{mode} {shape} B={batch}", f"compile:{mode}",
                                    args.methods, device, args, args.iters, new_inputs=new_inputs,
                                    before_timing=lambda: held.append(wait_then_lock(workdir, args.worker,
                                                                                     args.workers, args.deadline)))
        if row is not None:
            row["compile_checks"].update(side_by_side=args.workers, build_s=build_s, build_wait_s=build_wait_s,
                                         **autotune)
            if device.type == "cuda":  # (how many rows one card holds side by side, once built)
                row["compile_checks"].update(build_peak_reserved_gib=build_peak_gib,
                                             peak_reserved_gib=round(torch.cuda.max_memory_reserved() / 2**30, 2))
            if args.compile_cache:  # (counted before this process compiled anything: main)
                row["compile_checks"]["cache"] = {"dir": os.environ.get("TORCHINDUCTOR_CACHE_DIR"),
                                                  "files_before": args.cache_files_before}
    finally:
        write_result(workdir, args.worker, row, actions.cpu() if actions is not None else None)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True)
    parser.add_argument("--size", default="full", choices=["tiny", "small", "full"])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--engines", default="eager,graph",
                        help="comma list of eager, compile and the graph engines (GRAPH_ENGINES: "
                             + ", ".join(GRAPH_ENGINES) + ")")
    parser.add_argument("--compile-modes", default="reduce-overhead", help="comma list of lerobot compile_mode")
    parser.add_argument("--shapes", default=",".join(SHAPES))
    parser.add_argument("--batches", default="1,8")
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--iters", type=int, default=5)
    parser.add_argument("--graph-iters", type=int, default=30,
                        help="at least this many timed calls per total and per stage in a graph or compile engine's "
                             "row (a replay is 20-60 ms at B = 1: seconds a row; medians of 5 left one-process rows "
                             "0.5-0.9 ms apart where their stages agreed, session 50)")
    parser.add_argument("--eager-rounds", type=int, default=3,
                        help="interleaved rounds of the eager engine's methods (each round times a stage --iters / rounds "
                             "times)")
    parser.add_argument("--resume", action="store_true", help="skip rows already in the results file")
    parser.add_argument("--redo", default="",
                        help="with --resume: comma list of methods (as in --methods) measured again in the engines, "
                             "shapes and batch sizes of this run although the file has them")
    parser.add_argument("--float32-matmul-precision", default="high", choices=["highest", "high", "medium"],
                        help="torch.set_float32_matmul_precision for the eager and graph engines (compile engines "
                             "run at 'high': lerobot's compile_model=True sets it)")
    parser.add_argument("--parallel-compiles", type=int, default=1,
                        help="compile rows compiled side by side, one process each, timed one at a time "
                             "(benchmarks/e2e_workers.py; 1: one after the other in this process)")
    parser.add_argument("--compile-cache", default=None, metavar="DIR",
                        help="persistent compile caches, one per row (DIR/<mode>/<shape>_B<batch>_<method>), each "
                             "row in its own process: a row killed at the deadline leaves its autotuning and "
                             "kernels there, and --resume compiles it again warm (recorded in compile_checks' "
                             "'cache'; e2e_table reads such a compile time as not cold). Default: caches off, "
                             "every compile cold")
    parser.add_argument("--time-budget-s", type=float, default=None,
                        help="seconds this run may take: compile workers still waiting for the rows beside them "
                             "time their own row while there is time left")
    # a compile worker's own arguments (e2e_workers.run_workers passes them)
    parser.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--worker-dir", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--workers", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--deadline", type=float, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker is None:
        args.deadline = time.time() + args.time_budget_s if args.time_budget_s else None
    # compile times of two rows compare only within one process on one host (the same unpruned compile took
    # 233.8 s alone on one H200 host, session 28, and 489.4 s beside another row on another, session 56)
    args.run = f"{time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} {socket.gethostname()} pid {os.getpid()}"

    from geoscaffold_kernels.launch_config import current_config
    from geoscaffold_kernels.provenance import provenance

    device = torch.device(args.device)
    header = provenance(device, command=["python", "benchmarks/bench_e2e.py",
                                         *(argv if argv is not None else sys.argv[1:])])
    card = header["card"] if device.type == "cuda" else "cpu"
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"e2e_{_slug(card)}.json"
    # lerobot keeps SigLIP's tower in float32, and its compile_model=True sets 'high' (TF32) process-wide: every
    # group runs at one stated precision, or the graph / eager encode would be full FP32 against the compiled TF32
    precision = {"eager": args.float32_matmul_precision,
                 **dict.fromkeys(GRAPH_ENGINES, args.float32_matmul_precision), "compile": "high"}
    if device.type != "cuda":
        precision = dict.fromkeys(precision, "n/a (cpu)")
    prefix_cache = dict(PREFIX_CACHE)

    engines = []
    for engine in args.engines.split(","):
        engines += [f"compile:{m}" for m in args.compile_modes.split(",")] if engine == "compile" else [engine]
    running = {e.partition(":")[0] for e in engines}

    rows: list[dict[str, Any]] = []
    notes: list[str] = []  # the file's notes (how it was put together) stay with it
    reference: dict[str, Any] = {}  # _actions_key -> the actions of one compile row
    checks: dict[str, Any] = {}  # _actions_key -> what dynamo did in that compile row (_run_row)
    if args.resume and path.exists():
        previous = json.loads(path.read_text())
        rows = [dict(zip(COLUMNS, r)) for r in previous["rows"]]
        # the file's rows come from every run that added to it: its command names them all, in order
        earlier = [c for c in str(previous.get("command", "")).split(" ; ") if c]
        header["command"] = " ; ".join(earlier + [header["command"]] * (header["command"] not in earlier))
        rows = [r for r in rows if r.get("total_ms") != "FAILED"]  # a failed row is tried again
        notes = previous.get("notes") or []
        notes = [notes] if isinstance(notes, str) else list(notes)
        measured_at = previous.get("float32_matmul_precision", PRECISION_BEFORE_IT_WAS_RECORDED)
        # one file, one precision per engine: the rows of an engine this run measures at another precision are
        # measured again; an engine it does not run keeps its rows and their recorded precision
        precision = {e: p if e in running else measured_at.get(e, p) for e, p in precision.items()}
        stale = sorted(e for e in running if measured_at.get(e) != precision[e])
        if stale:
            print(f"resume: rerunning the {', '.join(stale)} rows (measured at float32 matmul precision "
                  f"{measured_at}, now {precision})", flush=True)
        # likewise for how the unpruned denoise steps read the prefix cache (a graph engine's unpruned rows changed)
        read_as = previous.get("unpruned_prefix_cache", PREFIX_CACHE_BEFORE_IT_WAS_RECORDED)
        prefix_cache = {e: v if e in running else read_as.get(e, v) for e, v in prefix_cache.items()}
        changed = sorted(e for e in running if read_as.get(e) != prefix_cache[e] and e not in stale)
        if changed:
            print(f"resume: rerunning the {', '.join(changed)} rows (unpruned prefix cache read as {read_as}, "
                  f"now {prefix_cache})", flush=True)
        stale = sorted({*stale, *changed})
        rows = [r for r in rows if r["engine"].partition(":")[0] not in stale]
        redo = {_row_key(m) for m in args.redo.split(",") if m}
        measured = (set(args.shapes.split(",")), set(args.batches.split(",")))
        rows = [r for r in rows if not (r["engine"] in engines and r["shape"] in measured[0]
                                        and str(r["batch"]) in measured[1]
                                        and (r["method"], str(r["ratio"])) in redo)]
        # (files of session 28 keyed a group's unpruned actions "engine|shape|batch")
        reference = {k if k.count("|") == 4 else f"{k}|unpruned|-": v
                     for k, v in previous.get("reference_actions", {}).items()
                     if k.partition("|")[0].partition(":")[0] not in stale}
        checks = {k: v for k, v in previous.get("compile_checks", {}).items()
                  if k.partition("|")[0].partition(":")[0] not in stale}
    done = {(r["shape"], r["batch"], r["engine"], r["method"], str(r["ratio"])) for r in rows}
    dtype = "bfloat16" if device.type == "cuda" else "float32"
    launch_config = current_config(device).as_dict() if device.type == "cuda" else None
    if any(e.startswith("compile:") for e in engines):
        # every compile_s is a cold compile: with inductor's caches on, the rows after the first would reuse the
        # first row's compiled kernels (vision tower, expert) and the pruned / unpruned ratio would favour
        # whichever row comes later. With --compile-cache each row's worker has a cache of its own, which only
        # that row's earlier attempts can have filled
        from torch._inductor import config as inductor_config

        caches_were_disabled = inductor_config.force_disable_caches
        own_cache = args.compile_cache is not None and args.worker is not None
        if own_cache:  # (the row's own dir, from e2e_workers.cache_env; before the throwaway compile adds to it)
            from e2e_workers import cache_files

            args.cache_files_before = cache_files(Path(os.environ["TORCHINDUCTOR_CACHE_DIR"]))
        inductor_config.force_disable_caches = not own_cache
        # and none of them pays the process's one-time compile costs (inductor's imports, its worker pool, the
        # first C++ / Triton toolchain run): a throwaway compile takes them before the first row
        torch.compile(lambda x: torch.sin(x) + 1)(torch.ones(8, device=device))
        _synchronize(device)
    if args.worker is not None:
        return _worker(args, device, dtype)
    if args.parallel_compiles > 1:  # a time limit's SIGTERM unwinds, so the workers are killed with this process
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))

    def save() -> None:
        meta = {"title": "pi0.5 whole action call per stage (ms): engines x pruning methods, "
                         f"{args.steps} denoise steps, random weights, {dtype}", **header, "card": card,
                "float32_matmul_precision": precision, "unpruned_prefix_cache": prefix_cache,
                "launch_config": launch_config, **({"notes": notes} if notes else {}), "columns": COLUMNS,
                "rows": [[r.get(c) for c in COLUMNS] for r in rows], "reference_actions": reference,
                "compile_checks": checks}
        path.write_text(json.dumps(meta, indent=1))

    # The eager and graph engines run on one build of the model (the graph engine captures and then gives the
    # model back as built); each compile mode needs its own build (lerobot compiles in the constructor). A build
    # whose groups are all in the file is skipped.
    plain = [e for e in engines if not e.startswith("compile:")]
    builds = ([(plain, None)] if plain else []) + [([e], e.partition(":")[2]) for e in engines if e not in plain]
    batches = [int(b) for b in args.batches.split(",")]
    methods = args.methods.split(",")
    for shape in args.shapes.split(","):
        for build_engines, compile_mode in builds:
            groups = {(engine, batch): [(shape, batch, engine, *_row_key(m)) for m in methods]
                      for batch in batches for engine in build_engines}
            if all(key in done for group in groups.values() for key in group):
                continue
            in_workers = compile_mode is not None and _in_workers(args)  # each worker builds its own
            policy = None
            if not in_workers:
                print(f"\n== {'/'.join(build_engines)} {shape}: building pi0.5 ({args.size}, {dtype})", flush=True)
                t0 = time.perf_counter()
                if compile_mode:
                    torch._dynamo.reset()
                policy = _build(args, shape, dtype, device, compile_mode)
                print(f"   built in {time.perf_counter() - t0:.1f}s", flush=True)
            for batch in batches:
                inputs, new_inputs = (None, None) if in_workers else _inputs(policy, shape, batch, compile_mode)
                for engine in build_engines:
                    if all(key in done for key in groups[engine, batch]):
                        continue
                    if device.type == "cuda":  # (the CPU smoke test leaves its process's settings alone)
                        torch.set_float32_matmul_precision(precision[engine.partition(":")[0]])
                    _run_group(policy, inputs, shape, batch, engine, methods, rows, reference, checks, save, device,
                               args, new_inputs)
            del policy
            torch.cuda.empty_cache() if device.type == "cuda" else None
    save()
    print(f"\nwrote {path}")
    if any(e.startswith("compile:") for e in engines):  # (tests call main in their own process)
        inductor_config.force_disable_caches = caches_were_disabled
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
