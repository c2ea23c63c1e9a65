"""Launch configurations: the data file's defaults, explicit configurations, and the plan they give."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from geoscaffold_kernels import select
from geoscaffold_kernels.launch_config import (
    LaunchConfig,
    config_for,
    current_config,
    load_config,
    use_config,
)

# the configuration verified on the H100 (commit 9f5e187, benchmarks/NOTES.md); changing a default is a
# measured decision, so it must show up here
VERIFIED = LaunchConfig(num_warps=8, tile_elements=8192, large_grid_tile_elements=16384, programs_per_sm=2,
                        unroll_heads=True)


def test_defaults_are_the_verified_configuration():
    assert config_for("default") == VERIFIED
    assert config_for("sm_90") == VERIFIED
    assert config_for("sm_80") == VERIFIED  # architectures without an entry take the defaults
    assert current_config(torch.device("cpu")) == VERIFIED


def test_use_config_is_scoped():
    other = dataclasses.replace(VERIFIED, num_warps=4)
    with use_config(other):
        assert current_config(torch.device("cpu")) == other
    assert current_config(torch.device("cpu")) == VERIFIED
    with pytest.raises(TypeError, match="LaunchConfig"), use_config({"num_warps": 4}):
        pass


def test_the_plan_is_the_plan_of_the_configuration_that_launches():
    from geoscaffold_kernels import launch

    def plan(config):
        return launch._launch_plan("geoscaffold", 64, 8, 200, 256, 3, 16, True, 132, config)

    S2, _, k2 = plan(VERIFIED)
    S8, _, k8 = plan(dataclasses.replace(VERIFIED, programs_per_sm=8, num_warps=4, unroll_heads=False))
    assert (k2["num_warps"], k2["UNROLL_HEADS"]) == (8, True)
    assert (k8["num_warps"], k8["UNROLL_HEADS"]) == (4, False)
    assert S8 > S2  # more programs per SM: the queries are split into more chunks
    big = launch._launch_plan("fastv", 1, 8, 200, 576, 3, 1, True, 132, VERIFIED)[2]
    assert big["BLOCK_SEL"] == min(256, 16384 // 1024)  # grids above 256 tokens use the large-grid tile


def test_an_explicit_configuration_keeps_the_indices():
    attn = torch.rand(2, 3, 9, 2 * 64).softmax(-1)
    kw = {"keep": 13, "grid": (8, 8), "num_views": 2, "regions": (3, 3), "backend": "triton"}
    expected = select(attn, **{**kw, "backend": "torch"})
    with use_config(LaunchConfig(num_warps=2, tile_elements=1024, large_grid_tile_elements=1024,
                                 programs_per_sm=1, unroll_heads=False)):
        assert torch.equal(select(attn, **kw), expected)


def test_load_config_and_bad_fields(tmp_path):
    path = tmp_path / "best_config.json"
    path.write_text(json.dumps(dataclasses.replace(VERIFIED, num_warps=16).as_dict()))
    assert load_config(path).num_warps == 16
    with pytest.raises(ValueError, match="unknown launch config field"):
        LaunchConfig.from_dict({**VERIFIED.as_dict(), "warps": 4})
    with pytest.raises(ValueError, match="lacks"):
        LaunchConfig.from_dict({"num_warps": 4})
    with pytest.raises(ValueError, match="power of two"):
        dataclasses.replace(VERIFIED, tile_elements=3000)
    with pytest.raises(ValueError, match="programs_per_sm"):
        dataclasses.replace(VERIFIED, programs_per_sm=0)
    with pytest.raises(TypeError, match="unroll_heads"):
        dataclasses.replace(VERIFIED, unroll_heads=1)
