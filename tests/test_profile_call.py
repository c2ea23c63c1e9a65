"""``benchmarks/profile_call.py`` on the CPU: the kernel classes by name, the per-call arithmetic of its summary on
hand-made events, and one run on tiny pi0.5 (eager aten ops; on a GPU it profiles the captured call's kernels)."""

from __future__ import annotations

import json

import pytest
import torch

from benchmarks.profile_call import kernel_class, main, summarize


@pytest.mark.parametrize(("name", "expected"), [
    ("sm90_xmma_gemm_bf16bf16_bf16f32_f32_tn_n_tilesize64x64x64_warpgroupsize1x1x1", "gemm"),
    ("ampere_bf16_s16816gemm_bf16_128x64_ldg8_f2f_stages_64x4_tn", "gemm"),
    ("void cutlass::Kernel2<cutlass_80_wmma_tensorop_bf16_s161616gemm_bf16_16x16_128x2_tn_align8>", "gemm"),
    ("triton_per_fused__to_copy_add_mean_mul_pow_rsqrt_0", "inductor"),  # inductor's, though it names a copy
    ("geoscaffold_select_kernel", "selection"),
    ("void flash_fwd_kernel<Flash_fwd_kernel_traits<256, 64, 64, 4>>", "attention"),
    ("void at::native::(anonymous namespace)::CatArrayBatchedCopy<at::native::(anonymous namespace)::OpaqueType<2>>",
     "copy"),
    ("void at::native::vectorized_elementwise_kernel<4, at::native::CUDAFunctor_add<c10::BFloat16>>", "other"),
    ("aten::addmm", "gemm"),
    ("aten::cat", "copy"),
    ("aten::mul", "other"),
    ("nvjet_sm90_tst_48x64_64x15_4x1_v_bz_TNN", "gemm"),  # cuBLAS 13's own GEMM kernels
    ("std::enable_if<!(false), void>::type internal::gemvx::kernel<int, int, float, float>", "gemm"),
    ("fmha_cutlassF_f32_aligned_64x128_rf_sm80(PyTorchMemEffAttention::AttentionKernel<float>)", "attention"),
])
def test_kernel_class_sorts_names(name, expected):
    assert kernel_class(name) == expected


def test_summarize_counts_per_call():
    # two calls' worth: 2 GEMMs of 10 us and 1 Triton kernel of 4 us a call, and one copy in the first call only
    events = [("ampere_bf16_s16816gemm", 40.0, 4), ("triton_poi_fused_add_0", 8.0, 2), ("aten::copy_", 2.0, 1)]
    summary = summarize(events, replays=2, wall_ms=0.05, top=2)
    assert summary["kernels"] == 3.5
    assert summary["classes"]["gemm"] == {"count": 2.0, "ms": 0.02}
    assert summary["classes"]["inductor"] == {"count": 1.0, "ms": 0.004}
    assert summary["classes"]["copy"] == {"count": 0.5, "ms": 0.001}
    assert list(summary["classes"]) == ["gemm", "inductor", "copy"]  # longest first
    assert summary["busy_ms"] == 0.025 and summary["busy_share"] == 0.5
    assert [entry["name"] for entry in summary["top"]] == ["ampere_bf16_s16816gemm", "triton_poi_fused_add_0"]
    assert summary["top"][0] == {"name": "ampere_bf16_s16816gemm", "count": 2.0, "us": 20.0, "mean_us": 10.0}


def test_profile_call_runs_on_the_cpu(tmp_path, capsys):
    assert main(["--size", "tiny", "--device", "cpu", "--out", str(tmp_path), "--steps", "2", "--replays", "1",
                 "--methods", "unpruned,geoscaffold@0.8"]) == 0
    data = json.loads((tmp_path / "profile_cpu.json").read_text())
    assert data["engine"] == "eager" and data["card"].startswith("CPU") and "profile_call.py" in data["command"]
    assert [r["method"] for r in data["results"]] == ["unpruned", "geoscaffold@0.8"]
    for result in data["results"]:
        assert result["classes"]["gemm"]["count"] > 0 and result["wall_ms"] > 0
        assert sum(entry["count"] for entry in result["classes"].values()) == pytest.approx(result["kernels"], abs=1)
        assert 0 < result["busy_share"]
    # pruning adds the anchor-layer scoring and the selection to the eager call's ops, and the second method
    # lists the ops whose count differs from the first's (the CPU's aten ops: those of the selection among them)
    assert data["results"][1]["kernels"] > data["results"][0]["kernels"]
    assert "launched_vs_first" not in data["results"][0] and "_events" not in data["results"][0]
    launched = data["results"][1]["launched_vs_first"]
    assert launched and all(row["count_method"] != row["count_first"] for row in launched)
    first_counts = {row["name"]: row["count_first"] for row in launched}
    assert sum(row["count_method"] for row in launched) > sum(first_counts.values())
    assert "== geoscaffold@0.8:" in capsys.readouterr().out
    # the file renders in the README's results section like every results file (benchmarks/report.py)
    from benchmarks.report import load_results

    tables = load_results(tmp_path)
    assert [t["title"].split(",")[0] for t in tables] == ["Kernels by class", "Longest kernels"] * 2 + [
        "Kernels launched a different number of times"]
    assert all(t["card"] == data["card"] and t["rows"] for t in tables)
    assert {row[0] for row in tables[0]["rows"]} == set(data["results"][0]["classes"])


