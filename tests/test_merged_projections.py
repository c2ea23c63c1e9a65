"""``MergedProjections``: the action expert's q / k / v and gate / up as one GEMM each, while a graph records (CPU).

What ``capture_sample_actions(merge_projections=True)`` relies on: the stacked weights share the Linears' storage
(nothing held twice; eager calls, ``state_dict`` and in-place loads unchanged), the routed call runs fewer GEMMs
and equals lerobot's call to rounding (pruned or not, compiled blocks or not), a replaced parameter is seen, and
``disable()`` leaves every parameter in its own storage again.
"""

from __future__ import annotations

import copy

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

pytest.importorskip("lerobot")
pytest.importorskip("transformers")

from lerobot_fixtures import NUM_STEPS, batch_for, tiny_policy
from test_whole_call_graph import CpuReplay

from geoscaffold_kernels.integrations.lerobot import capture_sample_actions, enable_pruning
from geoscaffold_kernels.integrations.lerobot.merged_projections import MergedProjections

pytestmark = pytest.mark.lerobot


class _Gemms(TorchDispatchMode):
    """Counts the matrix products run (``linear`` decomposes to ``mm`` / ``addmm`` on the CPU)."""

    OPS = frozenset({torch.ops.aten.mm.default, torch.ops.aten.addmm.default, torch.ops.aten.bmm.default})

    def __init__(self) -> None:
        super().__init__()
        self.count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.count += func in self.OPS
        return func(*args, **(kwargs or {}))


def _inputs(policy, seed, **kwargs):
    return batch_for(policy, seed=seed, **kwargs)["model_inputs"]


def _expert_layers(policy):
    return policy.model.paligemma_with_expert.gemma_expert.model.layers


@pytest.mark.parametrize("kind", ["pi05", "pi0"])
def test_the_stacks_are_the_parameters_and_eager_calls_do_not_change(kind):
    policy = copy.deepcopy(tiny_policy(kind))
    inputs = _inputs(policy, 21)
    layers = _expert_layers(policy)
    before = {name: p.detach().clone() for name, p in policy.model.named_parameters()}
    with torch.no_grad():
        want = policy.model.sample_actions(**inputs, num_steps=NUM_STEPS)
        merged = MergedProjections(policy)
        assert len(merged.groups) == 2 * len(layers) and "of 3" in repr(merged) and "of 2" in repr(merged)
        attention = layers[0].self_attn
        stack = merged.groups[0].weight
        assert stack.shape[0] == sum(m.out_features for m in (attention.q_proj, attention.k_proj, attention.v_proj))
        assert attention.k_proj.weight.untyped_storage().data_ptr() == stack.untyped_storage().data_ptr()
        assert merged.nbytes == sum(m.weight.numel() * m.weight.element_size()
                                    for g in merged.groups for m in g.members)
        assert all(torch.equal(p, before[name]) for name, p in policy.model.named_parameters())
        assert torch.equal(policy.model.sample_actions(**inputs, num_steps=NUM_STEPS), want)  # outside active()
        merged.undo()
    assert all(torch.equal(p, before[name]) for name, p in policy.model.named_parameters())
    assert attention.k_proj.weight.untyped_storage().data_ptr() != stack.untyped_storage().data_ptr()


@pytest.mark.parametrize(("kind", "pruning"), [("pi05", "unpruned"), ("pi05", "geoscaffold"), ("pi0", "unpruned")])
def test_inside_active_the_groups_run_as_one_gemm_and_the_actions_equal_lerobots(kind, pruning):
    policy = copy.deepcopy(tiny_policy(kind))
    model = policy.model
    inputs = _inputs(policy, 22)
    handle = enable_pruning(policy, ratio=0.8) if pruning != "unpruned" else None
    try:
        with torch.no_grad():
            plain, merged_gemms = _Gemms(), _Gemms()
            with plain:
                want = model.sample_actions(**inputs, num_steps=NUM_STEPS)
            merged = MergedProjections(policy)
            with merged.active(), merged_gemms:
                got = model.sample_actions(**inputs, num_steps=NUM_STEPS)
            assert all(type(m) is torch.nn.Linear for g in merged.groups for m in g.members)  # plain again
    finally:
        if handle is not None:
            handle.disable()
    # per expert layer and denoise step: 3 GEMMs (q, k, v) become 1 and 2 (gate, up) become 1
    assert plain.count - merged_gemms.count == 3 * len(_expert_layers(policy)) * NUM_STEPS
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def _tower_layers(policy):
    return policy.model.paligemma_with_expert.paligemma.model.vision_tower.vision_model.encoder.layers


