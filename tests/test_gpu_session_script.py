"""``benchmarks/gpu_session.sh`` on the CPU. Its fastpath step runs one pytest process per test, and the ``;``-separated
groups of ``GEOSCAFFOLD_FASTPATH_K`` in the order given (the GPU tests skip here, which is enough to see the order).
Its e2e_compile_bg and profile_bg steps compile in a process that outlives the call (the tiny pi0.5 on the CPU stands
in), and every other step waits for such a process to be collected."""

from __future__ import annotations

import ast
import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _def_lines(path: Path) -> dict[int, str]:
    """Line of each test function's ``def`` -> its name (pytest reports a skip at that line)."""
    tree = ast.parse(path.read_text())
    return {node.lineno: node.name for node in tree.body if isinstance(node, ast.FunctionDef)}


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_fastpath_groups_run_in_the_order_given(tmp_path):
    env = dict(os.environ, GEOSCAFFOLD_SESSION_BUDGET="240",
               GEOSCAFFOLD_FASTPATH_K="demo_times; select_op_under_reduce_overhead; demo_times")
    done = subprocess.run(["bash", "benchmarks/gpu_session.sh", str(tmp_path / "out"), "fastpath"], cwd=ROOT,
                          check=False, env=env, capture_output=True, text=True, timeout=300)
    log = done.stdout + done.stderr
    names = _def_lines(ROOT / "tests" / "test_gpu_fast_path.py")
    ran = [names.get(int(line), line) for line in re.findall(r"(?:SKIPPED|PASSED|FAILED) \[1\] "
                                                           r"tests/test_gpu_fast_path\.py:(\d+)", log)]
    if not ran:  # on a GPU machine the tests run instead of skipping; -rA then names them
        ran = re.findall(r"(?:PASSED|FAILED) tests/test_gpu_fast_path\.py::(\w+)", log)
    # the groups' order, not the file's (the demo test is defined after the other), and a test two groups name once
    assert ran == ["test_demo_times_the_whole_call_graph",
                   "test_select_op_under_reduce_overhead_creates_no_pool_tables"], log[-3000:]
    # each run's JUnit XML comes back in the logs, for the ledger of GPU tests per card (benchmarks/gpu_tests.py)
    from benchmarks.gpu_tests import junit_from_logs, outcomes_from_junit

    card, files = junit_from_logs(tmp_path / "out" / "logs.tgz")
    outcomes = [outcomes_from_junit(text) for text in files]
    assert sorted(test for o in outcomes for test in o) == sorted(
        f"tests/test_gpu_fast_path.py::{name}" for name in ran)
    if card is None:  # (no CUDA here: the tests skipped, and no card was named)
        assert all(outcome == "skipped" for o in outcomes for outcome in o.values())


def _session(out: Path, steps: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", "benchmarks/gpu_session.sh", str(out), *steps.split()], cwd=ROOT, check=False,
                          env=env, capture_output=True, text=True, timeout=900)


