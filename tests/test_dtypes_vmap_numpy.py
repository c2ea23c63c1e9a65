"""Dtypes the op cannot handle get a dtype error naming ``attn``; the finite check switches itself off under
fake / meta tensors and ``torch.vmap``; numpy scalars are accepted wherever Python numbers are."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from geoscaffold_kernels import keep_count, select

GRID = (4, 6)
T = 24


def _attn(B: int = 2, H: int = 3, Tq: int = 5, V: int = 1) -> torch.Tensor:
    return torch.softmax(torch.randn(B, H, Tq, V * T, generator=torch.Generator().manual_seed(0)), -1)


@pytest.mark.parametrize(
    "dtype", [torch.float8_e4m3fn, torch.float8_e5m2, torch.complex64, torch.uint8], ids=str
)
def test_unsupported_dtype_is_a_dtype_error_naming_attn(dtype) -> None:
    attn = _attn().to(dtype) if dtype.is_floating_point else torch.zeros(2, 3, 5, T, dtype=dtype)
    with pytest.raises(TypeError, match=r"^attn must be a float32, bfloat16, float16 or float64 tensor, got"):
        select(attn, keep=6, grid=GRID)


def test_fake_tensors_skip_the_finite_check() -> None:
    from torch._subclasses.fake_tensor import FakeTensorMode

    with FakeTensorMode() as mode:
        fake = mode.from_tensor(_attn())
        assert select(fake, keep=6, grid=GRID).shape == (2, 6)  # check_finite=True by default


def test_meta_tensors_skip_the_finite_check() -> None:
    out = select(torch.empty(2, 3, 5, 2 * T, device="meta"), keep=6, grid=GRID, num_views=2)
    assert out.shape == (2, 12) and out.device.type == "meta"


@pytest.mark.parametrize("method", ["geoscaffold", "fastv", "stride"])
def test_vmap_maps_over_an_extra_batch_axis(method: str) -> None:
    stacked = torch.stack([_attn(), _attn().flip(-1), _attn().roll(3, -1)])  # [N=3, B=2, H, Tq, T]
    mask = torch.rand(2, 5, generator=torch.Generator().manual_seed(2)) < 0.7
    run = lambda a: select(a, keep=6, grid=GRID, method=method, query_mask=mask, regions=(2, 3))
    got = torch.vmap(run)(stacked)
    assert torch.equal(got, torch.stack([run(a) for a in stacked]))
    on_axis_1 = torch.vmap(run, in_dims=2)(stacked.movedim(0, 2))  # the mapped axis need not be first
    assert torch.equal(on_axis_1, got)


def test_vmap_of_a_batched_mask() -> None:
    attn = _attn()
    masks = torch.rand(4, 2, 5, generator=torch.Generator().manual_seed(3)) < 0.5
    got = torch.vmap(lambda m: select(attn, keep=6, grid=GRID, query_mask=m))(masks)
    assert torch.equal(got, torch.stack([select(attn, keep=6, grid=GRID, query_mask=m) for m in masks]))


def test_numpy_scalars_are_accepted_like_python_numbers() -> None:
    attn = _attn(V=2)
    expected = select(attn, keep=6, grid=GRID, num_views=2, regions=(2, 3), rho=0.5)
    got = select(
        attn,
        keep=np.int64(6),
        grid=(np.int32(4), np.int64(6)),
        num_views=np.int64(2),
        regions=(np.int16(2), np.uint8(3)),
        rho=np.float32(0.5),
    )
    assert torch.equal(got, expected)
    assert keep_count(np.int64(256), np.float64(0.8)) == keep_count(256, 0.8) == 51
    assert keep_count(256, np.float32(0.875)) == 32


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"rho": "0.2"}, "rho"),
        ({"rho": np.bool_(True)}, "rho"),
        ({"keep": np.float32(6)}, "keep"),
        ({"num_views": np.float64(1)}, "num_views"),
        ({"num_views": True}, "num_views"),
    ],
    ids=["rho-str", "rho-np-bool", "keep-np-float", "views-np-float", "views-bool"],
)
def test_wrong_scalar_types_say_the_type_is_wrong(kwargs, name) -> None:
    with pytest.raises(TypeError, match=rf"^{name} must be .*, got"):
        select(_attn(), **{"keep": 6, "grid": GRID, **kwargs})
