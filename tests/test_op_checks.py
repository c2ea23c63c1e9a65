"""``torch.ops.geoscaffold.select`` called directly rejects what ``select`` rejects, with the same message,
eagerly, under fake tensors and in a ``torch.compile`` trace (it returned an empty tensor for ``keep=0``, ran
another preset for an unknown method, read part of the visual axis for a wrong grid, and divided by zero
for ``regions=(0, 0)``)."""

from __future__ import annotations

import re

import pytest
import torch

import geoscaffold_kernels  # noqa: F401  (registers the op)
from geoscaffold_kernels import select

OP = torch.ops.geoscaffold.select
GRID = (4, 6)
T = 24


def _attn(B: int = 2, H: int = 3, Tq: int = 5, V: int = 1) -> torch.Tensor:
    return torch.softmax(torch.randn(B, H, Tq, V * T, generator=torch.Generator().manual_seed(0)), -1)


def _op_args(
    attn,
    *,
    keep=6,
    grid=GRID,
    num_views=1,
    method="geoscaffold",
    regions=(4, 4),
    rho=0.2,
    query_mask=None,
    random_keys=None,
    backend="torch",
):
    return (
        attn,
        query_mask,
        random_keys,
        keep,
        grid[0],
        grid[1],
        num_views,
        method,
        regions[0],
        regions[1],
        rho,
        backend,
    )


CASES = [
    # id, attn factory, keyword overrides shared by select and the op
    ("keep-zero", _attn, {"keep": 0}),
    ("keep-negative", _attn, {"keep": -3}),
    ("keep-above-T", _attn, {"keep": T + 1}),
    ("unknown-method", _attn, {"method": "geo_scaffold"}),
    ("grid-vs-width", _attn, {"grid": (4, 5)}),
    ("grid-nonpositive", lambda: torch.rand(2, 5, 0), {"grid": (0, 6)}),
    ("grid-huge", _attn, {"grid": (1 << 13, 1 << 12)}),
    ("views-vs-width", _attn, {"num_views": 2}),
    ("views-zero", _attn, {"num_views": 0}),
    ("regions-zero", _attn, {"regions": (0, 0)}),
    ("regions-too-many", _attn, {"regions": (5, 2)}),
    ("rho-zero", _attn, {"rho": 0.0}),
    ("rho-above-one", _attn, {"rho": 1.5}),
    ("rho-nan", _attn, {"rho": float("nan")}),
    ("rank-2", lambda: torch.rand(5, T), {}),
    ("zero-queries", lambda: torch.rand(2, 3, 0, T), {}),
    ("float8", lambda: _attn().to(torch.float8_e4m3fn), {}),
    ("int-attn", lambda: torch.ones(2, 5, T, dtype=torch.int64), {}),
    ("mask-shape", _attn, {"query_mask": torch.ones(2, 4, dtype=torch.bool)}),
    ("mask-dtype", _attn, {"query_mask": torch.ones(2, 5)}),
    ("mask-device", _attn, {"query_mask": torch.ones(2, 5, dtype=torch.bool, device="meta")}),
    ("unknown-backend", _attn, {"backend": "cuda"}),
    ("triton-random", _attn, {"backend": "triton", "method": "random"}),
]


def _select_error(attn, kwargs) -> TypeError | ValueError:
    with pytest.raises((TypeError, ValueError)) as info:
        select(attn, **{"keep": 6, "grid": GRID, **kwargs})
    return info.value


def _select_message(attn, kwargs) -> str:
    return re.escape(str(_select_error(attn, kwargs)))


@pytest.mark.parametrize("make,kwargs", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_op_raises_what_select_raises(make, kwargs) -> None:
    attn = make()
    expected = _select_error(attn, kwargs)
    with pytest.raises(type(expected), match="^" + re.escape(str(expected)) + "$"):
        OP(*_op_args(attn, **kwargs))


@pytest.mark.parametrize(
    "make,kwargs", [c[1:] for c in CASES if c[0] != "float8"], ids=[c[0] for c in CASES if c[0] != "float8"]
)
def test_fake_raises_it_too(make, kwargs) -> None:
    from torch._subclasses.fake_tensor import FakeTensorMode

    attn = make()
    expected = _select_message(attn, kwargs)
    with FakeTensorMode(allow_non_fake_inputs=True) as mode:
        fake = mode.from_tensor(attn)
        with pytest.raises((TypeError, ValueError), match="^" + expected + "$"):
            OP(*_op_args(fake, **kwargs))


@pytest.mark.parametrize(
    "kwargs",
    [{"keep": 0}, {"method": "nope"}, {"grid": (4, 5)}, {"regions": (0, 0)}],
    ids=["keep-zero", "method", "grid", "regions-zero"],
)
def test_compiled_op_raises_at_trace_time(kwargs) -> None:
    attn = _attn()
    expected = _select_message(attn, kwargs)
    torch._dynamo.reset()
    fn = torch.compile(lambda a: OP(*_op_args(a, **kwargs)), backend="eager")
    with pytest.raises(Exception, match=expected):  # Dynamo wraps the ValueError of the fake
        fn(attn)


def test_random_presets_need_well_formed_keys() -> None:
    attn = _attn()
    with pytest.raises(
        ValueError, match=r"random_keys \[B, V, T\] are required by the random preset 'random'"
    ):
        OP(*_op_args(attn, method="random"))
    with pytest.raises(ValueError, match=r"random_keys must have shape \[B, V, T\] = \[2, 1, 24\]"):
        OP(*_op_args(attn, method="stratified_random", regions=(2, 2), random_keys=torch.rand(2, 24)))
    with pytest.raises(TypeError, match=r"random_keys must be a floating tensor"):
        OP(*_op_args(attn, method="random", random_keys=torch.ones(2, 1, 24, dtype=torch.long)))
    keys = torch.rand(2, 1, 24)
    out = OP(*_op_args(attn, method="random", random_keys=keys))
    assert torch.equal(
        out, torch.sort(torch.sort(keys, dim=-1, stable=True).indices[..., :6], dim=-1).values[:, 0]
    )


def test_valid_op_calls_still_answer() -> None:
    attn = _attn()
    assert torch.equal(OP(*_op_args(attn, regions=(2, 3))), select(attn, keep=6, grid=GRID, regions=(2, 3)))
