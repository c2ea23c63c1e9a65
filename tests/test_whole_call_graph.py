"""The whole-call CUDA graph API on CPU, as far as CPU allows: shape keys, static-input copies, eager
fallbacks, composition with enable_pruning / disable and lerobot's compile_model attribute.

Real capture and replay need a GPU (``test_whole_call_graph_replays`` below, run by benchmarks/gpu_session.sh);
here a subclass "captures" by keeping the call and "replays" by running it again on the static inputs, so the
bookkeeping around the graph is what is tested.
"""

from __future__ import annotations

import contextlib
import copy

import pytest
import torch

pytest.importorskip("lerobot")

from lerobot_fixtures import CAMERAS, MASKED, NUM_STEPS, batch_for, tiny_policy

from geoscaffold_kernels.integrations.lerobot import (
    DropPlan,
    WholeCallGraph,
    capture_sample_actions,
    enable_pruning,
)
from geoscaffold_kernels.integrations.lerobot.time_conditioning import step_constant_linears


class _Recorded:
    def __init__(self, replay):
        self.replay = replay


class CpuReplay(WholeCallGraph):
    """Capture = remember the call on the static inputs; replay = run it again into the static output (as
    ``record_graph`` does: the warm-up records the time conditioning, what replays run is served it)."""

    def _capturable(self, tensor):
        return True

    def _record(self, args, kwargs, device, time_table):
        with time_table.recording() if time_table is not None else contextlib.nullcontext():
            output = self._eager(*args, **kwargs)
        warm = output.clone()

        def replay():
            with time_table.serving() if time_table is not None else contextlib.nullcontext():
                output.copy_(self._eager(*args, **kwargs))

        return _Recorded(replay), output, warm, None


def _inputs(policy, seed, **kwargs):
    return batch_for(policy, seed=seed, **kwargs)["model_inputs"]


def test_replays_follow_new_observations_and_keys_split_on_shapes():
    policy = tiny_policy("pi05")
    model = policy.model
    with CpuReplay(policy) as graphs:
        a, b = _inputs(policy, 1), _inputs(policy, 2)
        first = model.sample_actions(**a, num_steps=NUM_STEPS)
        assert graphs.stats.last == "capture" and len(graphs.stats.captures) == 1
        second = model.sample_actions(**b, num_steps=NUM_STEPS)
        assert graphs.stats.last == "replay"
        eager_b = graphs._eager(**b, num_steps=NUM_STEPS)
        torch.testing.assert_close(second, eager_b, atol=0, rtol=0)  # the static inputs took b's values
        assert not torch.equal(first, second)
        model.sample_actions(**_inputs(policy, 3, batch_size=1, prompts=(7,)), num_steps=NUM_STEPS)
        assert len(graphs.stats.captures) == 2  # another batch size: another graph
        model.sample_actions(**a, num_steps=NUM_STEPS + 1)
        assert len(graphs.stats.captures) == 3  # another step count: another graph
        noise = a.pop("noise")
        model.sample_actions(**a, num_steps=NUM_STEPS)
        assert len(graphs.stats.captures) == 4  # noise=None is its own key (drawn inside the graph)
        a["noise"] = noise
        assert graphs.stats.replays == 1


def test_rtc_and_cpu_fall_back_to_eager_and_the_lru_bounds_graphs():
    policy = tiny_policy("pi05")
    model = policy.model
    inputs = _inputs(policy, 4)
    with capture_sample_actions(policy) as graphs:  # the real class on CPU tensors: always eager
        out = model.sample_actions(**inputs, num_steps=NUM_STEPS)
        assert graphs.stats.last.startswith("eager: CUDA graphs need CUDA tensors")
        torch.testing.assert_close(out, graphs._eager(**inputs, num_steps=NUM_STEPS), atol=0, rtol=0)
    with CpuReplay(policy, max_graphs=2) as graphs:
        model.sample_actions(**inputs, num_steps=NUM_STEPS, inference_delay=2)
        assert graphs.stats.last.startswith("eager: RTC")
        for steps in (1, 2, 3):
            model.sample_actions(**inputs, num_steps=steps)
        assert len(graphs._graphs) == 2 and len(graphs.stats.captures) == 3
    with pytest.raises(ValueError, match="max_graphs"):
        CpuReplay(policy, max_graphs=0)


