"""``integrations.inductor_fixes``: which compile modes get the split-scan fix, and that every way a user builds a
compiled pi0 / pi0.5 applies it before lerobot's first (compiling) call. The fix itself (a tuned scan kept in
bounds) needs Triton on a GPU: ``tests/test_gpu_fast_path.py::test_split_scan_fix_keeps_a_tuned_scan_in_bounds``."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from torch._inductor import config as inductor_config

from geoscaffold_kernels.integrations.inductor_fixes import (
    WIDE_SPLIT_SCAN_RBLOCK,
    fix_for_compile_mode,
    tunes_block_sizes,
    widen_split_scan_workspace,
)

TORCH_DEFAULT = 256  # torch 2.11's min_split_scan_rblock


@pytest.fixture(autouse=True)
def torch_defaults():
    """Each test starts from torch's setting and leaves it (and the float32 precision lerobot sets) as found."""
    precision = torch.get_float32_matmul_precision()
    with inductor_config.patch({"triton.min_split_scan_rblock": TORCH_DEFAULT}):
        yield
    torch.set_float32_matmul_precision(precision)


@pytest.mark.parametrize(("mode", "tunes"), [("max-autotune", True), ("max-autotune-no-cudagraphs", True),
                                             ("reduce-overhead", False), ("default", False), (None, False),
                                             ("not-a-mode", False)])
def test_block_tuning_modes_are_torchs(mode, tunes):
    assert tunes_block_sizes(mode) is tunes


def test_coordinate_descent_turned_on_process_wide_counts_for_every_mode():
    with inductor_config.patch({"coordinate_descent_tuning": True}):
        assert tunes_block_sizes("default") and tunes_block_sizes(None)


def test_widening_returns_the_previous_value_and_is_idempotent():
    assert widen_split_scan_workspace() == TORCH_DEFAULT
    assert inductor_config.triton.min_split_scan_rblock == WIDE_SPLIT_SCAN_RBLOCK
    assert widen_split_scan_workspace() == WIDE_SPLIT_SCAN_RBLOCK
    assert inductor_config.triton.min_split_scan_rblock == WIDE_SPLIT_SCAN_RBLOCK


@pytest.mark.parametrize(("fields", "applied"), [
    ({"compile_model": True, "compile_mode": "max-autotune"}, True),
    ({"compile_model": True, "compile_mode": "reduce-overhead"}, False),
    ({"compile_model": False, "compile_mode": "max-autotune"}, False),  # lerobot's default mode, not compiling
    ({}, False),  # not a lerobot config
])
def test_fix_follows_the_policy_config(fields, applied):
    assert fix_for_compile_mode(SimpleNamespace(**fields)) is applied
    assert (inductor_config.triton.min_split_scan_rblock == WIDE_SPLIT_SCAN_RBLOCK) is applied


@pytest.mark.lerobot
@pytest.mark.parametrize("mode", ["max-autotune", "reduce-overhead"])
def test_enable_pruning_applies_it_before_the_first_compiled_call(mode):
    pytest.importorskip("lerobot")
    from geoscaffold_kernels.integrations.lerobot import enable_pruning
    from geoscaffold_kernels.lerobot_tools.build import build_pi05

    policy = build_pi05("tiny")  # eager build: only enable_pruning can have applied the fix below
    policy.config.compile_model, policy.config.compile_mode = True, mode
    assert inductor_config.triton.min_split_scan_rblock == TORCH_DEFAULT
    with enable_pruning(policy, ratio=0.8):
        assert (inductor_config.triton.min_split_scan_rblock == WIDE_SPLIT_SCAN_RBLOCK) is tunes_block_sizes(mode)
    # kept after disable(): lerobot's unpruned program compiled next has the same scan
    assert (inductor_config.triton.min_split_scan_rblock == WIDE_SPLIT_SCAN_RBLOCK) is tunes_block_sizes(mode)


@pytest.mark.lerobot
def test_compiled_builds_get_it_for_the_unpruned_baseline_too():
    pytest.importorskip("lerobot")
    from geoscaffold_kernels.lerobot_tools.build import build_pi05

    policy = build_pi05("tiny", compile_model=True, compile_mode="max-autotune-no-cudagraphs")
    assert hasattr(policy.model.sample_actions, "_torchdynamo_orig_callable")  # lerobot wrapped it, lazily
    assert inductor_config.triton.min_split_scan_rblock == WIDE_SPLIT_SCAN_RBLOCK