@pytest.mark.skipif(shutil.which("bash") is None or shutil.which("setsid") is None, reason="needs bash and setsid")
def test_compile_bg_outlives_the_call_that_started_it_and_a_later_call_collects_its_rows(tmp_path):
    # lerobot's "max-autotune" compiles longer than one device call (> 530 s cold): the step's process must run on
    # after the script that started it returned, and a later call on the same machine must bring its rows back
    state = tmp_path / "state"
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
               GEOSCAFFOLD_STATE_DIR=str(state), GEOSCAFFOLD_COMPILE_MODES="default",
               GEOSCAFFOLD_COMPILE_METHODS="unpruned", GEOSCAFFOLD_COMPILE_PARALLEL="1",
               GEOSCAFFOLD_COMPILE_ARGS="--size tiny --device cpu --steps 2 --iters 1",
               GEOSCAFFOLD_SESSION_BUDGET="20")
    pid_file = state / "compile_bg" / "pid"
    try:
        # a 20 s call ends while the worker is still importing, building and compiling
        first = _session(tmp_path / "out1", "e2e_compile_bg e2e_b1", env)
        assert "still running after" in first.stdout, first.stdout + first.stderr[-3000:]
        # and the other e2e steps wait for it (they would time on a busy machine and write the file it replaces)
        assert "== e2e_b1: skipped, the e2e_compile_bg process" in first.stdout
        os.kill(int(pid_file.read_text()), 0)  # (raises if the process died with the call)
        second = _session(tmp_path / "out2", "e2e_compile_bg", dict(env, GEOSCAFFOLD_SESSION_BUDGET="800"))
        log = second.stdout + second.stderr[-3000:]
        assert "== e2e_compile_bg: waiting on pid" in second.stdout and "rc=0" in second.stdout, log
        data = json.loads((tmp_path / "out2" / "e2e_cpu.json").read_text())
        rows = [dict(zip(data["columns"], row)) for row in data["rows"]]
        assert [(r["engine"], r["method"], r["batch"]) for r in rows] == [("compile:default", "unpruned", 1)], log
        assert isinstance(rows[0]["compile_s"], float) and rows[0]["compile_s"] > 0
        assert data["compile_checks"]["compile:default|slots3_text200|1|unpruned|-"]["new_observation"]["graphs"] == 0
        # kept for the next step on the machine, collected once, and its log came back with the call
        assert (state / "e2e_cpu.json").read_text() == (tmp_path / "out2" / "e2e_cpu.json").read_text()
        assert not pid_file.exists()
        with tarfile.open(tmp_path / "out2" / "logs.tgz") as logs:
            assert "logs/e2e_compile_bg.log" in logs.getnames()
    finally:
        if pid_file.exists():
            with contextlib.suppress(ProcessLookupError):
                os.killpg(int(pid_file.read_text()), signal.SIGKILL)


def _bg_env(state: Path, budget: str) -> dict[str, str]:
    return dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
                GEOSCAFFOLD_STATE_DIR=str(state), GEOSCAFFOLD_SESSION_BUDGET=budget)


@pytest.mark.skipif(shutil.which("bash") is None or shutil.which("setsid") is None, reason="needs bash and setsid")
def test_profile_bg_profiles_lerobots_compiled_call_in_the_background_and_brings_its_file_back(tmp_path):
    # on an H100 the compiled-call profile's two cold compiles (one process) outlast a device call
    state = tmp_path / "state"
    env = dict(_bg_env(state, "600"), GEOSCAFFOLD_PROFILE_ARGS="--size tiny --device cpu --steps 2 --replays 1 "
               "--engine compile:default --methods unpruned,geoscaffold@0.8")
    done = _session(tmp_path / "out", "profile_bg", env)
    log = done.stdout + done.stderr[-3000:]
    assert "== profile_bg: started pid" in done.stdout and "ended after" in done.stdout and "rc=0" in done.stdout, log
    data = json.loads((tmp_path / "out" / "profile_cpu.json").read_text())
    assert data["engine"] == "compile:default"
    assert [r["method"] for r in data["results"]] == ["unpruned", "geoscaffold@0.8"]
    assert data["compiled_while_measured"]["graphs"] == 0
    assert not (state / "profile_bg" / "pid").exists()
    with tarfile.open(tmp_path / "out" / "logs.tgz") as logs:
        assert "logs/profile_bg.log" in logs.getnames()


