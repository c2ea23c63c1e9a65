"""CUDA-only: the op inside CUDA graphs and torch.compile on the GPU (skipped cleanly without CUDA)."""

from __future__ import annotations

import pytest
import torch

import reference
from geoscaffold_kernels import select
from geoscaffold_kernels.presets import KERNEL_METHODS

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU"),
]


def _inputs(seed: int, B=2, H=8, Tq=50, V=3, T=256):
    g = torch.Generator(device="cuda").manual_seed(seed)
    attn = torch.randn(B, H, Tq, V * T, device="cuda", generator=g).softmax(-1).to(torch.bfloat16)
    mask = torch.rand(B, Tq, device="cuda", generator=g) < 0.8
    return attn, mask


@pytest.mark.parametrize("method", KERNEL_METHODS)
def test_graph_capture_and_replay_with_new_inputs(method):
    kw = {"keep": 51, "grid": (16, 16), "num_views": 3, "method": method}
    static_attn, static_mask = _inputs(0)
    select(static_attn, query_mask=static_mask, **kw)  # warm up: compile, tables on device, counters
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):
        for _ in range(2):
            select(static_attn, query_mask=static_mask, **kw)
    torch.cuda.current_stream().wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        static_out = select(static_attn, query_mask=static_mask, **kw)  # check_finite skips itself here
    for seed in (1, 2, 3):
        attn, mask = _inputs(seed)
        static_attn.copy_(attn)
        static_mask.copy_(mask)
        graph.replay()
        torch.cuda.synchronize()
        expected = reference.select(attn.cpu(), query_mask=mask.cpu(), **kw)
        assert torch.equal(static_out.cpu(), expected)


def test_compile_fullgraph_on_cuda_no_recompile():
    torch._dynamo.reset()
    counter = torch._dynamo.testing.CompileCounter()

    @torch.compile(fullgraph=True, backend=counter)
    def pick(attn, mask):
        return select(attn, query_mask=mask, keep=51, grid=(16, 16), num_views=3)

    for seed in (0, 1, 2):
        attn, mask = _inputs(seed)
        got = pick(attn, mask)
        assert torch.equal(got, select(attn, query_mask=mask, keep=51, grid=(16, 16), num_views=3))
    assert counter.frame_count == 1


def test_compile_inductor_on_cuda():
    torch._dynamo.reset()

    @torch.compile(fullgraph=True)
    def pick(attn, mask):
        return select(attn, query_mask=mask, keep=32, grid=(16, 16), num_views=3)

    attn, mask = _inputs(5)
    expected = reference.select(attn.cpu(), query_mask=mask.cpu(), keep=32, grid=(16, 16), num_views=3)
    assert torch.equal(pick(attn, mask).cpu(), expected)


def test_nan_attention_inside_graph_gives_valid_indices():
    attn, mask = _inputs(9)
    kw = {"keep": 51, "grid": (16, 16), "num_views": 3}
    select(attn, query_mask=mask, **kw)
    graph = torch.cuda.CUDAGraph()
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):
        select(attn, query_mask=mask, **kw)
    torch.cuda.current_stream().wait_stream(stream)
    with torch.cuda.graph(graph):
        out = select(attn, query_mask=mask, **kw)
    attn[0, :, :, 10:300] = float("nan")
    graph.replay()
    per_view = out.reshape(2, 3, 51).cpu()
    lo = (torch.arange(3) * 256)[None, :, None]
    assert bool((per_view >= lo).all() and (per_view < lo + 256).all())
    assert bool((per_view[..., 1:] > per_view[..., :-1]).all())
