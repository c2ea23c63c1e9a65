"""GPU: pruning inside the fast paths users run (run by ``benchmarks/gpu_session.sh fastpath``; skipped on CPU).

- the whole-call CUDA graph (``capture_sample_actions``): replays of new observations equal the eager call
  on the same inputs and noise, ``noise=None`` draws fresh noise on every replay, ``select_action`` goes
  through it, pruned (with and without a pinned drop plan) and unpruned;
- the same with ``compile_blocks=True`` (inductor's blocks recorded in the graph), and with
  ``encode_images_together=True`` (one vision-tower pass); the recorded time conditioning (the default
  ``precompute_time_conditioning=True``) bit for bit against a graph that computes it, and recaptured on new weights;
  ``merge_projections=True`` (stacked q / k / v and gate / up) to rounding; ``fuse_attention=True`` (the
  expert's attention as one fused kernel) to rounding; ``split_stages=True`` (three graphs) bit for bit;
  ``concat_prefix_in_one_kernel=True`` (the prefix concatenated by one kernel) bit for bit;
- lerobot's own ``compile_model=True`` in every ``compile_mode``, with pruning enabled after construction:
  no error (cudagraph trees included), one graph across observations, actions equal the eager pruned call;
- ``geoscaffold demo`` on CUDA times every configuration's whole call from the graph (``--cuda-graph``);
- the inductor fix of a split scan that coordinate descent tuning overflows (``inductor_fixes``).
"""

from __future__ import annotations

import time

import pytest
import torch

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]
pytest.importorskip("lerobot")


def _policy(**kwargs):
    from geoscaffold_kernels.lerobot_tools.build import build_pi05

    return build_pi05("tiny", device="cuda", **kwargs)


def _inputs(policy, seed, masked=(1,)):
    from geoscaffold_kernels.lerobot_tools.inputs import make_batch

    return make_batch(policy, 2, 3, masked, (7, 15), seed=seed, max_length=24)["model_inputs"]


def _enable(policy, pruning: str):
    """``enable_pruning`` at R = 0.8 for ``pruning`` (a method, or ``drop_padding``: GeoScaffold with a pinned
    plan keeping slots 0 and 2 and 24 text tokens), None for ``"none"``."""
    from geoscaffold_kernels.integrations.lerobot import DropPlan, enable_pruning

    if pruning == "none":
        return None
    if pruning == "drop_padding":
        return enable_pruning(policy, ratio=0.8, drop_padding=True, drop_plan=DropPlan((0, 2), 24))
    return enable_pruning(policy, ratio=0.8, method=pruning)


@pytest.mark.parametrize("pruning", ["none", "geoscaffold", "fastv", "drop_padding"])
def test_whole_call_graph_replays_equal_eager(pruning):
    from geoscaffold_kernels.integrations.lerobot import DropPlan, capture_sample_actions

    policy = _policy()
    model = policy.model
    handle = _enable(policy, pruning)
    with capture_sample_actions(policy) as graphs:
        for seed in (1, 2, 3):
            inputs = _inputs(policy, seed)
            got = model.sample_actions(**inputs, num_steps=3)
            want = graphs._eager(**inputs, num_steps=3)
            torch.testing.assert_close(got, want, atol=1e-5, rtol=0)
        assert not graphs.failures, graphs.failures
        assert len(graphs.stats.captures) == 1 and graphs.stats.replays == 2
        from geoscaffold_kernels.lerobot_tools.inputs import make_batch

        # other prompt lengths, so other pad masks: the denoise steps' masks (built once a call) are the replay's
        other = make_batch(policy, 2, 3, (1,), (20, 4), seed=6, max_length=24)["model_inputs"]
        got = model.sample_actions(**other, num_steps=3)
        assert graphs.stats.last == "replay"
        torch.testing.assert_close(got, graphs._eager(**other, num_steps=3), atol=1e-5, rtol=0)
        assert graphs.stats.captures[0][1] < 20
        inputs = _inputs(policy, 4)
        inputs.pop("noise")
        a = model.sample_actions(**inputs, num_steps=3)
        b = model.sample_actions(**inputs, num_steps=3)
        assert graphs.stats.last == "replay"
        assert not torch.equal(a, b)  # fresh noise on every replay
        policy.reset()
        observation = make_batch(policy, 1, 3, (1,), (9,), seed=5, max_length=24)["observation"]
        if pruning == "drop_padding":  # select_action packs present cameras first: camera 2 runs in slot 1
            handle.pin_drop_plan(DropPlan((0, 1), 24))
        policy.select_action(observation)
        policy.reset()
        policy.select_action(observation)
        assert graphs.stats.last == "replay"
    if handle is not None:
        assert handle.last_lengths[-1] < handle.last_lengths[0]
        handle.disable()


