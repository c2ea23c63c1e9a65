"""``benchmarks/gpu_session.sh``'s fastpath step on the CPU: it runs one pytest process per test, and the ``;``-separated
groups of ``GEOSCAFFOLD_FASTPATH_K`` in the order given (the GPU tests skip here, which is enough to see the order)."""

from __future__ import annotations

import ast
import os
import re
import shutil
import subprocess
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
