"""The repository passes ruff (the version pinned in the ``test`` extra, pyproject's ``[tool.ruff]``)."""

from __future__ import annotations

import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_repository_passes_ruff():
    try:
        from ruff.__main__ import find_ruff_bin  # the wheel's own binary, whatever PATH holds
    except ImportError as exc:  # a clear failure, not a skip: the test extra pins ruff
        raise AssertionError("ruff is not installed: pip install -e '.[test]'") from exc
    done = subprocess.run([find_ruff_bin(), "check", "--no-cache", "--output-format", "concise", str(ROOT)],
                          capture_output=True, text=True, timeout=120, cwd=ROOT, check=False)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-1000:]
