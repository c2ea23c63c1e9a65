"""``capture_sample_actions(compile_blocks=...)`` on CPU: the whole-call graph records compiled SigLIP layers,
Gemma MLPs and RMSNorms, and only while it records.

The GPU's capture runs its warm-up and capture under the host-constant dispatch mode (``record_graph``); here a
subclass does the same on CPU tensors, keeps the call as its "graph" and replays it with the blocks active, so
what is tested is that dynamo's compiled blocks run under that mode (it skips compiled frames under ordinary
dispatch modes), compile once per shape, equal the eager call, and leave nothing switched on outside a capture.
The real capture and replay: ``tests/test_gpu_fast_path.py`` (run by ``benchmarks/gpu_session.sh fastpath``).
"""

from __future__ import annotations

import contextlib

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

pytest.importorskip("lerobot")

from lerobot_fixtures import NUM_STEPS, batch_for, tiny_policy

from geoscaffold_kernels.integrations.lerobot import WholeCallGraph, capture_sample_actions, enable_pruning
from geoscaffold_kernels.integrations.lerobot.blocks import (
    BLOCK_CLASSES,
    FUNCTION_SEAMS,
    CompiledBlocks,
    find_blocks,
)
from geoscaffold_kernels.integrations.lerobot.graphs import _HostConstants
from geoscaffold_kernels.integrations.lerobot.time_conditioning import TimeConditioningTable


class CountingBackend:
    """A ``torch.compile`` backend that runs dynamo's graph as is and counts compiles and runs."""

    def __init__(self) -> None:
        self.compiled = 0
        self.runs = 0

    def __call__(self, graph_module, example_inputs):
        self.compiled += 1

        def run(*args):
            self.runs += 1
            return graph_module(*args)

        return run


class _Kept:
    def __init__(self, replay):
        self.replay = replay


class ModeReplay(WholeCallGraph):
    """Capture = warm-up, then the call again under the serving mode, as ``record_graph`` does; replay = the
    call again with the blocks active (a GPU replay runs the recorded compiled kernels)."""

    def _capturable(self, tensor):
        return True

    def _record(self, args, kwargs, device, time_table):
        self.active_while_recording = [block._compiled_call_impl is not None for block in self.blocks.blocks]
        constants = _HostConstants()
        if time_table is not None:
            time_table.record_eagerly(lambda: self._eager(*args, **kwargs))
        with constants, _serving(time_table):
            warm = self._eager(*args, **kwargs)
        with constants.serve(), _serving(time_table):
            output = self._eager(*args, **kwargs)

        def replay():  # what the capture recorded: compiled blocks, served time table, merged projections
            merged = self.projections.active() if self.projections is not None else contextlib.nullcontext()
            with self.blocks.active(), _serving(time_table), merged:
                output.copy_(self._eager(*args, **kwargs))

        return _Kept(replay), output, warm, constants


def _serving(time_table):
    return time_table.serving() if time_table is not None else contextlib.nullcontext()


def _inputs(policy, seed, **kwargs):
    return batch_for(policy, seed=seed, **kwargs)["model_inputs"]


