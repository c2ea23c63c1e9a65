"""``benchmarks/bench_transformers.py --smoke`` runs on the CPU and writes both tables in the README generator's format."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch

pytest.importorskip("transformers")

from benchmarks.report import load_results


def _bench():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_transformers.py"
    spec = importlib.util.spec_from_file_location("bench_transformers", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench


def test_ideal_row_computes_what_the_bare_loop_computes():
    """The ``ideal`` reference (the model's forward through the seam, selection replaced by a fixed set) and
    ``ideal_loop`` run the same layers on the same kept set: same logits, and not the unpruned ones."""
    from geoscaffold_kernels import keep_count
    from geoscaffold_kernels.integrations.transformers import enable_pruning

    bench = _bench()
    model = bench.build(True, torch.device("cpu"), torch.float32)
    visual_start, prompt_start, length = bench.oft_layout()
    embeds = torch.randn(2, length, model.config.hidden_size, generator=torch.Generator().manual_seed(0))
    kept = bench.first_keep(keep_count(256, 0.875), length, torch.device("cpu"))
    with torch.no_grad():
        unpruned = model(inputs_embeds=embeds, use_cache=False).logits
        loop = bench.ideal_loop(model, embeds, kept)
        with enable_pruning(model, visual_start=visual_start, num_views=bench.VIEWS, grid=bench.GRID, ratio=0.875,
                            layer=bench.LAYER, queries=(prompt_start, -(bench.ACTIONS + 1))) as handle:
            bench.fixed_selection(handle, kept)
            seam = model(inputs_embeds=embeds, use_cache=False).logits
    torch.testing.assert_close(seam, loop, atol=1e-5, rtol=1e-5)
    assert (seam - unpruned).abs().max() > 1e-3


def test_smoke_run_writes_a_results_table(tmp_path):
    bench = _bench()
    assert bench.main(["--smoke", "--batch-sizes", "1", "--profile-decode", "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "transformers_cpu.json").read_text())
    methods = {(row[1], row[2]) for row in data["rows"]}
    assert methods == {("unpruned", None), ("ideal", 0.75), ("ideal", 0.875), ("ideal_loop", 0.75), ("ideal_loop", 0.875),
                       ("fastv", 0.75), ("fastv", 0.875),
                       ("geoscaffold", 0.75), ("geoscaffold", 0.875)}
    by_name = {(row[1], row[2]): row for row in data["rows"]}
    assert by_name[("geoscaffold", 0.875)][4] == 1 + 2 * 32 + 1 + 40 + 56 + 1  # tokens after K
    assert by_name[("geoscaffold", 0.875)][7] is not None  # compared with the ideal loop of the same run
    tables = load_results(tmp_path)
    assert len(tables) == 2
    fast = {(row[1], row[2]): row for row in tables[1]["rows"]}
    if importlib.util.find_spec("lerobot") is not None:  # the pi0-FAST table needs lerobot
        assert set(fast) == {("unpruned", None), ("fastv", 0.875), ("geoscaffold", 0.75), ("geoscaffold", 0.875)}
        assert fast[("geoscaffold", 0.875)][3] == 2 * 32 + 48 + 1  # prefix tokens after K
        profile = (tmp_path / "pi0_fast_decode_profile_b1.txt").read_text()
        assert profile.count("== ") == 4 and "aten::" in profile  # one op table per variant
