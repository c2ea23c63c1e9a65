"""Covering design of selection cases, shared by the PyTorch-path and Triton-kernel parity tests.

The full Cartesian product of the axes below is far too slow for the loop oracle, so ``sweep_cases``
builds a covering design instead:

* every ``preset x grid x regions x keep`` combination appears at least once (``keep`` drawn from
  ``{1, M-1, M, 51, T}``, deduplicated, combinations with ``keep > T``, ``keep < 1`` or regions larger
  than the grid skipped);
* the remaining axes (batch ``B``, views ``V``, heads ``H`` incl. the 3-D head-averaged form, queries
  ``Tq``, query-mask pattern, input dtype, ``rho``) are cycled deterministically over those combinations
  with pairwise co-prime cycle lengths, so every value of every axis appears many times and in varied
  company.

``budget="ci"`` is one case per combination (the CI sweep); ``budget="full"`` repeats every combination
with three different shape profiles (for GPU runs of the Triton kernel). ``make_inputs(case, seed)``
builds the inputs from fixed seeds, so a failing id reproduces exactly.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable
from dataclasses import dataclass

import pytest
import torch

from geoscaffold_kernels import METHODS
from geoscaffold_kernels.presets import PRESETS

GRIDS: tuple[tuple[int, int], ...] = ((16, 16), (24, 24), (14, 18), (5, 7))
REGIONS: tuple[tuple[int, int], ...] = ((4, 4), (3, 3), (2, 5), (1, 1))
BATCHES: tuple[int, ...] = (1, 3)
VIEWS: tuple[int, ...] = (1, 2, 3)
# 0 = the 3-D head-averaged form [B, Tq, V*T]; 1 and 8 = the 4-D per-head form [B, H, Tq, V*T]
HEADS: tuple[int, ...] = (0, 1, 8)
QUERIES: tuple[int, ...] = (1, 7, 200)
# none: query_mask=None; ragged: random per-sample masks, sample 1 (or, for B=1, every other
# ragged case's only sample) has no valid query; empty: no sample has a valid query; full: all True
MASKS: tuple[str, ...] = ("ragged", "none", "ragged", "full", "empty", "ragged", "none")
DTYPES: tuple[str, ...] = ("float32", "float32", "bfloat16", "float32", "float16")
RHOS: tuple[float, ...] = (0.2, 0.5, 1.0, 0.2, 0.1, 0.35, 0.2, 0.75, 0.2, 0.05, 0.2)

_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
_DTYPE_TAG = {"float32": "", "bfloat16": "-bf16", "float16": "-fp16"}


@dataclass(frozen=True)
class Case:
    """One selection problem. ``H == 0`` means the 3-D head-averaged attention form."""

    method: str
    grid: tuple[int, int]
    regions: tuple[int, int]
    keep: int
    B: int = 1
    V: int = 1
    H: int = 1
    Tq: int = 7
    mask: str = "ragged"
    dtype: str = "float32"
    rho: float = 0.2

    @property
    def T(self) -> int:
        return self.grid[0] * self.grid[1]

    @property
    def M(self) -> int:
        return self.regions[0] * self.regions[1]

    @property
    def torch_dtype(self) -> torch.dtype:
        return _DTYPES[self.dtype]

    @property
    def is_random(self) -> bool:
        return PRESETS[self.method].random

    @property
    def id(self) -> str:
        heads = "Havg" if self.H == 0 else f"H{self.H}"
        rho = "" if self.rho == 0.2 else f"-rho{self.rho:g}"
        mask = "" if self.mask == "ragged" else f"-m{self.mask}"
        return (
            f"B{self.B}-V{self.V}-{heads}-Tq{self.Tq}-g{self.grid[0]}x{self.grid[1]}"
            f"-r{self.regions[0]}x{self.regions[1]}-k{self.keep}-{self.method}"
            f"{_DTYPE_TAG[self.dtype]}{mask}{rho}"
        )

    def select_kwargs(self) -> dict:
        """Keyword arguments shared by ``geoscaffold_kernels.select`` and ``reference.select``."""
        return {"keep": self.keep, "grid": self.grid, "num_views": self.V, "method": self.method,
                "regions": self.regions, "rho": self.rho}


def keep_values(grid: tuple[int, int], regions: tuple[int, int]) -> list[int]:
    """``{1, M-1, M, 51, T}`` restricted to ``[1, T]``, deduplicated, ascending."""
    T = grid[0] * grid[1]
    M = regions[0] * regions[1]
    return sorted({k for k in (1, M - 1, M, 51, T) if 1 <= k <= T})


def combinations(methods: Iterable[str] = METHODS) -> list[tuple[str, tuple[int, int], tuple[int, int], int]]:
    """Every valid ``(method, grid, regions, keep)`` the sweep must cover."""
    out = []
    for method in methods:
        for grid in GRIDS:
            for regions in REGIONS:
                if regions[0] > grid[0] or regions[1] > grid[1]:
                    continue
                for keep in keep_values(grid, regions):
                    out.append((method, grid, regions, keep))
    return out


def _profile(i: int) -> dict:
    """Shape axes of the ``i``-th case: each axis cycles with its own (pairwise co-prime) period."""
    # periods: B 2, V 3, H 3 (offset by i // 3 so V and H do not lock together), Tq 3 (offset by i // 9),
    # masks 7, dtypes 5, rhos 11
    return {
        "B": BATCHES[i % 2],
        "V": VIEWS[i % 3],
        "H": HEADS[(i + i // 3) % 3],
        "Tq": QUERIES[(i + i // 9 + 1) % 3],
        "mask": MASKS[i % len(MASKS)],
        "dtype": DTYPES[i % len(DTYPES)],
        "rho": RHOS[i % len(RHOS)],
    }


def cases(methods: Iterable[str] = METHODS, budget: str = "ci") -> list[Case]:
    """The covering design as plain ``Case`` objects (see the module docstring)."""
    if budget not in ("ci", "full"):
        raise ValueError(f"budget must be 'ci' or 'full', got {budget!r}")
    repeats = 1 if budget == "ci" else 3
    out: list[Case] = []
    seen: set[str] = set()
    i = 0
    for r in range(repeats):
        for method, grid, regions, keep in combinations(methods):
            case = Case(method=method, grid=grid, regions=regions, keep=keep, **_profile(i + 17 * r))
            i += 1
            if case.id in seen:
                continue
            seen.add(case.id)
            out.append(case)
    return out


def sweep_cases(methods: Iterable[str] = METHODS, budget: str = "ci") -> list:
    """``pytest.param(Case(...), id="B1-V3-H8-Tq200-g16x16-r4x4-k51-geoscaffold")`` for every case."""
    return [pytest.param(case, id=case.id) for case in cases(methods, budget)]


def _seed_of(case: Case, seed: int) -> int:
    return (zlib.crc32(case.id.encode()) * 1_000_003 + seed) % (2**63 - 1)


def make_inputs(case: Case, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``(attn, query_mask)`` of a case from fixed seeds (CPU tensors; move them as needed).

    attn: softmax of ``randn`` (scaled, so some rows are peaky) over the visual keys plus a few text keys,
    visual part kept, so rows need not sum to 1; cast to the case's dtype. ``[B, Tq, V*T]`` for
    ``H == 0``, else ``[B, H, Tq, V*T]``. query_mask: ``[B, Tq]`` bool or None (see ``MASKS``).
    """
    g = torch.Generator().manual_seed(_seed_of(case, seed))
    VT = case.V * case.T
    heads = () if case.H == 0 else (case.H,)
    shape = (case.B, *heads, case.Tq)
    scale = 1.0 + 3.0 * torch.rand(shape + (1,), generator=g)  # per-row temperature
    logits = torch.randn(shape + (VT + 5,), generator=g) * scale
    attn = torch.softmax(logits, dim=-1)[..., :VT].to(case.torch_dtype)

    if case.mask == "none":
        return attn, None
    if case.mask == "full":
        return attn, torch.ones(case.B, case.Tq, dtype=torch.bool)
    if case.mask == "empty":
        return attn, torch.zeros(case.B, case.Tq, dtype=torch.bool)
    mask = torch.rand(case.B, case.Tq, generator=g) < 0.6
    mask[:, 0] |= torch.rand(case.B, generator=g) < 0.5  # some samples start with a valid query
    for b in range(case.B):  # prefix padding on some samples, random holes on others
        if b % 2 == 0:
            n = int(torch.randint(1, case.Tq + 1, (1,), generator=g))
            mask[b] = torch.arange(case.Tq) < n
    if case.B >= 2:
        mask[1] = False  # a sample with no valid query
    elif zlib.crc32(case.id.encode()) % 2:
        mask[0] = False
    return attn, mask


def random_keys(case: Case, seed: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """What ``select`` draws from ``torch.Generator(device).manual_seed(seed)`` for a random preset."""
    g = torch.Generator(device=device).manual_seed(seed)
    return torch.rand(case.B, case.V, case.T, generator=g, dtype=torch.float32, device=device)
