"""``benchmarks/gpu_tests.py``: the ledger of which GPU tests passed on which card, fed by pytest's JUnit XML."""

from __future__ import annotations

import copy
import io
import json
import subprocess
import sys
import tarfile
from pathlib import Path

from benchmarks import gpu_tests
from benchmarks.report import load_results

ROOT = Path(__file__).resolve().parents[1]

SAMPLE = '''
import pytest

@pytest.mark.parametrize("method", ["geoscaffold", "fastv"])
def test_replays(method):
    assert method != "fastv"

@pytest.mark.skipif(True, reason="needs a CUDA GPU")
def test_skipped():
    pass

class TestParity:
    def test_one(self):
        pass
'''


def _junit(tmp_path: Path) -> str:
    """A JUnit XML file as pytest writes it, for a sample module with a pass, a failure, a skip and a method."""
    (tmp_path / "tests").mkdir()
    (tmp_path / "tests" / "test_sample.py").write_text(SAMPLE)
    xml = tmp_path / "out.xml"
    subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--junitxml", str(xml),
                    "tests/test_sample.py"], cwd=tmp_path, capture_output=True, check=False)
    return xml.read_text()


def test_the_ledger_has_a_row_for_every_gpu_test_and_no_row_for_anything_else():
    # a GPU test added or renamed without a row would never be asked after on a card
    ids = gpu_tests.gpu_test_ids()
    assert "tests/test_gpu_fast_path.py::test_lerobot_compile_model_with_pruning[max-autotune-pruned]" in ids
    assert "tests/test_backend.py::test_decisions" not in ids  # runs on the CPU
    assert gpu_tests.check(gpu_tests.load(), ids) == []
    assert gpu_tests.check(gpu_tests.load(), [*ids, "tests/test_new.py::test_x"]) == [
        "tests/test_new.py::test_x: a GPU test with no row in the ledger"]


def test_outcomes_are_read_from_pytests_own_junit_xml(tmp_path):
    assert gpu_tests.outcomes_from_junit(_junit(tmp_path)) == {
        "tests/test_sample.py::test_replays[geoscaffold]": "passed",
        "tests/test_sample.py::test_replays[fastv]": "failed",
        "tests/test_sample.py::test_skipped": "skipped",
        "tests/test_sample.py::TestParity::test_one": "passed",
    }


def test_merge_adds_a_sessions_passes_and_failures_to_its_cards_columns(tmp_path):
    ledger = {"title": "t", "columns": ["test", "H100 passed", "H200 passed", "failed or cut"], "rows": [
        ["tests/test_sample.py::test_replays[geoscaffold]", "s8", "s44", ""],
        ["tests/test_sample.py::test_replays[fastv]", "", "", ""],
        ["tests/test_sample.py::test_skipped", "", "", ""],
    ]}
    outcomes = gpu_tests.outcomes_from_junit(_junit(tmp_path))
    merged = copy.deepcopy(ledger)
    added = gpu_tests.merge(merged, outcomes, "NVIDIA H100 80GB HBM3", "s62")
    rows = {r[0]: r for r in merged["rows"]}
    assert rows["tests/test_sample.py::test_replays[geoscaffold]"] == [
        "tests/test_sample.py::test_replays[geoscaffold]", "s8, s62", "s44", ""]
    assert rows["tests/test_sample.py::test_replays[fastv]"][1:] == ["", "", "H100 s62: failed"]
    assert rows["tests/test_sample.py::test_skipped"][1:] == ["", "", ""]  # a skip is no outcome
    assert added == ["tests/test_sample.py::TestParity::test_one"]  # a test the ledger lacked gets a row
    # merging the same call twice changes nothing; a new card gets a column of its own
    again = copy.deepcopy(merged)
    gpu_tests.merge(again, outcomes, "NVIDIA H100 80GB HBM3", "s62")
    assert again == merged
    gpu_tests.merge(again, outcomes, "NVIDIA A100-SXM4-80GB", "s63")
    assert again["columns"] == ["test", "H100 passed", "H200 passed", "A100 passed", "failed or cut"]
    rows = {r[0]: r for r in again["rows"]}
    assert rows["tests/test_sample.py::test_replays[geoscaffold]"][3] == "s63"
    assert rows["tests/test_sample.py::test_replays[fastv]"][4] == "H100 s62: failed, A100 s63: failed"
    assert gpu_tests.never_passed(again)["A100 passed"] == ["tests/test_sample.py::test_replays[fastv]",
                                                            "tests/test_sample.py::test_skipped"]


def test_a_whole_file_row_counts_its_cases_as_one(tmp_path):
    ledger = {"columns": ["test", "H100 passed", "failed or cut"],
              "rows": [["tests/test_sample.py (all)", "", ""]]}
    gpu_tests.merge(ledger, gpu_tests.outcomes_from_junit(_junit(tmp_path)), "NVIDIA H100 80GB HBM3", "s62")
    assert ledger["rows"] == [["tests/test_sample.py (all)", "", "H100 s62: 1 of 3 failed"]]


def test_merge_logs_reads_a_gpu_session_tarball_and_writes_the_ledger(tmp_path):
    ledger = tmp_path / "gpu_tests.json"
    ledger.write_text(json.dumps({"title": "t", "card": "c", "columns": ["test", "H100 passed", "failed or cut"],
                                  "rows": [["tests/test_sample.py::test_replays[geoscaffold]", "", ""]]}))
    tgz = tmp_path / "logs.tgz"
    with tarfile.open(tgz, "w:gz") as archive:
        for name, text in (("logs/junit/card.txt", "NVIDIA H100 80GB HBM3\n"),
                           ("logs/junit/fastpath_1.xml", _junit(tmp_path))):
            info = tarfile.TarInfo(name)
            info.size = len(text.encode())
            archive.addfile(info, io.BytesIO(text.encode()))
    assert gpu_tests.main(["--ledger", str(ledger), "--merge-logs", str(tgz), "--session", "s62"]) == 0
    data = json.loads(ledger.read_text())
    assert data["rows"][0] == ["tests/test_sample.py::test_replays[geoscaffold]", "s62", ""]
    # and the README shows the ledger like any results file
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "gpu_tests.json").write_text(ledger.read_text())
    (table,) = load_results(tmp_path / "results")
    assert table["columns"] == data["columns"]


def test_card_labels():
    assert [gpu_tests.card_label(c) for c in ("NVIDIA H100 80GB HBM3", "NVIDIA H200", "NVIDIA A100-SXM4-80GB",
                                               "NVIDIA GeForce RTX 4090")] == ["H100", "H200", "A100", "RTX4090"]
