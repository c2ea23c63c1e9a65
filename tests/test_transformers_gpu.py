"""CUDA-only: the pruned one-pass forward of a transformers decoder inside a CUDA graph (skipped without CUDA)."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("transformers")

from transformers_fixtures import GRID, VIEWS, VISUAL_START, tiny_decoder

from geoscaffold_kernels.integrations.transformers import enable_pruning

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU"),
]


@pytest.mark.parametrize("method", ["geoscaffold", "fastv"])
def test_pruned_forward_replays_from_a_cuda_graph_with_new_inputs(method):
    model = tiny_decoder("llama", "sdpa").cuda()
    length = 1 + VIEWS * GRID[0] * GRID[1] + 12
    embeds = torch.randn(2, length, model.config.hidden_size, device="cuda")
    static = embeds.clone()
    with torch.no_grad(), enable_pruning(model, visual_start=VISUAL_START, num_views=VIEWS, grid=GRID, keep=5,
                                         method=method) as handle:
        def forward():  # no mask, no cache: nothing in the call reads the device from the host
            return model(inputs_embeds=static, use_cache=False).logits

        stream = torch.cuda.Stream()
        stream.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(stream):
            for _ in range(2):
                forward()
        torch.cuda.current_stream().wait_stream(stream)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            out = forward()
        graph_indices = handle.last_indices
        for seed in range(3):
            static.copy_(torch.randn(embeds.shape, device="cuda", generator=torch.Generator("cuda").manual_seed(seed)))
            graph.replay()
            replayed, replayed_indices = out.clone(), graph_indices.clone()
            eager = forward()
            assert torch.equal(replayed_indices, handle.last_indices)
            torch.testing.assert_close(replayed, eager, atol=1e-4, rtol=0)