@pytest.mark.parametrize("pruning", ["none", "drop_padding"])
def test_whole_call_graph_serves_the_time_conditioning_bit_for_bit(pruning):
    """precompute_time_conditioning (the default) against a graph that computes it: the same actions bit for bit,
    and new weights make a new capture, not a replay of the old modulation."""
    from geoscaffold_kernels.integrations.lerobot import DropPlan, capture_sample_actions, enable_pruning
    from geoscaffold_kernels.integrations.lerobot.time_conditioning import step_constant_linears

    policy = _policy()
    model = policy.model
    handle = (enable_pruning(policy, ratio=0.8, drop_padding=True, drop_plan=DropPlan((0, 2), 24))
              if pruning == "drop_padding" else None)
    first, second = _inputs(policy, 11), _inputs(policy, 12)
    with capture_sample_actions(policy, precompute_time_conditioning=False) as graphs:
        model.sample_actions(**first, num_steps=3)
        computed = model.sample_actions(**second, num_steps=3)
    with capture_sample_actions(policy) as graphs:
        model.sample_actions(**first, num_steps=3)
        (captured,) = graphs._graphs.values()
        assert captured.time_table is not None and len(captured.time_table) == 3 * len(captured.time_table.linears)
        served = model.sample_actions(**second, num_steps=3)
        assert graphs.stats.last == "replay" and not graphs.failures, graphs.failures
        assert torch.equal(served, computed)
        torch.testing.assert_close(served, graphs._eager(**second, num_steps=3), atol=1e-5, rtol=0)
        with torch.no_grad():
            step_constant_linears(model)[0].bias.add_(0.5)
        changed = model.sample_actions(**second, num_steps=3)
        assert graphs.stats.recaptures == 1 and graphs.stats.last == "capture"
        again = model.sample_actions(**second, num_steps=3)
        assert graphs.stats.last == "replay" and torch.equal(again, changed)
        torch.testing.assert_close(again, graphs._eager(**second, num_steps=3), atol=1e-5, rtol=0)
        assert not torch.equal(again, served)
    if handle is not None:
        handle.disable()


@pytest.mark.parametrize("pruning", ["none", "geoscaffold"])
def test_whole_call_graph_merges_projections(pruning):
    """merge_projections=True with compiled blocks: replays of new observations equal the eager call to rounding,
    and disable() gives the projections their own storage back."""
    from geoscaffold_kernels.integrations.lerobot import capture_sample_actions, enable_pruning

    policy = _policy()
    model = policy.model
    handle = enable_pruning(policy, ratio=0.8) if pruning != "none" else None
    with capture_sample_actions(policy, compile_blocks=True, merge_projections=True) as graphs:
        for seed in (1, 2):
            inputs = _inputs(policy, seed)
            got = model.sample_actions(**inputs, num_steps=3)
            torch.testing.assert_close(got, graphs._eager(**inputs, num_steps=3), atol=1e-4, rtol=0)
        stacks = {g.weight.untyped_storage().data_ptr() for g in graphs.projections.groups}  # made by the capture
        assert not graphs.failures, graphs.failures
        assert graphs.stats.replays == 1
    assert all(p.untyped_storage().data_ptr() not in stacks for p in model.parameters())
    if handle is not None:
        handle.disable()