def test_composes_with_pruning_enable_and_disable():
    """Enabling or disabling pruning after a capture is a new key: never a replay of the other state."""
    policy = tiny_policy("pi05")
    model = policy.model
    inputs = _inputs(policy, 5)
    plain = model.sample_actions(**inputs, num_steps=NUM_STEPS)
    with CpuReplay(policy) as graphs:
        torch.testing.assert_close(model.sample_actions(**inputs, num_steps=NUM_STEPS), plain, atol=0, rtol=0)
        with enable_pruning(policy, ratio=0.8) as handle:
            pruned_eager = graphs._eager(**inputs, num_steps=NUM_STEPS)
            pruned = model.sample_actions(**inputs, num_steps=NUM_STEPS)
            assert graphs.stats.last == "capture"
            torch.testing.assert_close(pruned, pruned_eager, atol=0, rtol=0)
            assert handle.last_lengths[-1] < handle.last_lengths[0]
        torch.testing.assert_close(model.sample_actions(**inputs, num_steps=NUM_STEPS), plain, atol=0, rtol=0)
        assert graphs.stats.last == "replay"
        assert not torch.allclose(pruned, plain)


def test_drop_padding_plans_are_keys_and_a_misfit_runs_eagerly():
    policy = tiny_policy("pi05")
    model = policy.model
    inputs = _inputs(policy, 6)
    live = _inputs(policy, 6, masked=())  # every camera slot live
    plan = DropPlan(tuple(v for v in range(CAMERAS) if v not in MASKED), 16)  # prompts of 7 and 15 fit
    with CpuReplay(policy) as graphs, enable_pruning(policy, ratio=0.8, drop_padding=True) as handle:
        model.sample_actions(**inputs, num_steps=NUM_STEPS)  # unpinned: the batch's own plan is the key
        model.sample_actions(**live, num_steps=NUM_STEPS)
        assert len(graphs.stats.captures) == 2
        assert handle.pinned_drop_plan is None  # the capture's temporary pin is undone
        assert plan not in {key[-1] for key in graphs._graphs}
        handle.pin_drop_plan(plan)
        model.sample_actions(**inputs, num_steps=NUM_STEPS)
        assert graphs.stats.last == "capture"  # a pinned plan of its own: its own graph
        model.sample_actions(**inputs, num_steps=NUM_STEPS)
        assert graphs.stats.last == "replay"
        with pytest.raises(ValueError, match="does not fit"):
            model.sample_actions(**live, num_steps=NUM_STEPS)  # eager under the pinned plan: the clear error
        assert graphs.stats.last.startswith("eager: the batch does not fit")


class CheckingReplay(CpuReplay):
    """As on a GPU: a pinned plan's replay is checked once launched (``plan_check.PlanCheck``; here on the
    CPU, right after the stand-in replay; on a GPU on a side stream beside it)."""

    def _checks_beside_replay(self, device):
        return True


def test_a_pinned_plans_graph_checks_the_batch_itself_and_a_misfit_replay_is_discarded(monkeypatch):
    """With the check beside the replay nothing runs before a pinned plan's replay: the fit flag is computed
    from the graph's static inputs once the replay is launched; a batch that does not fit has its replay
    discarded and runs eagerly, and the next fitting batch replays again."""
    from geoscaffold_kernels.integrations.lerobot import seam

    policy = tiny_policy("pi05")
    model = policy.model
    inputs, other = _inputs(policy, 6), _inputs(policy, 7)
    live = _inputs(policy, 6, masked=())  # the slot the plan drops has images
    plan = DropPlan(tuple(v for v in range(CAMERAS) if v not in MASKED), 16)
    with CheckingReplay(policy) as graphs, enable_pruning(policy, ratio=0.8, drop_plan=plan,
                                                           drop_padding=True):
        model.sample_actions(**inputs, num_steps=NUM_STEPS)  # checked on the host before its capture
        (captured,) = graphs._graphs.values()
        assert captured.plan_check is not None and captured.plan_check.plan == plan
        got = model.sample_actions(**other, num_steps=NUM_STEPS)
        assert graphs.stats.last == "replay" and bool(captured.plan_check.flag)
        torch.testing.assert_close(got, graphs._eager(**other, num_steps=NUM_STEPS), atol=0, rtol=0)
        # the eager seam would raise on the misfit inside this CPU stand-in's replay; a GPU replay runs no Python
        monkeypatch.setattr(seam, "sync_checks_allowed", lambda x: False)
        before = graphs.stats.replays
        model.sample_actions(**live, num_steps=NUM_STEPS)
        assert not bool(captured.plan_check.flag)  # the check of the static inputs saw the live slot
        assert graphs.stats.last.startswith("eager: the batch does not fit") and graphs.stats.replays == before
        monkeypatch.undo()
        model.sample_actions(**other, num_steps=NUM_STEPS)
        assert graphs.stats.last == "replay" and bool(captured.plan_check.flag)
        with pytest.raises(ValueError, match="does not fit"):
            model.sample_actions(**live, num_steps=NUM_STEPS)  # the eager call the discarded replay falls back to


