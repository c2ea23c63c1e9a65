"""``benchmarks/run_gpu_tests.py``: which tests it picks from the ledger, in which order, and what it records of
tests that pass, fail, or are still running when its budget is spent (stand-in tests written here, run on the CPU)."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import run_gpu_tests


def _ledger(tmp_path: Path) -> Path:
    rows = [["tests/a.py::t_passed_on_both", "s1", "s2", ""],
            ["tests/a.py::t_only_h200", "", "s2", "H100 s1: cut"],
            ["tests/b.py (all)", "", "", ""],
            ["tests/b.py::t_compile_model[x]", "", "", ""]]
    path = tmp_path / "gpu_tests.json"
    path.write_text(json.dumps({"title": "t", "card": "-", "date": "-", "command": "-", "notes": [],
                                "columns": ["test", "H100 passed", "H200 passed", "failed or cut"], "rows": rows}))
    return path


def test_pending_ids_are_the_cards_unpassed_tests_without_whole_file_rows(tmp_path):
    ledger = _ledger(tmp_path)
    assert run_gpu_tests.pending_ids(ledger, "H100") == ["tests/a.py::t_only_h200", "tests/b.py::t_compile_model[x]"]
    assert run_gpu_tests.pending_ids(ledger, "H200") == ["tests/b.py::t_compile_model[x]"]
    with pytest.raises(SystemExit, match="--card: the ledger has no column 'A100 passed'"):
        run_gpu_tests.pending_ids(ledger, "A100")


def test_the_longest_tests_start_first_and_the_rest_keep_their_order():
    ids = ["q1", "x_compiled_blocks", "q2", "y_compile_model[b]", "q3", "y_compile_model[a]"]
    assert run_gpu_tests.order(ids, ("compile_model", "compiled_blocks")) == [
        "y_compile_model[b]", "y_compile_model[a]", "x_compiled_blocks", "q1", "q2", "q3"]


_STAND_INS = '''
import os, time

def test_passes():
    assert int(os.environ["TORCHINDUCTOR_COMPILE_THREADS"]) >= 1

def test_fails():
    assert False, "a failure the runner must report"

def test_outlasts_the_budget():
    time.sleep(120)
'''


def test_a_run_records_passed_failed_and_cut_tests_with_their_junit_and_logs(tmp_path):
    tests = tmp_path / "test_stand_ins.py"
    tests.write_text(_STAND_INS)
    ids = [f"{tests}::{name}" for name in ("test_outlasts_the_budget", "test_passes", "test_fails")]
    out = tmp_path / "run"
    rc = run_gpu_tests.main(["--out", str(out), "--ids", *ids, "--parallel", "2", "--budget-s", "20",
                             "--first", "outlasts"])
    assert rc == 1  # a failure and a cut test
    data = json.loads((out / "out" / "gpu_test_runs.json").read_text())
    outcomes = {row["test"].rsplit("::", 1)[1]: row for row in data["runs"]}
    assert {name: row["outcome"] for name, row in outcomes.items()} == {
        "test_outlasts_the_budget": "cut", "test_passes": "passed", "test_fails": "failed"}
    cut = outcomes["test_outlasts_the_budget"]
    assert cut["rc"] is None and 19 <= cut["seconds"] < 60
    # the ended tests' JUnit XML (what gpu_tests.py --merge-logs reads) and every test's log
    from gpu_tests import outcomes_from_junit

    ended = sorted(v for f in (out / "junit").glob("*.xml") for v in outcomes_from_junit(f.read_text()).values())
    assert ended == ["failed", "passed"]
    assert "a failure the runner must report" in (out / "logs" / "3.log").read_text()
    assert len(list((out / "logs").glob("*.log"))) == 3


def test_without_a_cuda_device_it_asks_for_the_card(tmp_path, monkeypatch, capsys):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(SystemExit):
        run_gpu_tests.main(["--out", str(tmp_path)])
    assert "pass --card (e.g. H100) or --ids" in capsys.readouterr().err


@pytest.mark.parametrize(("flag", "value", "message"), [("--parallel", "0", "--parallel must be >= 1, got 0"),
                                                         ("--budget-s", "-1", "--budget-s must be > 0, got -1.0")])
def test_bad_arguments_are_named(tmp_path, capsys, flag, value, message):
    with pytest.raises(SystemExit):
        run_gpu_tests.main(["--out", str(tmp_path), "--ids", "x", flag, value])
    assert message in capsys.readouterr().err


def test_show_prints_each_tests_outcome(tmp_path, capsys):
    path = tmp_path / "runs.json"
    path.write_text(json.dumps({"card": "H100", "runs": [{"test": "t::a", "outcome": "passed", "seconds": 3.5},
                                                         {"test": "t::b", "outcome": "not started"}]}))
    assert run_gpu_tests.main(["--show", str(path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["passed", "3.5", "t::a"] and lines[1].split() == ["not", "started", "t::b"]


def test_compile_threads_are_twice_a_fair_share_of_the_cores():
    assert run_gpu_tests.compile_threads(16, 10) == 4 and run_gpu_tests.compile_threads(16, 1) == 32
    assert run_gpu_tests.compile_threads(2, 10) == 1


def test_each_test_gets_its_share_of_compile_threads(tmp_path, monkeypatch):
    tests = tmp_path / "test_threads.py"
    tests.write_text("import os\n\ndef test_threads():\n    assert os.environ['TORCHINDUCTOR_COMPILE_THREADS'] == "
                     f"'{run_gpu_tests.compile_threads(os.cpu_count() or 1, 3)}'\n")
    monkeypatch.delenv("TORCHINDUCTOR_COMPILE_THREADS", raising=False)
    assert run_gpu_tests.main(["--out", str(tmp_path / "run"), "--ids", f"{tests}::test_threads",
                               "--parallel", "3", "--budget-s", "60"]) == 0
