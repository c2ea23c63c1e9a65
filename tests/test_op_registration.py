"""``torch.ops.geoscaffold.select``: opcheck, the fake (static shape), ``torch.compile(fullgraph=True)``."""

from __future__ import annotations

import pytest
import torch
import torch._dynamo
import torch._dynamo.testing

import geoscaffold_kernels
import reference
from geoscaffold_kernels import select
from geoscaffold_kernels.presets import PRESETS

OP = torch.ops.geoscaffold.select


def _inputs(B: int, H: int, Tq: int, V: int, grid: tuple[int, int], seed: int = 0, device: str = "cpu"):
    g = torch.Generator().manual_seed(seed)
    T = grid[0] * grid[1]
    shape = (B, Tq, V * T) if H == 0 else (B, H, Tq, V * T)
    attn = torch.softmax(torch.randn(shape, generator=g) * 2, -1)
    mask = torch.rand(B, Tq, generator=g) < 0.7
    mask[0] = False
    keys = torch.rand(B, V, T, generator=g)
    return attn.to(device), mask.to(device), keys.to(device)


OPCHECK_CASES = [
    # id, (B, H, Tq, V, grid, regions, keep, method, use_mask, rho)
    ("B2-H3-Tq5-V2-g8x8-r4x4-k20-geoscaffold", (2, 3, 5, 2, (8, 8), (4, 4), 20, "geoscaffold", True, 0.2)),
    ("B1-Havg-Tq7-V1-g5x7-r2x5-k7-region_semantic",
     (1, 0, 7, 1, (5, 7), (2, 5), 7, "region_semantic", False, 0.5)),
    ("B3-H1-Tq4-V3-g6x6-r1x1-k9-fastv", (3, 1, 4, 3, (6, 6), (1, 1), 9, "fastv", True, 0.2)),
    ("B2-H2-Tq3-V1-g4x6-r2x3-k3-random", (2, 2, 3, 1, (4, 6), (2, 3), 3, "random", False, 0.2)),
    ("B2-H2-Tq3-V2-g4x6-r2x3-k10-stratified_random",
     (2, 2, 3, 2, (4, 6), (2, 3), 10, "stratified_random", True, 1.0)),
    ("B1-H2-Tq2-V2-g7x5-r3x2-k11-region_stride_center",
     (1, 2, 2, 2, (7, 5), (3, 2), 11, "region_stride_center", True, 0.2)),
    ("B2-H2-Tq2-V1-g9x9-r3x3-k30-stride", (2, 2, 2, 1, (9, 9), (3, 3), 30, "stride", False, 0.2)),
    ("B2-H2-Tq2-V1-g9x9-r3x3-k30-global_fps", (2, 2, 2, 1, (9, 9), (3, 3), 30, "global_fps", False, 0.2)),
]


def _op_args(case):
    B, H, Tq, V, grid, regions, keep, method, use_mask, rho = case
    attn, mask, keys = _inputs(B, H, Tq, V, grid)
    random = PRESETS[method].random
    return (attn, mask if use_mask else None, keys if random else None, keep, grid[0], grid[1], V, method,
            regions[0], regions[1], float(rho), "torch")


@pytest.mark.parametrize("case", [c[1] for c in OPCHECK_CASES], ids=[c[0] for c in OPCHECK_CASES])
def test_opcheck(case) -> None:
    args = _op_args(case)
    torch.library.opcheck(OP, args)
    # and the op computes what the oracle does
    attn, mask, keys, keep, h, w, V, method, nr, nc, rho, _ = args
    expected = reference.select(attn, keep=keep, grid=(h, w), num_views=V, method=method, regions=(nr, nc),
                                rho=rho, query_mask=mask, random_keys=keys)
    assert torch.equal(OP(*args), expected)


def test_fake_gives_the_static_shape() -> None:
    from torch._subclasses.fake_tensor import FakeTensorMode

    with FakeTensorMode():
        attn = torch.empty(3, 2, 7, 2 * 35)
        out = OP(attn, None, None, 9, 5, 7, 2, "geoscaffold", 2, 5, 0.2, "torch")
    assert out.shape == (3, 18) and out.dtype == torch.int64
    meta = OP(torch.empty(3, 2, 7, 70, device="meta"), None, None, 9, 5, 7, 2, "geoscaffold", 2, 5, 0.2,
              "torch")
    assert meta.shape == (3, 18) and meta.dtype == torch.int64


