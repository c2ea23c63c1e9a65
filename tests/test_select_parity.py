"""The vectorized PyTorch path (``backend="torch"``) equals the loop oracle exactly, over the sweep."""

from __future__ import annotations

import itertools

import pytest
import torch
from sweep import (
    BATCHES,
    DTYPES,
    GRIDS,
    HEADS,
    MASKS,
    QUERIES,
    REGIONS,
    RHOS,
    VIEWS,
    Case,
    cases,
    combinations,
    make_inputs,
    random_keys,
    sweep_cases,
)

import reference
from geoscaffold_kernels import METHODS, select

SEED = 1234


def _oracle(case: Case, attn: torch.Tensor, query_mask: torch.Tensor | None, seed: int) -> torch.Tensor:
    keys = random_keys(case, seed) if case.is_random else None
    # the oracle gets the very same (possibly bf16/fp16) tensor: it upcasts the same values to float64
    return reference.select(attn, query_mask=query_mask, random_keys=keys, **case.select_kwargs())


@pytest.mark.parametrize("case", sweep_cases())
def test_torch_path_matches_oracle(case: Case) -> None:
    attn, query_mask = make_inputs(case, SEED)
    generator = torch.Generator().manual_seed(SEED) if case.is_random else None
    got = select(attn, query_mask=query_mask, generator=generator, backend="torch", **case.select_kwargs())
    expected = _oracle(case, attn, query_mask, SEED)
    assert got.dtype == torch.int64
    assert got.shape == (case.B, case.V * case.keep)
    assert torch.equal(got, expected), f"first mismatch at {(got != expected).nonzero()[:5].tolist()}"


@pytest.mark.parametrize("method", ["geoscaffold", "fastv", "region_semantic", "stratified_random"])
def test_auto_backend_on_cpu_is_the_torch_path(method: str) -> None:
    case = Case(method=method, grid=(14, 18), regions=(3, 3), keep=40, B=3, V=2, H=8, Tq=7)
    attn, query_mask = make_inputs(case, SEED)
    generator = torch.Generator().manual_seed(SEED) if case.is_random else None
    got = select(attn, query_mask=query_mask, generator=generator, **case.select_kwargs())
    assert torch.equal(got, _oracle(case, attn, query_mask, SEED))


def test_non_contiguous_attention_matches_oracle() -> None:
    """Any strides: a transposed-then-transposed-back view and a slice of a wider tensor."""
    case = Case(method="geoscaffold", grid=(16, 16), regions=(4, 4), keep=51, B=3, V=2, H=4, Tq=7)
    attn, query_mask = make_inputs(case, SEED)
    strided = attn.transpose(1, 2).contiguous().transpose(1, 2)
    wide = torch.cat([attn, torch.rand_like(attn)], dim=-1)[..., : attn.shape[-1]]
    expected = _oracle(case, attn, query_mask, SEED)
    for x in (strided, wide):
        assert not x.is_contiguous()
        got = select(x, query_mask=query_mask, backend="torch", **case.select_kwargs())
        assert torch.equal(got, expected)


# ------------------------------------------------------------------------------ the design's own coverage
def test_sweep_covers_every_combination_and_axis_value() -> None:
    design = cases()
    covered = {(c.method, c.grid, c.regions, c.keep) for c in design}
    assert covered == set(combinations(METHODS))
    assert {c.method for c in design} == set(METHODS)
    for name, values in [("B", BATCHES), ("V", VIEWS), ("H", HEADS), ("Tq", QUERIES), ("mask", MASKS),
                         ("dtype", DTYPES), ("rho", RHOS), ("grid", GRIDS), ("regions", REGIONS)]:
        assert {getattr(c, name) for c in design} == set(values), name
    # the keep axis: 1, M-1, M, 51 and T all occur
    kinds = {k for c in design for k, value in
             [("1", 1), ("M-1", c.M - 1), ("M", c.M), ("51", 51), ("T", c.T)] if c.keep == value}
    assert kinds == {"1", "M-1", "M", "51", "T"}
    # semantic presets meet heavy shapes, low precision and empty masks, not just the cheap profiles
    for method in ("geoscaffold", "fastv", "region_semantic"):
        mine = [c for c in design if c.method == method]
        assert any(c.H == 8 and c.Tq == 200 for c in mine), method
        assert any(c.B == 3 and c.V == 3 for c in mine), method
        assert {c.dtype for c in mine} == set(DTYPES), method
        assert {c.mask for c in mine} == set(MASKS), method
    ids = [c.id for c in design]
    assert len(ids) == len(set(ids))


def test_sweep_inputs_are_deterministic_and_as_described() -> None:
    case = Case(method="geoscaffold", grid=(5, 7), regions=(2, 5), keep=10, B=3, V=2, H=8, Tq=7,
                dtype="bfloat16")
    a1, m1 = make_inputs(case, 7)
    a2, m2 = make_inputs(case, 7)
    a3, _ = make_inputs(case, 8)
    assert torch.equal(a1, a2) and torch.equal(m1, m2) and not torch.equal(a1, a3)
    assert a1.shape == (3, 8, 7, 70) and a1.dtype == torch.bfloat16
    assert bool((a1 >= 0).all()) and bool((a1.float().sum(-1) <= 1.01).all())
    assert m1.shape == (3, 7) and m1.dtype == torch.bool and not bool(m1[1].any())
    full = cases(budget="full")
    assert {(c.method, c.grid, c.regions, c.keep) for c in full} == set(combinations(METHODS))
    assert len(full) > len(cases())
    for a, b in itertools.pairwise(sweep_cases(methods=["stride"])):
        assert a.id != b.id
