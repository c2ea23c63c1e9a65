"""Run GPU tests side by side, one pytest process per test: by default the ledger's tests that have not passed on
this card yet (``benchmarks/results/gpu_tests.json``, :mod:`gpu_tests`).

Until session 62 the device sessions ran the GPU tests one step at a time and one test after another (the fastpath
step: one process per test, in order), and a 600 s call fits few of them: the six ``compile_model`` cases take
minutes each, so 28 of the 61 GPU tests had never passed on an H100. Here they run ``--parallel`` at a time, the
longest first (``--first``), under one ``--budget-s`` that may outlive a device call (``gpu_session.sh pending_bg``
runs this in the background on the warm machine). The tests are correctness tests (bit-for-bit replays, actions
against the eager call); none times anything it asserts on, so sharing the card and the cores changes how long they
take, not what they check.

    python benchmarks/run_gpu_tests.py --out DIR                      # this card's pending tests, 10 at a time
    python benchmarks/run_gpu_tests.py --out DIR --ids 'tests/a.py::t[x]' ...   # named tests instead

Writes ``DIR/junit/<n>.xml`` (pytest's JUnit XML, what ``gpu_tests.py --merge-logs`` reads), ``DIR/logs/<n>.log``
(each test's output) and ``DIR/out/gpu_test_runs.json`` (per test: outcome, seconds, rc; rewritten as each ends, so
a run cut short still says which tests were still running: ``"cut"``).

Environment: ``TORCHINDUCTOR_COMPILE_THREADS`` is set to ``ceil(2 * cores / parallel)`` for each test unless set
already (:func:`compile_threads`), so the compile tests side by side do not each start a worker per core.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from gpu_tests import LEDGER, ROOT, card_label, load, never_passed

# the minutes-long tests, started first so the quick ones fill the other slots meanwhile
LONGEST_FIRST = ("compile_model", "compiled_blocks", "split_scan")


def pending_ids(ledger: Path, card: str) -> list[str]:
    """The ledger's tests with no pass on ``card`` (a label such as "H100"), aggregate rows left out."""
    data = load(ledger)
    column = f"{card} passed"
    missing = never_passed(data)
    if column not in missing:
        raise SystemExit(f"--card: the ledger has no column {column!r} (it has {sorted(missing)})")
    return [test_id for test_id in missing[column] if "::" in test_id]


def order(ids: list[str], first: tuple[str, ...]) -> list[str]:
    """``ids`` with those naming a ``first`` substring ahead (in ``first``'s order), the rest as given."""
    def rank(test_id: str) -> int:
        return next((i for i, part in enumerate(first) if part in test_id), len(first))

    return sorted(ids, key=rank)  # stable: each rank keeps the given order


def compile_threads(cores: int, parallel: int) -> int:
    """Inductor's compile workers per test: twice a fair share of the cores, since a test is not compiling all the
    time (without this each of ten tests would start a worker per core)."""
    return max(1, -(-2 * cores // parallel))


@dataclass
class Run:
    index: int
    test_id: str
    process: subprocess.Popen | None = None
    started: float = 0.0
    result: dict = field(default_factory=dict)


def _running(runs: list[Run]) -> list[Run]:
    return [run for run in runs if run.process is not None and not run.result]


def _summary(runs: list[Run], path: Path, card: str | None, now: float) -> None:
    rows = []
    for run in runs:
        if run.result:
            rows.append({"test": run.test_id, **run.result})
        elif run.process is not None:
            rows.append({"test": run.test_id, "outcome": "running", "seconds": round(now - run.started, 1)})
        else:
            rows.append({"test": run.test_id, "outcome": "not started"})
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"card": card, "runs": rows}, indent=1) + "\n")
    tmp.replace(path)


def _outcome(junit: Path, rc: int) -> str:
    from gpu_tests import outcomes_from_junit

    try:
        outcomes = set(outcomes_from_junit(junit.read_text()).values())
    except (OSError, ValueError):  # no XML: pytest did not get to write it
        return "failed" if rc else "unknown"
    if "failed" in outcomes or rc not in (0, 5):
        return "failed"
    return "passed" if "passed" in outcomes else ("skipped" if outcomes else "not collected")


