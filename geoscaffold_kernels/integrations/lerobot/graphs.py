"""The whole ``sample_actions`` of a pi0.5 / pi0 model in one CUDA graph, without ``torch.compile``.

    from geoscaffold_kernels.integrations.lerobot import capture_sample_actions, enable_pruning
    pruning = enable_pruning(policy, ratio=0.8)          # optional, before or after
    graphs = capture_sample_actions(policy)              # shadows model.sample_actions on the instance
    actions = policy.select_action(batch)                # 1st call per shape: eager warm-up + capture
    actions = policy.select_action(batch)                # later calls with the same shapes: one replay
    graphs.disable()                                     # or: with capture_sample_actions(policy): ...

Image encode, the prefill (pruned or not) and every denoise step are captured together, once per *shape
key*: the shapes, dtypes and devices of every tensor argument, the Python arguments (``num_steps``,
whether ``noise`` is given), and the pruning state (which handle, its config, its drop plan). Any other
call runs eagerly: CPU tensors, RTC guidance (``inference_delay`` / ``prev_chunk_left_over``: its
autograd cannot be captured), a key whose capture failed (``graphs.failures`` says why).

Noise: with ``noise`` given it is copied into the graph's input like every other tensor; with
``noise=None`` lerobot's own ``torch.normal`` is part of the graph and CUDA graphs advance the generator's
Philox offset on every replay, so each replay draws fresh noise from the default CUDA generator (seeded as
usual by ``torch.manual_seed``), never the previous call's.

``drop_padding`` composes: with a pinned plan the graph is captured for it and each call checks that the batch
fits it (``check_plan=True``; a batch that does not fit runs eagerly and so raises like any eager call). On a
GPU the check runs beside the replay (:mod:`.plan_check`): once the replay is launched, its few small kernels
compute the fit flag from the static inputs on a side stream, and the host waits for those alone, so nothing
is launched before the replay (each small op launched there kept an idle GPU waiting: the whole pinned-plan
call measured 0.4-0.9 ms longer than the same call without the check, session 50, H200) and the call returns
while the replay runs, as one without a pinned plan does; a replay that turns out to have run on a misfit
batch is discarded. Without a pinned plan each call reads
its plan (the host read that eager ``drop_padding`` does anyway) and replays the graph captured for that plan.

Weights: a graph reads its weights where they were when it was captured. After each replay is launched, the host
checks (while the GPU runs it) that no parameter or buffer of the model was replaced or moved since
(``policy.to(...)`` moves their data; an assignment replaces them); if one was, that replay is discarded and the
call captures again. Until then the graph keeps the captured storages alive, so the discarded replay read the
old values, never freed memory. Values written in place (``load_state_dict``) need no new capture, except under
``precompute_time_conditioning``, whose recorded values the same check catches.

Why capture is a few seconds, not minutes: nothing is compiled. The eager call is run once (warm-up, on the
capture stream) and then recorded. lerobot builds a few small constants with ``torch.tensor(...,
device=cuda)`` (the denoise time steps, attention-mask patterns), host-to-device copies that a capture cannot
contain; the warm-up records each one and the capture reuses those device tensors (:class:`_HostConstants`,
which checks that the values are the same).

``compile_blocks=True`` records inductor-compiled SigLIP layers, Gemma MLPs and RMSNorms instead of their eager
kernels (:mod:`.blocks`; compiled in the first capture's warm-up, and only switched on while recording), for the
fusion a graph of eager kernels lacks; replays then equal the compiled warm-up rather than the eager call.

Replayed actions equal the eager call on the same inputs and noise: the graph replays the eager call's own
kernels (bit-identical in all 32 graph rows of ``benchmarks/results/e2e_h200.json``, H200; the GPU tests
allow ``1e-5`` for kernels whose algorithm choice could change between processes). One difference, lossless:
an unpruned graph's denoise steps read the prefix cache in place instead of lerobot's per-step copy of it
(``prefix_in_place=True``, :mod:`.prefix_in_place`), as pruned calls always do; the expert then runs the same
layers on the same keys and values (bit for bit against lerobot's step on the CPU; the 32 rows above were
recorded before this, session 42). ``encode_images_together=True`` records the camera slots' image encodes as
one batched vision-tower pass (:mod:`.images_together`): the same per-image computation in a larger GEMM, so
equal to float32 rounding rather than bit for bit. ``precompute_time_conditioning=True`` (the default) records
pi0.5's step-constant time conditioning once, in the warm-up, and the graph reads it instead of computing it
(:mod:`.time_conditioning`): the same values bit for bit, 390 fewer GEMMs in a 10-step call
(37 adaptive norms and the time MLP's 2 Linears, per step).
``merge_projections=True`` records the action expert's projections that share an input as one GEMM each
(:mod:`.merged_projections`; equal to rounding). ``fuse_attention=True`` records the action expert's attention as
one fused Triton kernel that reads the prefix cache and the suffix where they lie (:mod:`.fused_attention`; equal
to bfloat16 rounding).
"""

from __future__ import annotations

import contextlib
import time
import warnings
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Self

import torch
from torch import Tensor
from torch.utils._python_dispatch import TorchDispatchMode

