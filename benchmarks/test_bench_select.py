"""pytest-benchmark suite of the selection op (the same contenders as bench_kernel.py, in pytest-benchmark form).

    python -m pytest benchmarks/test_bench_select.py --benchmark-enable                  # GPU: fused kernel etc.
    python -m pytest benchmarks/test_bench_select.py --benchmark-enable -k "torch or oracle"   # any machine

Not collected by the test suite (``testpaths = tests``): timings are claims for the benchmark tables, never
assertions. Each round synchronizes the device, so a round is one selection call end to end (plain launch,
host time included); ``bench_kernel.py`` reports device medians and CUDA-graph replays with do_bench.
Shapes: pi0.5 at B = 1 (V = 3, Tq = 200, 16x16, keep 51) and the large B = 64 block, bf16 attention, H = 8.
"""

from __future__ import annotations

import pathlib
import sys

import pytest
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
import reference
from geoscaffold_kernels import keep_count, select

CUDA = torch.cuda.is_available()
DEVICE = "cuda" if CUDA else "cpu"
SHAPES = {"b1": (1, 3, 200, (16, 16)), "b64": (64, 3, 200, (16, 16))}


def _inputs(B: int, V: int, Tq: int, grid: tuple[int, int]) -> tuple[torch.Tensor, dict]:
    T = grid[0] * grid[1]
    g = torch.Generator(device=DEVICE).manual_seed(0)
    attn = torch.randn(B, 8, Tq, V * T, device=DEVICE, generator=g).softmax(-1).to(torch.bfloat16)
    qmask = torch.ones(B, Tq, dtype=torch.bool, device=DEVICE)
    qmask[:, Tq * 3 // 4:] = False
    return attn, {"keep": keep_count(T, 0.8), "grid": grid, "num_views": V, "query_mask": qmask}


def _synchronized(fn):
    def run():
        out = fn()
        if CUDA:
            torch.cuda.synchronize()
        return out
    return run


@pytest.mark.parametrize("shape", list(SHAPES))
@pytest.mark.parametrize("backend", ["triton", "torch"])
def test_select(benchmark, shape: str, backend: str) -> None:
    if backend == "triton" and not CUDA:
        pytest.skip("the fused kernel is timed on a GPU (the interpreter is for correctness only)")
    attn, kw = _inputs(*SHAPES[shape])
    if backend == "torch" and not CUDA and shape == "b64":
        pytest.skip("B = 64 on the CPU takes minutes per round")
    benchmark.group = f"select {shape}"
    out = benchmark(_synchronized(lambda: select(attn, backend=backend, check_finite=False, **kw)))
    assert out.shape == (attn.shape[0], kw["num_views"] * kw["keep"])


@pytest.mark.parametrize("shape", list(SHAPES))
def test_fastv_torch(benchmark, shape: str) -> None:
    """FastV's selection as the paper's baseline writes it: mean, topk, sort."""
    attn, kw = _inputs(*SHAPES[shape])
    if not CUDA and shape == "b64":
        pytest.skip("B = 64 on the CPU: the large block is a GPU benchmark")
    B, V, keep = attn.shape[0], kw["num_views"], kw["keep"]

    def fastv() -> torch.Tensor:
        scores = attn.float().mean(dim=(1, 2)).reshape(B, V, -1)
        return scores.topk(keep, dim=-1).indices.sort(dim=-1).values

    benchmark.group = f"select {shape}"
    out = benchmark(_synchronized(fastv))
    assert out.shape == (B, V, keep)


def test_oracle_cpu(benchmark) -> None:
    """The loop oracle at B = 1 (host CPU): what the fused kernel replaces in correctness tests."""
    attn, kw = _inputs(*SHAPES["b1"])
    attn, kw["query_mask"] = attn.cpu(), kw["query_mask"].cpu()
    benchmark.group = "select b1"
    out = benchmark.pedantic(lambda: reference.select(attn, **kw), rounds=1, iterations=1)
    assert out.shape == (1, kw["num_views"] * kw["keep"])