def test_profile_call_rejects_no_replays(tmp_path):
    with pytest.raises(SystemExit):
        main(["--size", "tiny", "--device", "cpu", "--out", str(tmp_path), "--replays", "0"])


def test_kernel_differences_per_call_largest_first():
    from benchmarks.profile_call import kernel_differences

    whole = [("nvjet_gemm", 40.0, 4), ("CatArrayBatchedCopy", 10.0, 2), ("triton_poi_fused_add_0", 6.0, 2)]
    stages = [("nvjet_gemm", 38.0, 4), ("triton_poi_fused_add_0", 6.0, 2), ("elementwise_kernel", 4.0, 2)]
    rows = kernel_differences(whole, stages, replays=2)
    assert [row["name"] for row in rows] == ["CatArrayBatchedCopy", "elementwise_kernel", "nvjet_gemm",
                                             "triton_poi_fused_add_0"]
    assert rows[0] == {"name": "CatArrayBatchedCopy", "class": "copy", "count_whole": 1.0, "count_stages": 0.0,
                       "us_whole": 5.0, "us_stages": 0.0, "delta_us": 5.0}
    assert rows[1]["delta_us"] == -2.0 and rows[2]["delta_us"] == 1.0 and rows[3]["delta_us"] == 0.0


def test_kernel_differences_counts_only_names_its_sides():
    from benchmarks.profile_call import kernel_differences

    pruned = [("nvjet_gemm", 30.0, 4), ("geoscaffold_select_kernel", 8.0, 2), ("CatArrayBatchedCopy", 6.0, 4)]
    unpruned = [("nvjet_gemm", 40.0, 4), ("CatArrayBatchedCopy", 4.0, 2)]
    rows = kernel_differences(pruned, unpruned, replays=2, sides=("method", "first"), counts_only=True)
    # the GEMM runs as often in both (only faster): not a kernel one call launches and the other does not
    assert [row["name"] for row in rows] == ["geoscaffold_select_kernel", "CatArrayBatchedCopy"]
    assert rows[0] == {"name": "geoscaffold_select_kernel", "class": "selection", "count_method": 1.0, "count_first": 0.0,
                       "us_method": 4.0, "us_first": 0.0, "delta_us": 4.0}
    assert rows[1]["count_method"] == 2.0 and rows[1]["count_first"] == 1.0


def test_profile_call_stages_on_the_cpu_dispatch_the_whole_calls_ops(tmp_path):
    # on a CPU the stages run eagerly as bench_e2e's StageRunner runs them: the same aten ops as the whole call
    # (the arithmetic the GPU's whole-call-against-stages table rests on), pruned with a pinned drop plan too
    assert main(["--size", "tiny", "--device", "cpu", "--out", str(tmp_path), "--steps", "2", "--replays", "1",
                 "--methods", "unpruned,geoscaffold@0.8+drop_padding", "--stages"]) == 0
    data = json.loads((tmp_path / "profile_cpu.json").read_text())
    assert data["stages"] is True
    for result in data["results"]:
        assert result["stages"]["kernels"] == result["kernels"] > 0
        assert all(row["count_whole"] == row["count_stages"] for row in result["differences"])
        assert result["alone_ms"] > 0 and result["stages"]["alone_ms"] > 0 and result["host_ms"] > 0
    from benchmarks.report import load_results

    titles = [t["title"] for t in load_results(tmp_path)]
    assert sum(title.startswith("Whole call against its stages") for title in titles) == 2


