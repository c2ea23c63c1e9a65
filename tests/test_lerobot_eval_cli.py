"""lerobot-eval itself on a wrapped tiny checkpoint, and ``geoscaffold libero-table`` over it (resumable).

The env is the tests' own plugin ``lerobot_env_geoscaffold_test`` (LIBERO's observation layout on CPU; the
real LIBERO env downloads its assets at first use, see that module). lerobot finds it the way it finds any
plugin, by an installed distribution's metadata: the fixture writes that ``.dist-info`` into a folder put
on ``PYTHONPATH``. Each lerobot-eval runs through ``tests/tiny_lerobot.py`` (tiny Gemma sizes, see there).
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("lerobot")
pytest.importorskip("lerobot_policy_geoscaffold", reason="pip install -e plugins/lerobot_policy_geoscaffold")
pytest.importorskip("datasets", reason="lerobot-eval needs lerobot[dataset] (installed with the plugin)")

from lerobot_plugin_fixtures import save_tiny_checkpoint

from geoscaffold_kernels.cli import main

pytestmark = pytest.mark.lerobot

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
ENV_PLUGIN = "lerobot_env_geoscaffold_test"


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """Environment variables under which lerobot's discovery finds the test env plugin."""
    site = tmp_path_factory.mktemp("site")
    info = site / f"{ENV_PLUGIN}-0.0.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {ENV_PLUGIN}\nVersion: 0.0.0\n")
    path = os.pathsep.join([str(ROOT), str(TESTS / "plugins"), str(site), os.environ.get("PYTHONPATH", "")])
    return {**os.environ, "PYTHONPATH": path}


@pytest.fixture(scope="module")
def stock(tmp_path_factory):
    return save_tiny_checkpoint(tmp_path_factory.mktemp("eval") / "stock", "pi05", seed=11)


def lerobot_eval() -> list[str]:
    return [sys.executable, str(TESTS / "tiny_lerobot.py"), "lerobot-eval"]


def test_lerobot_eval_runs_a_wrapped_checkpoint_with_cli_overrides(stock, env, tmp_path):
    wrapped = tmp_path / "gs"
    assert main(["wrap-checkpoint", str(stock), str(wrapped), "--ratio", "0.8"]) == 0
    out = tmp_path / "eval"
    command = [
        *lerobot_eval(),
        f"--policy.path={wrapped}",
        "--policy.pruning_ratio=0.875",
        "--policy.pruning_method=fastv",
        "--policy.device=cpu",
        "--env.type=geoscaffold_test",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        f"--output_dir={out}",
    ]
    run = subprocess.run(command, capture_output=True, text=True, env=env, timeout=600, cwd=tmp_path, check=False)
    log = run.stdout + run.stderr
    assert run.returncode == 0, log[-3000:]
    overall = json.loads((out / "eval_info.json").read_text())["overall"]
    assert overall["n_episodes"] == 1 and overall["pc_success"] == 100.0  # every action reached the env
    assert "pi05_geoscaffold: PruningHandle(enabled, ratio=0.875 (keep=32), layer=2, method='fastv')" in log


def test_libero_table_writes_the_grid_and_resumes(stock, env, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("PYTHONPATH", env["PYTHONPATH"])
    out = tmp_path / "table"
    argv = [
        "-q",
        "libero-table",
        str(stock),
        "--out",
        str(out),
        "--suites",
        "suite_a",
        "--methods",
        "geoscaffold",
        "--ratios",
        "0.8",
        "--episodes",
        "1",
        "--device",
        "cpu",
        "--env-type",
        "geoscaffold_test",
        "--lerobot-eval",
        shlex.join(lerobot_eval()),
        "--latency-iters",
        "1",
    ]
    assert main(argv) == 0
    first = capsys.readouterr().out
    assert first.count("lerobot-eval --policy.path=") == 2  # unpruned + geoscaffold R = 0.8
    table = json.loads((out / "table.json").read_text())
    assert table["columns"] == ["method", "ratio", "suite_a", "average", "prefill_ms", "total_ms"]
    assert [row[:4] for row in table["rows"]] == [
        ["unpruned", 0.0, 100.0, 100.0],
        ["geoscaffold", 0.8, 100.0, 100.0],
    ]
    assert all(row[4] > 0 and row[5] > 0 for row in table["rows"])
    assert "| geoscaffold | 0.8 | 100 | 100 |" in (out / "table.md").read_text()
    config = json.loads((out / "checkpoints" / "geoscaffold_r0.8" / "config.json").read_text())
    assert (config["type"], config["pruning_ratio"], config["pruning_method"]) == (
        "pi05_geoscaffold",
        0.8,
        "geoscaffold",
    )

    # interrupted: one cell's result is missing (its partial run folder is left behind)
    (out / "cells" / "suite_a" / "geoscaffold_r0.8" / "result.json").unlink()
    assert main(argv) == 0
    second = capsys.readouterr().out
    ran = [line.split("]")[0] for line in second.splitlines() if "lerobot-eval --policy.path=" in line]
    assert ran == ["[suite_a / geoscaffold_r0.8"]
    assert "[latency" not in second  # cached
    assert json.loads((out / "table.json").read_text())["rows"] == table["rows"]

    # a different grid setting never mixes into the finished cells
    assert main([*argv[:-2], "--episodes", "2"]) == 2
    assert "was run with" in capsys.readouterr().err
