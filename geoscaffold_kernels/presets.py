"""The selection presets: points of one design space (allocation x intra-region rule x seed).

See ``SPEC.md`` "Baseline presets". This module only names them and says which ingredients each needs,
so validation, the PyTorch path, the kernel launcher and the oracle agree on one list.
"""

from __future__ import annotations

METHODS: tuple[str, ...] = (
    "geoscaffold",
    "fastv",
    "random",
    "stride",
    "global_fps",
    "stratified_random",
    "region_semantic",
    "region_stride",
    "region_stride_center",
    "region_fps_corner",
)

# Allocation by semantic region weights (SPEC step 3 with step-1 scores).
SEMANTIC_ALLOCATION: frozenset[str] = frozenset(
    {"geoscaffold", "region_semantic", "region_stride", "region_stride_center", "region_fps_corner"}
)
# Region presets: allocation over regions, then an intra-region rule.
REGION_METHODS: frozenset[str] = SEMANTIC_ALLOCATION | {"stratified_random"}
# Need random keys drawn from the caller's generator.
RANDOM_METHODS: frozenset[str] = frozenset({"random", "stratified_random"})
# Deterministic presets: what the fused Triton kernel implements.
KERNEL_METHODS: tuple[str, ...] = tuple(m for m in METHODS if m not in RANDOM_METHODS)


def method_id(method: str) -> int:
    """Stable integer id of a preset (position in ``METHODS``), used as a kernel constexpr."""
    return METHODS.index(method)
