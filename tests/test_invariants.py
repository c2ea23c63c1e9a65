"""Output-contract invariants on generated inputs, garbage included (SPEC "Output").

Every preset, every input (NaN, Inf, all-zero, one-hot, negative, huge): ``[B, V*keep]`` int64, per view
exactly ``keep`` indices, strictly ascending (so distinct), inside view v's columns ``[v*T, (v+1)*T)``;
the region presets give every region at least one token when ``keep >= M`` and at most one when
``keep < M``. Regions are recomputed here from the SPEC's band formula, not read from the package.
"""

from __future__ import annotations

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import reference
from geoscaffold_kernels import METHODS, select
from geoscaffold_kernels.presets import PRESETS

# SPEC "Baseline presets": the presets whose allocation runs over regions (semantic or uniform), and those
# drawing random keys (tests/test_presets.py pins every record against the SPEC's table)
REGION_PRESETS = {name for name, p in PRESETS.items() if p.regional}
RANDOM_PRESETS = {name for name, p in PRESETS.items() if p.random}
PATTERNS = ("softmax", "nan", "inf", "neg_inf", "zero", "onehot", "negative", "huge", "constant")

HYPOTHESIS = settings(max_examples=120, deadline=None, derandomize=True, database=None,
                      suppress_health_check=[HealthCheck.too_slow])