def _slots(inputs):
    return len(inputs["images"])


def _language_layers(policy):
    return policy.model.paligemma_with_expert.paligemma.model.language_model.layers


@pytest.mark.parametrize(("kind", "pruning"), [("pi05", "unpruned"), ("pi05", "geoscaffold"),
                                               ("pi05", "drop_padding"), ("pi0", "unpruned")])
def test_scope_all_merges_the_language_models_groups_too(kind, pruning, monkeypatch):
    """scope="all": the prefill's q / k / v and gate / up and the vision tower's q / k / v (biases stacked too)
    run as one GEMM each as well (the pruned prefill's anchor query recomputation included: its stacked GEMM
    replaces the q GEMM one for one), and the actions equal lerobot's to rounding."""
    from geoscaffold_kernels.integrations.lerobot import merged_projections

    # (the fixture's B * P rows pass the real limit: without one, every group here merges)
    monkeypatch.setattr(merged_projections, "LANGUAGE_MLP_MAX_ROWS", None)
    policy = copy.deepcopy(tiny_policy(kind))
    model = policy.model
    inputs = _inputs(policy, 24)
    handle = None
    if pruning != "unpruned":
        handle = enable_pruning(policy, ratio=0.8, drop_padding=pruning == "drop_padding")
    try:
        with torch.no_grad():
            if pruning == "drop_padding":
                model.sample_actions(**inputs, num_steps=NUM_STEPS)
                handle.pin_drop_plan(handle.last_drop_plan)
            plain, merged_gemms = _Gemms(), _Gemms()
            with plain:
                want = model.sample_actions(**inputs, num_steps=NUM_STEPS)
            merged = MergedProjections(policy, scope="all")
            language = {id(m) for layer in _language_layers(policy) for m in layer.modules()}
            tower = {id(m) for m in model.paligemma_with_expert.paligemma.model.vision_tower.modules()}
            in_language = [all(id(m) in language for m in g.members) for g in merged.groups]
            in_tower = [g for g in merged.groups if all(id(m) in tower for m in g.members)]
            assert sum(in_language) == 2 * len(_language_layers(policy)) and "'all'" in repr(merged)
            assert len(in_tower) == len(_tower_layers(policy))
            assert all(g.bias is not None and g.bias.shape == (g.weight.shape[0],) for g in in_tower)
            with merged.active(), merged_gemms:
                got = model.sample_actions(**inputs, num_steps=NUM_STEPS)
            merged.undo()
    finally:
        if handle is not None:
            handle.disable()
    # SigLIP: 2 of 3 GEMMs saved per layer and encoded slot (the dead slots of a pinned plan are not encoded)
    slots = len(handle.pinned_drop_plan.views) if pruning == "drop_padding" else _slots(inputs)
    expected = (3 * (len(_expert_layers(policy)) * NUM_STEPS + len(_language_layers(policy)))
                + 2 * len(_tower_layers(policy)) * slots)
    assert plain.count - merged_gemms.count == expected
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="scope"):
        MergedProjections(policy, scope="vlm")