from .blocks import BLOCK_MODES, CompiledBlocks
from .fused_attention import FusedExpertAttention
from .images_together import images_encoded_together
from .merged_projections import SCOPES as MERGE_SCOPES
from .merged_projections import MergedProjections
from .padding import DropPlan, plan_for_batch
from .plan_check import PlanCheck
from .prefix_concat import prefix_concatenated_in_one_kernel
from .prefix_in_place import prefix_read_in_place
from .seam import pruning_handle, resolve_model
from .segments import SegmentedGraph, StageSplitter, stage_boundaries
from .suffix_in_place import suffix_written_in_place
from .time_conditioning import TimeConditioningTable

_MISFIT = "the batch does not fit the pinned drop_padding plan"
_MISSING = object()
_RTC_ARGUMENTS = ("inference_delay", "prev_chunk_left_over", "execution_horizon")


class _HostConstants(TorchDispatchMode):
    """Records host-to-device copies during the warm-up and serves the recorded device tensors during the
    capture, in the same order and only for the same values (else it raises: the call is not capturable)."""

    def __init__(self) -> None:
        super().__init__()
        self.constants: list[tuple[Tensor, Tensor]] = []
        self.serving = False
        self._next = 0
        self._lift_cpu_only: list[bool] = []

    def serve(self) -> Self:
        self.serving, self._next = True, 0
        return self

    # Dynamo runs every compiled frame eagerly while a dispatch mode that does not say this is active, so
    # ``compile_blocks=True`` would record eager kernels. With it, dynamo compiles with this mode off and runs
    # the compiled code under it; the blocks it compiles make no host-to-device copies, so nothing is missed.
    @classmethod
    def ignore_compile_internals(cls) -> bool:
        return True

    # ``torch.tensor(data, device=cuda)`` makes its host-to-device copy with the Python dispatch key excluded,
    # so no mode sees it, unless "only lift CPU tensors" is on (as FakeTensorMode does): then the tensor is
    # built on the host and moved by a ``_to_copy`` that this mode can record and serve.
    def __enter__(self) -> Self:
        self._lift_cpu_only.append(torch._C._only_lift_cpu_tensors())
        torch._C._set_only_lift_cpu_tensors(True)
        return super().__enter__()

    def __exit__(self, *exc: object) -> None:
        super().__exit__(*exc)
        torch._C._set_only_lift_cpu_tensors(self._lift_cpu_only.pop())

    def __torch_dispatch__(self, func: Any, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        kwargs = kwargs or {}
        if func is torch.ops.aten._to_copy.default and _host_to_device(args[0], kwargs.get("device")):
            if not self.serving:
                out = func(*args, **kwargs)
                self.constants.append((args[0].clone(), out))
                return out
            if self._next >= len(self.constants):
                raise RuntimeError("a host-to-device copy during capture that the warm-up did not make")
            source, out = self.constants[self._next]
            self._next += 1
            if source.shape != args[0].shape or source.dtype != args[0].dtype or not _same_values(source, args[0]):
                raise RuntimeError("a host-to-device copy during capture differs from the warm-up's: "
                                   "the call depends on host data, so it cannot be replayed")
            return out
        return func(*args, **kwargs)


def record_graph(fn: Callable[[], Any], device: torch.device | str, *, pool: Any = None,
                 time_table: TimeConditioningTable | None = None, split_stages_of: Any = None
                 ) -> tuple[torch.cuda.CUDAGraph | SegmentedGraph, Any, Any, _HostConstants]:
    """Warm ``fn()`` up once on a side stream, then capture it in one CUDA graph.

    The warm-up creates every lazily made table and workspace outside the graph and records the call's
    host-to-device constants, which the capture then reuses (:class:`_HostConstants`); with ``time_table`` a call
    before it records the step-constant time conditioning (compiled code off), which the warm-up and the capture
    then read instead of computing it (:mod:`.time_conditioning`). With ``split_stages_of`` (a pi0.5 / pi0 model whose ``sample_actions`` ``fn``
    runs) the capture is split where the call's stages meet into a :class:`~.segments.SegmentedGraph` of three
    graphs in one pool. Returns ``(graph, output of the captured call (static), output of the warm-up, the
    constants to keep alive)``.
    """
    constants = _HostConstants()
    serving = time_table.serving() if time_table is not None else contextlib.nullcontext()
    stream = torch.cuda.Stream(device=device)
    stream.wait_stream(torch.cuda.current_stream(device))
    with torch.cuda.stream(stream):
        if time_table is not None:
            # recorded in a call of its own with compiled code off; the warm-up below serves it, so dynamo traces
            # the served norms there, never inside the capture (time_conditioning.py)
            time_table.record_eagerly(fn)
        with constants, time_table.serving() if time_table is not None else contextlib.nullcontext():
            warm = fn()
        if split_stages_of is None:
            graph: torch.cuda.CUDAGraph | SegmentedGraph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(graph, pool=pool, stream=stream), constants.serve(), serving:
                output = fn()
        else:
            # what torch.cuda.graph does around a capture, with the capture ended and begun again at each split
            torch.cuda.synchronize(device)
            torch.cuda.empty_cache()
            splitter = StageSplitter(pool if pool is not None else torch.cuda.graph_pool_handle())
            splitter.begin()
            try:
                with constants.serve(), serving, stage_boundaries(split_stages_of, splitter.split):
                    output = fn()
            finally:
                splitter.end()
            graph = SegmentedGraph(splitter.graphs)
    torch.cuda.current_stream(device).wait_stream(stream)
    return graph, output, warm, constants


def _same_values(recorded: Tensor, now: Tensor) -> bool:
    from torch._subclasses.fake_tensor import is_fake

    # Fake tensors (the CPU test of a capture, tests/test_whole_call_graph.py) hold no values to compare.
    return is_fake(recorded) or is_fake(now) or torch.equal(recorded, now)


def _host_to_device(source: Any, device: Any) -> bool:
    return (isinstance(source, Tensor) and source.device.type == "cpu" and device is not None
            and torch.device(device).type != "cpu")


class _CapturedWeights:
    """Every parameter and buffer of a model as a capture found them, and their storages kept alive.

    A graph bakes in the addresses of the weights it read. ``policy.to(...)`` swaps a parameter's data (same
    object, new storage) and an assignment replaces the object; a replay after either would read the old
    address. Keeping the old storages alive makes such a replay harmless (it reads the old values, never freed
    memory), and :meth:`moved` tells the caller to discard it and capture again. Host-side, no device sync:
    the whole-call graph runs it after the replay is launched, while the GPU works."""

    def __init__(self, model: torch.nn.Module) -> None:
        self._entries = [(tensors, name, tensor, tensor.data_ptr())
                         for module in model.modules()
                         for tensors in (module._parameters, module._buffers)
                         for name, tensor in tensors.items() if tensor is not None]
        self._storages = [tensor.detach() for _, _, tensor, _ in self._entries]  # alive while the graph is

    def moved(self) -> bool:
        """Whether a parameter or buffer was replaced or its data moved since the capture."""
        # (the modules' own dicts, not getattr: nn.Module's attribute lookup would be most of this loop's time)
        return any(tensors.get(name) is not tensor or tensor.data_ptr() != address
                   for tensors, name, tensor, address in self._entries)

    def __len__(self) -> int:
        return len(self._entries)


@dataclass
class _Captured:
    """One shape key's graph: its static inputs (copied into before each replay) and static output."""

    graph: Any
    inputs: list[Tensor]
    output: Tensor
    constants: _HostConstants
    seconds: float
    replays: int = 0
    time_table: TimeConditioningTable | None = None  # what the graph reads instead of computing (None: nothing)
    plan_check: PlanCheck | None = None  # whether each batch fits the pinned plan, beside the replay (None: unchecked)
    weights: _CapturedWeights | None = None  # the model's weights as captured (None: not checked)


@dataclass
class GraphStats:
    """What the whole-call graph did so far."""

    captures: list[tuple[str, float]] = field(default_factory=list)  # (key summary, seconds to capture)
    replays: int = 0
    eager_calls: int = 0
    recaptures: int = 0  # captures made again because weights the graph had precomputed from changed
    last: str = ""  # "capture", "replay" or "eager: <why>"


def _flatten(value: Any, tensors: list[Tensor]) -> Any:
    """A hashable description of an argument; its tensors are appended to ``tensors``."""
    if isinstance(value, Tensor):
        tensors.append(value)
        return ("tensor", tuple(value.shape), value.dtype, value.device)
    if isinstance(value, (list, tuple)):
        return (type(value).__name__, tuple(_flatten(item, tensors) for item in value))
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"cannot key a whole-call graph on an argument of type {type(value).__name__}")


