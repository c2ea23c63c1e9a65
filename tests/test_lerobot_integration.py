"""Physical pruning inside lerobot's pi0.5 / pi0 against independent references (CPU, tiny models)."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import pytest
import torch

pytest.importorskip("lerobot")
pytest.importorskip("transformers")

from lerobot_fixtures import (
    CAMERAS,
    MASKED,
    MAX_LENGTH,
    PROMPTS,
    assert_same_inputs,
    batch_for,
    capture_eager_weights,
    clone_inputs,
    layers_of,
    masked_from_layer,
    pruned_mask,
    sample,
    tiny_policy,
    tokens_per_view,
)

from geoscaffold_kernels import keep_count, select
from geoscaffold_kernels.integrations.lerobot import PruningHandle, enable_pruning

pytestmark = pytest.mark.lerobot

KINDS = ["pi05", "pi0"]
IMPLS = [None, "sdpa"]  # None: lerobot's forced eager


@pytest.fixture(scope="module", params=KINDS)
def policy(request):
    return tiny_policy(request.param)


def test_import_does_not_import_lerobot():
    code = ("import sys, geoscaffold_kernels, geoscaffold_kernels.integrations.lerobot; "
            "assert 'lerobot' not in sys.modules and 'transformers' not in sys.modules, sorted(sys.modules)")
    subprocess.run([sys.executable, "-c", code], check=True, env=None)


@pytest.mark.parametrize("impl", IMPLS, ids=["eager", "sdpa"])
def test_keep_all_matches_unpatched(policy, impl):
    batch = batch_for(policy)
    reference = sample(policy, batch)
    with enable_pruning(policy, ratio=0.0, attn_implementation=impl) as handle:
        actions = sample(policy, batch)
    assert handle.last_indices.shape == (2, CAMERAS * tokens_per_view(policy))
    torch.testing.assert_close(actions, reference, atol=1e-5, rtol=0)


@pytest.mark.parametrize("impl", IMPLS, ids=["eager", "sdpa"])
# length_multiple: the default 8 and 32 round the length after layer K up with masked fillers (R = 0.8 on the
# tiny pi0.5 keeps 177 tokens and runs 184); 1 runs the exact kept length. Fillers copy the last token, so
# the x32 case gives sample 0 a full-length prompt: its copies are valid tokens that only the fillers' own
# mask columns hide (with padding last, lerobot's mask would hide them anyway). It anchors at K=2 of the
# 4-layer backbone: at K=3 only the last layer is pruned, and no output depends on its prefix attention.
@pytest.mark.parametrize(("method", "ratio", "layer", "multiple"), [("geoscaffold", 0.8, 2, None),
                                                                    ("fastv", 0.9, 1, 1),
                                                                    ("geoscaffold", 0.875, 3, None),
                                                                    ("geoscaffold", 0.875, 2, 32)],
                         ids=["geoscaffold-R0.8-K2", "fastv-R0.9-K1-exact", "geoscaffold-R0.875-K3",
                              "geoscaffold-R0.875-K2-x32-full-prompt"])
def test_pruning_matches_masked_reference(policy, impl, method, ratio, layer, multiple):
    batch = batch_for(policy, seed=3, prompts=(MAX_LENGTH, PROMPTS[0]) if multiple == 32 else PROMPTS)
    extra = {} if multiple is None else {"length_multiple": multiple}
    with enable_pruning(policy, ratio=ratio, layer=layer, method=method, attn_implementation=impl,
                        **extra) as handle:
        actions = sample(policy, batch)
    tokens = tokens_per_view(policy)
    keep = keep_count(tokens, ratio)
    prefix_len = CAMERAS * tokens + batch["model_inputs"]["masks" if "masks" in batch["model_inputs"]
                                                          else "lang_masks"].shape[1]
    depth = len(layers_of(policy)[0])
    kept_len = prefix_len - CAMERAS * (tokens - keep)
    run_len = -(-kept_len // (multiple or 8)) * (multiple or 8)
    assert handle.last_lengths == [prefix_len] * layer + [run_len] * (depth - layer)
    indices = handle.last_indices
    assert indices.shape == (2, CAMERAS * keep) and indices.dtype == torch.int64
    for view in range(CAMERAS):  # exactly keep per view, ascending, inside the view
        block = indices[:, view * keep:(view + 1) * keep]
        assert bool(((block >= view * tokens) & (block < (view + 1) * tokens)).all())
        assert bool((block.diff(dim=1) > 0).all())
    with masked_from_layer(policy, layer, pruned_mask(policy, indices, prefix_len)):
        reference = sample(policy, batch)
    torch.testing.assert_close(actions, reference, atol=1e-4, rtol=0)
    # Pruning must matter at all, or the comparison above proves nothing.
    assert (actions - sample(policy, batch)).abs().max() > 1e-3


def test_scores_match_materialized_eager_weights(policy):
    """``record=True`` attention equals the unpatched eager weights of layer K-1; indices = select of it."""
    layer = 2
    batch = batch_for(policy, seed=5)
    with capture_eager_weights(policy, layer - 1) as captured:
        sample(policy, batch)
    weights = captured[0]  # the prefill call: [B, H, P, P]
    vis = CAMERAS * tokens_per_view(policy)
    expected = weights[:, :, vis:, :vis].float().mean(dim=1)
    with enable_pruning(policy, ratio=0.8, layer=layer, record=True) as handle:
        sample(policy, batch)
    torch.testing.assert_close(handle.last_attention, expected, atol=1e-6, rtol=1e-5)
    masks = batch["model_inputs"].get("masks", batch["model_inputs"].get("lang_masks"))
    assert torch.equal(handle.last_query_mask, masks)
    side = int(tokens_per_view(policy) ** 0.5)
    again = select(handle.last_attention, keep=keep_count(side * side, 0.8), grid=(side, side),
                   num_views=CAMERAS, query_mask=masks)
    assert torch.equal(again, handle.last_indices)


def test_disable_restores_bit_identical_and_inputs_untouched(policy):
    model = policy.model
    pwe = model.paligemma_with_expert
    batch = batch_for(policy, seed=7)
    before = sample(policy, batch)
    pristine = clone_inputs(batch)
    handle = enable_pruning(policy, ratio=0.9)
    assert "forward" in pwe.__dict__ and "embed_prefix" in model.__dict__
    pruned = sample(policy, batch)
    assert_same_inputs(pristine, batch)
    handle.disable()
    assert "forward" not in pwe.__dict__ and "embed_prefix" not in model.__dict__
    assert torch.equal(sample(policy, batch), before)
    assert not torch.equal(pruned, before)
    handle.disable()  # idempotent
    with enable_pruning(policy, keep=10):  # and can be enabled again
        pass
    assert torch.equal(sample(policy, batch), before)


@pytest.mark.parametrize("impl", IMPLS, ids=["eager", "sdpa"])
def test_drop_padding_is_lossless_and_shorter(policy, impl):
    batch = batch_for(policy, seed=11)
    reference = sample(policy, batch)
    with enable_pruning(policy, ratio=0.0, drop_padding=True, attn_implementation=impl) as handle:
        actions = sample(policy, batch)
    torch.testing.assert_close(actions, reference, atol=1e-5, rtol=0)
    tokens = tokens_per_view(policy)
    full = CAMERAS * tokens + 24
    dropped = (CAMERAS - len(MASKED)) * tokens + 15  # 2 views + the longest prompt ...
    expected = min(-(-dropped // 32) * 32, full - tokens)  # ... rounded up to 32, at most all kept tokens
    assert handle.last_lengths[0] == expected < full
    # The masked slot is gone from the indices: they hold views 0 and 2 only.
    assert bool(((handle.last_indices < tokens) | (handle.last_indices >= 2 * tokens)).all())


def test_drop_padding_with_pruning_equals_pruning(policy):
    """Dropping a dead camera slot and padding changes nothing about what the live tokens see."""
    batch = batch_for(policy, seed=13)
    tokens = tokens_per_view(policy)
    with enable_pruning(policy, ratio=0.8, record=True) as handle:
        plain = sample(policy, batch)
        live = handle.last_indices[:, [i for i in range(handle.last_indices.shape[1])
                                       if i // keep_count(tokens, 0.8) not in MASKED]]
        attention, query_mask = handle.last_attention, handle.last_query_mask
    with enable_pruning(policy, ratio=0.8, drop_padding=True, record=True) as handle:
        dropped = sample(policy, batch)
        assert torch.equal(handle.last_indices, live)
        # Same [B, Tq, V*T] layout: the dropped slot's columns are zero, as its masked keys got exactly 0.
        assert handle.last_attention.shape == attention.shape
        assert torch.equal(handle.last_query_mask, query_mask)
        rows = query_mask[:, :, None]
        torch.testing.assert_close(handle.last_attention * rows, attention * rows, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(dropped, plain, atol=1e-4, rtol=0)


def test_pinned_drop_plan_is_the_same_prefill_without_a_host_read(policy, monkeypatch):
    """A pinned plan gives the same actions as reading it, never calls the host-read planner, and its
    device-side fit flag tells apart a batch that fits from one that does not."""
    from geoscaffold_kernels.integrations.lerobot import DropPlan, seam

    batch = batch_for(policy, seed=19)
    with enable_pruning(policy, ratio=0.8, drop_padding=True, record=True) as handle:
        read = sample(policy, batch)
        plan = handle.last_drop_plan
        assert isinstance(plan, DropPlan) and handle.last_plan_fits is None
        tokens = tokens_per_view(policy)
        assert plan.views == tuple(v for v in range(CAMERAS) if v not in MASKED)
        assert handle.last_lengths[0] == len(plan.views) * tokens + plan.text_keep
        handle.pin_drop_plan(plan)

        def no_host_read(*args, **kwargs):
            raise AssertionError("the planner (a host read) ran under a pinned plan")

        monkeypatch.setattr(seam, "plan_for_batch", no_host_read)
        pinned = sample(policy, batch)
        assert torch.equal(pinned, read) and bool(handle.last_plan_fits)
        # a batch whose masked camera is live does not fit: eager calls refuse it ...
        live = batch_for(policy, seed=19, masked=())
        with pytest.raises(ValueError, match="does not fit the pinned drop_padding plan"):
            sample(policy, live)
        # ... and where host reads are off (capture, compile) the flag carries it
        monkeypatch.setattr(seam, "sync_checks_allowed", lambda x: False)
        sample(policy, live)
        assert not bool(handle.last_plan_fits)
        handle.pin_drop_plan(None)
        monkeypatch.undo()
        assert torch.equal(sample(policy, batch), read) and handle.last_plan_fits is None
    with enable_pruning(policy, ratio=0.8) as handle, pytest.raises(RuntimeError, match="drop_padding=True"):
        handle.pin_drop_plan(plan)


def test_a_drop_plan_that_drops_nothing_is_the_plain_pruned_call(policy):
    """A plan that keeps every camera slot and the whole prompt (2 live cameras and a short prompt, whose
    rounding keeps it all) runs exactly the pruned call without drop_padding: the same actions bit for bit and
    the same aten ops, none spent reordering text or gathering the masks of the layers below the anchor."""
    import collections

    from torch.utils._python_dispatch import TorchDispatchMode

    from geoscaffold_kernels.integrations.lerobot import DropPlan

    class Ops(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.counts = collections.Counter()

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            self.counts[str(func)] += 1
            return func(*args, **(kwargs or {}))

    batch = batch_for(policy, seed=21, masked=())
    runs = {}
    for plan in (None, DropPlan(tuple(range(CAMERAS)), MAX_LENGTH)):
        with enable_pruning(policy, ratio=0.8, drop_padding=plan is not None, drop_plan=plan), Ops() as ops:
            runs[plan is None] = sample(policy, batch), ops.counts
    (plain, plain_ops), (dropped, dropped_ops) = runs[True], runs[False]
    assert torch.equal(dropped, plain)
    fit_check = {"aten.new_ones.default", "aten.sum.dim_IntList", "aten.max.default", "aten.le.Scalar",
                 "aten.bitwise_and.Tensor"}  # the pinned plan's fit flag (a few ops a call, no host read)
    extra = {op: n for op, n in (dropped_ops - plain_ops).items() if op not in fit_check}
    assert not extra, extra
    assert not plain_ops - dropped_ops


def test_drop_plan_fits_checks_views_and_text():
    from geoscaffold_kernels.integrations.lerobot import DropPlan

    img_masks = [torch.ones(2, dtype=torch.bool), torch.zeros(2, dtype=torch.bool),
                 torch.zeros(2, dtype=torch.bool)]  # slot 0 live, slots 1 and 2 dead
    text = torch.zeros(2, 6, dtype=torch.bool)
    text[0, :3] = True  # 3 and 5 valid text tokens
    text[1, :5] = True
    assert bool(DropPlan((0,), 5).fits(img_masks, text))
    assert not bool(DropPlan((0,), 4).fits(img_masks, text))  # the longer prompt does not fit
    assert not bool(DropPlan((1,), 5).fits(img_masks, text))  # drops the live slot
    assert bool(DropPlan((0, 2), 6).fits(img_masks, text))
    img_masks[2] = torch.tensor([False, True])  # slot 2 live in one sample: dropping it loses that sample's image
    assert not bool(DropPlan((0,), 6).fits(img_masks, text))


@pytest.mark.parametrize("bad, error", [(((1, 0), 4), ValueError), (((), 4), TypeError), (((0,), -1), TypeError),
                                        (([0], 4), TypeError), (((0, True), 4), TypeError)])
def test_drop_plan_rejects_malformed_plans(bad, error):
    from geoscaffold_kernels.integrations.lerobot import DropPlan

    with pytest.raises(error, match="DropPlan"):
        DropPlan(*bad)


def test_drop_padding_never_runs_the_vision_tower_on_dead_slots(policy, monkeypatch):
    """Camera slots masked for the whole batch are left out of ``embed_prefix`` (lossless, and cheaper)."""
    batch = batch_for(policy, seed=23)
    pwe = policy.model.paligemma_with_expert
    embedded: list[int] = []
    original = pwe.embed_image

    def counting(image):
        embedded.append(image.shape[0])
        return original(image)

    monkeypatch.setattr(pwe, "embed_image", counting)
    plain = sample(policy, batch)
    assert len(embedded) == CAMERAS
    embedded.clear()
    with enable_pruning(policy, ratio=0.0, drop_padding=True) as handle:
        dropped = sample(policy, batch)
        assert len(embedded) == CAMERAS - len(MASKED)
        embedded.clear()
        handle.pin_drop_plan(handle.last_drop_plan)
        torch.testing.assert_close(sample(policy, batch), dropped, atol=0, rtol=0)
        assert len(embedded) == CAMERAS - len(MASKED)
    torch.testing.assert_close(dropped, plain, atol=1e-5, rtol=0)


def test_select_action_through_the_policy(policy):
    """The policy-level entry (``select_action`` / ``predict_action_chunk``) prunes too."""
    batch = batch_for(policy, seed=17, masked=())
    observation = batch["observation"]
    torch.manual_seed(0)
    reference = policy.predict_action_chunk(observation)
    with enable_pruning(policy, ratio=0.0) as handle:
        torch.manual_seed(0)
        actions = policy.predict_action_chunk(observation)
        assert handle.last_indices is not None
    torch.testing.assert_close(actions, reference, atol=1e-5, rtol=0)
    policy.reset()
    with enable_pruning(policy, ratio=0.9):
        action = policy.select_action(observation)
    policy.reset()
    assert action.shape == (2, policy.config.output_features["action"].shape[0])
    assert bool(torch.isfinite(action).all())


def test_select_action_runs_a_missing_camera_in_the_last_slot(policy):
    """What ``DropPlan``'s docstring and the README say: through ``predict_action_chunk`` lerobot puts the
    cameras an observation has first, so without camera 1 of 3 the pinned plan keeps slots (0, 1)."""
    from geoscaffold_kernels.integrations.lerobot import DropPlan

    observation = batch_for(policy, seed=23, masked=(1,))["observation"]
    with enable_pruning(policy, ratio=0.8, drop_padding=True) as handle:
        torch.manual_seed(0)
        read = policy.predict_action_chunk(observation)
        assert handle.last_drop_plan.views == (0, 1)
        handle.pin_drop_plan(DropPlan((0, 1), MAX_LENGTH))
        torch.manual_seed(0)
        torch.testing.assert_close(policy.predict_action_chunk(observation), read, atol=1e-5, rtol=0)
        handle.pin_drop_plan(DropPlan((0, 2), MAX_LENGTH))
        with pytest.raises(ValueError, match="missing ones last"):
            policy.predict_action_chunk(observation)


def test_inner_model_and_batch_of_one():
    policy = tiny_policy("pi05")
    batch = batch_for(policy, seed=19, batch_size=1, prompts=(24,), masked=())
    with enable_pruning(policy.model, keep=20, method="stride") as handle:
        actions = sample(policy, batch)
    assert handle.last_indices.shape == (1, CAMERAS * 20)
    with masked_from_layer(policy, 2, pruned_mask(policy, handle.last_indices, CAMERAS * 256 + 24)):
        reference = sample(policy, batch)
    torch.testing.assert_close(actions, reference, atol=1e-4, rtol=0)


def test_bfloat16():
    policy = tiny_policy("pi05", "bfloat16")
    batch = batch_for(policy, seed=23)
    reference = sample(policy, batch)
    with enable_pruning(policy, ratio=0.0) as handle:
        keep_all = sample(policy, batch)
    # The same bfloat16 ops on the same data: equal up to bfloat16 rounding of gathered copies (none).
    torch.testing.assert_close(keep_all, reference, atol=1e-5, rtol=0)
    with enable_pruning(policy, ratio=0.8, attn_implementation="sdpa") as handle:
        pruned = sample(policy, batch)
    with masked_from_layer(policy, 2, pruned_mask(policy, handle.last_indices, CAMERAS * 256 + 24)):
        masked = sample(policy, batch)
    assert bool(torch.isfinite(pruned).all())
    torch.testing.assert_close(pruned, masked, atol=0.1, rtol=0.05)


def test_save_and_reload_prunes_the_same(tmp_path):
    from geoscaffold_kernels.lerobot_tools.build import load_policy

    policy = tiny_policy("pi05")
    policy.save_pretrained(tmp_path)
    reloaded = load_policy(tmp_path, "tiny")
    batch = batch_for(policy, seed=29)
    assert torch.equal(sample(reloaded, batch), sample(policy, batch))
    with enable_pruning(policy, ratio=0.875) as a, enable_pruning(reloaded, ratio=0.875) as b:
        torch.testing.assert_close(sample(reloaded, batch), sample(policy, batch), atol=0, rtol=0)
        assert torch.equal(a.last_indices, b.last_indices)


def test_compiled_sample_actions_has_no_graph_break(policy):
    batch = batch_for(policy, seed=31)
    with enable_pruning(policy, ratio=0.8, drop_padding=False):
        explained = torch._dynamo.explain(policy.model.sample_actions)(**batch["model_inputs"], num_steps=2)
    assert explained.graph_break_count == 0, [b.reason for b in explained.break_reasons]


def test_compiled_no_recompile_across_observations_and_disable():
    """A compiled ``sample_actions`` (as lerobot's compile_model does) traces once for new observations."""
    from torch._dynamo.utils import counters

    policy = tiny_policy("pi05")
    torch._dynamo.reset()
    compiled = torch.compile(policy.model.sample_actions, backend="eager")
    with enable_pruning(policy, ratio=0.8):
        counters.clear()
        outs = []
        for seed in (37, 41, 43):
            batch = batch_for(policy, seed=seed)
            outs.append((compiled(**batch["model_inputs"], num_steps=2),
                         policy.model.sample_actions(**batch["model_inputs"], num_steps=2)))
        assert counters["stats"]["unique_graphs"] == 1, dict(counters["stats"])
    for got, want in outs:
        torch.testing.assert_close(got, want, atol=1e-5, rtol=0)
    # After disable() the compiled function must not replay the pruned graph.
    batch = batch_for(policy, seed=47)
    torch.testing.assert_close(compiled(**batch["model_inputs"], num_steps=2),
                               policy.model.sample_actions(**batch["model_inputs"], num_steps=2),
                               atol=1e-5, rtol=0)
    torch._dynamo.reset()


def test_errors(policy, monkeypatch):
    depth = len(layers_of(policy)[0])
    with pytest.raises(ValueError, match="layer"):
        enable_pruning(policy, ratio=0.5, layer=depth)
    with pytest.raises(ValueError, match="layer"):
        enable_pruning(policy, ratio=0.5, layer=0)
    with pytest.raises(TypeError, match="layer"):
        enable_pruning(policy, ratio=0.5, layer=2.0)
    with pytest.raises(ValueError, match="ratio"):
        enable_pruning(policy, ratio=1.0)
    with pytest.raises(ValueError, match="exactly one"):
        enable_pruning(policy)
    with pytest.raises(ValueError, match="exactly one"):
        enable_pruning(policy, ratio=0.5, keep=3)
    with pytest.raises(ValueError, match="keep"):
        enable_pruning(policy, keep=257)
    with pytest.raises(ValueError, match="method"):
        enable_pruning(policy, ratio=0.5, method="nope")
    with pytest.raises(ValueError, match="attn_implementation"):
        enable_pruning(policy, ratio=0.5, attn_implementation="flash_attention_2")
    with pytest.raises(ValueError, match="length_multiple"):
        enable_pruning(policy, ratio=0.5, length_multiple=0)
    with pytest.raises(TypeError, match="length_multiple"):
        enable_pruning(policy, ratio=0.5, length_multiple=8.0)
    with pytest.raises(TypeError, match="policy"):
        enable_pruning(torch.nn.Linear(2, 2), ratio=0.5)
    handle = enable_pruning(policy, ratio=0.5)
    try:
        assert isinstance(handle, PruningHandle)
        with pytest.raises(RuntimeError, match="already enabled"):
            enable_pruning(policy, ratio=0.5)
    finally:
        handle.disable()
    import importlib.metadata

    monkeypatch.setattr(importlib.metadata, "version", lambda name: "0.5.2")
    with pytest.raises(RuntimeError, match="lerobot"):
        enable_pruning(policy, ratio=0.5)


@pytest.mark.parametrize(("cameras", "masked"), [(1, ()), (2, (0,))], ids=["V1", "V2-slot0-masked"])
def test_other_camera_counts(cameras, masked):
    from geoscaffold_kernels.lerobot_tools.inputs import make_batch

    policy = tiny_policy("pi05")
    batch = make_batch(policy, 2, cameras, masked, (4, 20), seed=53, max_length=24)
    reference = sample(policy, batch)
    with enable_pruning(policy, ratio=0.0):
        torch.testing.assert_close(sample(policy, batch), reference, atol=1e-5, rtol=0)
    with enable_pruning(policy, ratio=0.85) as handle:
        actions = sample(policy, batch)
    assert handle.last_indices.shape == (2, cameras * keep_count(256, 0.85))
    pruned = torch.zeros(2, cameras * 256 + 24, dtype=torch.bool)
    pruned[:, : cameras * 256] = True
    pruned = pruned.scatter(1, handle.last_indices, False)
    with masked_from_layer(policy, 2, pruned):
        torch.testing.assert_close(actions, sample(policy, batch), atol=1e-4, rtol=0)


def test_grid_mismatch_is_a_clear_error():
    from geoscaffold_kernels.lerobot_tools.inputs import make_batch

    policy = tiny_policy("pi05")
    batch = make_batch(policy, 1, 1, (), (5,), seed=59, max_length=24)
    with enable_pruning(policy, ratio=0.5) as handle, pytest.raises(ValueError, match="grid"):
        # a vision config that disagrees with the prefix the images produced
        handle.config = dataclasses.replace(handle.config, grid=(8, 8), regions=(2, 2))
        sample(policy, batch)


def _denoise_after_replayed_prefill(policy, runner) -> torch.Tensor:
    """Capture the (pruned) prefill in a CUDA graph, replay it once and denoise from the replayed cache."""
    prefix = runner.encode()
    kwargs = runner.prefill_inputs(prefix)
    forward = policy.model.paligemma_with_expert.forward
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):  # warm-up off the capture stream: lazily made tables exist before capture
        for _ in range(3):
            forward(**kwargs)
    torch.cuda.current_stream().wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        _, cache = forward(**kwargs)
    graph.replay()
    return runner.denoise(prefix[1], cache)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_pruned_prefill_replays_in_a_cuda_graph():
    from geoscaffold_kernels.lerobot_tools.build import build_pi05
    from geoscaffold_kernels.lerobot_tools.inputs import make_batch
    from geoscaffold_kernels.lerobot_tools.timing import StageRunner

    policy = build_pi05("tiny", device="cuda")
    batch = make_batch(policy, 2, 3, (1,), (7, 15), seed=61, max_length=24)
    with enable_pruning(policy, ratio=0.8):
        runner = StageRunner(policy, batch["model_inputs"], num_steps=3)
        eager = runner.total()
        replayed = _denoise_after_replayed_prefill(policy, runner)
    torch.testing.assert_close(replayed, eager, atol=1e-4, rtol=0)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_drop_padding_replays_in_a_cuda_graph_under_a_pinned_plan():
    from geoscaffold_kernels.lerobot_tools.build import build_pi05
    from geoscaffold_kernels.lerobot_tools.inputs import make_batch
    from geoscaffold_kernels.lerobot_tools.timing import StageRunner

    policy = build_pi05("tiny", device="cuda")
    batch = make_batch(policy, 2, 3, (1,), (7, 15), seed=63, max_length=24)
    with enable_pruning(policy, ratio=0.8, drop_padding=True) as handle:
        runner = StageRunner(policy, batch["model_inputs"], num_steps=3)
        eager = runner.total()
        handle.pin_drop_plan(handle.last_drop_plan)
        replayed = _denoise_after_replayed_prefill(policy, runner)
        assert bool(handle.last_plan_fits)
    torch.testing.assert_close(replayed, eager, atol=1e-4, rtol=0)