def test_a_pinned_plans_graph_checks_the_batch_and_still_refuses_a_misfit(monkeypatch):
    """With a pinned drop_padding plan the fit flag is computed beside the replay (nothing launched before
    it; ``plan_check.PlanCheck``) and the call returns without waiting for the replay; a batch whose masked
    camera is live still runs eagerly and raises, and the next fitting batch replays and equals the eager call."""
    from geoscaffold_kernels.integrations.lerobot import capture_sample_actions

    policy = _policy()
    model = policy.model
    handle = _enable(policy, "drop_padding")
    first, second = _inputs(policy, 15), _inputs(policy, 16)
    live = _inputs(policy, 16, masked=())
    with capture_sample_actions(policy) as graphs:
        model.sample_actions(**first, num_steps=3)
        (captured,) = graphs._graphs.values()
        check = captured.plan_check  # beside the replay, on a side stream, into a pinned host flag
        assert graphs.stats.last == "capture" and check is not None and check.flag.is_pinned()
        got = model.sample_actions(**second, num_steps=3)
        assert graphs.stats.last == "replay" and bool(check.flag)
        torch.testing.assert_close(got, graphs._eager(**second, num_steps=3), atol=1e-5, rtol=0)
        # a replay made long (a ~0.5 s sleep queued right behind it): the call returns while it still runs,
        # having waited for the check alone (reading a flag the replay wrote would wait for the sleep)
        replay = captured.graph.replay
        monkeypatch.setattr(captured.graph, "replay", lambda: (replay(), torch.cuda._sleep(10**9)))
        stream = torch.cuda.current_stream()
        long = model.sample_actions(**second, num_steps=3)
        assert graphs.stats.last == "replay" and not stream.query() and bool(check.flag)
        torch.cuda.synchronize()
        assert torch.equal(long, got)
        monkeypatch.undo()
        with pytest.raises(ValueError, match="does not fit"):
            model.sample_actions(**live, num_steps=3)
        assert graphs.stats.last.startswith("eager: the batch does not fit") and graphs.stats.replays == 2
        assert not bool(check.flag)  # the discarded replay's check saw the live slot
        again = model.sample_actions(**second, num_steps=3)
        assert graphs.stats.last == "replay" and torch.equal(again, got)
    handle.disable()


def _against_the_default(policy, seeds, **options):
    """Two captures on observation ``seeds[0]``, the default one then one with ``options``, each replaying
    ``seeds[1]`` (3 steps): ``(default replay, options replay, options' graphs (enabled), the second inputs)``."""
    from geoscaffold_kernels.integrations.lerobot import capture_sample_actions

    first, second = _inputs(policy, seeds[0]), _inputs(policy, seeds[1])
    replays = []
    for chosen in ({}, options):
        graphs = capture_sample_actions(policy, **chosen)
        policy.model.sample_actions(**first, num_steps=3)
        replays.append(policy.model.sample_actions(**second, num_steps=3))
        assert graphs.stats.last == "replay" and not graphs.failures, graphs.failures
        if not chosen:
            graphs.disable()
    return replays[0], replays[1], graphs, second


@pytest.mark.parametrize("pruning", ["none", "geoscaffold", "drop_padding"])
def test_whole_call_graph_writes_the_suffix_in_place_bit_for_bit(pruning):
    """suffix_in_place=True: replays of new observations equal the same graph without it bit for bit (the
    attention reads the same keys and values), and both equal the eager call."""
    policy = _policy()
    handle = _enable(policy, pruning)
    concatenated, written, graphs, second = _against_the_default(policy, (13, 14), suffix_in_place=True)
    with graphs:
        assert torch.equal(written, concatenated)
        torch.testing.assert_close(written, graphs._eager(**second, num_steps=3), atol=1e-5, rtol=0)
    if handle is not None:
        handle.disable()


