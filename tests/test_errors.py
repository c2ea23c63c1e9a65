"""Every bad argument gets a ValueError/TypeError whose message names it (SPEC, api.select docstring)."""

from __future__ import annotations

import pytest
import torch

from geoscaffold_kernels import keep_count, select

GRID = (4, 6)
T = 24


def attn(B: int = 2, H: int = 3, Tq: int = 5, V: int = 1, dtype=torch.float32) -> torch.Tensor:
    return torch.softmax(torch.randn(B, H, Tq, V * T), -1).to(dtype)


def ok(**overrides):
    kwargs = {"keep": 6, "grid": GRID}
    kwargs.update(overrides)
    return kwargs


CASES = [
    # (id, attn factory, kwargs, exception, message pattern)
    ("rank-2", lambda: torch.rand(5, T), ok(), ValueError, r"rank 2"),
    ("rank-5", lambda: torch.rand(1, 2, 3, 5, T), ok(), ValueError, r"rank 5"),
    ("not-a-tensor", lambda: [[0.5] * T], ok(), TypeError, r"attn"),
    ("int-attn", lambda: torch.ones(2, 5, T, dtype=torch.int64), ok(), TypeError, r"attn.*float|int64"),
    ("bool-attn", lambda: torch.ones(2, 5, T, dtype=torch.bool), ok(), TypeError, r"attn"),
    ("zero-queries", lambda: torch.rand(2, 3, 0, T), ok(), ValueError, r"attn"),
    ("zero-batch", lambda: torch.rand(0, 3, 5, T), ok(), ValueError, r"attn"),
    ("grid-vs-width", lambda: attn(), ok(grid=(5, 5)), ValueError, r"grid"),
    ("views-vs-width", lambda: attn(), ok(num_views=2), ValueError, r"num_views"),
    ("views-zero", lambda: attn(), ok(num_views=0), ValueError, r"num_views"),
    ("grid-not-pair", lambda: attn(), ok(grid=(24,)), TypeError, r"grid"),
    ("grid-float", lambda: attn(), ok(grid=(4.0, 6)), TypeError, r"grid"),
    ("grid-nonpositive", lambda: torch.rand(2, 5, 0), ok(grid=(0, 6)), ValueError, r"grid"),
    ("keep-zero", lambda: attn(), ok(keep=0), ValueError, r"keep"),
    ("keep-negative", lambda: attn(), ok(keep=-3), ValueError, r"keep"),
    ("keep-above-T", lambda: attn(), ok(keep=T + 1), ValueError, r"keep"),
    ("keep-float", lambda: attn(), ok(keep=6.0), TypeError, r"keep"),
    ("keep-bool", lambda: attn(), ok(keep=True), TypeError, r"keep"),
    ("keep-tensor", lambda: attn(), ok(keep=torch.tensor(6)), TypeError, r"keep"),
    ("regions-rows-too-many", lambda: attn(), ok(regions=(5, 2)), ValueError, r"regions"),
    ("regions-cols-too-many", lambda: attn(), ok(regions=(2, 7)), ValueError, r"regions"),
    ("regions-zero", lambda: attn(), ok(regions=(0, 2)), ValueError, r"regions"),
    ("regions-not-pair", lambda: attn(), ok(regions=4), TypeError, r"regions"),
    ("unknown-method", lambda: attn(), ok(method="geo_scaffold"), ValueError, r"method"),
    ("rho-zero", lambda: attn(), ok(rho=0.0), ValueError, r"rho"),
    ("rho-above-one", lambda: attn(), ok(rho=1.5), ValueError, r"rho"),
    ("rho-negative", lambda: attn(), ok(rho=-0.2), ValueError, r"rho"),
    ("rho-nan", lambda: attn(), ok(rho=float("nan")), ValueError, r"rho"),
    ("rho-string", lambda: attn(), ok(rho="0.2"), (TypeError, ValueError), r"rho"),
    ("mask-shape", lambda: attn(), ok(query_mask=torch.ones(2, 4, dtype=torch.bool)), ValueError,
     r"query_mask"),
    ("mask-rank", lambda: attn(), ok(query_mask=torch.ones(2, 3, 5, dtype=torch.bool)), ValueError,
     r"query_mask"),
    ("mask-batch", lambda: attn(), ok(query_mask=torch.ones(1, 5, dtype=torch.bool)), ValueError,
     r"query_mask"),
    ("mask-dtype", lambda: attn(), ok(query_mask=torch.ones(2, 5)), TypeError, r"query_mask"),
    ("mask-int", lambda: attn(), ok(query_mask=torch.ones(2, 5, dtype=torch.int64)), TypeError,
     r"query_mask"),
    ("mask-not-tensor", lambda: attn(), ok(query_mask=[[True] * 5] * 2), TypeError, r"query_mask"),
    ("mask-device", lambda: attn(), ok(query_mask=torch.ones(2, 5, dtype=torch.bool, device="meta")),
     ValueError,     r"query_mask"),
    ("unknown-backend", lambda: attn(), ok(backend="cuda"), ValueError, r"backend"),
    ("triton-random", lambda: attn(), ok(backend="triton", method="random"), ValueError,
     r"triton.*random|random.*triton"),
    ("triton-stratified", lambda: attn(), ok(backend="triton", method="stratified_random"), ValueError,
     r"stratified_random"),
    ("generator-type", lambda: attn(), ok(method="random", generator=0), TypeError, r"generator"),
]


