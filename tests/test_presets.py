"""The preset records against SPEC's table, and the lists every other place derives from them."""

from __future__ import annotations

import reference
from geoscaffold_kernels import METHODS
from geoscaffold_kernels.presets import KERNEL_METHODS, PRESETS

# SPEC "Baseline presets", typed from its table: (scores, allocation, inside a region, seed)
SPEC_TABLE = {
    "geoscaffold": ("SEMANTIC", "SEMANTIC", "FPS", "CENTER"),
    "fastv": ("ALL_QUERIES", "NONE", "TOP_SCORE", "NONE"),
    "random": ("NONE", "NONE", "RANDOM", "NONE"),
    "stride": ("NONE", "NONE", "LINSPACE", "CORNER"),
    "global_fps": ("NONE", "NONE", "FPS", "CENTER"),
    "stratified_random": ("NONE", "UNIFORM", "RANDOM", "NONE"),
    "region_semantic": ("SEMANTIC", "SEMANTIC", "TOP_SCORE", "NONE"),
    "region_stride": ("SEMANTIC", "SEMANTIC", "LINSPACE", "CORNER"),
    "region_stride_center": ("SEMANTIC", "SEMANTIC", "LINSPACE", "CENTER"),
    "region_fps_corner": ("SEMANTIC", "SEMANTIC", "FPS", "CORNER"),
}


def test_records_are_the_spec_table():
    assert list(PRESETS) == list(SPEC_TABLE)
    for name, p in PRESETS.items():
        assert p.name == name
        assert (p.scores.name, p.allocation.name, p.within.name, p.seed.name) == SPEC_TABLE[name], name


def test_the_oracle_knows_the_same_presets_in_the_same_order():
    assert tuple(reference.PRESETS) == METHODS


def test_derived_properties_and_lists():
    assert {n for n, p in PRESETS.items() if p.random} == {"random", "stratified_random"}
    assert KERNEL_METHODS == tuple(n for n in METHODS if n not in ("random", "stratified_random"))
    assert {n for n, p in PRESETS.items() if not p.regional} == {"fastv", "random", "stride", "global_fps"}
    assert {n for n, p in PRESETS.items() if p.reads_attention} == {
        "geoscaffold", "fastv", "region_semantic", "region_stride", "region_stride_center",
        "region_fps_corner"}


def test_every_kernel_preset_compiles_its_own_variant():
    from geoscaffold_kernels.launch import kernel_switches

    switches = [tuple(kernel_switches(PRESETS[n]).items()) for n in KERNEL_METHODS]
    assert len(set(switches)) == len(KERNEL_METHODS)