@pytest.mark.parametrize("pruning", ["none", "geoscaffold", "drop_padding"])
def test_whole_call_graph_split_into_stages_bit_for_bit(pruning):
    """split_stages=True: the call is three graphs (encode, prefill, denoise) in one pool, and replays of new
    observations equal the one-graph capture bit for bit (the same kernels on the same values), and the eager
    call; noise=None still draws fresh noise on every replay."""
    from geoscaffold_kernels.integrations.lerobot.segments import SegmentedGraph

    policy = _policy()
    model = policy.model
    handle = _enable(policy, pruning)
    whole, split, graphs, second = _against_the_default(policy, (17, 18), split_stages=True)
    with graphs:
        (captured,) = graphs._graphs.values()
        assert isinstance(captured.graph, SegmentedGraph) and len(captured.graph) == 3
        assert torch.equal(split, whole)
        torch.testing.assert_close(split, graphs._eager(**second, num_steps=3), atol=1e-5, rtol=0)
        drawn = dict(second, noise=None)
        one, two = model.sample_actions(**drawn, num_steps=3), model.sample_actions(**drawn, num_steps=3)
        assert graphs.stats.last == "replay" and not torch.equal(one, two)
    assert "embed_prefix" not in model.__dict__ or handle is not None  # the split's shadows are gone
    if handle is not None:
        handle.disable()


@pytest.mark.parametrize("pruning", ["none", "geoscaffold", "drop_padding"])
def test_whole_call_graph_concatenates_the_prefix_in_one_kernel_bit_for_bit(pruning):
    """concat_prefix_in_one_kernel=True on a bfloat16 policy (float32 image features, bfloat16 language): replays
    of new observations equal the default capture bit for bit, and the eager call."""
    policy = _policy(dtype="bfloat16")
    handle = _enable(policy, pruning)
    default, one_kernel, graphs, second = _against_the_default(policy, (19, 20), concat_prefix_in_one_kernel=True)
    with graphs:
        assert torch.equal(one_kernel, default)
        torch.testing.assert_close(one_kernel, graphs._eager(**second, num_steps=3), atol=1e-5, rtol=0)
    assert "embed_language_tokens" not in policy.model.paligemma_with_expert.__dict__
    if handle is not None:
        handle.disable()


@pytest.mark.parametrize("pruning", ["none", "geoscaffold", "drop_padding"])
def test_whole_call_graph_fuses_the_expert_attention(pruning, monkeypatch):
    """fuse_attention=True: the graph records the fused expert attention (every expert layer of every step, the
    prefix read where it lies), replays of new observations equal the eager call to float32 rounding, and the
    expert's attention setting is lerobot's again outside the recording."""
    from geoscaffold_kernels import expert_attention as module
    from geoscaffold_kernels.integrations.lerobot import capture_sample_actions

    policy = _policy()
    model = policy.model
    expert = model.paligemma_with_expert.gemma_expert.model
    handle = _enable(policy, pruning)
    calls = []
    original = module.expert_attention

    def counting(query, prefix_key, *args, **kwargs):
        calls.append(prefix_key.shape[-2])
        return original(query, prefix_key, *args, **kwargs)

    monkeypatch.setattr(module, "expert_attention", counting)
    with capture_sample_actions(policy, fuse_attention=True) as graphs:
        for seed in (1, 2):
            inputs = _inputs(policy, seed)
            got = model.sample_actions(**inputs, num_steps=3)
            torch.testing.assert_close(got, graphs._eager(**inputs, num_steps=3), atol=1e-4, rtol=0)
        assert not graphs.failures, graphs.failures
        assert graphs.stats.replays == 1
    # recorded once per expert layer and step (warm-up and capture), each with a prefix of its own
    assert len(calls) >= 3 * len(expert.layers) and min(calls) > 0
    assert expert.config._attn_implementation == "eager"
    if handle is not None:
        handle.disable()


@pytest.mark.parametrize(("pruning", "mode"), [("none", True), ("geoscaffold", True),
                                               ("none", "max-autotune-no-cudagraphs")])