@pytest.mark.parametrize("kind", ["pi05", "pi0"])
def test_the_capture_runs_compiled_blocks_and_nothing_stays_compiled_outside_it(kind):
    policy = tiny_policy(kind)
    model = policy.model
    counting = CountingBackend()
    blocks = CompiledBlocks(policy, backend=counting)
    assert {type(b).__name__ for b in blocks.blocks} >= {"SiglipEncoderLayer", "GemmaMLP"}
    assert len(blocks.blocks) == len(find_blocks(model)) and all(type(b).__name__ in BLOCK_CLASSES
                                                                 for b in blocks.blocks)
    limit = torch._dynamo.config.recompile_limit
    a, b = _inputs(policy, 1), _inputs(policy, 2)
    with ModeReplay(policy, compile_blocks=blocks) as graphs:
        first = model.sample_actions(**a, num_steps=NUM_STEPS)
        assert graphs.stats.last == "capture" and all(graphs.active_while_recording)
        assert counting.compiled >= 3 and counting.runs > 0  # under the host-constant mode, not skipped
        torch.testing.assert_close(first, graphs._eager(**a, num_steps=NUM_STEPS))
        compiled, runs = counting.compiled, counting.runs
        second = model.sample_actions(**b, num_steps=NUM_STEPS)
        assert graphs.stats.last == "replay"
        assert counting.compiled == compiled and counting.runs > runs  # a new observation: no recompile
        torch.testing.assert_close(second, graphs._eager(**b, num_steps=NUM_STEPS))
        runs = counting.runs
        model.sample_actions(**a, num_steps=NUM_STEPS, inference_delay=2)  # RTC: eager, blocks uncompiled
        assert graphs.stats.last.startswith("eager: RTC") and counting.runs == runs
    assert all(block._compiled_call_impl is None for block in blocks.blocks)
    assert torch._dynamo.config.recompile_limit == limit
    assert {name for _, name, _, _ in blocks.functions} == {name for _, name in FUNCTION_SEAMS}
    assert all(getattr(module, name) is original for module, name, original, _ in blocks.functions)


def test_the_functions_are_swapped_only_inside_active_and_a_later_patch_stays():
    from transformers.models.gemma import modeling_gemma

    policy = tiny_policy("pi05")
    counting = CountingBackend()
    blocks = CompiledBlocks(policy, backend=counting)
    attention = modeling_gemma.eager_attention_forward
    with blocks.active():
        assert modeling_gemma.eager_attention_forward is not attention
        with _HostConstants():
            policy.model.sample_actions(**_inputs(policy, 7), num_steps=NUM_STEPS)
    assert modeling_gemma.eager_attention_forward is attention
    with_functions = counting.compiled

    def users_attention(*args, **kwargs):
        users_attention.calls += 1
        return attention(*args, **kwargs)

    users_attention.calls = 0
    modeling_gemma.eager_attention_forward = users_attention
    try:
        with blocks.active():
            assert modeling_gemma.eager_attention_forward is users_attention
            with _HostConstants():
                policy.model.sample_actions(**_inputs(policy, 8), num_steps=NUM_STEPS)
        assert modeling_gemma.eager_attention_forward is users_attention and users_attention.calls > 0
    finally:
        modeling_gemma.eager_attention_forward = attention
    blocks_only = CountingBackend()
    inputs = _inputs(policy, 9)
    with CompiledBlocks(policy, backend=blocks_only, functions=False).active(), _HostConstants():
        policy.model.sample_actions(**inputs, num_steps=NUM_STEPS)
    assert 0 < blocks_only.compiled < with_functions  # the functions are graphs of their own (not per layer)