def test_stage_runner_prunes_every_prefill_and_denoise():
    """The timing harness (and CUDA-graph capture) call the prefill repeatedly after one embed_prefix."""
    from geoscaffold_kernels.lerobot_tools.timing import StageRunner, time_stages

    policy = tiny_policy("pi05")
    batch = batch_for(policy, seed=67)
    with enable_pruning(policy, ratio=0.9) as handle:
        runner = StageRunner(policy, batch["model_inputs"], num_steps=3)
        total = runner.total()
        prefix = runner.encode()
        caches = [runner.prefill(prefix) for _ in range(2)]
        depth = len(layers_of(policy)[0])
        for cache in caches:
            assert [layer.keys.shape[-2] for layer in cache.layers] == handle.last_lengths
            assert handle.last_lengths[-1] < handle.last_lengths[0]
        torch.testing.assert_close(runner.denoise(prefix[1], caches[-1]), total, atol=1e-6, rtol=0)
        stages = time_stages(policy, batch["model_inputs"], num_steps=2, warmup=0, iters=1)
    assert len(handle.last_lengths) == depth
    assert set(stages) == {"encode_ms", "prefill_ms", "denoise_ms", "total_ms"}
    assert all(v > 0 for v in stages.values())


def test_lerobots_compile_model_path(monkeypatch):
    """``compile_model=True``: lerobot wraps the bound ``sample_actions`` in ``torch.compile`` at construction.

    Inductor on a CPU box takes minutes for the first call, so lerobot's ``torch.compile`` call is routed to
    dynamo's "eager" backend: the tracing (graph breaks, guards, recompiles) is the same.
    """
    from torch._dynamo.utils import counters

    from geoscaffold_kernels.lerobot_tools.build import build_pi05

    real_compile = torch.compile
    requested = []

    def compile_eagerly(fn, *, mode=None, **kwargs):
        requested.append(mode)
        return real_compile(fn, backend="eager")

    monkeypatch.setattr(torch, "compile", compile_eagerly)
    torch._dynamo.reset()
    compiled = build_pi05("tiny", compile_model=True, compile_mode="max-autotune")
    eager = tiny_policy("pi05")
    assert requested == ["max-autotune"] * 2  # sample_actions and forward
    with enable_pruning(compiled, ratio=0.875, record=True) as a, enable_pruning(eager, ratio=0.875) as b:
        counters.clear()
        for seed in (71, 73, 79):
            batch = batch_for(compiled, seed=seed)
            torch.testing.assert_close(sample(compiled, batch), sample(eager, batch), atol=1e-5, rtol=0)
            assert torch.equal(a.last_indices, b.last_indices)
        assert counters["stats"]["unique_graphs"] == 1, dict(counters["stats"])
        assert not counters["graph_break"], dict(counters["graph_break"])
    batch = batch_for(compiled, seed=83)
    torch.testing.assert_close(sample(compiled, batch), sample(eager, batch), atol=1e-5, rtol=0)
    torch._dynamo.reset()


