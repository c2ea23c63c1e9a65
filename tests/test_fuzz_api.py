"""Hypothesis drives the public API with arbitrary, often wrong, arguments. Every call either raises a
``TypeError`` / ``ValueError`` whose message names an argument, or returns a valid result: for ``select``
sorted, unique, in-range indices, ``keep`` per view; for ``coverage_radius`` a finite ``[B, V]`` radius.

Deterministic (``derandomize=True``) and small (CPU; the kernel in Triton's interpreter), well under a minute.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import reference
from geoscaffold_kernels import METHODS, coverage_radius, keep_count, select

ARGUMENTS = (
    "attn",
    "keep",
    "grid",
    "num_views",
    "method",
    "regions",
    "rho",
    "query_mask",
    "generator",
    "backend",
    "indices",
    "tokens_per_view",
    "ratio",
)
NAMED = re.compile(r"\b(" + "|".join(ARGUMENTS) + r")\b")
FUZZ = settings(
    derandomize=True,
    max_examples=400,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

OUTCOMES = {"error": 0, "valid": 0}  # select's, counted to check that the fuzzed space reaches both
DTYPES = (
    torch.float32,
    torch.float32,
    torch.bfloat16,
    torch.float16,
    torch.float64,
    torch.int64,
    torch.bool,
    torch.float8_e4m3fn,
)


def _int_like(lo: int, hi: int):
    """Ints, and the look-alikes a caller passes by mistake or from numpy."""
    ints = st.integers(lo, hi)
    return st.one_of(ints, ints.map(np.int64), ints.map(float), st.booleans(), st.just(None), st.just("3"))


def _pair(lo: int, hi: int):
    return st.one_of(
        st.tuples(_int_like(lo, hi), _int_like(lo, hi)),
        st.lists(st.integers(lo, hi), max_size=3),
        st.integers(lo, hi),
    )


@st.composite
def select_calls(draw):
    B, H, Tq, V = (
        draw(st.integers(1, 2)),
        draw(st.integers(0, 3)),
        draw(st.integers(1, 4)),
        draw(st.integers(1, 2)),
    )
    h, w = draw(st.integers(1, 5)), draw(st.integers(1, 5))
    width = V * h * w + draw(st.sampled_from([0] * 8 + [1, -1]))
    shape = (B, Tq, max(width, 0)) if H == 0 else (B, H, Tq, max(width, 0))
    values = torch.rand(shape, generator=torch.Generator().manual_seed(draw(st.integers(0, 2**16))))
    special = draw(st.sampled_from([None, None, None, float("nan"), float("inf"), 0.0, 3e38, 1e20]))
    if special is not None and values.numel():
        values.view(-1)[draw(st.integers(0, values.numel() - 1))] = special
    dtype = draw(st.sampled_from(DTYPES)) if draw(st.integers(0, 3)) == 0 else torch.float32
    attn = values.to(dtype) if dtype is not torch.float8_e4m3fn else values.clamp(max=400).to(dtype)
    mask = draw(st.sampled_from(["none", "none", "ok", "ok", "wrong-shape", "float"]))
    query_mask = {
        "none": None,
        "ok": torch.rand(B, Tq) < 0.6,
        "wrong-shape": torch.ones(B, Tq + 1, dtype=torch.bool),
        "float": torch.ones(B, Tq),
    }[mask]

    def maybe(good, bad):  # mostly a well-formed value, so that valid calls are common too
        return draw(st.one_of(good, bad) if draw(st.integers(0, 5)) == 0 else good)

    kwargs = {
        "keep": maybe(st.integers(1, h * w), _int_like(-1, h * w + 1)),
        "grid": maybe(st.just((h, w)), _pair(0, 6)),
        "num_views": maybe(st.just(V), _int_like(-1, 3)),
        "method": draw(st.sampled_from((*METHODS, "geo_scaffold"))),
        "regions": maybe(st.tuples(st.integers(1, min(h, 3)), st.integers(1, min(w, 3))), _pair(0, 6)),
        "rho": maybe(
            st.floats(0.01, 1.0),
            st.one_of(st.floats(-0.5, 1.5), st.just(float("nan")), st.just(np.float32(0.3)), st.just("0.2")),
        ),
        "query_mask": query_mask,
        "check_finite": draw(st.booleans()),
        "backend": draw(st.sampled_from(["auto", "torch", "torch", "triton", "cuda"])),
    }
    if draw(st.booleans()):
        kwargs["generator"] = draw(st.sampled_from([torch.Generator().manual_seed(1), 0]))
    return attn, kwargs


def _assert_names_an_argument(error: Exception) -> None:
    assert isinstance(error, (TypeError, ValueError)), repr(error)
    assert NAMED.search(str(error)), f"the message names no argument: {error}"


def _assert_valid_selection(out: torch.Tensor, attn: torch.Tensor, kwargs: dict) -> None:
    h, w = (int(x) for x in kwargs["grid"])
    T, V, keep = h * w, int(kwargs["num_views"]), int(kwargs["keep"])
    assert out.dtype == torch.int64 and out.shape == (attn.shape[0], V * keep)
    per_view = out.reshape(-1, V, keep)
    lo = (torch.arange(V) * T)[None, :, None]
    assert bool((per_view >= lo).all()) and bool((per_view < lo + T).all()), out
    assert bool((per_view[..., 1:] > per_view[..., :-1]).all()), out


@FUZZ
@given(select_calls())
def test_select_raises_a_named_error_or_answers_validly(call) -> None:
    attn, kwargs = call
    try:
        out = select(attn, **kwargs)
    except Exception as error:  # noqa: BLE001 - the assertion says which errors are allowed
        _assert_names_an_argument(error)
        OUTCOMES["error"] += 1
        return
    _assert_valid_selection(out, attn, kwargs)
    OUTCOMES["valid"] += 1


@FUZZ
@given(select_calls())
def test_the_op_called_directly_agrees_with_select(call) -> None:
    """``torch.ops.geoscaffold.select`` answers exactly where ``select`` (without its data check) does."""
    attn, kwargs = call
    args = _op_args(attn, kwargs)
    if args is None:
        return  # an argument the op's schema itself refuses (not a Python int / float / str)
    kwargs = {**kwargs, "check_finite": False, "generator": None}
    try:
        expected = select(attn, **kwargs)
    except (TypeError, ValueError) as error:
        with pytest.raises(type(error), match=re.escape(str(error))):
            torch.ops.geoscaffold.select(*args)
        return
    assert torch.equal(torch.ops.geoscaffold.select(*args), expected)


def _op_args(attn: torch.Tensor, kwargs: dict) -> tuple | None:
    """The op's flat arguments for a ``select`` call, or None where its schema types do not fit."""
    grid, regions = kwargs["grid"], kwargs["regions"]
    if not (
        isinstance(grid, (tuple, list))
        and len(grid) == 2
        and isinstance(regions, (tuple, list))
        and len(regions) == 2
    ) or kwargs["method"] in ("random", "stratified_random"):
        return None
    ints = (kwargs["keep"], *grid, kwargs["num_views"], *regions)
    if not all(type(x) is int for x in ints) or type(kwargs["rho"]) is not float:
        return None
    keep, h, w, views, nr, nc = ints
    return (
        attn,
        kwargs["query_mask"],
        None,
        keep,
        h,
        w,
        views,
        kwargs["method"],
        nr,
        nc,
        kwargs["rho"],
        kwargs["backend"],
    )


