"""The fused kernel compiles for Ampere (sm_80), Ada (sm_89) and Hopper (sm_90) on a CPU-only box.

The interpreter (test_kernel_parity) checks what the kernel computes; this checks that Triton's real
compiler (it ships ptxas) accepts every preset for the cards our users run, without a GPU, so no
Hopper-only construct slips in (the sm_80 build would reject it).
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import pytest

from geoscaffold_kernels.presets import KERNEL_METHODS

pytest.importorskip("triton")
HERE = pathlib.Path(__file__).resolve().parent


@pytest.mark.parametrize("arch", [80, 89, 90], ids=["sm80", "sm89", "sm90"])
def test_every_preset_compiles(arch):
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    env["PYTHONPATH"] = os.pathsep.join([str(HERE.parent), env.get("PYTHONPATH", "")])
    done = subprocess.run([sys.executable, str(HERE / "compile_kernel.py"), str(arch)], env=env,
                          capture_output=True, text=True, timeout=600, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert set(report) == set(KERNEL_METHODS)
    failed = {m: r for m, r in report.items() if r != "ok"}
    assert not failed, failed
