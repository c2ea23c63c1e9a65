"""benchmarks/bench_expert_gemms.py on a CPU: the swapped form computes nn.Linear's product, the file is written."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_expert_gemms as bench


@pytest.mark.parametrize("rows, in_features, out_features", [(50, 64, 80), (400, 128, 32), (1, 16, 16)])
def test_swapped_equals_nn_linear(rows: int, in_features: int, out_features: int) -> None:
    x, weight = bench.projection_inputs(rows, in_features, out_features, torch.float32, torch.device("cpu"))
    layer = torch.nn.Linear(in_features, out_features, bias=False)
    with torch.no_grad():
        layer.weight.copy_(weight)
        expected = layer(x)
    torch.testing.assert_close(bench.linear(x, weight), expected, rtol=0, atol=0)
    got = bench.swapped(x, weight)
    assert got.shape == expected.shape and got.is_contiguous()
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


def test_projections_are_pi05_experts() -> None:
    shapes = {name: (k, n) for name, k, n in bench.PROJECTIONS}
    # a stack is its members' output features side by side (merge_projections)
    assert shapes["qkv_merged"] == (1024, sum(shapes[p][1] for p in ("q", "k", "v")))
    assert shapes["gate_up_merged"] == (1024, shapes["gate"][1] + shapes["up"][1])
    assert shapes["o"] == (shapes["q"][1], 1024) and shapes["down"] == (shapes["up"][1], 1024)


def test_cpu_run_writes_and_renders(tmp_path: Path) -> None:
    import report

    assert bench.main(["--device", "cpu", "--out", str(tmp_path), "--scale", "16", "--rep", "30",
                       "--batches", "1,2", "--splitk-configs", "32x2,64x1", "--copies", "2"]) == 0
    data = json.loads((tmp_path / "gemms_cpu.json").read_text())
    assert data["copies"] == 2
    assert [r["projection"] for r in data["results"]] == [p[0] for p in bench.PROJECTIONS] * 2
    for r in data["results"]:
        assert r["M"] == 50 * r["batch"] and r["linear"]["max_diff"] == 0.0
        for form in ("swapped", "transposed"):
            assert r[form]["us"] > 0 and r[form]["max_diff"] < 1e-4, form
        assert r["floor"]["us"] > 0 and r["read"]["us"] > 0
        assert r["autotuned"]["us"] is None  # GPU only
        assert r["splitk"]["us"] > 0 and r["splitk"]["max_diff"] < 1e-4 and r["splitk_config"] in ([32, 2], [64, 1])
    assert len(data["rows"]) == len(data["results"]) and all(len(row) == len(data["columns"]) for row in data["rows"])
    rendered = report.render_markdown(report.load_results(tmp_path))
    assert "gate_up_merged" in rendered and "swapped us" in rendered


@pytest.mark.parametrize("rows, in_features, out_features", [(50, 256, 80), (1, 64, 16), (130, 200, 96)])
@pytest.mark.parametrize("block_n, split", [(32, 1), (64, 2), (32, 8)])
def test_splitk_prototype_equals_nn_linear(rows: int, in_features: int, out_features: int, block_n: int,
                                           split: int) -> None:
    """The Triton prototype (interpreted on a CPU) against nn.Linear, over odd sizes: rows and features not
    multiples of the tiles, a K (200) that does not split evenly, more slices asked than K has blocks."""
    from splitk_gemm import splitk_linear

    x, weight = bench.projection_inputs(rows, in_features, out_features, torch.float32, torch.device("cpu"), seed=3)
    torch.testing.assert_close(splitk_linear(x, weight, block_n, split), x @ weight.t(), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("numel, block", [(1000, 256), (256, 256), (7, 64)])
def test_read_kernel_reads_every_element_once(numel: int, block: int, monkeypatch) -> None:
    """The read floor's kernel (interpreted on a CPU) sums each block of the weight: every element counted
    once, the tail masked."""
    monkeypatch.setenv("TRITON_INTERPRET", "1")
    from splitk_gemm import read_partial_sums

    x = torch.arange(numel, dtype=torch.float32)
    partial = torch.full((-(-numel // block),), float("nan"))
    read_partial_sums(x, partial, block)
    torch.testing.assert_close(partial, torch.stack([c.sum() for c in x.split(block)]))
    with pytest.raises(ValueError, match="partial"):
        read_partial_sums(x, torch.zeros(1), block if numel > block else 1)


def test_splitk_prototype_names_bad_operands() -> None:
    from splitk_gemm import splitk_linear

    with pytest.raises(ValueError, match="weight"):
        splitk_linear(torch.zeros(4, 8), torch.zeros(3, 9))
    with pytest.raises(ValueError, match="contiguous"):
        splitk_linear(torch.zeros(8, 4).t(), torch.zeros(3, 8))


def test_vlm_rows_run_the_prefill_projections(tmp_path: Path) -> None:
    """--model vlm --rows: the language model's shapes at the given row counts, in their own file."""
    assert bench.main(["--device", "cpu", "--out", str(tmp_path), "--scale", "64", "--rep", "30", "--model", "vlm",
                       "--rows", "7,20", "--projections", "gate_up_merged,down", "--splitk-configs", "32x1",
                       "--copies", "2"]) == 0
    data = json.loads((tmp_path / "gemms_vlm_cpu.json").read_text())
    shapes = {name: (k, n) for name, k, n in bench.VLM_PROJECTIONS}
    assert data["model"] == "vlm" and "language model" in data["title"]
    assert [(r["projection"], r["M"]) for r in data["results"]] == [
        ("gate_up_merged", 7), ("down", 7), ("gate_up_merged", 20), ("down", 20)]
    for r in data["results"]:
        assert (r["K"] * 64, r["N"] * 64) == shapes[r["projection"]] and r["batch"] is None
    assert shapes["gate_up_merged"] == (2048, shapes["gate"][1] + shapes["up"][1])
    assert shapes["down"] == (shapes["up"][1], 2048)


def test_unknown_projection_is_named() -> None:
    with pytest.raises(SystemExit):
        bench.main(["--device", "cpu", "--out", "/tmp/unused", "--model", "vlm", "--projections", "gate,qkv_fused"])


def test_each_form_is_timed_over_every_weight_copy() -> None:
    """The timed call runs the form once per weight matrix (so the weights are read from memory, not L2)."""
    x, weight = bench.projection_inputs(4, 8, 8, torch.float32, torch.device("cpu"))
    weights = [weight, weight.clone(), weight.clone()]
    seen: list[int] = []
    bench.per_weight_us(lambda x, w: seen.append(id(w)) or x, x, weights, torch.device("cpu"), 30)
    assert len(seen) % 3 == 0 and set(seen) == {id(w) for w in weights}