def _tensors_in(obj: object, depth: int = 3) -> list[str]:
    """Names of the tensors reachable from ``obj``'s attributes (lists, tuples, dicts, dataclasses)."""
    found: list[str] = []

    def walk(value: object, name: str, level: int) -> None:
        if isinstance(value, torch.Tensor):
            found.append(name)
        elif level > 0 and isinstance(value, (list, tuple)):
            for i, item in enumerate(value):
                walk(item, f"{name}[{i}]", level - 1)
        elif level > 0 and isinstance(value, dict):
            for key, item in value.items():
                walk(item, f"{name}[{key!r}]", level - 1)
        elif level > 0 and dataclasses.is_dataclass(value) and not isinstance(value, type):
            for f in dataclasses.fields(value):
                walk(getattr(value, f.name), f"{name}.{f.name}", level - 1)

    for key, value in vars(obj).items():
        if key != "model":
            walk(value, key, depth)
    return found


@pytest.mark.parametrize("drop_padding", [False, True])
def test_compiled_calls_leave_no_tensor_on_the_handle(drop_padding):
    """Nothing of a compiled call outlives it on the handle (no CUDA-graph pool memory pinned), unless
    ``record=True``, which keeps the indices and the attention."""
    policy = tiny_policy("pi05")
    torch._dynamo.reset()
    compiled = torch.compile(policy.model.sample_actions, backend="eager")
    batch = batch_for(policy, seed=89)
    from geoscaffold_kernels.integrations.lerobot import DropPlan

    plan = DropPlan(tuple(v for v in range(CAMERAS) if v not in MASKED), 24) if drop_padding else None
    with enable_pruning(policy, ratio=0.8, drop_padding=drop_padding, drop_plan=plan) as handle:
        compiled(**batch["model_inputs"], num_steps=2)
        assert handle.last_lengths and handle.last_lengths[-1] < handle.last_lengths[0]
        assert _tensors_in(handle) == []
    torch._dynamo.reset()
    with enable_pruning(policy, ratio=0.8, drop_padding=drop_padding, drop_plan=plan, record=True) as handle:
        compiled = torch.compile(policy.model.sample_actions, backend="eager")
        compiled(**batch["model_inputs"], num_steps=2)
        kept = _tensors_in(handle)
        assert "last_indices" in kept and "last_attention" in kept
        assert handle.last_indices.shape == (2, (CAMERAS - len(MASKED) if drop_padding else CAMERAS) * 51)
    torch._dynamo.reset()