def _rebuild(value: Any, tensors: list[Tensor], position: list[int]) -> Any:
    """``value`` with its tensors replaced, in order, by ``tensors`` (the static inputs)."""
    if isinstance(value, Tensor):
        position[0] += 1
        return tensors[position[0] - 1]
    if isinstance(value, (list, tuple)):
        return type(value)(_rebuild(item, tensors, position) for item in value)
    return value


class WholeCallGraph:
    """``model.sample_actions`` replaced, on the instance, by CUDA-graph replays per shape key.

    Args:
        policy: a ``PI05Policy`` / ``PI0Policy`` or the inner model.
        max_graphs: graphs kept at once (least recently used first out; each holds its activations).
        check_plan: with a pinned ``drop_padding`` plan, check that each batch fits it (a batch that does not
            runs eagerly, which raises); on a GPU the flag is computed beside the replay once it is launched
            (:mod:`.plan_check`) and the call returns without waiting for the replay.
        compile_blocks: ``True`` (or a ``torch.compile`` mode, ``"default"`` or ``"max-autotune-no-cudagraphs"``,
            or a :class:`~.blocks.CompiledBlocks` of this model) records inductor-compiled SigLIP layers, Gemma MLPs and RMSNorms instead of their eager
            kernels (:mod:`.blocks`): the first capture per shape then compiles (tens of seconds cold;
            inductor's on-disk cache makes later processes faster), and replays no longer equal the eager call
            bit for bit (inductor's fused arithmetic: 5e-7 on the tiny float32 test model), they equal the
            compiled warm-up. Calls that run eagerly run the blocks uncompiled. ``True`` is ``"default"`` (the
            GEMMs stay cuBLAS's); ``"max-autotune-no-cudagraphs"`` also lets inductor time its Triton GEMM
            templates against cuBLAS per shape and record the fastest (a longer first capture).
        compile_layers: with ``compile_blocks``, also compile every Gemma decoder layer whole but for its
            attention (``CompiledBlocks(..., layers=True)``, :mod:`.blocks`): inductor fuses each gated residual
            into the norm after it, which the blocks apart cannot. Off by default: not yet timed on a GPU.
        prefix_in_place: unpruned graphs record denoise steps that read the prefix cache in place instead of
            lerobot's per-step copy of it (:mod:`.prefix_in_place`: the same keys and values bit for bit, the
            copy pruned graphs always skip). False records lerobot's step as shipped, copy included.
        encode_images_together: record one vision-tower pass over every camera slot the call encodes (those of
            a pinned ``drop_padding`` plan) instead of lerobot's pass per slot (:mod:`.images_together`). The
            tower treats each image on its own, but a larger batch may get another GEMM kernel, so replays
            equal the eager call only to float32 rounding of the image features; off by default for that
            (on an H200 it made the 3-slot B = 1 call 1.18x faster, README "The whole action call").
        precompute_time_conditioning: the graph reads pi0.5's time conditioning (the adaptive norms'
            modulation and the time MLP, functions of the denoise step alone) as recorded in the warm-up instead
            of computing it in every replay (:mod:`.time_conditioning`): bit for bit the same values, no kernel
            for them. Once each replay is launched, the host checks (while the GPU runs it) that those Linears'
            weights did not change since the capture; if they did, that replay is discarded and the call
            captures again. No effect on pi0. False records them like every other kernel.
        merge_projections: record the action expert's ``q`` / ``k`` / ``v`` and ``gate`` / ``up`` projections as
            one GEMM each (:mod:`.merged_projections`: their weights stacked at the first capture, the Linears'
            parameters made views of the stack, so no memory is held twice; stacked again when a capture finds
            them replaced, e.g. by ``policy.to(device)``; ``disable()`` separates them again). Fewer, wider
            GEMMs in the launch-bound denoise loop; equal to the eager call only to rounding (another GEMM kernel
            may sum in another order), so off by default. ``True`` is ``"expert"``; ``"all"`` merges the prefill
            language model's groups too (its weight-bound GEMMs at a pruned prefix's 150-350 rows).
        fuse_attention: record the action expert's attention as one fused kernel over the prefix cache and the
            suffix, read where they lie (:mod:`.fused_attention`: no concatenation of the prefix per layer and
            step, one or two launches instead of 6-7). Equal to the eager call to bfloat16 rounding (another order
            of the softmax sums; the weights are not rounded before the value product). Experimental: slower than
            the compiled eager attention on an H200 so far (README, session 48), so off by default.
        suffix_in_place: record denoise steps that build each expert layer's ``[prefix, suffix]`` keys and
            values once per call and write later steps' suffix into them (:mod:`.suffix_in_place`: bit for bit
            the concatenation, which copies the whole prefix per layer and step), wherever our prefix reader runs
            (pruned calls; unpruned ones with ``prefix_in_place``). Opt-in: no gain measured at B = 1 on an
            H200 (session 51).
        split_stages: capture each call as three graphs split where its stages meet (image encode; prefill;
            denoise loop), replayed in order from one memory pool (:mod:`.segments`): the same kernels on the
            same memory, bit for bit the one graph's actions, launched in three pieces so the GPU starts on the
            encode while the host launches the rest. Opt-in until timed in a whole call (the stages replayed as
            separate graphs took 0.3-1.0 ms less than the one graph on session 51's H200s).
        concat_prefix_in_one_kernel: record ``embed_prefix`` with the language embeddings handed over in the
            image features' float32 (:mod:`.prefix_concat`), so its ``torch.cat`` is one kernel instead of a
            fallback of one copy per input (at B = 1 two or three device-to-device memcpy nodes, which the
            driver may run on a copy engine between kernels). Bit for bit the same prefix. Opt-in until timed.

    Attributes:
        stats: a :class:`GraphStats`.
        failures: per shape key, why its capture failed (that key then runs eagerly).
    """

    def __init__(self, policy: Any, *, max_graphs: int = 4, check_plan: bool = True,
                 compile_blocks: bool | str | CompiledBlocks = False, prefix_in_place: bool = True,
                 encode_images_together: bool = False, precompute_time_conditioning: bool = True,
                 merge_projections: bool | str = False, fuse_attention: bool = False,
                 suffix_in_place: bool = False, split_stages: bool = False,
                 concat_prefix_in_one_kernel: bool = False, compile_layers: bool = False) -> None:
        if isinstance(max_graphs, bool) or not isinstance(max_graphs, int) or max_graphs < 1:
            raise ValueError(f"max_graphs must be a positive int, got {max_graphs!r}")
        if not isinstance(compile_blocks, (bool, str, CompiledBlocks)):
            raise TypeError("compile_blocks must be a bool, a torch.compile mode or a CompiledBlocks, got "
                            f"{type(compile_blocks).__name__}")
        if isinstance(compile_blocks, str) and compile_blocks not in BLOCK_MODES:
            raise ValueError(f"compile_blocks must be one of the modes {BLOCK_MODES} (or a bool), got {compile_blocks!r}")
        if not isinstance(compile_layers, bool):
            raise TypeError(f"compile_layers must be a bool, got {type(compile_layers).__name__}")
        if compile_layers and (compile_blocks is False or isinstance(compile_blocks, CompiledBlocks)):
            raise ValueError("compile_layers=True needs compile_blocks=True or a mode (a CompiledBlocks you pass "
                             "decides for itself: CompiledBlocks(policy, layers=True))")
        if not isinstance(prefix_in_place, bool):
            raise TypeError(f"prefix_in_place must be a bool, got {type(prefix_in_place).__name__}")
        if not isinstance(suffix_in_place, bool):
            raise TypeError(f"suffix_in_place must be a bool, got {type(suffix_in_place).__name__}")
        if not isinstance(split_stages, bool):
            raise TypeError(f"split_stages must be a bool, got {type(split_stages).__name__}")
        if not isinstance(concat_prefix_in_one_kernel, bool):
            raise TypeError("concat_prefix_in_one_kernel must be a bool, got "
                            f"{type(concat_prefix_in_one_kernel).__name__}")
        if not isinstance(encode_images_together, bool):
            raise TypeError(f"encode_images_together must be a bool, got {type(encode_images_together).__name__}")
        if not isinstance(merge_projections, (bool, str)):
            raise TypeError(f"merge_projections must be a bool or one of {MERGE_SCOPES}, got "
                            f"{type(merge_projections).__name__}")
        if isinstance(merge_projections, str) and merge_projections not in MERGE_SCOPES:
            raise ValueError(f"merge_projections must be one of {MERGE_SCOPES} (or a bool), got {merge_projections!r}")
        if not isinstance(fuse_attention, bool):
            raise TypeError(f"fuse_attention must be a bool, got {type(fuse_attention).__name__}")
        if not isinstance(precompute_time_conditioning, bool):
            raise TypeError("precompute_time_conditioning must be a bool, got "
                            f"{type(precompute_time_conditioning).__name__}")
        self.model = model = resolve_model(policy)
        if isinstance(compile_blocks, CompiledBlocks) and not compile_blocks.belongs_to(model):
            raise ValueError("compile_blocks is a CompiledBlocks of another model")
        if "sample_actions" in model.__dict__ and isinstance(model.__dict__["sample_actions"], WholeCallGraph):
            raise RuntimeError("sample_actions is already captured by another WholeCallGraph; disable() it first")
        self.max_graphs = max_graphs
        self.check_plan = check_plan
        self.prefix_in_place = prefix_in_place
        self.suffix_in_place = suffix_in_place
        self.split_stages = split_stages
        self.concat_prefix_in_one_kernel = concat_prefix_in_one_kernel
        self.encode_images_together = encode_images_together
        self.precompute_time_conditioning = precompute_time_conditioning
        self.blocks = (compile_blocks if isinstance(compile_blocks, CompiledBlocks)
                       else CompiledBlocks(model, mode=compile_blocks, layers=compile_layers)
                       if isinstance(compile_blocks, str)
                       else CompiledBlocks(model, layers=compile_layers) if compile_blocks else None)
        self.stats = GraphStats()
        self.failures: dict[Any, str] = {}
        self._graphs: OrderedDict[Any, _Captured] = OrderedDict()
        self._pool: Any = None
        self._hinted = False
        # The uncompiled method, also under lerobot's compile_model=True (whose torch.compile'd attribute is
        # shadowed, and restored by disable()).
        self._eager: Callable[..., Tensor] = type(model).sample_actions.__get__(model)
        # the scope MergedProjections stacks ("expert" / "all"), or False; True is "expert"
        self.merge_projections: str | bool = "expert" if merge_projections is True else merge_projections
        self.fuse_attention = fuse_attention
        self.attention = FusedExpertAttention(model) if fuse_attention else None
        # stacked at the first capture, from the parameters the model holds then (lerobot moves a policy to its
        # device after building it; stacks made before would be left behind on the host)
        self.projections: MergedProjections | None = None
        self._previous = model.__dict__.get("sample_actions", _MISSING)
        model.sample_actions = self

    @property
    def enabled(self) -> bool:
        return self.model.__dict__.get("sample_actions") is self

    def disable(self) -> None:
        """Restore ``model.sample_actions`` (lerobot's compiled one, if it had one) and free every graph.
        A no-op once disabled; raises if something replaced ``sample_actions`` after us."""
        if self._previous is None:
            return
        current = self.model.__dict__.get("sample_actions", _MISSING)
        if current is not self:
            raise RuntimeError("cannot disable the whole-call graph: model.sample_actions was replaced after it")
        if self._previous is _MISSING:
            del self.model.__dict__["sample_actions"]
        else:
            self.model.sample_actions = self._previous
        self._previous = None
        self._graphs.clear()
        self._pool = None
        if self.projections is not None:
            self.projections.undo()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.disable()

    # -- calls ----------------------------------------------------------------------------------------
    def __call__(self, *args: Any, **kwargs: Any) -> Tensor:
        why = self._eager_reason(args, kwargs)
        check = None
        if why is None:
            tensors: list[Tensor] = []
            try:
                pruning_key, check = self._pruning_key(args, kwargs)
                key = (_flatten(args, tensors), _flatten(sorted(kwargs.items()), tensors), _arithmetic_key(),
                       *pruning_key)
            except TypeError as error:
                why = str(error)
        if why is not None:
            return self._run_eagerly(why, args, kwargs)
        captured = self._graphs.get(key)
        if check is not None and (captured is None or key in self.failures or captured.plan_check is None):
            # no graph whose replay checks the batch beside it (a capture comes, or not on a GPU): read now
            if not self._fits_now(check):
                return self._run_eagerly(_MISFIT, args, kwargs)
            check = None  # checked: nothing left to read after a replay
        if key in self.failures:
            return self._run_eagerly(f"capture failed earlier: {self.failures[key]}", args, kwargs)
        if captured is None:
            return self._capture(key, args, kwargs, tensors)
        self._graphs.move_to_end(key)
        # one dispatch for every input: at B = 1 the GPU idles until the launch, and a copy_ per tensor cost the
        # GPU hosts ~10 us of Python and dispatch each
        torch._foreach_copy_(captured.inputs, tensors)
        plan_check = captured.plan_check if check is not None else None
        if plan_check is not None:
            plan_check.inputs_copied()
        captured.graph.replay()
        if plan_check is not None:
            plan_check.launch()  # beside the replay, reading the static inputs
        output = captured.output.clone()  # the static output is overwritten by the next replay
        # The host-side checks run while the GPU runs the replay, not before it: at B = 1 the GPU idles until the
        # launch, and on the GPU hosts these Python loops over every stacked or precomputed weight took 0.2-0.7
        # ms (session 51). A stale replay only read memory this object keeps alive (the weights as captured, the
        # stacks, the recorded time conditioning) and wrote into its own pool: its output is discarded and the
        # call captures again.
        stale_table = captured.time_table is not None and captured.time_table.stale()
        moved = captured.weights is not None and captured.weights.moved()
        stale_stack = self.projections is not None and not self.projections.intact()
        if stale_table or moved or stale_stack:
            if plan_check is not None:
                plan_check.wait()  # done reading the static inputs the new capture may free
            return self._capture_again(key, args, kwargs, tensors, check, every_graph=moved or stale_stack)
        if plan_check is not None and not plan_check.fits():  # waits for the check's kernels, not the replay's
            # the replay ran on a batch its plan drops live tokens of: discarded, and the eager call refuses it
            return self._run_eagerly(_MISFIT, args, kwargs)
        captured.replays += 1
        self.stats.replays += 1
        self.stats.last = "replay"
        return output

    @staticmethod
    def _fits_now(check: tuple[DropPlan, Any, Tensor]) -> bool:
        plan, img_masks, text_masks = check
        return bool(plan.fits(img_masks, text_masks))

    def _capture_again(self, key: Any, args: tuple, kwargs: dict, tensors: list[Tensor],
                       check: tuple[DropPlan, Any, Tensor] | None, every_graph: bool) -> Tensor:
        """A replay found stale after its launch (weights changed under a precomputed table; or parameters
        replaced, moved or unstacked: every graph then reads old addresses): drop the graph(s), capture anew."""
        if _on_cuda(tensors):
            torch.cuda.current_stream(tensors[0].device).synchronize()  # the discarded replay is done with its pool
        if every_graph:
            self._graphs.clear()
        else:
            del self._graphs[key]
        self.stats.recaptures += 1
        if check is not None and not self._fits_now(check):
            return self._run_eagerly(_MISFIT, args, kwargs)
        return self._capture(key, args, kwargs, tensors)

    def _eager_reason(self, args: tuple, kwargs: dict) -> str | None:
        if any(kwargs.get(name) is not None for name in _RTC_ARGUMENTS):
            return "RTC guidance (autograd inside the denoise loop) is not capturable"
        first = next((a for a in (*args, *kwargs.values()) if isinstance(a, Tensor)), None)
        if first is None or not self._capturable(first):
            return "CUDA graphs need CUDA tensors"
        if torch.compiler.is_compiling() or (first.device.type == "cuda" and torch.cuda.is_current_stream_capturing()):
            return "called inside another capture / compile"
        return None

    def _pruning_key(self, args: tuple, kwargs: dict) -> tuple[tuple, tuple[DropPlan, Any, Tensor] | None]:
        """The pruning state a graph bakes in (handle, config, drop plan: read per batch if not pinned), and for
        a pinned plan with ``check_plan`` what its fit check needs: ``(plan, img_masks, text_masks)`` (nothing
        computed yet: a graph that checks the batch itself needs no op before its replay)."""
        handle = pruning_handle(self.model)
        if handle is None:
            return (None,), None
        plan = handle.pinned_drop_plan
        img_masks, text_masks = _masks_of(args, kwargs)
        check = None
        if handle.config.drop_padding and img_masks is not None and isinstance(text_masks, Tensor):
            if plan is None:  # the per-batch plan (the host read eager drop_padding does anyway)
                plan = plan_for_batch(img_masks, text_masks, handle.config.tokens_per_view)
            elif self.check_plan:
                check = (plan, img_masks, text_masks)
        return (id(handle), handle.config, plan), check

    def _checks_beside_replay(self, device: torch.device) -> bool:
        """Whether a pinned plan's replays are checked beside the replay, once it is launched (on a GPU;
        elsewhere the host checks before each call: there is no launch to spare)."""
        return device.type == "cuda"

    def _run_eagerly(self, why: str, args: tuple, kwargs: dict) -> Tensor:
        self.stats.eager_calls += 1
        self.stats.last = f"eager: {why}"
        return self._eager(*args, **kwargs)

    def _capture(self, key: Any, args: tuple, kwargs: dict, tensors: list[Tensor]) -> Tensor:
        started = time.perf_counter()
        if not self._hinted and _on_cuda(tensors):
            self._hinted = True
            hint = _full_fp32_hint(self.model)
            if hint is not None:
                warnings.warn(hint, UserWarning, stacklevel=3)
        inputs = [t.clone() for t in tensors]
        position = [0]
        static_args = _rebuild(args, inputs, position)
        static_kwargs = {k: _rebuild(v, inputs, position) for k, v in sorted(kwargs.items())}  # the key's order
        handle = pruning_handle(self.model)
        plan = key[-1] if handle is not None else None
        pinned_before = handle.pinned_drop_plan if handle is not None else None
        table = TimeConditioningTable(self.model) if self.precompute_time_conditioning else None
        table = table if table is not None and table.linears else None
        if self.merge_projections and (self.projections is None or not self.projections.intact()):
            # stack the parameters the model holds now
            self.projections = MergedProjections(self.model, scope=self.merge_projections)
        plan_check = None
        if (handle is not None and isinstance(plan, DropPlan) and plan == pinned_before and self.check_plan
                and self._checks_beside_replay(inputs[0].device)):
            img_masks, text_masks = _masks_of(static_args, static_kwargs)
            if img_masks is not None and isinstance(text_masks, Tensor):
                plan_check = PlanCheck(plan, img_masks, text_masks)
        try:
            if handle is not None and isinstance(plan, DropPlan):
                handle._pinned_plan = plan  # the graph bakes this plan in (restored below)
            try:
                graph, output, warm, constants = self._record_under_seams(handle, plan, static_args, static_kwargs,
                                                                          inputs[0].device, table)
            except Exception as error:  # one more try below, without the table (ours to leave out)
                if table is None:
                    raise
                # The time table is an optimisation on by default: a capture it breaks is tried once more with
                # the conditioning computed in the graph, as before it existed, rather than run eagerly.
                if inputs[0].device.type == "cuda":
                    torch.cuda.synchronize()
                warnings.warn(f"geoscaffold: capture with the precomputed time conditioning failed "
                              f"({type(error).__name__}: {error}); capturing again with it computed in the graph",
                              RuntimeWarning, stacklevel=3)
                table = None
                graph, output, warm, constants = self._record_under_seams(handle, plan, static_args, static_kwargs,
                                                                          inputs[0].device, None)
        except Exception as error:  # noqa: BLE001 - any capture failure falls back to eager for this key
            if inputs[0].device.type == "cuda":
                torch.cuda.synchronize()
            self.failures[key] = f"{type(error).__name__}: {error}"
            warnings.warn(f"geoscaffold: whole-call CUDA graph capture failed, running this shape eagerly: "
                          f"{self.failures[key]}", RuntimeWarning, stacklevel=3)
            return self._run_eagerly(f"capture failed: {self.failures[key]}", args, kwargs)
        finally:
            if handle is not None:
                handle._pinned_plan = pinned_before
        seconds = time.perf_counter() - started
        self._graphs[key] = _Captured(graph, inputs, output, constants, seconds, time_table=table,
                                      plan_check=plan_check, weights=_CapturedWeights(self.model))
        while len(self._graphs) > self.max_graphs:
            self._graphs.popitem(last=False)
        self.stats.captures.append((_summary(key), seconds))
        self.stats.last = "capture"
        return warm  # the warm-up ran on these very inputs: it is this call's answer

    def _record_under_seams(self, handle: Any, plan: Any, args: tuple, kwargs: dict, device: torch.device,
                            table: TimeConditioningTable | None) -> tuple[Any, Tensor, Tensor, Any]:
        """:meth:`_record` with every seam a capture records under entered (blocks, prefix in place, images
        together, merged projections, fused attention, suffix in place, prefix concatenation)."""
        # a pruned handle reads its prefix in place itself; an unpruned graph does so only while recording
        in_place = handle is None and self.prefix_in_place
        with (self.blocks.active() if self.blocks is not None else contextlib.nullcontext(),
              prefix_read_in_place(self.model) if in_place else contextlib.nullcontext(),
              images_encoded_together(self.model, encoded_views(handle, plan))
              if self.encode_images_together else contextlib.nullcontext(),
              self.projections.active() if self.projections is not None else contextlib.nullcontext(),
              self.attention.active() if self.attention is not None else contextlib.nullcontext(),
              suffix_written_in_place() if self.suffix_in_place else contextlib.nullcontext(),
              prefix_concatenated_in_one_kernel(self.model) if self.concat_prefix_in_one_kernel
              else contextlib.nullcontext()):
            return self._record(args, kwargs, device, table)

    def _record(self, args: tuple, kwargs: dict, device: torch.device, time_table: TimeConditioningTable | None
                ) -> tuple[Any, Tensor, Tensor, Any]:
        """Capture the eager call on the static inputs."""
        if self._pool is None:
            self._pool = torch.cuda.graph_pool_handle()
        return record_graph(lambda: self._eager(*args, **kwargs), device, pool=self._pool, time_table=time_table,
                            split_stages_of=self.model if self.split_stages else None)

    def _capturable(self, tensor: Tensor) -> bool:
        return tensor.device.type == "cuda"

    def __repr__(self) -> str:
        s = self.stats
        blocks = ", compiled blocks" if self.blocks is not None else ""
        return (f"WholeCallGraph({'enabled' if self.enabled else 'disabled'}, {len(self._graphs)} graphs, "
                f"{s.replays} replays, {s.eager_calls} eager calls{blocks})")