def run_all(ids: list[str], out: Path, parallel: int, budget_s: float, card: str | None) -> list[Run]:
    """Run every id, ``parallel`` at a time, until all ended or ``budget_s`` is spent (then the running ones are
    killed, process group and all, and recorded as ``"cut"``)."""
    for sub in ("junit", "logs", "out"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    summary = out / "out" / "gpu_test_runs.json"
    env = dict(os.environ)
    env.setdefault("TORCHINDUCTOR_COMPILE_THREADS", str(compile_threads(os.cpu_count() or 1, parallel)))
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    runs = [Run(i, test_id) for i, test_id in enumerate(ids, 1)]
    queue = list(runs)
    deadline = time.monotonic() + budget_s
    while queue or _running(runs):
        while queue and len(_running(runs)) < parallel:
            run = queue.pop(0)
            log = (out / "logs" / f"{run.index}.log").open("w")
            run.process = subprocess.Popen(
                [sys.executable, "-m", "pytest", "-q", "-rA", "--tb=short", "--durations=0", "-p", "no:cacheprovider",
                 "--junitxml", str(out / "junit" / f"{run.index}.xml"), run.test_id],
                cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
            log.close()
            run.started = time.monotonic()
            print(f"started [{run.index}/{len(runs)}] {run.test_id}", flush=True)
        time.sleep(0.5)
        now = time.monotonic()
        for run in _running(runs):
            rc = run.process.poll()
            if rc is None and now < deadline:
                continue
            if rc is None:  # the budget is spent: kill the test and whatever it started
                os.killpg(run.process.pid, signal.SIGKILL)
                run.process.wait()
                run.result = {"outcome": "cut", "seconds": round(now - run.started, 1), "rc": None}
            else:
                run.result = {"outcome": _outcome(out / "junit" / f"{run.index}.xml", rc),
                              "seconds": round(now - run.started, 1), "rc": rc}
            print(f"{run.result['outcome']:>8} after {run.result['seconds']:.0f} s: {run.test_id}", flush=True)
        if now >= deadline:
            queue.clear()
        _summary(runs, summary, card, now)
    return runs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, help="directory of junit/, logs/ and out/")
    parser.add_argument("--show", type=Path, help="print a gpu_test_runs.json file's outcomes and exit")
    parser.add_argument("--ids", nargs="*", help="test ids to run (default: the ledger's pending ones for --card)")
    parser.add_argument("--card", help="ledger label of the card, e.g. H100 (default: this CUDA device's)")
    parser.add_argument("--ledger", type=Path, default=LEDGER)
    parser.add_argument("--match", help="only ids containing one of these ','-separated substrings (not pytest -k)")
    parser.add_argument("--parallel", type=int, default=10, help="tests at a time (default 10)")
    parser.add_argument("--first", default=",".join(LONGEST_FIRST),
                        help="','-separated substrings of ids to start first, in that order")
    parser.add_argument("--budget-s", type=float, default=1500.0, help="seconds for the whole run (default 1500)")
    args = parser.parse_args(argv)
    if args.show:
        for row in json.loads(args.show.read_text())["runs"]:
            print(f"   {row['outcome']:>11} {row.get('seconds', '')!s:>7} {row['test']}")
        return 0
    if args.out is None:
        parser.error("--out is required")
    if args.parallel < 1:
        parser.error(f"--parallel must be >= 1, got {args.parallel}")
    if args.budget_s <= 0:
        parser.error(f"--budget-s must be > 0, got {args.budget_s}")
    card = args.card
    if card is None:
        import torch

        if torch.cuda.is_available():
            card = card_label(torch.cuda.get_device_name())
    ids = args.ids
    if ids is None:
        if card is None:
            parser.error("no CUDA device here to name the card: pass --card (e.g. H100) or --ids")
        ids = pending_ids(args.ledger, card)
    if args.match:
        parts = [part.strip() for part in args.match.split(",") if part.strip()]
        ids = [test_id for test_id in ids if any(part in test_id for part in parts)]
    ids = order(ids, tuple(part.strip() for part in args.first.split(",") if part.strip()))
    print(f"{len(ids)} tests, {args.parallel} at a time, card {card}, budget {args.budget_s:.0f} s", flush=True)
    runs = run_all(ids, args.out, args.parallel, args.budget_s, card)
    outcomes = [run.result.get("outcome", "not started") for run in runs]
    print(" ".join(f"{name} {outcomes.count(name)}" for name in sorted(set(outcomes))), flush=True)
    return 0 if all(outcome in ("passed", "skipped") for outcome in outcomes) else 1


if __name__ == "__main__":
    raise SystemExit(main())