@pytest.mark.skipif(shutil.which("bash") is None or shutil.which("setsid") is None, reason="needs bash and setsid")
def test_every_other_step_waits_while_a_background_step_is_not_collected(tmp_path):
    # a stand-in for a compile still running in the background: any step timed beside it (or a second background
    # job) would measure a shared GPU and CPUs
    state = tmp_path / "state"
    (state / "compile_bg").mkdir(parents=True)
    stand_in = subprocess.Popen(["sleep", "120"])
    try:
        (state / "compile_bg" / "pid").write_text(f"{stand_in.pid}\n")
        (state / "compile_bg" / "started").write_text("0\n")
        # the rows it has saved so far come back with the call, apart from what a collected process returns
        (state / "compile_bg" / "out").mkdir()
        (state / "compile_bg" / "out" / "e2e_cpu.json").write_text('{"rows": [["three rows so far"]]}')
        done = _session(tmp_path / "out", "e2e_compile_bg profile_bg kernel tests e2e_b1", _bg_env(state, "20"))
        for name in ("profile_bg", "kernel", "tests", "e2e_b1"):
            assert f"== {name}: skipped, the e2e_compile_bg process (pid {stand_in.pid}) is not collected yet" \
                in done.stdout, done.stdout + done.stderr[-3000:]
        assert not (state / "profile_bg").exists()
        assert "still running after" in done.stdout and (state / "compile_bg" / "pid").exists()
        so_far = tmp_path / "out" / "e2e_compile_bg_so_far" / "e2e_cpu.json"
        assert so_far.read_text() == '{"rows": [["three rows so far"]]}' and not (tmp_path / "out" / "e2e_cpu.json").exists()
    finally:
        stand_in.kill()
        stand_in.wait()
    # once it is gone, the step that started it collects it (as killed: it wrote no rc) and the others run again
    done = _session(tmp_path / "out2", "e2e_compile_bg profile_bg", dict(_bg_env(state, "60"),
                    GEOSCAFFOLD_PROFILE_ARGS="--no-such-argument"))
    assert "== e2e_compile_bg: waiting on pid" in done.stdout and "rc=none (killed)" in done.stdout, done.stdout
    assert "== profile_bg: started pid" in done.stdout and not (state / "compile_bg" / "pid").exists(), done.stdout


@pytest.mark.skipif(shutil.which("bash") is None or shutil.which("setsid") is None, reason="needs bash and setsid")
def test_pending_bg_runs_the_cards_unpassed_tests_and_brings_each_ones_junit_back(tmp_path):
    # on the CPU the two GPU tests skip, which is enough to see them picked from the ledger, run and brought back
    state = tmp_path / "state"
    # a ledger of its own, where those two and a third (filtered out by --match) have not passed on an H100
    ids = [f"tests/test_gpu_fast_path.py::{name}" for name in (
        "test_select_op_under_reduce_overhead_creates_no_pool_tables", "test_demo_times_the_whole_call_graph",
        "test_whole_call_graph_merges_projections[none]")]
    ledger = tmp_path / "gpu_tests.json"
    ledger.write_text(json.dumps({"title": "t", "card": "-", "date": "-", "command": "-", "notes": [],
                                  "columns": ["test", "H100 passed", "H200 passed", "failed or cut"],
                                  "rows": [[i, "", "s1", ""] for i in ids]}))
    env = dict(_bg_env(state, "120"), GEOSCAFFOLD_PENDING_ARGS=f"--ledger {ledger} --card H100 "
                                                                "--match demo_times,pool_tables --parallel 2")
    done = _session(tmp_path / "out", "pending_bg kernel", env)
    log = done.stdout + done.stderr[-3000:]
    assert "== pending_bg: started pid" in done.stdout and "rc=0" in done.stdout, log
    assert "== kernel" in done.stdout and "== kernel: skipped" not in done.stdout, log  # collected, so others run
    runs = json.loads((tmp_path / "out" / "gpu_test_runs.json").read_text())["runs"]
    assert sorted(r["test"].rsplit("::", 1)[1] for r in runs) == [
        "test_demo_times_the_whole_call_graph", "test_select_op_under_reduce_overhead_creates_no_pool_tables"], log
    from benchmarks.gpu_tests import junit_from_logs, outcomes_from_junit

    _, files = junit_from_logs(tmp_path / "out" / "logs.tgz")
    outcomes = {k: v for text in files for k, v in outcomes_from_junit(text).items()}
    assert sorted(outcomes) == sorted(r["test"] for r in runs) and set(outcomes.values()) == {"skipped"}, log
    with tarfile.open(tmp_path / "out" / "logs.tgz") as logs:
        assert sum(name.startswith("logs/pending/") and name.endswith(".log") for name in logs.getnames()) == 2
    assert not (state / "pending_bg" / "pid").exists()