def _masks_of(args: tuple, kwargs: dict) -> tuple[Any, Any]:
    """``sample_actions``' ``img_masks`` and text masks (pi0.5 ``masks``, pi0 ``lang_masks``), positional or not."""
    img_masks = args[1] if len(args) > 1 else kwargs.get("img_masks")
    text_masks = args[3] if len(args) > 3 else kwargs.get("masks", kwargs.get("lang_masks"))
    return img_masks, text_masks


def encoded_views(handle: Any, plan: Any) -> tuple[int, ...] | None:
    """The camera slots a recorded call encodes: a ``drop_padding`` plan's ``views`` (the slots the pruning seam
    keeps), else None (every slot)."""
    if handle is not None and handle.config.drop_padding and isinstance(plan, DropPlan):
        return plan.views
    return None


def _arithmetic_key() -> tuple[str, str, str, bool]:
    """The process-wide math settings a capture bakes into its kernels (cuBLAS / cuDNN choose TF32 or not when
    recorded): a replay after one of them changes would no longer equal the eager call, so it is a new key.
    Read through torch's per-backend ``fp32_precision`` API: the legacy ``torch.get_float32_matmul_precision()``
    raises once a user has mixed the two APIs."""
    backends = torch.backends
    return (backends.fp32_precision, backends.cuda.matmul.fp32_precision, backends.cudnn.conv.fp32_precision,
            backends.cuda.matmul.allow_bf16_reduced_precision_reduction)