def test_above_max_rows_the_language_models_gate_up_run_apart(monkeypatch):
    """LANGUAGE_MLP_MAX_ROWS: a prefill longer than it runs the language model's gate / up apart (slower
    stacked at ~1000 rows), its q / k / v still stacked; the expert's groups have no limit."""
    from geoscaffold_kernels.integrations.lerobot import merged_projections

    policy = copy.deepcopy(tiny_policy("pi05"))
    inputs = _inputs(policy, 25)
    with torch.no_grad():
        plain, limited = _Gemms(), _Gemms()
        with plain:
            want = policy.model.sample_actions(**inputs, num_steps=NUM_STEPS)
        monkeypatch.setattr(merged_projections, "LANGUAGE_MLP_MAX_ROWS", 3)  # below the fixture's prefix
        merged = MergedProjections(policy, scope="all")
        limits = {g.max_rows for g in merged.groups}
        assert limits == {None, 3}
        assert all((g.max_rows == 3) == (type(g.members[0]).__name__ == "Linear" and g.members[0] in
                                          [layer.mlp.gate_proj for layer in _language_layers(policy)])
                   for g in merged.groups)
        with merged.active(), limited:
            got = policy.model.sample_actions(**inputs, num_steps=NUM_STEPS)
        merged.undo()
    expected = (3 * len(_expert_layers(policy)) * NUM_STEPS + 2 * len(_language_layers(policy))
                + 2 * len(_tower_layers(policy)) * _slots(inputs))
    assert plain.count - limited.count == expected
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_a_member_called_out_of_turn_computes_its_own():
    policy = copy.deepcopy(tiny_policy("pi05"))
    merged = MergedProjections(policy)
    attention = _expert_layers(policy)[0].self_attn
    x, other = torch.randn(2, 5, attention.q_proj.in_features), torch.randn(2, 5, attention.q_proj.in_features)
    with torch.no_grad():
        want = [torch.nn.functional.linear(x, m.weight) for m in (attention.q_proj, attention.k_proj, attention.v_proj)]
        with merged.active():
            attention.q_proj(x)
            wrong_input = attention.k_proj(other)  # another tensor: its own GEMM, not x's slice
            v_first = attention.v_proj(x)  # v before k: out of turn, its own GEMM
            k = attention.k_proj(x)  # k's turn on x: the slice
    torch.testing.assert_close(wrong_input, torch.nn.functional.linear(other, attention.k_proj.weight))
    torch.testing.assert_close(v_first, want[2])
    torch.testing.assert_close(k, want[1])


def test_loads_update_the_stack_and_replaced_parameters_are_seen():
    policy = copy.deepcopy(tiny_policy("pi05"))
    model = policy.model
    inputs = _inputs(policy, 23)
    # (without the time table, whose own check would capture again after any load: here the stack alone is tested)
    with torch.no_grad(), CpuReplay(policy, merge_projections=True, precompute_time_conditioning=False) as graphs:
        first = model.sample_actions(**inputs, num_steps=NUM_STEPS)
        torch.testing.assert_close(first, graphs._eager(**inputs, num_steps=NUM_STEPS), atol=1e-5, rtol=1e-5)
        state = {k: v * 1.5 if "gemma_expert" in k and "up_proj" in k else v for k, v in model.state_dict().items()}
        model.load_state_dict(state)  # in place: the stack holds the new values
        loaded = model.sample_actions(**inputs, num_steps=NUM_STEPS)
        assert graphs.stats.last == "replay"
        torch.testing.assert_close(loaded, graphs._eager(**inputs, num_steps=NUM_STEPS), atol=1e-5, rtol=1e-5)
        assert not torch.allclose(loaded, first)
        mlp = _expert_layers(policy)[1].mlp
        mlp.gate_proj.weight = torch.nn.Parameter(mlp.gate_proj.weight.detach() * 2)  # replaced: the stack is stale
        assert not graphs.projections.intact()
        replaced = model.sample_actions(**inputs, num_steps=NUM_STEPS)
        assert graphs.stats.recaptures == 1 and graphs.stats.last == "capture" and graphs.projections.intact()
        torch.testing.assert_close(replaced, graphs._eager(**inputs, num_steps=NUM_STEPS), atol=1e-5, rtol=1e-5)
        stacks = [g.weight for g in graphs.projections.groups]
    assert all(m.weight.untyped_storage().data_ptr() not in {s.untyped_storage().data_ptr() for s in stacks}
               for m in mlp.modules() if isinstance(m, torch.nn.Linear))  # disable() separated them
    with pytest.raises(ValueError, match="merge_projections"):
        capture_sample_actions(policy, merge_projections="yes")
    with pytest.raises(TypeError, match="merge_projections"):
        capture_sample_actions(policy, merge_projections=1)
    merged = MergedProjections(policy)
    _expert_layers(policy)[0].self_attn.v_proj.weight = torch.nn.Parameter(torch.zeros(1))
    with pytest.raises(RuntimeError, match="replaced since they were merged"), merged.active():
        pass