def test_under_a_users_dispatch_mode_the_blocks_stay_eager_and_compile_later():
    # dynamo skips compiled frames under a dispatch mode that does not ignore compile internals (as
    # _HostConstants declares it does) and marks their code skipped for good: nn.Module._call_impl would never
    # compile again in this process. active() must not switch the blocks on there.
    class UsersMode(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            return func(*args, **(kwargs or {}))

    policy = tiny_policy("pi05")
    counting = CountingBackend()
    blocks = CompiledBlocks(policy, backend=counting)
    inputs = _inputs(policy, 3)
    with UsersMode():
        switched_on = blocks.active()
        with pytest.warns(RuntimeWarning, match="uncompiled"):
            switched_on.__enter__()
        try:
            assert all(block._compiled_call_impl is None for block in blocks.blocks)
            policy.model.sample_actions(**inputs, num_steps=NUM_STEPS)
        finally:
            switched_on.__exit__(None, None, None)
    assert counting.runs == 0
    with blocks.active(), _HostConstants():
        policy.model.sample_actions(**inputs, num_steps=NUM_STEPS)
    assert counting.runs > 0  # still compiles: the code was not marked skipped


def test_pruned_captures_compile_their_own_lengths_and_equal_eager_pruned():
    policy = tiny_policy("pi05")
    model = policy.model
    counting = CountingBackend()
    inputs = _inputs(policy, 4)
    with ModeReplay(policy, compile_blocks=CompiledBlocks(policy, backend=counting)) as graphs:
        model.sample_actions(**inputs, num_steps=NUM_STEPS)
        unpruned = counting.compiled
        with enable_pruning(policy, ratio=0.8) as handle:
            pruned = model.sample_actions(**inputs, num_steps=NUM_STEPS)
            assert graphs.stats.last == "capture" and handle.last_lengths[-1] < handle.last_lengths[0]
            torch.testing.assert_close(pruned, graphs._eager(**inputs, num_steps=NUM_STEPS))
        assert counting.compiled > unpruned  # the shorter prefix after layer K: new shapes, new entries


def test_inductor_blocks_equal_eager_on_cpu():
    from torch._dynamo.utils import counters

    policy = tiny_policy("pi05")
    model = policy.model
    breaks = dict(counters["graph_break"])
    with ModeReplay(policy, compile_blocks=True) as graphs:
        assert graphs.blocks.mode == "default" and "compiled blocks" in repr(graphs)
        for seed in (5, 6):
            inputs = _inputs(policy, seed)
            got = model.sample_actions(**inputs, num_steps=NUM_STEPS)
            torch.testing.assert_close(got, graphs._eager(**inputs, num_steps=NUM_STEPS), atol=1e-5, rtol=1e-5)
        assert not graphs.failures, graphs.failures
        assert graphs.stats.replays == 1
    # the blocks compile whole, but for the one split the time conditioning asks for: the adaptive norms'
    # modulation is served outside the compiled code (precompute_time_conditioning=True, time_conditioning.py)
    added = {reason for reason, n in counters["graph_break"].items() if n > breaks.get(reason, 0)}
    assert all("torch.compiler.disable" in reason and "_routed_class" in reason for reason in added), added


class GraphsBackend(CountingBackend):
    """A counting backend that also keeps each compiled graph's call targets (names)."""

    def __init__(self) -> None:
        super().__init__()
        self.graphs: list[list[str]] = []

    def __call__(self, graph_module, example_inputs):
        self.graphs.append([getattr(node.target, "__name__", str(node.target))
                            for node in graph_module.graph.nodes if node.op in ("call_function", "call_method")])
        return super().__call__(graph_module, example_inputs)


@pytest.mark.parametrize("layers", [False, True])
def test_compiled_norms_read_their_modulation_by_step_in_one_graph(layers):
    """precompute_time_conditioning under compiled blocks (or layers): each adaptive norm's served modulation is a
    row read inside the norm's own graph (reduction and modulation together, which inductor fuses), not a split
    around a served call; the step index moves the rows, so a new observation replays equal to eager and nothing
    recompiles. Recorded in one eager call before the compiled blocks (time_conditioning.py says why)."""
    policy = tiny_policy("pi05")
    model = policy.model
    backend = GraphsBackend()
    blocks = CompiledBlocks(policy, backend=backend, layers=layers)
    a, b = _inputs(policy, 51), _inputs(policy, 52)
    with ModeReplay(policy, compile_blocks=blocks, prefix_in_place=not layers) as graphs:
        torch.testing.assert_close(model.sample_actions(**a, num_steps=NUM_STEPS), graphs._eager(**a, num_steps=NUM_STEPS))
        compiled = backend.compiled
        torch.testing.assert_close(model.sample_actions(**b, num_steps=NUM_STEPS), graphs._eager(**b, num_steps=NUM_STEPS))
        assert graphs.stats.last == "replay" and backend.compiled == compiled
        assert not graphs.failures, graphs.failures
        # a table of its own recorded around the compiled blocks (as bench_e2e's stage graphs do), then a pruned
        # capture: no recording ever compiles a split norm that a later capture would reuse
        table = TimeConditioningTable(model)
        with blocks.active():
            table.record_eagerly(lambda: graphs._eager(**a, num_steps=NUM_STEPS))
            with table.serving():
                graphs._eager(**a, num_steps=NUM_STEPS)
        with enable_pruning(policy, ratio=0.8):
            torch.testing.assert_close(model.sample_actions(**a, num_steps=NUM_STEPS),
                                       graphs._eager(**a, num_steps=NUM_STEPS))
            assert graphs.stats.last == "capture"
        assert not graphs.failures, graphs.failures
    served = [targets for targets in backend.graphs if "index_select" in targets]
    assert served and all("rsqrt" in targets for targets in served)  # read inside a norm's graph
    # no graph is the norm's second half alone (a modulation that arrived as an input after a split)
    assert not [targets for targets in backend.graphs if "chunk" in targets and "rsqrt" not in targets]


def test_compile_blocks_arguments_are_checked():
    policy = tiny_policy("pi05")
    with pytest.raises(TypeError, match="compile_blocks"):
        capture_sample_actions(policy, compile_blocks=1.0)
    with pytest.raises(ValueError, match="compile_blocks must be one of the modes"):
        capture_sample_actions(policy, compile_blocks="reduce-overhead")
    with pytest.raises(ValueError, match="another model"):
        capture_sample_actions(policy, compile_blocks=CompiledBlocks(tiny_policy("pi0"), backend="eager"))
    assert "sample_actions" not in policy.model.__dict__  # a refused capture leaves the model alone
    for mode in ("reduce-overhead", "max-autotune"):
        with pytest.raises(ValueError, match="not one that makes CUDA graphs"):
            CompiledBlocks(policy, mode=mode)
    with pytest.raises(TypeError, match="policy must be"):
        CompiledBlocks(torch.nn.Linear(2, 2))
    blocks = CompiledBlocks(policy, backend="eager")
    assert blocks.belongs_to(policy.model) and "GemmaMLP" in repr(blocks)
    # a mode string is CompiledBlocks(model, mode=...); True is the default mode
    for option, mode in ((True, "default"), ("max-autotune-no-cudagraphs", "max-autotune-no-cudagraphs")):
        graphs = capture_sample_actions(policy, compile_blocks=option)
        try:
            assert graphs.blocks.mode == mode and graphs.blocks.belongs_to(policy.model)
        finally:
            graphs.disable()


def test_merged_projections_compile_into_the_blocks_once():
    """merge_projections=True under compile_blocks: dynamo traces the routed gate / up into the MLP's one graph
    (no graph break of its own, one entry for every layer: no recompile per layer or per new observation)."""
    import copy

    from torch._dynamo.utils import counters

    policy = copy.deepcopy(tiny_policy("pi05"))
    model = policy.model
    counting = CountingBackend()
    breaks = dict(counters["graph_break"])
    with ModeReplay(policy, compile_blocks=CompiledBlocks(policy, backend=counting), merge_projections=True) as graphs:
        a, b = _inputs(policy, 31), _inputs(policy, 32)
        torch.testing.assert_close(model.sample_actions(**a, num_steps=NUM_STEPS),
                                   graphs._eager(**a, num_steps=NUM_STEPS), atol=1e-5, rtol=1e-5)
        compiled = counting.compiled
        got = model.sample_actions(**b, num_steps=NUM_STEPS)
        assert graphs.stats.last == "replay" and counting.compiled == compiled
        torch.testing.assert_close(got, graphs._eager(**b, num_steps=NUM_STEPS), atol=1e-5, rtol=1e-5)
    added = {reason for reason, n in counters["graph_break"].items() if n > breaks.get(reason, 0)}
    assert all("_routed_class" in reason for reason in added), added  # only the time table's split


@pytest.mark.parametrize("kind", ["pi05", "pi0"])
def test_compiled_layers_stop_at_their_attention_compile_once_and_equal_eager(kind):
    """compile_layers=True: every Gemma decoder layer of both towers is one compiled block whose graph stops at its
    attention (a disabled call, the cache's update eager), pruned or not, with no recompile for a new observation;
    outside the capture nothing of it stays switched on."""
    from torch._dynamo.utils import counters

    policy = tiny_policy(kind)
    model = policy.model
    counting = CountingBackend()
    blocks = CompiledBlocks(policy, backend=counting, layers=True)
    pwe = model.paligemma_with_expert
    towers = (pwe.paligemma.model.language_model.layers, pwe.gemma_expert.model.layers)
    assert blocks.layers == [layer for tower in towers for layer in tower] and "whole decoder layers" in repr(blocks)
    inside = []
    breaks = dict(counters["graph_break"])
    a, b = _inputs(policy, 41), _inputs(policy, 42)
    # prefix_in_place=False: ModeReplay's replay runs the eager call again without the seams a capture records
    # under, and the prefix-in-place seam calls the layers with other keyword arguments (a GPU replay runs no Python)
    with ModeReplay(policy, compile_blocks=blocks, prefix_in_place=False) as graphs:
        with blocks.active():
            inside = [(layer._compiled_call_impl is not None, "forward" in layer.self_attn.__dict__)
                      for layer in blocks.layers]
        torch.testing.assert_close(model.sample_actions(**a, num_steps=NUM_STEPS), graphs._eager(**a, num_steps=NUM_STEPS))
        compiled = counting.compiled
        torch.testing.assert_close(model.sample_actions(**b, num_steps=NUM_STEPS), graphs._eager(**b, num_steps=NUM_STEPS))
        assert graphs.stats.last == "replay" and counting.compiled == compiled  # no recompile
        with enable_pruning(policy, ratio=0.8):
            torch.testing.assert_close(model.sample_actions(**a, num_steps=NUM_STEPS),
                                       graphs._eager(**a, num_steps=NUM_STEPS))
    assert inside and all(compiled_impl and disabled for compiled_impl, disabled in inside)
    assert all(layer._compiled_call_impl is None and "forward" not in layer.self_attn.__dict__
               for layer in blocks.layers)
    added = {reason for reason, n in counters["graph_break"].items() if n > breaks.get(reason, 0)}
    assert any("GemmaAttention.forward" in reason for reason in added)  # the layers did compile, up to there
    assert all("torch.compiler.disable" in reason and ("GemmaAttention.forward" in reason or "_routed_class" in reason)
               for reason in added), added


def test_inductor_layers_equal_eager_on_cpu_and_keep_a_users_attention_patch():
    import copy

    policy = copy.deepcopy(tiny_policy("pi05"))
    model = policy.model
    attention = model.paligemma_with_expert.gemma_expert.model.layers[0].self_attn
    calls = []
    original = attention.forward

    def patched(*args, **kwargs):  # someone's own instance patch: runs inside the compiled layer, stays after
        calls.append(1)
        return original(*args, **kwargs)

    attention.forward = patched
    with ModeReplay(policy, compile_blocks=True, compile_layers=True) as graphs:
        assert graphs.blocks.layers and graphs.blocks.mode == "default"
        for seed in (43, 44):
            inputs = _inputs(policy, seed)
            got = model.sample_actions(**inputs, num_steps=NUM_STEPS)
            torch.testing.assert_close(got, graphs._eager(**inputs, num_steps=NUM_STEPS), atol=1e-5, rtol=1e-5)
        assert not graphs.failures, graphs.failures
    assert calls and attention.__dict__["forward"] is patched


def test_compile_layers_arguments_are_checked(monkeypatch):
    from geoscaffold_kernels.integrations.lerobot import blocks as blocks_module

    policy = tiny_policy("pi05")
    with pytest.raises(TypeError, match="compile_layers must be a bool"):
        capture_sample_actions(policy, compile_blocks=True, compile_layers="yes")
    with pytest.raises(ValueError, match="compile_layers=True needs compile_blocks"):
        capture_sample_actions(policy, compile_layers=True)
    with pytest.raises(ValueError, match="decides for itself"):
        capture_sample_actions(policy, compile_blocks=CompiledBlocks(policy, backend="eager"), compile_layers=True)
    assert "sample_actions" not in policy.model.__dict__
    assert not CompiledBlocks(policy, backend="eager").layers  # off by default
    monkeypatch.setattr(blocks_module, "LAYER_CLASSES", ("NoSuchDecoderLayer",))  # another lerobot's layer class
    with pytest.raises(ValueError, match="no decoder layers"):
        CompiledBlocks(policy, backend="eager", layers=True)