def test_drop_padding_under_compile_without_a_pinned_plan_is_a_clear_error():
    policy = tiny_policy("pi05")
    torch._dynamo.reset()
    compiled = torch.compile(policy.model.sample_actions, backend="eager", fullgraph=True)
    batch = batch_for(policy, seed=97)
    with enable_pruning(policy, ratio=0.8, drop_padding=True), pytest.raises(Exception, match="pinned plan"):
        compiled(**batch["model_inputs"], num_steps=2)
    torch._dynamo.reset()


def test_handle_ownership():
    """A handle undoes only its own patch; a stale handle's disable() is a no-op; a patch stacked on top of
    ours makes disable() refuse instead of leaving a half-patched model."""
    policy = tiny_policy("pi05")
    model = policy.model
    batch = batch_for(policy, seed=101)
    plain = sample(policy, batch)
    h1 = enable_pruning(policy, ratio=0.5)
    h1.disable()
    h2 = enable_pruning(policy, ratio=0.8)
    h1.disable()  # stale: must not touch h2's patch
    assert h2.enabled and "embed_prefix" in model.__dict__
    with pytest.raises(RuntimeError, match="already enabled"):
        enable_pruning(policy, ratio=0.9)
    pruned = sample(policy, batch)
    assert not torch.allclose(pruned, plain)
    # another library patches on top of us: disable() refuses and changes nothing
    ours = model.denoise_step
    model.denoise_step = lambda *a, **k: ours(*a, **k)
    with pytest.raises(RuntimeError, match="replaced after"):
        h2.disable()
    assert h2.enabled and "forward" in model.paligemma_with_expert.__dict__
    model.denoise_step = ours
    h2.disable()
    h2.disable()  # idempotent
    assert not {"embed_prefix", "denoise_step", "_geoscaffold_pruning"} & set(model.__dict__)
    assert "forward" not in model.paligemma_with_expert.__dict__
    torch.testing.assert_close(sample(policy, batch), plain, atol=0, rtol=0)
    with enable_pruning(policy, ratio=0.8) as h3:  # a fresh handle works after all that
        torch.testing.assert_close(sample(policy, batch), pruned, atol=0, rtol=0)
    assert not h3.enabled