@FUZZ
@given(
    st.integers(1, 3),
    st.integers(1, 2),
    st.integers(1, 4),
    st.integers(1, 4),
    st.integers(1, 4),
    st.integers(-2, 2),
    _int_like(0, 3),
    _pair(0, 5),
    st.sampled_from(["sorted", "shuffled", "shift", "neg"]),
)
def test_coverage_radius_raises_a_named_error_or_answers(
    B, V, h, w, keep, extra, num_views, grid, how
) -> None:
    T = h * w
    keep = min(keep, T)
    g = torch.Generator().manual_seed(B * 100 + V * 10 + keep)
    idx = torch.cat(
        [torch.stack([torch.randperm(T, generator=g)[:keep] for _ in range(B)]) + v * T for v in range(V)],
        dim=1,
    )
    idx = {"sorted": idx.sort(-1).values, "shuffled": idx, "shift": idx + extra, "neg": idx - T}[how]
    grid = (h, w) if extra == 0 else grid
    num_views = V if extra == 1 else num_views
    try:
        out = coverage_radius(idx, grid=grid, num_views=num_views)
    except Exception as error:  # noqa: BLE001
        _assert_names_an_argument(error)
        return
    # it answered, so the indices must have fitted: every entry inside its view of the grid
    T, views = int(grid[0]) * int(grid[1]), int(num_views)
    local = idx.reshape(B, views, -1) - (torch.arange(views) * T)[:, None]
    assert bool((local >= 0).all()) and bool((local < T).all()), "answered for indices outside their view"
    assert out.shape == (B, views) and out.dtype == torch.float32
    torch.testing.assert_close(
        out.double(), reference.coverage_radius(idx, grid=grid, num_views=views), rtol=0, atol=1e-5
    )


@FUZZ
@given(
    _int_like(-2, 300),
    st.one_of(st.floats(-1, 2), st.just(float("nan")), st.just(np.float32(0.8)), st.just("0.8")),
)
def test_keep_count_raises_a_named_error_or_answers(tokens, ratio) -> None:
    try:
        keep = keep_count(tokens, ratio)
    except Exception as error:  # noqa: BLE001
        _assert_names_an_argument(error)
        return
    assert isinstance(keep, int) and 1 <= keep <= int(tokens)


def test_the_fuzzed_space_reaches_both_outcomes() -> None:
    """Runs after the select fuzz (file order): its calls were neither all errors nor all valid."""
    if OUTCOMES["error"] + OUTCOMES["valid"] == 0:
        pytest.skip("the select fuzz did not run in this session")
    assert OUTCOMES["valid"] >= 30 and OUTCOMES["error"] >= 30, OUTCOMES