def _on_cuda(tensors: list[Tensor]) -> bool:
    return bool(tensors) and tensors[0].device.type == "cuda"


def _full_fp32_hint(model: torch.nn.Module) -> str | None:
    """The warning a capture gives once when a reduced-precision model keeps float32 matrices (lerobot keeps
    SigLIP's tower and projector in float32) and float32 matmuls run without TF32, torch's default; lerobot's
    ``compile_model=True`` sets ``torch.set_float32_matmul_precision('high')`` (TF32) process-wide. On an H200
    (pi0.5, B = 1, 3 camera slots) that full-FP32 encode is 44 of the graph-replayed call's 91 ms. ``None``
    when it does not apply (a model all in float32 asked for full float32)."""
    if not _full_fp32_matmuls():
        return None
    matrices = {p.dtype for p in model.parameters() if p.dim() >= 2}
    if torch.float32 not in matrices or not matrices & {torch.bfloat16, torch.float16}:
        return None
    return ("geoscaffold: this bfloat16/float16 model keeps float32 weights (lerobot keeps the vision tower in "
            "float32), and float32 matmuls run without TF32 (torch's default), so the whole-call graph replays "
            "full-FP32 matmuls there. lerobot's compile_model=True sets torch.set_float32_matmul_precision('high') "
            "(TF32) process-wide; set it too (before the first call) for the same arithmetic and a several times "
            "faster image encode.")


