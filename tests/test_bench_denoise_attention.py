"""benchmarks/bench_denoise_attention.py on a CPU: every form computes lerobot's attention, the file is written."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_denoise_attention as bench


def test_prefix_lengths_follow_the_shapes() -> None:
    rows = {(shape, method): prefix for shape, method, prefix in bench.prefix_lengths([0.8])}
    # 3 slots of 256 patches + 200 text tokens; at R = 0.8 round(0.2 * 256) = 51 kept per view
    assert rows["slots3_text200", "unpruned"] == 968
    assert rows["slots3_text200", "geoscaffold@0.8"] == 3 * 51 + 200
    assert rows["slots3_text200", "geoscaffold+drop_padding@0.8"] == 2 * 51 + 60
    assert rows["cams2_text48", "unpruned"] == 560


@pytest.mark.parametrize("form", [f for f in bench.FORMS if f not in ("eager", "fused_best")])
@pytest.mark.parametrize("prefix", [1, 13, 64])
def test_every_form_is_the_same_attention(form: str, prefix: int) -> None:
    dtype = torch.float32 if form.startswith("fused") else torch.float64  # the fused kernel's dtypes: float32, bf16, fp16
    query, key, value, mask = bench.attention_inputs(2, 4, prefix, 5, 16, dtype, torch.device("cpu"), seed=3)
    # a masked column must get no weight in every form (the padded forms add their own on top)
    mask[..., 2] = torch.finfo(mask.dtype).min
    reference = bench.eager(query, key, value, mask)
    out = bench.FORM_FUNCTIONS[form](query, key, value, mask)
    assert out.shape == reference.shape == (2, 4, 5, 16)
    # the softmax runs in float32 as transformers runs it, so agreement is to float32 precision
    torch.testing.assert_close(out, reference, rtol=1e-5, atol=1e-6)


def test_eager_matches_transformers() -> None:
    from transformers.models.gemma.modeling_gemma import eager_attention_forward

    query, key, value, mask = bench.attention_inputs(1, 8, 30, 6, 16, torch.float32, torch.device("cpu"), seed=1)
    module = torch.nn.Module()
    module.num_key_value_groups, module.training = 8, False
    expected, _ = eager_attention_forward(module, query, key, value, mask, scaling=16 ** -0.5)
    torch.testing.assert_close(bench.eager(query, key, value, mask).transpose(1, 2), expected, rtol=0, atol=0)


def test_cpu_run_writes_every_form(tmp_path: Path) -> None:
    assert bench.main(["--device", "cpu", "--out", str(tmp_path), "--head-dim", "16", "--rep", "30",
                       "--ratios", "0.8", "--fused-configs", "64x32x0x8,64x32x1x8"]) == 0
    data = json.loads((tmp_path / "attention_cpu.json").read_text())
    assert data["forms"] == list(bench.FORMS)
    assert len(data["results"]) == 3 * len(bench.SHAPES)
    for row in data["results"]:
        assert row["L"] == row["P"] + 50
        for form in bench.FORMS:
            assert row[form]["us"] > 0
            assert row[form]["max_diff"] < 1e-4, (row["method"], form)
    table = data["columns"], data["rows"]
    assert len(table[0]) == 5 + 2 * len(bench.FORMS) and len(table[1]) == len(data["results"])
    assert {row["fused_config"] for row in data["results"]} <= {"64x32x0x8", "64x32x1x8"}
    for row, result in zip(table[1], data["results"]):
        assert row[:4] == [result["shape"], result["method"], result["batch"], result["L"]]
        assert row[4] == result["eager"]["us"]


def test_forms_restrict_what_is_timed(tmp_path: Path) -> None:
    """--forms: only those forms are timed and tabled (the GPU sweep's quick rerun), an unknown one is named."""
    assert bench.main(["--device", "cpu", "--out", str(tmp_path), "--head-dim", "16", "--rep", "30",
                       "--ratios", "0.8", "--forms", "eager_cat,fused_best", "--fused-configs", "64x32x1x8"]) == 0
    data = json.loads((tmp_path / "attention_cpu.json").read_text())
    assert data["forms"] == ["eager_cat", "fused_best"]
    assert all("eager" not in row and "fused" not in row and row["fused_best"]["max_diff"] < 1e-4
               for row in data["results"])
    assert data["columns"][4:6] == ["eager_cat us", "eager_cat diff"] and len(data["columns"]) == 9
    with pytest.raises(SystemExit):
        bench.main(["--device", "cpu", "--out", str(tmp_path), "--forms", "eager,flash"])


def test_results_render_in_the_report(tmp_path: Path) -> None:
    """report.py refuses a results file without columns / rows (session 47: the first GPU file had none)."""
    import report

    bench.main(["--device", "cpu", "--out", str(tmp_path), "--head-dim", "16", "--rep", "5", "--ratios", "0.8",
                "--fused-configs", "64x32x1x8"])
    rendered = report.render_markdown(report.load_results(tmp_path))
    assert "padded8 us" in rendered and "slots3_text200" in rendered


@pytest.mark.parametrize("config", bench.FUSED_CONFIGS)
def test_every_fused_config_is_the_same_attention(config: str) -> None:
    """Each launch configuration fused_best may pick computes the same attention (interpreted on a CPU; the
    blocks are clamped by the launcher where the shape is smaller)."""
    # head dim 64: a value_split of 4 leaves the kernel 16 columns, its minimum
    query, key, value, mask = bench.attention_inputs(1, 4, 37, 5, 64, torch.float32, torch.device("cpu"), seed=4)
    torch.testing.assert_close(bench.fused(query, key, value, mask, config), bench.eager(query, key, value, mask),
                               rtol=1e-5, atol=1e-5)
