"""``benchmarks/report.py``: the README's results section regenerated from the results files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks.report import main


def run_report(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def assert_one_line_error(rc: int, err: str, *needles: str) -> None:
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("report.py: error:"), err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], (n, err)



def _write_results(d: Path) -> None:
    d.mkdir(parents=True)
    (d / "a_kernel.json").write_text(
        json.dumps(
            {
                "title": "Selection kernel",
                "card": "NVIDIA H200",
                "torch": "2.11.0",
                "triton": "3.6.0",
                "cuda": "13.0",
                "date": "2026-12-14",
                "command": "python benchmarks/bench_kernel.py --out benchmarks/results",
                "columns": ["shape", "torch ms", "triton ms", "speedup"],
                "rows": [["B1 V3 Tq200", 0.4123, 0.0512, 8.05], ["B8 V3 Tq200", 1.5, 0.09, 16.7]],
            }
        )
    )
    (d / "b_policy.json").write_text(
        json.dumps(
            {
                "card": "NVIDIA H100 80GB HBM3",
                "torch": "2.11.0",
                "date": "2026-12-15",
                "command": "python bench_policy.py",
                # a summary copy of tables[0] at the top level (bench_policy.py writes one): shown once
                "title": "pi0.5 prefill",
                "columns": ["R", "ms"],
                "rows": [[0.0, 24.4], [0.875, 10.2]],
                "tables": [
                    {"title": "pi0.5 prefill", "columns": ["R", "ms"], "rows": [[0.0, 24.4], [0.875, 10.2]]},
                    {
                        "title": "pi0.5 total",
                        "date": "2026-12-16",
                        "columns": ["R", "ms"],
                        "rows": [[0.0, 313.0]],
                    },
                ],
            }
        )
    )


def test_report_report_only_rewrites_only_the_marked_section(capsys, tmp_path):
    _write_results(tmp_path / "benchmarks" / "results")
    readme = tmp_path / "README.md"
    readme.write_text(
        "# Title\n\nintro\n\n<!-- results:begin -->\nold table\n<!-- results:end -->\n\n## After\ntail\n"
    )
    rc, out, _ = run_report(capsys, "--root", str(tmp_path))
    assert rc == 0
    text = readme.read_text()
    assert text.startswith("# Title\n\nintro\n\n<!-- results:begin -->\n")
    assert text.endswith("<!-- results:end -->\n\n## After\ntail\n")
    assert "old table" not in text
    section = text.split("<!-- results:begin -->")[1].split("<!-- results:end -->")[0]
    for s in (
        "### Selection kernel",
        "NVIDIA H200, torch 2.11.0, triton 3.6.0, CUDA 13.0, 2026-12-14",
        "`python benchmarks/bench_kernel.py --out benchmarks/results`",
        "| shape | torch ms | triton ms | speedup |",
        "|---|---:|---:|---:|",
        "| B1 V3 Tq200 | 0.412 | 0.0512 | 8.05 |",
        "### pi0.5 prefill",
        "NVIDIA H100 80GB HBM3, torch 2.11.0, 2026-12-15",
        "| 0.875 | 10.2 |",
        "### pi0.5 total",
        "2026-12-16",
        "| 0 | 313 |",
    ):
        assert s in section, s
    assert section.index("Selection kernel") < section.index("pi0.5 prefill") < section.index("pi0.5 total")
    assert section.count("### ") == 3
    assert "updated" in out
    rc, out, _ = run_report(capsys, "--root", str(tmp_path))
    assert rc == 0 and "unchanged" in out and readme.read_text() == text


def test_report_errors(capsys, tmp_path):
    (tmp_path / "README.md").write_text("no markers here\n")
    _write_results(tmp_path / "benchmarks" / "results")
    rc, _, err = run_report(capsys, "--root", str(tmp_path))
    assert_one_line_error(rc, err, "results:begin")
    (tmp_path / "benchmarks" / "results" / "c_broken.json").write_text("{not json")
    rc, _, err = run_report(capsys, "--root", str(tmp_path), "--no-readme")
    assert_one_line_error(rc, err, "c_broken.json", "not valid JSON")
    (tmp_path / "benchmarks" / "results" / "c_broken.json").write_text(
        json.dumps({"columns": ["a"], "rows": [[1, 2]]})
    )
    rc, _, err = run_report(capsys, "--root", str(tmp_path), "--no-readme")
    assert_one_line_error(rc, err, "c_broken.json", "row 0")


def test_report_without_gpu_says_so(capsys, tmp_path):
    torch = pytest.importorskip("torch")
    if torch.cuda.is_available():
        pytest.skip("a GPU is present: --run would run the benchmarks")
    rc, _, err = run_report(capsys, "--run", "--root", str(tmp_path))
    assert_one_line_error(rc, err, "needs a CUDA GPU", "without --run")


def test_report_report_with_no_results_says_how_to_get_them(capsys, tmp_path):
    rc, out, _ = run_report(capsys, "--root", str(tmp_path), "--no-readme")
    assert rc == 0 and "No benchmark results yet" in out


def test_report_run_runs_both_scripts_then_rewrites_the_readme(capsys, tmp_path, monkeypatch):
    """The GPU path with stand-in scripts (CI has no GPU): each gets --out and writes a results file."""
    torch = pytest.importorskip("torch")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    bench = tmp_path / "benchmarks"
    bench.mkdir()
    script = (
        "import argparse, json, pathlib, sys\n"
        "p = argparse.ArgumentParser(); p.add_argument('--out'); p.add_argument('--quick', action='store_true')\n"
        "a = p.parse_args()\n"
        "pathlib.Path(a.out, '{name}.json').write_text(json.dumps({{'title': '{name} table', 'card': 'FakeGPU',\n"
        "    'columns': ['quick'], 'rows': [[a.quick]]}}))\n"
    )
    for name in ("kernel", "policy"):
        (bench / f"bench_{name}.py").write_text(script.format(name=name))
    (tmp_path / "README.md").write_text("a\n<!-- results:begin -->\n<!-- results:end -->\nb\n")
    rc, out, err = run_report(capsys, "--run", "--root", str(tmp_path), "--quick")
    assert rc == 0, err
    assert out.count("$ ") == 2 and "--out" in out and "--quick" in out
    assert {p.name for p in (bench / "results").iterdir()} == {"kernel.json", "policy.json"}
    text = (tmp_path / "README.md").read_text()
    assert "### kernel table" in text and "### policy table" in text and "| yes |" in text
    assert text.startswith("a\n<!-- results:begin -->\n") and text.endswith("<!-- results:end -->\nb\n")
    (bench / "bench_policy.py").write_text("raise SystemExit(3)\n")
    rc, _, err = run_report(capsys, "--run", "--root", str(tmp_path), "--only", "policy")
    assert_one_line_error(rc, err, "bench_policy.py failed with exit code 3")
    (bench / "bench_kernel.py").unlink()
    rc, _, err = run_report(capsys, "--run", "--root", str(tmp_path))
    assert_one_line_error(rc, err, "bench_kernel.py not found")