def test_whole_call_graph_with_compiled_blocks(pruning, mode):
    """``compile_blocks=True`` (and ``"max-autotune-no-cudagraphs"``: inductor's GEMM templates tuned against
    cuBLAS): the graph records inductor's SigLIP layers, MLPs, norms and attention functions; replays of new
    observations stay within 1e-4 of the eager call (fused float32 arithmetic, full FP32 matmuls)."""
    from torch._dynamo.utils import counters

    from geoscaffold_kernels.integrations.lerobot import capture_sample_actions, enable_pruning

    policy = _policy()
    model = policy.model
    handle = enable_pruning(policy, ratio=0.8) if pruning != "none" else None
    counters.clear()
    with capture_sample_actions(policy, compile_blocks=mode) as graphs:
        for seed in (1, 2, 3):
            inputs = _inputs(policy, seed)
            got = model.sample_actions(**inputs, num_steps=3)
            torch.testing.assert_close(got, graphs._eager(**inputs, num_steps=3), atol=1e-4, rtol=0)
        assert not graphs.failures, graphs.failures
        assert len(graphs.stats.captures) == 1 and graphs.stats.replays == 2
        assert graphs.blocks.mode == ("default" if mode is True else mode)
        assert counters["stats"]["unique_graphs"] >= 3, dict(counters["stats"])  # compiled, not skipped
        # no break but the time MLP's served call (precompute_time_conditioning=True: the adaptive norms read their
        # modulation by step inside their graphs, time_conditioning.py)
        breaks = set(counters["graph_break"])
        assert all("torch.compiler.disable" in reason and "_routed_class" in reason for reason in breaks), breaks
    assert all(block._compiled_call_impl is None for block in graphs.blocks.blocks)
    assert graphs.blocks.functions and all(getattr(module, name) is original
                                           for module, name, original, _ in graphs.blocks.functions)
    if handle is not None:
        handle.disable()


@pytest.mark.parametrize("pruning", ["none", "geoscaffold", "drop_padding"])
def test_whole_call_graph_with_compiled_layers(pruning):
    """``compile_layers=True``: every Gemma decoder layer compiled whole but for its attention; replays of new
    observations stay within 1e-4 of the eager call (fused float32 arithmetic), with no graph break but at the
    attention modules and the time conditioning's split."""
    from torch._dynamo.utils import counters

    from geoscaffold_kernels.integrations.lerobot import DropPlan, capture_sample_actions, enable_pruning

    policy = _policy()
    model = policy.model
    handle = (enable_pruning(policy, ratio=0.8, drop_padding=True, drop_plan=DropPlan((0, 2), 24))
              if pruning == "drop_padding" else enable_pruning(policy, ratio=0.8) if pruning != "none" else None)
    counters.clear()
    try:
        with capture_sample_actions(policy, compile_blocks=True, compile_layers=True) as graphs:
            for seed in (1, 2, 3):
                inputs = _inputs(policy, seed)
                got = model.sample_actions(**inputs, num_steps=3)
                torch.testing.assert_close(got, graphs._eager(**inputs, num_steps=3), atol=1e-4, rtol=0)
            assert not graphs.failures, graphs.failures
            assert len(graphs.stats.captures) == 1 and graphs.stats.replays == 2 and graphs.blocks.layers
            breaks = set(counters["graph_break"])
            assert any("GemmaAttention.forward" in reason for reason in breaks), breaks
            assert all("torch.compiler.disable" in reason for reason in breaks), breaks
        assert all(layer._compiled_call_impl is None and "forward" not in layer.self_attn.__dict__
                   for layer in graphs.blocks.layers)
    finally:
        if handle is not None:
            handle.disable()