# ------------------------------------------------------------------------------------------ torch.compile
COMPILE_CASES = [
    ("geoscaffold-H4-g16x16-k51", {"method": "geoscaffold", "regions": (4, 4), "keep": 51},
     (2, 4, 7, 2, (16, 16))),
    ("fastv-Havg-g5x7-k7", {"method": "fastv", "regions": (1, 1), "keep": 7}, (3, 0, 5, 1, (5, 7))),
    ("region_stride-H2-g14x18-k25", {"method": "region_stride", "regions": (3, 3), "keep": 25},
     (1, 2, 4, 3, (14, 18))),
]


def _compiled_matches_eager_without_recompiling(device: str, kwargs: dict, shape) -> None:
    B, H, Tq, V, grid = shape
    torch._dynamo.reset()
    counter = torch._dynamo.testing.CompileCounterWithBackend("inductor")

    def fn(attn, mask):
        return select(attn, grid=grid, num_views=V, query_mask=mask, **kwargs)

    compiled = torch.compile(fn, backend=counter, fullgraph=True)
    for seed in range(3):
        attn, mask, _ = _inputs(B, H, Tq, V, grid, seed=seed, device=device)
        out = compiled(attn, mask)
        assert torch.equal(out, fn(attn, mask))
        expected = reference.select(attn.cpu(), grid=grid, num_views=V, query_mask=mask.cpu(), **kwargs)
        assert torch.equal(out.cpu(), expected)
        assert counter.frame_count == 1, "new data of the same shapes recompiled"
    assert counter.op_count >= 1


@pytest.mark.parametrize("kwargs,shape", [c[1:] for c in COMPILE_CASES], ids=[c[0] for c in COMPILE_CASES])
def test_compile_fullgraph_cpu(kwargs, shape) -> None:
    _compiled_matches_eager_without_recompiling("cpu", kwargs, shape)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("kwargs,shape", [c[1:] for c in COMPILE_CASES], ids=[c[0] for c in COMPILE_CASES])
def test_compile_fullgraph_cuda(kwargs, shape) -> None:
    _compiled_matches_eager_without_recompiling("cuda", kwargs, shape)


def test_compile_skips_the_finite_check_and_stays_valid() -> None:
    """Inside a graph the NaN check (a host sync) is skipped: non-finite entries read as 0."""
    torch._dynamo.reset()
    counter = torch._dynamo.testing.CompileCounter()
    grid = (8, 8)

    @torch.compile(backend=counter, fullgraph=True)
    def fn(attn):
        return select(attn, keep=20, grid=grid)

    attn, _, _ = _inputs(2, 2, 3, 1, grid)
    attn[0, 0, 0, 5] = float("nan")
    out = fn(attn)
    assert counter.frame_count == 1
    assert torch.equal(out, select(attn, keep=20, grid=grid, check_finite=False))
    assert torch.equal(out, reference.select(attn, keep=20, grid=grid))


def test_package_imports_without_a_gpu_query() -> None:
    assert hasattr(torch.ops.geoscaffold, "select")
    assert geoscaffold_kernels.__all__ == ["METHODS", "coverage_radius", "keep_count", "select"]


def test_eager_select_skips_the_dispatcher_only_where_it_is_invisible(monkeypatch) -> None:
    """Eager ``select`` on plain tensors calls the op's implementation directly; fake tensors still get the op."""
    from torch._subclasses.fake_tensor import FakeTensorMode

    from geoscaffold_kernels import ops

    attn = torch.rand(2, 3, 7, 2 * 20).softmax(-1)
    kwargs = {"keep": 5, "grid": (4, 5), "num_views": 2}
    assert ops.dispatcher_can_be_skipped(attn, None)
    direct = select(attn, **kwargs)
    through_op = torch.ops.geoscaffold.select(attn, None, None, 5, 4, 5, 2, "geoscaffold", 4, 4, 0.2, "auto")
    assert torch.equal(direct, through_op)
    with FakeTensorMode() as mode:
        fake = mode.from_tensor(attn)
        assert not ops.dispatcher_can_be_skipped(fake, None)
        assert select(fake, check_finite=False, **kwargs).shape == (2, 10)  # the fake implementation answered
    # with the shortcut forced off, the op path gives the same answer
    monkeypatch.setattr(ops, "dispatcher_can_be_skipped", lambda *tensors: False)
    assert torch.equal(select(attn, **kwargs), direct)