def test_enable_time_validation(policy):
    """Everything is checked when pruning is enabled, never on the first call."""
    from geoscaffold_kernels.integrations.lerobot import DropPlan

    side = tokens_per_view(policy) ** 0.5
    with pytest.raises(ValueError, match="regions"):
        enable_pruning(policy, ratio=0.5, regions=(int(side) + 1, 2))
    with pytest.raises(TypeError, match="generator"):
        enable_pruning(policy, ratio=0.5, method="random", generator=42)
    with pytest.raises(TypeError, match="drop_plan"):
        enable_pruning(policy, ratio=0.5, drop_padding=True, drop_plan=((0,), 8))
    with pytest.raises(ValueError, match="camera slot"):
        enable_pruning(policy, ratio=0.5, drop_padding=True, drop_plan=DropPlan((0, CAMERAS), 8))
    with pytest.raises(ValueError, match="tokenizer_max_length"):
        enable_pruning(policy, ratio=0.5, drop_padding=True, drop_plan=DropPlan((0,), 10_000))
    with pytest.raises(ValueError, match="drop_padding=True"):
        enable_pruning(policy, ratio=0.5, drop_plan=DropPlan((0,), 8))
    with pytest.raises(TypeError, match="drop_padding"):
        enable_pruning(policy, ratio=0.5, drop_padding="yes")
    assert "_geoscaffold_pruning" not in policy.model.__dict__  # nothing half-installed


