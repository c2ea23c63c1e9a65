"""The demo's whole-call CUDA graph timing (``--cuda-graph``) on CPU: the switch, the eager-fallback report, the
table. The replays themselves are timed on a GPU by ``tests/test_gpu_fast_path.py`` (``gpu_session.sh fastpath``)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

from geoscaffold_kernels.cli import main
from geoscaffold_kernels.cli._common import CLIError
from geoscaffold_kernels.cli.demo import _attach_graph_latency, _print_table, resolve_cuda_graph

sys.path.insert(0, str(Path(__file__).resolve().parent))


def test_cuda_graph_switch():
    assert resolve_cuda_graph("auto", "cuda") and resolve_cuda_graph("on", "cuda:1")
    assert not resolve_cuda_graph("auto", "cpu") and not resolve_cuda_graph("off", "cuda")
    with pytest.raises(CLIError, match="--cuda-graph on needs a CUDA --device"):
        resolve_cuda_graph("on", "cpu")


def test_demo_cuda_graph_on_without_a_gpu_is_an_error(capsys, tmp_path):
    rc = main(["demo", "--size", "tiny", "--device", "cpu", "--cuda-graph", "on", "--out", str(tmp_path), "-q"])
    err = capsys.readouterr().err
    assert rc == 2 and "--cuda-graph on needs a CUDA --device" in err
    assert not (tmp_path / "demo.json").exists()


def test_demo_on_cpu_times_no_graph_by_default(capsys, tmp_path):
    pytest.importorskip("lerobot")
    rc = main(["demo", "--size", "tiny", "--device", "cpu", "--repeats", "1", "--warmup", "0", "--ratios", "0.8",
               "--methods", "geoscaffold", "--out", str(tmp_path), "-q"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "graph ms" not in out and "total ms" in out
    data = json.loads((tmp_path / "demo.json").read_text())
    assert data["cuda_graph"] is False
    assert all("whole_call_graph" not in r for r in data["runs"])


def test_whole_call_timing_on_cpu_reports_the_eager_fallback_and_undoes_the_capture():
    pytest.importorskip("lerobot")
    from lerobot_fixtures import batch_for, tiny_policy

    from geoscaffold_kernels.lerobot_tools.timing import time_whole_call_graph

    policy = tiny_policy()
    inputs = batch_for(policy, batch_size=1, prompts=(7,))["model_inputs"]
    timing = time_whole_call_graph(policy, inputs, num_steps=2, warmup=1, iters=3)
    assert timing.capture_s is None
    assert timing.eager_reason is not None and "CUDA" in timing.eager_reason
    assert len(timing.total_ms) == 3 and all(ms > 0 for ms in timing.total_ms)
    eager = policy.model.sample_actions(**inputs, num_steps=2)
    assert timing.actions.dtype == torch.float32 and torch.equal(timing.actions, eager.float().cpu())
    assert "sample_actions" not in policy.model.__dict__  # the capture is undone


def _run(method: str, ratio: float, total: float, graph: dict | None) -> dict:
    run = {"method": method, "ratio": ratio, "keep": None if method == "unpruned" else 51,
           "latency_ms": {"image_encode": 1.0, "prefill": 2.0, "denoise": 3.0, "total": total},
           "latency_samples_ms": {"total": [total]},
           "speedup": {"image_encode": 1.0, "prefill": 1.0, "denoise": 1.0, "total": 1.0},
           "action_diff": {"rel_l2": 0.0, "max_abs": 0.0}, "coverage_radius": None}
    if graph is not None:
        run["whole_call_graph"] = graph
    return run


def test_graph_latency_speedups_are_over_the_unpruned_graph():
    from geoscaffold_kernels.lerobot_tools.timing import WholeCallTiming

    runs = [_run("unpruned", 0.0, 90.0, None), _run("geoscaffold", 0.8, 80.0, None)]
    eager = [torch.zeros(1, 4, 2), torch.ones(1, 4, 2)]
    replayed = [torch.zeros(1, 4, 2), torch.ones(1, 4, 2)]
    replayed[1][0, 3, 1] = 1.25
    _attach_graph_latency(runs, [WholeCallTiming([40.0, 30.0, 35.0], 2.0, None, replayed[0]),
                                 WholeCallTiming([25.0, 28.0], 2.1, None, replayed[1])], eager)
    assert runs[0]["whole_call_graph"]["total_ms"] == 35.0 and runs[0]["whole_call_graph"]["speedup"] == 1.0
    assert runs[1]["whole_call_graph"]["total_ms"] == 26.5
    assert runs[1]["whole_call_graph"]["speedup"] == pytest.approx(35.0 / 26.5)
    assert runs[1]["whole_call_graph"]["capture_s"] == 2.1
    assert runs[0]["whole_call_graph"]["max_diff_vs_eager"] == 0.0
    assert runs[1]["whole_call_graph"]["max_diff_vs_eager"] == 0.25


def test_table_shows_graph_columns_and_names_rows_that_ran_eagerly(capsys):
    graph = {"total_ms": 35.0, "total_samples_ms": [35.0] * 4, "capture_s": 2.0, "speedup": 1.0,
             "eager_reason": None, "max_diff_vs_eager": 0.0}
    fell_back = {**graph, "total_ms": 70.0, "speedup": 0.5, "eager_reason": "capture failed: OutOfMemoryError"}
    _print_table([_run("unpruned", 0.0, 90.0, graph), _run("fastv", 0.8, 80.0, fell_back)], "median")
    out = capsys.readouterr().out
    assert "graph ms" in out and "graph x" in out and "0.50x" in out
    assert "median of 4 replays" in out and "max |da| 0" in out
    assert "note: fastv R = 0.8 ran eagerly, not from the graph: capture failed: OutOfMemoryError" in out
    assert "note: unpruned" not in out


def test_table_without_graph_has_no_graph_columns(capsys):
    _print_table([_run("unpruned", 0.0, 90.0, None)], "min")
    assert "graph" not in capsys.readouterr().out


def test_graph_configs_enable_each_method_and_report_the_cpu_fallback():
    pytest.importorskip("lerobot")
    from lerobot_fixtures import batch_for, tiny_policy

    from geoscaffold_kernels.cli._policy import integration
    from geoscaffold_kernels.cli.demo import time_graph_configs
    from geoscaffold_kernels.integrations.lerobot.seam import pruning_handle

    policy = tiny_policy()
    inputs = batch_for(policy, batch_size=1, prompts=(7,))["model_inputs"]
    integ = integration()
    seen = []
    enable = integ.enable_pruning

    def spy(*args, **kwargs):  # records what each configuration enables, then enables it
        seen.append((kwargs["method"], kwargs["ratio"]))
        return enable(*args, **kwargs)

    integ.enable_pruning = spy
    configs = [("unpruned", 0.0), ("geoscaffold", 0.8), ("fastv", 0.9)]
    timings = time_graph_configs(policy, inputs, configs, layer=2, repeats=2, warmup=0, integ=integ)
    assert seen == [("geoscaffold", 0.8), ("fastv", 0.9)]
    assert len(timings) == 3 and all(len(t.total_ms) == 2 and "CUDA" in t.eager_reason for t in timings)
    assert pruning_handle(policy.model) is None  # every handle was disabled