def _full_fp32_matmuls() -> bool:
    """Whether float32 matmuls run without TF32 (``'none'`` defers to the global setting, whose default is IEEE)."""
    precision = torch.backends.cuda.matmul.fp32_precision
    if precision == "none":
        precision = torch.backends.fp32_precision
    return precision != "tf32"


def _summary(key: Any) -> str:
    shapes: list[str] = []

    def walk(value: Any) -> None:
        if isinstance(value, tuple) and value and value[0] == "tensor":
            shapes.append("x".join(map(str, value[1])))
        elif isinstance(value, tuple):
            for item in value:
                walk(item)

    walk(key[:2])
    return " ".join(shapes)


def capture_sample_actions(policy: Any, *, max_graphs: int = 4, check_plan: bool = True,
                           compile_blocks: bool | str | CompiledBlocks = False, prefix_in_place: bool = True,
                           encode_images_together: bool = False, precompute_time_conditioning: bool = True,
                           merge_projections: bool | str = False, fuse_attention: bool = False,
                           suffix_in_place: bool = False, split_stages: bool = False,
                           concat_prefix_in_one_kernel: bool = False, compile_layers: bool = False) -> WholeCallGraph:
    """Replay the whole ``sample_actions`` (encode, prefill, every denoise step) from CUDA graphs, one per
    shape key; see the module docstring. Returns a :class:`WholeCallGraph` (``disable()`` / ``with``)."""
    return WholeCallGraph(policy, max_graphs=max_graphs, check_plan=check_plan, compile_blocks=compile_blocks,
                          prefix_in_place=prefix_in_place, encode_images_together=encode_images_together,
                          precompute_time_conditioning=precompute_time_conditioning,
                          merge_projections=merge_projections, fuse_attention=fuse_attention,
                          suffix_in_place=suffix_in_place, split_stages=split_stages,
                          concat_prefix_in_one_kernel=concat_prefix_in_one_kernel, compile_layers=compile_layers)