def test_a_pinned_plans_replay_runs_no_op_before_the_graph(monkeypatch):
    """Nothing is dispatched between a call and its replay for a pinned plan (the launches that kept an idle
    GPU waiting) but the static-input copies; after the launch: the fit check's few ops, the output's clone and
    the flag's one read, last (on a GPU it waits for the check's kernels alone)."""
    from torch.utils._python_dispatch import TorchDispatchMode

    policy = tiny_policy("pi05")
    model = policy.model
    inputs = _inputs(policy, 6)
    plan = DropPlan(tuple(v for v in range(CAMERAS) if v not in MASKED), 16)
    ops: list[str] = []

    class Ops(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            ops.append(str(func))
            return func(*args, **(kwargs or {}))

    with CheckingReplay(policy) as graphs, enable_pruning(policy, ratio=0.8, drop_plan=plan, drop_padding=True):
        model.sample_actions(**inputs, num_steps=NUM_STEPS)
        (captured,) = graphs._graphs.values()
        monkeypatch.setattr(captured.graph, "replay", lambda: ops.append("replay"))  # the GPU's part
        with Ops():
            model.sample_actions(**inputs, num_steps=NUM_STEPS)
        assert graphs.stats.last == "replay"
    launched = ops.index("replay")
    assert ops[:launched] == ["aten._foreach_copy_.default"], ops  # one dispatch for every static input
    after = ops[launched + 1:]
    assert after[-1] == "aten._local_scalar_dense.default" and after.count("aten._local_scalar_dense.default") == 1
    assert after.count("aten.clone.default") == 1 and len(after) <= 16, after


def test_a_replay_is_launched_before_the_host_checks_its_weights(monkeypatch):
    """The stale checks (the precomputed time table's weights, the merged stacks' views: Python loops over
    every such parameter) run after the replay is launched, so an idle GPU does not wait for them; a replay
    they find stale is discarded and the call captures again (its output: the eager call's on new weights)."""
    policy = copy.deepcopy(tiny_policy("pi05"))
    model = policy.model
    inputs = _inputs(policy, 8)
    order = []
    with torch.no_grad(), CpuReplay(policy, merge_projections=True) as graphs:
        model.sample_actions(**inputs, num_steps=NUM_STEPS)
        (captured,) = graphs._graphs.values()
        assert captured.time_table is not None and graphs.projections is not None
        replay = captured.graph.replay
        monkeypatch.setattr(captured.graph, "replay", lambda: (order.append("replay"), replay()))
        for owner, name in ((captured.time_table, "stale"), (graphs.projections, "intact")):
            check = getattr(owner, name)
            monkeypatch.setattr(owner, name, lambda check=check, name=name: (order.append(name), check())[1])
        model.sample_actions(**inputs, num_steps=NUM_STEPS)
        assert graphs.stats.last == "replay" and order == ["replay", "stale", "intact"], order
        order.clear()
        for norm_dense in step_constant_linears(model)[:2]:
            norm_dense.bias.mul_(2)  # the recorded time conditioning is stale now
        got = model.sample_actions(**inputs, num_steps=NUM_STEPS)
        assert order[:2] == ["replay", "stale"] and graphs.stats.recaptures == 1 and graphs.stats.last == "capture"
        torch.testing.assert_close(got, graphs._eager(**inputs, num_steps=NUM_STEPS), atol=1e-5, rtol=1e-5)


def test_a_replay_after_weights_were_moved_or_replaced_is_discarded_and_captured_again():
    """A graph bakes in its weights' addresses: once one was moved (``.data`` swapped, as ``policy.to(...)``
    does) or replaced, the replay is discarded and the call captures again; until then the captured storages
    stay alive, so that replay reads the old values, never freed memory."""
    policy = copy.deepcopy(tiny_policy("pi05"))
    model = policy.model
    inputs = _inputs(policy, 9)
    # (no merged stacks and no time table: the check of every weight is what is tested, here on SigLIP's)
    with torch.no_grad(), CpuReplay(policy, precompute_time_conditioning=False) as graphs:
        model.sample_actions(**inputs, num_steps=NUM_STEPS)
        (captured,) = graphs._graphs.values()
        assert len(captured.weights) == len(list(model.parameters())) + len(list(model.buffers()))
        model.sample_actions(**inputs, num_steps=NUM_STEPS)
        assert graphs.stats.last == "replay" and graphs.stats.recaptures == 0
        vision = next(m for m in model.modules() if type(m).__name__ == "SiglipEncoderLayer")
        weight = vision.mlp.fc1.weight
        old = weight.data_ptr()
        weight.data = weight.data * 2  # moved: the same Parameter, new storage
        assert any(kept.data_ptr() == old for kept in captured.weights._storages)  # the old storage is alive
        moved = model.sample_actions(**inputs, num_steps=NUM_STEPS)
        assert graphs.stats.recaptures == 1 and graphs.stats.last == "capture"
        torch.testing.assert_close(moved, graphs._eager(**inputs, num_steps=NUM_STEPS), atol=0, rtol=0)
        model.sample_actions(**inputs, num_steps=NUM_STEPS)
        assert graphs.stats.last == "replay"
        vision.mlp.fc1.bias = torch.nn.Parameter(vision.mlp.fc1.bias.detach() + 1)  # replaced
        model.sample_actions(**inputs, num_steps=NUM_STEPS)
        assert graphs.stats.recaptures == 2 and graphs.stats.last == "capture"


def test_disable_restores_lerobots_compiled_attribute_and_ownership():
    policy = tiny_policy("pi05")
    model = policy.model
    compiled = object()
    model.sample_actions = compiled  # what compile_model=True leaves on the instance
    try:
        graphs = CpuReplay(policy)
        assert model.sample_actions is graphs
        with pytest.raises(RuntimeError, match="already captured"):
            CpuReplay(policy)
        graphs.disable()
        assert model.sample_actions is compiled
        graphs.disable()  # a no-op
        again = CpuReplay(policy)
        model.sample_actions = lambda *a, **k: None  # replaced on top of us
        with pytest.raises(RuntimeError, match="replaced"):
            again.disable()
    finally:
        model.__dict__.pop("sample_actions", None)
    assert "sample_actions" not in model.__dict__


def test_select_action_goes_through_the_graph():
    policy = tiny_policy("pi05")
    batch = batch_for(policy, seed=7, masked=())["observation"]
    with CpuReplay(policy) as graphs:
        policy.reset()
        torch.manual_seed(0)
        first = policy.select_action(batch)
        assert graphs.stats.last == "capture"
        policy.reset()
        torch.manual_seed(0)
        second = policy.select_action(batch)
        assert graphs.stats.last == "replay"
    policy.reset()
    torch.manual_seed(0)
    torch.testing.assert_close(policy.select_action(batch), first, atol=0, rtol=0)
    torch.testing.assert_close(second, first, atol=0, rtol=0)


@pytest.fixture
def restore_fp32_precision():
    backends = torch.backends
    saved = (backends.fp32_precision, backends.cuda.matmul.fp32_precision, backends.cudnn.conv.fp32_precision)
    yield
    backends.fp32_precision, backends.cuda.matmul.fp32_precision, backends.cudnn.conv.fp32_precision = saved


def test_a_changed_matmul_precision_is_a_new_graph_not_a_stale_replay(restore_fp32_precision):
    # cuBLAS picks TF32 kernels or not when a graph is recorded: a replay after the setting changed would
    # no longer equal the eager call
    policy = tiny_policy("pi05")
    # from a known state: lerobot's compile_model=True (other tests) sets TF32 process-wide
    torch.backends.cuda.matmul.fp32_precision = "ieee"
    torch.backends.cudnn.conv.fp32_precision = "tf32"
    with CpuReplay(policy) as graphs:
        a = _inputs(policy, 1)
        policy.model.sample_actions(**a, num_steps=NUM_STEPS)
        policy.model.sample_actions(**a, num_steps=NUM_STEPS)
        assert len(graphs.stats.captures) == 1 and graphs.stats.replays == 1
        torch.backends.cuda.matmul.fp32_precision = "tf32"
        policy.model.sample_actions(**a, num_steps=NUM_STEPS)
        assert len(graphs.stats.captures) == 2
        torch.backends.cudnn.conv.fp32_precision = "ieee"
        policy.model.sample_actions(**a, num_steps=NUM_STEPS)
        assert len(graphs.stats.captures) == 3


def test_the_full_fp32_hint_names_the_setting_only_for_mixed_precision_models(restore_fp32_precision):
    from geoscaffold_kernels.integrations.lerobot.graphs import _full_fp32_hint
    from geoscaffold_kernels.lerobot_tools.build import build_pi05

    # its own model, not the shared fixture: a bfloat16 round trip rounds the weights for good (and non-persistent
    # buffers such as rotary frequencies then differ from a saved-and-reloaded copy: session 42)
    model = build_pi05("tiny").model
    torch.backends.cuda.matmul.fp32_precision = "ieee"
    assert _full_fp32_hint(model) is None  # all float32: the user asked for float32
    model.to(torch.bfloat16)
    assert _full_fp32_hint(model) is None  # nothing kept in float32
    vision = model.paligemma_with_expert.paligemma.model.vision_tower
    vision.to(torch.float32)  # what lerobot's to_bfloat16_for_selected_params does
    hint = _full_fp32_hint(model)
    assert hint is not None and "set_float32_matmul_precision('high')" in hint
    torch.backends.cuda.matmul.fp32_precision = "tf32"
    assert _full_fp32_hint(model) is None
    torch.backends.cuda.matmul.fp32_precision = "none"  # defers to the global setting
    torch.backends.fp32_precision = "tf32"
    assert _full_fp32_hint(model) is None
