"""Which GPU tests have passed on which card: the ledger ``benchmarks/results/gpu_tests.json``.

Issue 15 is done when, among other things, "the GPU tests pass on the card" (the H100). The tests that need CUDA
skip in CI, so whether each one has passed on a card is only known from the device sessions' logs. Until session
61 that lived in prose (``NOTES.md``), and 28 of the 61 GPU tests had in fact never passed on an H100. This ledger
keeps it per test id instead: one row per GPU test, one column per card listing the sessions in which it passed,
one column of failures and cut runs.

    python benchmarks/gpu_tests.py --merge-logs OUT/logs.tgz --session s62     # add a device call's outcomes
    python benchmarks/gpu_tests.py --check     # every GPU test has a row (none renamed or forgotten); the gaps

A GPU test is a collected test with a ``skipif`` marker whose reason says it needs CUDA or a GPU
(:func:`gpu_test_ids`). ``benchmarks/gpu_session.sh`` has pytest write a JUnit XML file per run into its logs
(``logs/junit/*.xml``, with the card's name in ``logs/junit/card.txt``), which come back in ``OUT/logs.tgz``.
Outcomes of a test file with an ``(all)`` row (the kernel == oracle parity, 605 cases that also run on the CPU)
count as one: passed when none failed.

The file is a table of ``report.py``'s kind, so the README shows it with the other results.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tarfile
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LEDGER = ROOT / "benchmarks" / "results" / "gpu_tests.json"
FAILED = "failed or cut"
WHOLE_FILE = " (all)"
_NEEDS_GPU = re.compile(r"^needs\b.*\b(cuda|gpu)\b", re.IGNORECASE)


class _GpuTestCollector:
    """pytest plugin: the ids of collected tests that skip without CUDA."""

    def __init__(self) -> None:
        self.ids: list[str] = []

    def pytest_collection_modifyitems(self, items: list) -> None:
        for item in items:
            if any(_NEEDS_GPU.search(str(m.kwargs.get("reason", ""))) for m in item.iter_markers("skipif")):
                self.ids.append(item.nodeid)


def gpu_test_ids(paths: Iterable[str] = ("tests",)) -> list[str]:
    """Every test under ``paths`` (relative to the repository) that needs CUDA, in collection order. Collected in
    a process of its own (pytest's collection imports every test module)."""
    script = ("import json, sys; sys.path.insert(0, 'benchmarks'); import pytest; from gpu_tests import "
              "_GpuTestCollector as C; c = C(); "
              "rc = pytest.main(['--collect-only', '-q', '-p', 'no:cacheprovider', *sys.argv[1:]], plugins=[c]); "
              "print('GPU_TEST_IDS ' + json.dumps(c.ids)); sys.exit(0 if rc in (0, 5) else rc)")
    done = subprocess.run([sys.executable, "-c", script, *paths], cwd=ROOT, capture_output=True, text=True,
                          check=False)
    for line in done.stdout.splitlines():
        if line.startswith("GPU_TEST_IDS "):
            if done.returncode:
                break
            return json.loads(line.removeprefix("GPU_TEST_IDS "))
    raise RuntimeError(f"collecting the GPU tests failed (rc {done.returncode}):\n{done.stdout[-3000:]}\n"
                       f"{done.stderr[-3000:]}")


def card_label(card: str) -> str:
    """The ledger's short name of a card: "NVIDIA H100 80GB HBM3" -> "H100"."""
    match = re.search(r"\b(RTX \d{4}|[A-Z]+\d{2,4})", card.replace("NVIDIA", "").replace("GeForce", ""))
    if match is None:
        raise ValueError(f"card: no model name in {card!r} (expected e.g. 'NVIDIA H100 80GB HBM3')")
    return match.group(1).replace(" ", "")


def load(path: Path = LEDGER) -> dict:
    data = json.loads(path.read_text())
    if data.get("columns", [None])[0] != "test" or data["columns"][-1] != FAILED:
        raise ValueError(f"{path}: not a GPU test ledger (columns {data.get('columns')})")
    return data


def outcomes_from_junit(xml_text: str) -> dict[str, str]:
    """test id -> "passed" / "failed" / "skipped" for each testcase of one JUnit XML file (pytest's)."""
    outcomes = {}
    for case in ET.fromstring(xml_text).iter("testcase"):
        classname, name = case.get("classname", ""), case.get("name", "")
        module, _, klass = classname, None, None
        parts = classname.split(".")
        # pytest's classname is the module path with dots, plus a class name for methods of a test class
        if parts and parts[-1][:1].isupper():
            module, klass = ".".join(parts[:-1]), parts[-1]
        test_id = module.replace(".", "/") + ".py::" + (f"{klass}::" if klass else "") + name
        if case.find("failure") is not None or case.find("error") is not None:
            outcomes[test_id] = "failed"
        elif case.find("skipped") is not None:
            outcomes[test_id] = "skipped"
        else:
            outcomes[test_id] = "passed"
    return outcomes


def junit_from_logs(tgz: Path) -> tuple[str | None, list[str]]:
    """``(card, [xml text, ...])`` from a ``gpu_session.sh`` logs tarball (``logs/junit/``)."""
    card, files = None, []
    with tarfile.open(tgz) as archive:
        for member in archive.getmembers():
            if not member.isfile() or "/junit/" not in f"/{member.name}":
                continue
            text = archive.extractfile(member).read().decode()
            if member.name.endswith("card.txt"):
                card = text.strip()
            elif member.name.endswith(".xml"):
                files.append(text)
    return card, files


def _cells(row: list[str], column: int) -> list[str]:
    return [c for c in row[column].split(", ") if c]


def _add(row: list[str], column: int, entry: str) -> None:
    cells = _cells(row, column)
    if entry not in cells:
        row[column] = ", ".join([*cells, entry])


def merge(data: dict, outcomes: dict[str, str], card: str, session: str) -> list[str]:
    """Add one session's outcomes on ``card`` to the ledger ``data`` (in place). Returns the ids that had no row
    (given one now)."""
    label = card_label(card)
    column = f"{label} passed"
    if column not in data["columns"]:  # a card the ledger has not seen: a column of its own, before the failures
        at = len(data["columns"]) - 1
        data["columns"].insert(at, column)
        for row in data["rows"]:
            row.insert(at, "")
    at, failed_at = data["columns"].index(column), len(data["columns"]) - 1
    rows = {row[0]: row for row in data["rows"]}
    whole: dict[str, list[str]] = {}
    added = []
    for test_id, outcome in outcomes.items():
        file = test_id.split("::")[0]
        if file + WHOLE_FILE in rows:
            whole.setdefault(file + WHOLE_FILE, []).append(outcome)
            continue
        if outcome == "skipped":
            continue
        if test_id not in rows:
            rows[test_id] = [test_id] + [""] * (len(data["columns"]) - 1)
            data["rows"].append(rows[test_id])
            added.append(test_id)
        if outcome == "passed":
            _add(rows[test_id], at, session)
        else:
            _add(rows[test_id], failed_at, f"{label} {session}: failed")
    for key, seen in whole.items():
        ran = [outcome for outcome in seen if outcome != "skipped"]
        if "failed" in ran:
            _add(rows[key], failed_at, f"{label} {session}: {ran.count('failed')} of {len(ran)} failed")
        elif "passed" in seen:
            _add(rows[key], at, session)
    return added


def never_passed(data: dict) -> dict[str, list[str]]:
    """card column -> the ids with no session in it."""
    return {column: [row[0] for row in data["rows"] if not row[i]]
            for i, column in enumerate(data["columns"]) if column.endswith(" passed")}


def check(data: dict, ids: list[str]) -> list[str]:
    """What is wrong between the ledger and the collected GPU tests: a test with no row, a row with no test."""
    rows = {row[0] for row in data["rows"] if not row[0].endswith(WHOLE_FILE)}
    problems = [f"{i}: a GPU test with no row in the ledger" for i in ids if i not in rows]
    problems += [f"{r}: a row for no collected GPU test (renamed or removed?)" for r in sorted(rows - set(ids))]
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ledger", type=Path, default=LEDGER)
    parser.add_argument("--merge-logs", type=Path, nargs="*", default=[], help="gpu_session.sh logs.tgz files")
    parser.add_argument("--merge-xml", type=Path, nargs="*", default=[], help="pytest JUnit XML files")
    parser.add_argument("--card", help="the card the merged runs ran on (default: the logs' junit/card.txt)")
    parser.add_argument("--session", help="the session label of the merged runs, e.g. s62")
    parser.add_argument("--check", action="store_true", help="every GPU test has a row and every row a test")
    args = parser.parse_args(argv)
    data = load(args.ledger)
    if args.merge_logs or args.merge_xml:
        if not args.session:
            parser.error("--session is needed with --merge-logs / --merge-xml")
        runs: list[tuple[str | None, list[str]]] = [junit_from_logs(p) for p in args.merge_logs]
        runs.append((None, [p.read_text() for p in args.merge_xml]))
        for card, texts in runs:
            card = args.card or card
            if texts and not card:
                parser.error("--card is needed: no junit/card.txt in the logs")
            for text in texts:
                for test_id in merge(data, outcomes_from_junit(text), card, args.session):
                    print(f"new row: {test_id}")
        args.ledger.write_text(json.dumps(data, indent=1) + "\n")
    status = 0
    if args.check:
        problems = check(data, gpu_test_ids())
        for problem in problems:
            print(problem)
        status = 1 if problems else 0
    for column, ids in never_passed(data).items():
        print(f"no pass yet ({column.removesuffix(' passed')}): {len(ids)} of {len(data['rows'])}")
        for test_id in ids:
            print(f"  {test_id}")
    return status


if __name__ == "__main__":
    raise SystemExit(main())