@pytest.mark.parametrize("pruning", ["none", "drop_padding"])
def test_whole_call_graph_encodes_images_together(pruning):
    """``encode_images_together=True``: the recorded call runs one vision-tower pass over the slots it encodes (2 of
    3 under the pinned plan), and replays of new observations equal the eager call to float32 rounding of the
    image features (full FP32 matmuls, as in the other tests here)."""
    from lerobot_fixtures import vision_tower_batches

    from geoscaffold_kernels.integrations.lerobot import DropPlan, capture_sample_actions, enable_pruning

    policy = _policy()
    model = policy.model
    handle = (enable_pruning(policy, ratio=0.8, drop_padding=True, drop_plan=DropPlan((0, 2), 24))
              if pruning == "drop_padding" else None)
    try:
        with vision_tower_batches(model) as sizes, capture_sample_actions(policy, encode_images_together=True) as graphs:
            for seed in (1, 2, 3):
                inputs = _inputs(policy, seed)
                got = model.sample_actions(**inputs, num_steps=3)
                if seed == 1:
                    # three eager-shaped runs of the call, each one pass over every encoded slot: the time
                    # conditioning's recording (precompute_time_conditioning=True, the default since session 45),
                    # the warm-up and the capture (session 62 on an H100: the expectation of two was older)
                    assert sizes == [2 * (2 if handle is not None else 3)] * 3, sizes
                torch.testing.assert_close(got, graphs._eager(**inputs, num_steps=3), atol=1e-4, rtol=0)
            assert not graphs.failures, graphs.failures
            assert len(graphs.stats.captures) == 1 and graphs.stats.replays == 2
    finally:
        if handle is not None:
            handle.disable()


# (mode, part). "both": the pruned calls, then disable() and lerobot's own program, in one process (two compiles).
# The block-tuning modes autotune every GEMM: one compile of the tiny model took about four minutes on an H200
# (session 42) and the two parts did not fit one 570 s step on an H100 (session 43). There each part is its own
# test, so its own pytest process in gpu_session.sh, and a step cut short still reports the part that finished.
_COMPILE_CASES = [("reduce-overhead", "both"), ("default", "both"),
                  ("max-autotune-no-cudagraphs", "pruned"), ("max-autotune-no-cudagraphs", "disabled"),
                  ("max-autotune", "pruned"), ("max-autotune", "disabled")]


def _progress(mode: str, part: str, start: float, what: str) -> None:
    """A line in the step log as it happens (gpu_session.sh runs pytest with --capture=tee-sys), so a test killed
    by the step's limit still shows how far its compile got."""
    print(f"[{mode} / {part}] {what} at {time.perf_counter() - start:.0f} s", flush=True)


@pytest.mark.parametrize(("mode", "part"), _COMPILE_CASES, ids=[f"{m}-{p}" for m, p in _COMPILE_CASES])
def test_lerobot_compile_model_with_pruning(mode, part):
    """pruned: one compiled graph across new observations, no graph break, nothing of a call left on the handle,
    actions equal the eager pruned call. disabled: after ``disable()`` the compiled policy runs lerobot's own
    program (in "both" after the pruned calls, so dynamo compiles it again; in "disabled" before any compiled
    call) and its actions equal the eager unpruned call."""
    from torch._dynamo.utils import counters
    from torch._inductor import config as inductor_config

    from geoscaffold_kernels.integrations.inductor_fixes import tunes_block_sizes
    from geoscaffold_kernels.integrations.lerobot import DropPlan, enable_pruning

    start = time.perf_counter()
    torch._dynamo.reset()
    compiled = _policy(compile_model=True, compile_mode=mode)
    eager = _policy()
    # the split-scan fix is in before lerobot's first compiled call in the block-tuning modes (session 42's crash)
    assert inductor_config.triton.min_split_scan_rblock == 1 or not tunes_block_sizes(mode)
    # lerobot's constructor set TF32 ('high') process-wide; at TF32 max-autotune's Triton GEMMs and cuBLAS round
    # differently, and a near-tie at the anchor layer can then keep another token: a different action, not a
    # bug. This test is about the compiled program, so both run at full FP32 (the e2e benchmark runs TF32).
    precision = torch.get_float32_matmul_precision()
    torch.set_float32_matmul_precision("highest")
    plan = DropPlan((0, 2), 24)
    try:
        with (enable_pruning(compiled, ratio=0.8, drop_padding=True, drop_plan=plan) as a,
              enable_pruning(eager, ratio=0.8, drop_padding=True, drop_plan=plan)):
            if part != "disabled":
                counters.clear()
                pairs = []
                for seed in (11, 12, 13):
                    inputs = _inputs(compiled, seed)
                    pairs.append((compiled.model.sample_actions(**inputs, num_steps=3).clone(),
                                  eager.model.sample_actions(**inputs, num_steps=3)))
                    _progress(mode, part, start, f"pruned call, observation seed {seed}")
                # the program first (one graph across observations, no break), then its numbers
                assert counters["stats"]["unique_graphs"] == 1, dict(counters["stats"])
                assert not counters["graph_break"], dict(counters["graph_break"])
                assert a.last_indices is None  # nothing of a compiled call left on the handle
                for seed, (got, want) in zip((11, 12, 13), pairs, strict=True):
                    torch.testing.assert_close(got, want, atol=2e-3, rtol=0,
                                               msg=lambda m, seed=seed: f"{mode}, observation seed {seed}: {m}")
        if part != "pruned":  # disabled: lerobot's compiled call as before
            inputs = _inputs(compiled, 14)
            got = compiled.model.sample_actions(**inputs, num_steps=3).clone()
            _progress(mode, part, start, "unpruned call after disable()")
            torch.testing.assert_close(got, eager.model.sample_actions(**inputs, num_steps=3), atol=2e-3, rtol=0)
    finally:
        torch.set_float32_matmul_precision(precision)
        torch._dynamo.reset()


