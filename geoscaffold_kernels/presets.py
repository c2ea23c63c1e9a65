"""The selection presets: points of one design space, defined once (SPEC "Baseline presets").

A preset is a record of four choices: where token scores come from, how the per-view budget is allocated
over regions, which rule picks tokens inside a region, and where that rule starts (its seed). Everything
else reads these fields instead of the preset's name: validation (which presets need a generator), the
PyTorch path's dispatch, the fused kernel's constexpr switches (``launch.kernel_switches``), the
launcher's workspaces and the CLI's lists. The oracle in ``reference/`` keeps its own per-name branches
(it must stay independent); ``tests/test_presets.py`` checks its list against ``METHODS``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum


class Scores(IntEnum):
    """Where token scores come from."""

    NONE = 0  # content-free presets read no attention
    SEMANTIC = 1  # SPEC step 1: mean over the m(n) valid queries of largest variance
    ALL_QUERIES = 2  # FastV's s': mean over all valid queries


class Allocation(IntEnum):
    """How ``keep`` is split over regions (SPEC step 3)."""

    NONE = 0  # one region, the whole view, gets all of keep
    SEMANTIC = 1  # region weights = summed semantic scores
    UNIFORM = 2  # region weights = capacities


class Within(IntEnum):
    """The rule that picks a region's ``n_r`` tokens."""

    FPS = 0  # the first n_r cells of the region's farthest point sampling order
    TOP_SCORE = 1  # the n_r best-scoring cells (ties: lower token)
    LINSPACE = 2  # local row-major indices floor(i * c_r / n_r), i < n_r, from the seed cell on
    RANDOM = 3  # the n_r cells with the smallest random keys


class Seed(IntEnum):
    """Where FPS or the linspace starts inside a region."""

    NONE = 0  # rules without a start (top-score, random)
    CENTER = 1  # the cell nearest the region's centroid (SPEC step 4)
    CORNER = 2  # the region's top-left cell


@dataclass(frozen=True)
class Preset:
    """One point of the design space: ``scores`` x ``allocation`` x ``within`` x ``seed``."""

    name: str
    scores: Scores
    allocation: Allocation
    within: Within
    seed: Seed = Seed.NONE

    @property
    def random(self) -> bool:
        """Draws random keys from the caller's generator (so the deterministic fused kernel cannot run it)."""
        return self.within is Within.RANDOM

    @property
    def regional(self) -> bool:
        """Allocates over the ``regions`` split (else the whole view is one region)."""
        return self.allocation is not Allocation.NONE

    @property
    def reads_attention(self) -> bool:
        return self.scores is not Scores.NONE


_S, _A, _W, _D = Scores, Allocation, Within, Seed
PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        Preset("geoscaffold", _S.SEMANTIC, _A.SEMANTIC, _W.FPS, _D.CENTER),
        Preset("fastv", _S.ALL_QUERIES, _A.NONE, _W.TOP_SCORE),
        Preset("random", _S.NONE, _A.NONE, _W.RANDOM),
        Preset("stride", _S.NONE, _A.NONE, _W.LINSPACE, _D.CORNER),  # floor(i*T/keep) over the whole view
        Preset("global_fps", _S.NONE, _A.NONE, _W.FPS, _D.CENTER),
        Preset("stratified_random", _S.NONE, _A.UNIFORM, _W.RANDOM),
        Preset("region_semantic", _S.SEMANTIC, _A.SEMANTIC, _W.TOP_SCORE),
        Preset("region_stride", _S.SEMANTIC, _A.SEMANTIC, _W.LINSPACE, _D.CORNER),
        Preset("region_stride_center", _S.SEMANTIC, _A.SEMANTIC, _W.LINSPACE, _D.CENTER),
        Preset("region_fps_corner", _S.SEMANTIC, _A.SEMANTIC, _W.FPS, _D.CORNER),
    )
}

METHODS: tuple[str, ...] = tuple(PRESETS)
# Deterministic presets: what the fused Triton kernel implements.
KERNEL_METHODS: tuple[str, ...] = tuple(name for name, p in PRESETS.items() if not p.random)