def test_gap_summary_sums_idle_time_between_kernels_per_call():
    from benchmarks.profile_call import gap_summary

    # two calls: a 0-10, b 12-20 (gap 2 after a), c 15-30 overlaps b (no gap), a 40-45 (gap 10 after c), b 46-50
    spans = [(0.0, 10.0, "a"), (12.0, 20.0, "b"), (15.0, 30.0, "c"), (40.0, 45.0, "a"), (46.0, 50.0, "b")]
    summary = gap_summary(spans, replays=2)
    assert summary["gap_us"] == 6.5  # (2 + 10 + 1) / 2
    assert summary["largest"][0] == {"before": "c", "after": "a", "us": 5.0, "count": 0.5}
    assert summary["largest"][1] == {"before": "a", "after": "b", "us": 1.5, "count": 1.0}
    assert gap_summary([], replays=1) == {"gap_us": 0.0, "largest": []}


def test_dump_graph_keeps_nodes_during_the_capture_and_summarizes_the_dump(tmp_path, monkeypatch):
    import gzip
    import types

    from test_graph_dot import DOT

    from benchmarks.profile_call import _dump_graph, _graphs_kept_for_dumps

    class FakeGraph:  # stands in for torch.cuda.CUDAGraph on a machine without CUDA
        def __new__(cls, keep_graph=False):
            return super().__new__(cls)

        def __init__(self, keep_graph=False):
            self.debug, self.keep_graph = False, keep_graph

        def enable_debug_mode(self):
            self.debug = True

        def debug_dump(self, path):
            if not self.keep_graph:  # as torch 2.11: without keep_graph the nodes are gone, nothing is written
                return
            assert self.debug, "debug_dump needs debug mode"
            with open(path, "w") as handle:
                handle.write(DOT)

    monkeypatch.setattr(torch.cuda, "CUDAGraph", FakeGraph)
    with _graphs_kept_for_dumps():
        graph = torch.cuda.CUDAGraph()  # what record_graph makes inside the block
        assert isinstance(graph, FakeGraph) and graph.debug and graph.keep_graph
    assert torch.cuda.CUDAGraph is FakeGraph and not FakeGraph().debug  # restored after the block
    lost = types.SimpleNamespace(_graphs={"key": types.SimpleNamespace(graph=FakeGraph())})
    assert "error" in _dump_graph(lost, tmp_path / "lost.dot.gz")  # a graph that kept nothing: said, not raised
    graphs = types.SimpleNamespace(_graphs={"key": types.SimpleNamespace(graph=graph)})
    path = tmp_path / "graph_geoscaffold_0_8.dot.gz"
    summary = _dump_graph(graphs, path)
    assert gzip.decompress(path.read_bytes()).decode() == DOT and not (tmp_path / "graph_geoscaffold_0_8.dot").exists()
    assert summary["kinds"] == {"KERNEL": 4, "MEMSET": 1, "MEMCPY": 1}


def test_probe_launch_replays_every_segment_of_a_split_graph(monkeypatch):
    import probe_launch

    from geoscaffold_kernels.integrations.lerobot.segments import SegmentedGraph

    class Counting:
        def __init__(self) -> None:
            self.replays = 0

        def replay(self) -> None:
            self.replays += 1

    first, second = Counting(), Counting()
    assert probe_launch.segments_of(SegmentedGraph([first, second])) == [first, second]
    assert probe_launch.segments_of(first) == [first]
    monkeypatch.setattr(torch.cuda, "synchronize", lambda device=None: None)
    times = probe_launch.launch_times([first, second], torch.device("cpu"), iters=3)
    assert len(times) == 2 and all(t >= 0 for t in times)
    assert (first.replays, second.replays) == (3, 3)