def test_select_op_under_reduce_overhead_creates_no_pool_tables():
    """The op's device tables are made outside cudagraph trees' pool on first use inside a compiled call
    (a grid, region split and query count no other test uses, so its tables are new here)."""
    import geoscaffold_kernels

    torch._dynamo.reset()

    @torch.compile(mode="reduce-overhead")
    def pick(attn):
        return geoscaffold_kernels.select(attn, keep=29, grid=(13, 11), num_views=2, regions=(3, 5),
                                          check_finite=False) + 0

    for seed in range(4):
        attn = torch.rand(1, 4, 37, 2 * 143, device="cuda", generator=torch.Generator("cuda").manual_seed(seed))
        want = geoscaffold_kernels.select(attn, keep=29, grid=(13, 11), num_views=2, regions=(3, 5),
                                          backend="torch")
        assert torch.equal(pick(attn), want)
    torch._dynamo.reset()


def test_demo_times_the_whole_call_graph(tmp_path, capsys):
    import json

    from geoscaffold_kernels.cli import main

    rc = main(["demo", "--size", "tiny", "--device", "cuda", "--repeats", "3", "--warmup", "1", "--ratios", "0.8",
               "--out", str(tmp_path), "-q"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "graph ms" in out and "ran eagerly" not in out
    data = json.loads((tmp_path / "demo.json").read_text())
    assert data["cuda_graph"] is True and len(data["runs"]) == 3
    for run in data["runs"]:
        graph = run["whole_call_graph"]
        assert graph["eager_reason"] is None, run["method"]
        assert graph["capture_s"] > 0 and len(graph["total_samples_ms"]) == 3
        assert all(ms > 0 for ms in graph["total_samples_ms"])
        assert graph["max_diff_vs_eager"] <= 1e-5, run["method"]  # the replay runs the eager call's kernels


def _split_scan_check(*flags: str) -> dict:
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([sys.executable, str(root / "benchmarks" / "split_scan_check.py"), *flags],
                          check=False, capture_output=True, text=True, env=env, timeout=300)
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    assert lines, f"split_scan_check.py {' '.join(flags)} printed no result (rc {done.returncode}): {done.stderr[-2000:]}"
    return json.loads(lines[-1])


def test_split_scan_fix_keeps_a_tuned_scan_in_bounds():
    """inductor_fixes: with coordinate descent tuning driven to R0_BLOCK = 16 on lerobot's position-id scan,
    the widened scratch buffer gives exact sums. The unfixed run is printed, not asserted: it documents the
    torch bug (a CUDA error or wrong sums), and a torch that fixed it would pass there too."""
    fixed = _split_scan_check("--fixed")
    assert fixed["forced_from"], f"no split scan was tuned, the check proves nothing: {fixed}"
    assert fixed.get("error") is None and fixed.get("equal"), fixed
    print("unfixed:", _split_scan_check())
