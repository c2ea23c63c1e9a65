"""Workspaces first needed during a CUDA-graph capture, checked on CPU with the capture simulated.

PyTorch's documented capture recipe warms up on a side stream and then captures on ``torch.cuda.graph``'s
own stream. The kernel's arrival counters are per stream, so that stream has none yet: the capture must get
counters of its own, made inside it and never cached (a cached tensor from a graph's pool would be memory the
pool hands out again). The real capture runs in tests/test_gpu_graphs.py and tests/test_transformers_gpu.py.
"""

from __future__ import annotations

import pytest
import torch
from sweep import Case, make_inputs

import reference
from geoscaffold_kernels import device_cache


@pytest.fixture
def capturing(monkeypatch: pytest.MonkeyPatch) -> dict:
    """Every device looks mid-capture; the workspace cache starts empty. Returns the (patched) cache."""
    workspaces: dict = {}
    monkeypatch.setattr(device_cache, "_workspaces", workspaces)
    monkeypatch.setattr(device_cache, "stream_is_capturing", lambda device: True)
    return workspaces


def test_a_workspace_first_needed_in_capture_is_made_there_and_not_cached(capturing: dict) -> None:
    made: list[str] = []

    def make() -> str:
        made.append("cached")
        return "cached"

    def in_capture() -> str:
        made.append("in capture")
        return "in capture"

    assert device_cache.cached_on_device(("w",), make, "cpu", in_capture=in_capture) == "in capture"
    assert device_cache.cached_on_device(("w",), make, "cpu", in_capture=in_capture) == "in capture"
    assert capturing == {} and made == ["in capture", "in capture"]


def test_a_workspace_cached_before_the_capture_is_reused_in_it(capturing: dict,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(device_cache, "stream_is_capturing", lambda device: False)
    first = device_cache.cached_on_device(("w",), lambda: ["warm-up"], "cpu", in_capture=lambda: ["capture"])
    monkeypatch.setattr(device_cache, "stream_is_capturing", lambda device: True)
    assert device_cache.cached_on_device(("w",), lambda: ["new"], "cpu", in_capture=lambda: ["capture"]) is first


def test_the_kernel_in_a_capture_without_warm_up_counters_is_exact(capturing: dict) -> None:
    from geoscaffold_kernels.launch import select_triton

    case = Case(method="geoscaffold", grid=(16, 16), regions=(4, 4), keep=13, B=2, V=2, H=2, Tq=9)
    attn, query_mask = make_inputs(case, seed=3)
    for _ in range(2):  # the second call must not find counters left over from the first
        out = torch.full((case.B, case.V * case.keep), -1, dtype=torch.long)
        select_triton(attn, query_mask, keep=case.keep, grid=case.grid, num_views=case.V, method=case.method,
                      regions=case.regions, rho=case.rho, out=out)
        assert torch.equal(out, reference.select(attn, query_mask=query_mask, **case.select_kwargs()))
    assert not any(key[0] == "arrival_counters" for key in capturing), "counters were cached mid-capture"