def test_probe_launch_refuses_a_machine_without_a_gpu(tmp_path, monkeypatch):
    import probe_launch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(SystemExit):
        probe_launch.main(["--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        probe_launch.main(["--out", str(tmp_path), "--engines", "graph+nonsense"])
    with pytest.raises(SystemExit):
        probe_launch.main(["--out", str(tmp_path), "--blas", "default,mkl"])


def test_probe_launch_times_a_replay_queued_behind_another(monkeypatch):
    import probe_launch

    class Event:  # a CUDA event on a fake clock that the replays advance
        clock = 0.0

        def __init__(self, enable_timing: bool = False) -> None:
            self.at = None

        def record(self) -> None:
            self.at = Event.clock

        def synchronize(self) -> None:
            pass

        def elapsed_time(self, end: Event) -> float:
            return end.at - self.at

    replays = []

    def replay() -> None:  # the first of each pair takes 5 ms, the timed one 3 ms
        replays.append(1)
        Event.clock += 5.0 if len(replays) % 2 else 3.0

    monkeypatch.setattr(torch.cuda, "Event", Event)
    monkeypatch.setattr(torch.cuda, "synchronize", lambda device=None: None)
    assert probe_launch.queued_replay_ms(replay, torch.device("cpu"), iters=4) == 3.0
    assert len(replays) == 8


def test_probe_launch_times_each_part_before_the_launch(monkeypatch):
    import types

    import probe_launch

    seen = []
    graphs = types.SimpleNamespace(_eager_reason=lambda args, kwargs: seen.append(("eager", sorted(kwargs))),
                                   _pruning_key=lambda args, kwargs: seen.append(("pruning", sorted(kwargs))))
    kwargs = {"images": [torch.ones(2, 3)], "masks": torch.ones(4, dtype=torch.bool), "num_steps": 3}
    captured = types.SimpleNamespace(inputs=[torch.zeros(2, 3), torch.zeros(4, dtype=torch.bool)])
    monkeypatch.setattr(torch.cuda, "synchronize", lambda device=None: None)
    parts = probe_launch.pre_launch_parts(graphs, captured, kwargs, torch.device("cpu"), iters=2)
    assert set(parts) == {"eager_reason", "pruning_key", "key", "copies"} and all(t >= 0 for t in parts.values())
    assert seen == [("eager", ["images", "masks", "num_steps"])] * 2 + [("pruning", ["images", "masks", "num_steps"])] * 2
    assert bool(captured.inputs[0].eq(1).all()) and bool(captured.inputs[1].all())  # copied in the key's order


def test_probe_launch_splits_a_call_at_its_replay(monkeypatch):
    import time

    import probe_launch

    class Graph:
        def replay(self) -> None:
            time.sleep(0.002)

    timed = probe_launch.TimedReplay(Graph())

    def call() -> None:
        time.sleep(0.004)  # before the launch
        timed.replay()
        time.sleep(0.001)

    monkeypatch.setattr(torch.cuda, "synchronize", lambda device=None: None)
    phases = probe_launch.call_phases(call, timed, torch.device("cpu"), iters=3)
    assert phases["before_launch_ms"] >= 4.0 and phases["launch_in_call_ms"] >= 2.0
    assert phases["after_launch_ms"] >= 1.0 and phases["before_launch_ms"] > phases["after_launch_ms"]
    with pytest.raises(RuntimeError, match="2 times"):
        probe_launch.call_phases(lambda: (timed.replay(), timed.replay()), timed, torch.device("cpu"), iters=1)


def test_profile_call_profiles_lerobots_compiled_call(tmp_path):
    # --engine compile:<mode>: lerobot's own compile_model=True call, one compiled policy per method with its pruning
    # (the compile rows' totals have no per-stage split; this is what tells where a pruned compiled call saves)
    common = ["--size", "tiny", "--device", "cpu", "--steps", "2", "--replays", "1"]
    assert main([*common, "--out", str(tmp_path / "compiled"), "--engine", "compile:default",
                 "--methods", "unpruned,geoscaffold@0.8+drop_padding"]) == 0
    assert main([*common, "--out", str(tmp_path / "eager"), "--methods", "unpruned"]) == 0
    compiled = json.loads((tmp_path / "compiled" / "profile_cpu.json").read_text())
    (eager,) = json.loads((tmp_path / "eager" / "profile_cpu.json").read_text())["results"]
    assert compiled["engine"] == "compile:default"
    # each policy compiled once, before the timings: nothing compiled again while it was timed or profiled
    assert compiled["compiled_while_measured"]["graphs"] == 0 and compiled["compiled_while_measured"]["frames"] == 0
    unpruned, pruned = compiled["results"]
    assert [unpruned["method"], pruned["method"]] == ["unpruned", "geoscaffold@0.8+drop_padding"]
    # compiled: inductor fused the pointwise ops, so the call dispatches fewer aten ops than the eager one
    assert 0 < unpruned["kernels"] < eager["kernels"]
    assert unpruned["classes"]["gemm"]["count"] > 0 and pruned["classes"]["gemm"]["count"] > 0
    # the pruned policy ran pruned: the dropped slot and the kept tokens change which ops it dispatches
    assert pruned["launched_vs_first"] and pruned["kernels"] != unpruned["kernels"]


def test_profile_call_compile_engines_have_no_stages(tmp_path):
    with pytest.raises(SystemExit):
        main(["--size", "tiny", "--device", "cpu", "--out", str(tmp_path), "--engine", "compile:default", "--stages"])