def region_of_token(grid: tuple[int, int], regions: tuple[int, int]) -> torch.Tensor:
    """[T] region id from SPEC step 2: row bands cut at floor(i*h/nr), column bands at floor(j*w/nc)."""
    h, w = grid
    nr, nc = regions
    row_band = [max(i for i in range(nr) if (i * h) // nr <= y) for y in range(h)]
    col_band = [max(j for j in range(nc) if (j * w) // nc <= x) for x in range(w)]
    return torch.tensor([row_band[t // w] * nc + col_band[t % w] for t in range(h * w)])


def make_attention(pattern: str, shape: tuple[int, ...], seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    base = torch.softmax(torch.randn(shape, generator=g) * 3, dim=-1)
    sprinkle = torch.rand(shape, generator=g) < 0.2
    if pattern == "softmax":
        return base
    if pattern == "nan":
        return torch.where(sprinkle, torch.full_like(base, float("nan")), base)
    if pattern == "inf":
        return torch.where(sprinkle, torch.full_like(base, float("inf")), base)
    if pattern == "neg_inf":
        return torch.where(sprinkle, torch.full_like(base, float("-inf")), base)
    if pattern == "zero":
        return torch.zeros(shape)
    if pattern == "onehot":
        hot = torch.randint(0, shape[-1], shape[:-1], generator=g)
        return torch.nn.functional.one_hot(hot, shape[-1]).float()
    if pattern == "negative":
        return torch.randn(shape, generator=g)
    if pattern == "huge":
        return torch.rand(shape, generator=g) * 3e38
    if pattern == "constant":
        return torch.full(shape, 0.125)
    raise ValueError(pattern)


def check_contract(out: torch.Tensor, *, B: int, V: int, keep: int, grid: tuple[int, int],
                   regions: tuple[int, int], method: str) -> None:
    T = grid[0] * grid[1]
    M = regions[0] * regions[1]
    assert out.dtype == torch.int64
    assert out.shape == (B, V * keep)
    region = region_of_token(grid, regions)
    for b in range(B):
        for v in range(V):
            part = out[b, v * keep:(v + 1) * keep]
            assert bool((part >= v * T).all()) and bool((part < (v + 1) * T).all()), (b, v, part)
            assert bool((part[1:] > part[:-1]).all()), f"not strictly ascending: {part.tolist()}"
            if method in REGION_PRESETS:
                per_region = torch.bincount(region[part - v * T], minlength=M)
                if keep >= M:
                    assert bool((per_region >= 1).all()), f"empty region: {per_region.tolist()}"
                else:
                    assert bool((per_region <= 1).all()), f"region with 2 tokens: {per_region.tolist()}"


@st.composite
def problems(draw):
    h = draw(st.integers(1, 10))
    w = draw(st.integers(1, 10))
    nr = draw(st.integers(1, min(h, 4)))
    nc = draw(st.integers(1, min(w, 4)))
    T = h * w
    return {
        "grid": (h, w), "regions": (nr, nc), "T": T,
        "V": draw(st.integers(1, 3)), "B": draw(st.integers(1, 3)), "Tq": draw(st.integers(1, 5)),
        "H": draw(st.sampled_from([0, 1, 3])),
        "keep": draw(st.one_of(st.integers(1, T),
                            st.sampled_from([1, T, min(T, nr * nc), max(1, nr * nc - 1)]))),
        "method": draw(st.sampled_from(METHODS)),
        "rho": draw(st.one_of(st.sampled_from([0.2, 1.0]), st.floats(0.01, 1.0))),
        "pattern": draw(st.sampled_from(PATTERNS)),
        "mask": draw(st.sampled_from(["none", "random", "empty"])),
        "dtype": draw(st.sampled_from([torch.float32, torch.float32, torch.bfloat16, torch.float16])),
        "seed": draw(st.integers(0, 2**31 - 1)),
    }


def build(p: dict) -> tuple[torch.Tensor, torch.Tensor | None]:
    heads = () if p["H"] == 0 else (p["H"],)
    attn = make_attention(p["pattern"], (p["B"], *heads, p["Tq"], p["V"] * p["T"]), p["seed"]).to(p["dtype"])
    g = torch.Generator().manual_seed(p["seed"] + 1)
    if p["mask"] == "none":
        mask = None
    elif p["mask"] == "empty":
        mask = torch.zeros(p["B"], p["Tq"], dtype=torch.bool)
    else:
        mask = torch.rand(p["B"], p["Tq"], generator=g) < 0.5
    return attn, mask


@HYPOTHESIS
@given(problems())
def test_output_contract_on_any_input(p: dict) -> None:
    attn, mask = build(p)
    generator = torch.Generator().manual_seed(p["seed"]) if p["method"] in RANDOM_PRESETS else None
    out = select(attn, keep=p["keep"], grid=p["grid"], num_views=p["V"], method=p["method"],
                 regions=p["regions"], rho=p["rho"], query_mask=mask, generator=generator,
                 check_finite=False, backend="torch")
    check_contract(out, B=p["B"], V=p["V"], keep=p["keep"], grid=p["grid"], regions=p["regions"],
                   method=p["method"])


@HYPOTHESIS
@given(problems())
def test_op_output_contract_with_any_random_keys(p: dict) -> None:
    """The custom op straight, random presets fed keys with ties (a coarse grid of values)."""
    attn, mask = build(p)
    g = torch.Generator().manual_seed(p["seed"])
    keys = None
    if p["method"] in RANDOM_PRESETS:
        keys = torch.randint(0, 4, (p["B"], p["V"], p["T"]), generator=g).float() / 4
    out = torch.ops.geoscaffold.select(attn, mask, keys, p["keep"], *p["grid"], p["V"], p["method"],
                                       *p["regions"], float(p["rho"]), "torch")
    check_contract(out, B=p["B"], V=p["V"], keep=p["keep"], grid=p["grid"], regions=p["regions"],
                   method=p["method"])


# ------------------------------------------------------------------ garbage input: same answer as the oracle
# Non-finite entries read as 0 after the head mean and zero weight sums fall back to capacities in both
# implementations; these patterns have no float near-ties, so the comparison is exact.
@pytest.mark.parametrize("pattern", ["nan", "inf", "neg_inf", "zero", "negative", "constant"])
@pytest.mark.parametrize("method", [m for m in METHODS if m not in RANDOM_PRESETS])
@pytest.mark.parametrize("grid,regions,keep",
                         [((8, 8), (4, 4), 20), ((5, 7), (2, 3), 4), ((6, 9), (3, 4), 12)],
                         ids=["g8x8-r4x4-k20", "g5x7-r2x3-k4", "g6x9-r3x4-k12"])
def test_garbage_attention_matches_oracle(pattern: str, method: str, grid, regions, keep) -> None:
    B, H, Tq, V = 2, 2, 5, 2
    T = grid[0] * grid[1]
    attn = make_attention(pattern, (B, H, Tq, V * T), seed=11)
    mask = torch.tensor([[True, True, False, True, True], [False, True, True, True, False]])
    kwargs = {"keep": keep, "grid": grid, "num_views": V, "method": method, "regions": regions, "query_mask": mask}
    got = select(attn, check_finite=False, backend="torch", **kwargs)
    expected = reference.select(attn, **kwargs)
    assert torch.equal(got, expected), f"{got.tolist()} != {expected.tolist()}"
    check_contract(got, B=B, V=V, keep=keep, grid=grid, regions=regions, method=method)


def test_one_hot_attention_matches_oracle() -> None:
    """One-hot rows, one head, T a power of two: every float32 step is exact, ties are real ties."""
    grid, V = (8, 8), 1
    for seed in range(5):
        attn = make_attention("onehot", (2, 1, 6, V * 64), seed=seed)
        for method in [m for m in METHODS if m not in RANDOM_PRESETS]:
            kwargs = {"keep": 20, "grid": grid, "num_views": V, "method": method, "regions": (4, 4), "rho": 0.5}
            got = select(attn, backend="torch", **kwargs)
            assert torch.equal(got, reference.select(attn, **kwargs)), method


@pytest.mark.parametrize("method", [m for m in METHODS if m not in RANDOM_PRESETS])
def test_no_valid_query_means_zero_scores(method: str) -> None:
    """With no valid query every s_t = 0: the selection cannot depend on the attention values."""
    grid, regions, keep, V = (8, 8), (4, 4), 20, 2
    a1 = make_attention("softmax", (2, 3, 4, V * 64), seed=1)
    a2 = make_attention("softmax", (2, 3, 4, V * 64), seed=2)
    empty = torch.zeros(2, 4, dtype=torch.bool)
    kwargs = {"keep": keep, "grid": grid, "num_views": V, "method": method, "regions": regions, "query_mask": empty}
    out = select(a1, backend="torch", **kwargs)
    assert torch.equal(out, select(a2, backend="torch", **kwargs))
    assert torch.equal(out, select(torch.zeros_like(a1), backend="torch", **kwargs))
    assert torch.equal(out, reference.select(a1, **kwargs))


# ------------------------------------------------------------------------------------------ random presets
@pytest.mark.parametrize("method", sorted(RANDOM_PRESETS))
@pytest.mark.parametrize("grid,regions,keep",
                         [((16, 16), (4, 4), 51), ((5, 7), (2, 5), 7), ((14, 18), (3, 3), 8)],
                         ids=["g16x16-r4x4-k51", "g5x7-r2x5-k7", "g14x18-r3x3-k8"])
def test_random_presets_are_seeded_and_valid(method: str, grid, regions, keep: int) -> None:
    B, V = 3, 2
    T = grid[0] * grid[1]
    attn = make_attention("softmax", (B, 2, 4, V * T), seed=0)
    kwargs = {"keep": keep, "grid": grid, "num_views": V, "method": method, "regions": regions}

    def run(seed: int) -> torch.Tensor:
        return select(attn, generator=torch.Generator().manual_seed(seed), **kwargs)

    first = run(7)
    assert torch.equal(first, run(7)), "same seed, different output"
    others = [run(seed) for seed in (8, 9, 10)]
    assert all(not torch.equal(first, o) for o in others), "different seeds gave the same output"
    for out in [first, *others]:
        check_contract(out, B=B, V=V, keep=keep, grid=grid, regions=regions, method=method)
    # the kept sets differ between samples and views of one call (one key per sample, view and token)
    per_view = first.reshape(B, V, keep) - (torch.arange(V) * T)[:, None]
    assert len({tuple(x.tolist()) for x in per_view.reshape(B * V, keep)}) > 1
    # the generator is consumed: two draws in a row differ, and a reseeded generator reproduces both
    g = torch.Generator().manual_seed(7)
    a, b = select(attn, generator=g, **kwargs), select(attn, generator=g, **kwargs)
    assert torch.equal(a, first) and not torch.equal(a, b)
    # and the draws are what the oracle expects from torch.rand(B, V, T) on the same generator
    keys = torch.rand(B, V, T, generator=torch.Generator().manual_seed(7))
    assert torch.equal(first, reference.select(attn, random_keys=keys, **kwargs))


def test_random_preset_without_generator_is_valid() -> None:
    attn = make_attention("softmax", (2, 3, 48), seed=0)
    for method in sorted(RANDOM_PRESETS):
        out = select(attn, keep=10, grid=(6, 8), method=method, regions=(2, 2))
        check_contract(out, B=2, V=1, keep=10, grid=(6, 8), regions=(2, 2), method=method)


def test_random_selection_is_roughly_uniform() -> None:
    """Each of the T tokens is kept with probability keep/T (a loose binomial bound)."""
    T, keep, draws = 35, 7, 400
    attn = torch.zeros(draws, 1, T)
    out = select(attn, keep=keep, grid=(5, 7), method="random", generator=torch.Generator().manual_seed(0))
    counts = torch.bincount(out.flatten(), minlength=T).float()
    expected = draws * keep / T  # 80, sd ~ 8
    assert bool((counts - expected).abs().max() < 40), counts.tolist()