@pytest.mark.parametrize("make,kwargs,exc,pattern", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_argument_is_named(make, kwargs, exc, pattern) -> None:
    with pytest.raises(exc, match=pattern):
        select(make(), **kwargs)


def test_head_averaged_shapes_are_checked_too() -> None:
    a = torch.rand(2, 5, T)
    with pytest.raises(ValueError, match="grid"):
        select(a, keep=6, grid=(3, 6))
    with pytest.raises(ValueError, match="query_mask"):
        select(a, keep=6, grid=GRID, query_mask=torch.ones(2, 6, dtype=torch.bool))
    assert select(a, keep=6, grid=GRID, query_mask=torch.ones(2, 5, dtype=torch.bool)).shape == (2, 6)


def test_valid_boundaries_are_accepted() -> None:
    a = attn()
    for kwargs in (ok(keep=1), ok(keep=T), ok(rho=1.0), ok(rho=1), ok(regions=(4, 6)), ok(regions=[2, 3]),
                   ok(grid=[4, 6])):
        out = select(a, **kwargs)
        assert out.shape == (2, kwargs["keep"])
    for dtype in (torch.bfloat16, torch.float16, torch.float64):
        assert select(attn(dtype=dtype), **ok()).shape == (2, 6)


@pytest.mark.parametrize("ratio", [1.0, 1.5, -0.1, float("nan"), float("inf")])
def test_keep_count_ratio_out_of_range(ratio: float) -> None:
    with pytest.raises(ValueError, match="ratio"):
        keep_count(256, ratio)


@pytest.mark.parametrize("ratio", ["0.8", None, True])
def test_keep_count_ratio_wrong_type(ratio) -> None:
    with pytest.raises(TypeError, match="ratio"):
        keep_count(256, ratio)


@pytest.mark.parametrize("tokens", [0, -1, 2.5, True])
def test_keep_count_tokens_per_view(tokens) -> None:
    with pytest.raises(ValueError, match="tokens_per_view"):
        keep_count(tokens, 0.5)


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("method", ["geoscaffold", "fastv", "stride"])
def test_non_finite_attention(value: float, method: str) -> None:
    a = attn()
    a[1, 2, 3, 7] = value
    with pytest.raises(ValueError, match=r"(?=.*NaN)(?=.*Inf)(?=.*check_finite)"):
        select(a, method=method, **ok())
    out = select(a, method=method, check_finite=False, **ok())
    assert out.shape == (2, 6)
    for row in out:
        assert bool((row[1:] > row[:-1]).all()) and bool((row >= 0).all()) and bool((row < T).all())


def test_non_finite_low_precision_attention_is_caught() -> None:
    a = attn(dtype=torch.float16)
    a[0, 0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="check_finite"):
        select(a, **ok())


@pytest.mark.skip(reason="a generator on another device type needs a CUDA (or other accelerator) generator")
def test_generator_on_wrong_device() -> None:  # pragma: no cover
    raise AssertionError
