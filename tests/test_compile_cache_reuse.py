"""A pruned ``compile_model=True`` program goes into inductor's on-disk caches and a later process loads it.

A cold compile of full-size pi0.5 takes minutes (5-10 on an H100), and lerobot compiles in the policy's
constructor, so each load of a policy pays it again unless inductor's FX graph and AOT autograd caches serve the
second load. Anything our pruning put into the graph that those caches cannot key or pickle (a closure, a
tensor constant of the handle) would make them bypass the pruned program, and every pruned load would compile
cold while unpruned ones load warm. So: a first process compiles the tiny pi0.5 pruned (misses, saves), a second
one with the same cache directory loads it (hits, no miss), and a third with another ratio must not be handed the
first ratio's program (a miss: the keep counts are static shapes of the graph). Each checks its actions against
the eager pruned call at its own ratio. Inductor on the CPU; the CUDA path uses the same caches.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("lerobot")
pytest.importorskip("transformers")

TESTS = Path(__file__).resolve().parent

# one process: build the tiny pi0.5 with lerobot's compile_model=True, prune it, call it once, and report inductor's
# cache counters and the largest action difference to the eager pruned call (same inputs, same noise)
PROCESS = """
import json, sys
sys.path.insert(0, {tests!r})
from torch._dynamo.utils import counters
from geoscaffold_kernels.integrations.lerobot import DropPlan, enable_pruning
from geoscaffold_kernels.lerobot_tools.build import build_pi05
from lerobot_fixtures import CAMERAS, MASKED, batch_for, tiny_policy

ratio = float(sys.argv[1])
compiled = build_pi05("tiny", compile_model=True, compile_mode="default")
eager = tiny_policy("pi05")
plan = DropPlan(tuple(v for v in range(CAMERAS) if v not in MASKED), 24)
with (enable_pruning(compiled, ratio=ratio, drop_padding=True, drop_plan=plan),
      enable_pruning(eager, ratio=ratio, drop_padding=True, drop_plan=plan)):
    batch = batch_for(compiled, seed=103)  # (its model_inputs carry the noise: both calls draw none)
    got = compiled.model.sample_actions(**batch["model_inputs"], num_steps=2)
    want = eager.model.sample_actions(**batch["model_inputs"], num_steps=2)
print(json.dumps({{"inductor": dict(counters["inductor"]), "aot": dict(counters["aot_autograd"]),
                  "max_diff": float((got - want).abs().max())}}))
"""


def _compile_in_a_process(ratio: float, cache: Path) -> dict:
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(cache), "TRITON_CACHE_DIR": str(cache / "triton")}
    env.pop("TORCHINDUCTOR_FORCE_DISABLE_CACHES", None)
    done = subprocess.run([sys.executable, "-c", PROCESS.format(tests=str(TESTS)), str(ratio)], env=env, check=False,
                          capture_output=True, text=True, timeout=1500)
    assert done.returncode == 0, done.stderr[-4000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_a_pruned_compile_model_program_is_loaded_from_inductors_cache_by_the_next_process(tmp_path):
    first = _compile_in_a_process(0.8, tmp_path)
    assert first["inductor"].get("fxgraph_cache_miss", 0) >= 1, first
    assert first["aot"].get("autograd_cache_saved", 0) >= 1, first  # saved, not bypassed
    assert not first["aot"].get("autograd_cache_bypass"), first
    assert first["max_diff"] <= 1e-4, first

    again = _compile_in_a_process(0.8, tmp_path)
    assert again["aot"].get("autograd_cache_hit", 0) >= 1, again
    assert not again["aot"].get("autograd_cache_miss"), again
    assert not again["inductor"].get("fxgraph_cache_miss"), again
    assert again["max_diff"] <= 1e-4, again

    other = _compile_in_a_process(0.5, tmp_path)  # another keep count: another program, not the cached one
    assert other["aot"].get("autograd_cache_miss", 0) >= 1, other
    assert other["max_diff"] <= 1e-4, other