def test_the_integration_does_not_import_the_tools():
    """Builders, batches and timing live in ``lerobot_tools`` for tests / CLI / benchmarks only."""
    code = ("import sys, geoscaffold_kernels.integrations.lerobot as m; "
            "assert not [k for k in sys.modules if k.startswith('geoscaffold_kernels.lerobot_tools')], sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


# max-autotune-no-cudagraphs: inductor's GEMM autotuning around the op (on the CPU its C++ GEMM templates, about
# two minutes), the code generation that differs from "default"; "max-autotune" on the CPU is the same program
@pytest.mark.parametrize("mode", ["default", "max-autotune-no-cudagraphs"])
def test_lerobots_compile_model_with_inductor_on_cpu(mode):
    """lerobot's own ``compile_model=True`` with the real inductor backend (CPU: no CUDA graphs): one graph
    across observations, no graph break, pruned actions equal the eager pruned call."""
    from torch._dynamo.utils import counters

    from geoscaffold_kernels.integrations.lerobot import DropPlan
    from geoscaffold_kernels.lerobot_tools.build import build_pi05

    torch._dynamo.reset()
    compiled = build_pi05("tiny", compile_model=True, compile_mode=mode)
    eager = tiny_policy("pi05")
    plan = DropPlan(tuple(v for v in range(CAMERAS) if v not in MASKED), 24)
    with (enable_pruning(compiled, ratio=0.8, drop_padding=True, drop_plan=plan),
          enable_pruning(eager, ratio=0.8, drop_padding=True, drop_plan=plan) as reference):
        counters.clear()
        for seed in (103, 107):
            batch = batch_for(compiled, seed=seed)
            got = compiled.model.sample_actions(**batch["model_inputs"], num_steps=2)
            want = eager.model.sample_actions(**batch["model_inputs"], num_steps=2)
            torch.testing.assert_close(got, want, atol=1e-4, rtol=0)
            assert reference.last_lengths[-1] < reference.last_lengths[0]
        assert counters["stats"]["unique_graphs"] == 1, dict(counters["stats"])
        assert not counters["graph_break"], dict(counters["graph_break"])
    torch._dynamo.reset()
