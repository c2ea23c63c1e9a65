"""``benchmarks/e2e_table.py``: the e2e results as Table-4 tables and issue 15's targets, on hand-made rows whose
ratios are worked out below by hand; and ``benchmarks/bench_e2e.py`` run on the CPU (tiny pi0.5) into them."""

from __future__ import annotations

import argparse
import importlib.util
import json
from pathlib import Path

import pytest
import torch

from benchmarks.e2e_table import TABLE4_COLUMNS, check_targets, e2e_tables, main, rows_of, table4
from benchmarks.report import ResultsError, load_results

ROOT = Path(__file__).resolve().parents[1]
COLUMNS = ["shape", "batch", "engine", "method", "ratio", "encode_ms", "prefill_ms", "denoise_ms", "total_ms",
           "total_speedup", "capture_s", "compile_s"]
S = "slots3_text200"


def _row(engine, method, ratio="-", encode=None, prefill=None, total=None, speedup=None, capture=None,
         compile_s=None):
    return [S, 1, engine, method, ratio, encode, prefill, None, total, speedup, capture, compile_s]


# listed out of table order on purpose: the tables sort engines (eager, graph, compile:*) and methods
ROWS = [
    _row("compile:reduce-overhead", "geoscaffold", 0.8, total=27.0, speedup=1.3, compile_s=70.0),
    _row("eager", "fastv", 0.8, 10.0, 20.0, 79.0, 1.266),
    _row("eager", "unpruned", encode=10.0, prefill=40.0, total=100.0, speedup=1.0),
    _row("eager", "geoscaffold", 0.8, 10.0, 20.0, 80.0, 1.25),
    _row("eager", "geoscaffold+drop_padding", 0.8, 7.0, 15.0, 76.0, 1.316),
    _row("graph", "unpruned", encode=3.0, prefill=10.0, total=30.0, speedup=1.0, capture=12.0),
    _row("graph", "geoscaffold", 0.8, 3.0, 6.0, 24.0, 1.25, capture=25.0),
    _row("compile:reduce-overhead", "unpruned", total=35.0, speedup=1.0, compile_s=40.0),
    _row("compile:reduce-overhead", "fastv", 0.8, total="FAILED"),
    _row("compile:max-autotune", "unpruned", total=33.0, speedup=1.0, compile_s=300.0),
    _row("graph+blocks", "geoscaffold", 0.8, 2.0, 5.0, 29.0, 34 / 29, capture=50.0),
    _row("graph+blocks", "unpruned", encode=2.0, prefill=8.0, total=34.0, speedup=1.0, capture=45.0),
]
DATA = {"card": "NVIDIA H100 80GB HBM3", "torch": "2.11.0", "date": "2026-12-18", "command": "bench", "title": "raw",
        "columns": COLUMNS, "rows": ROWS}

# (target, engine, row) -> (value, met), each worked out from ROWS by hand
EXPECTED = {
    # eager: saved total / saved prefill (+ saved encode for drop_padding)
    ("saving_kept", "eager", "fastv@0.8"): (21 / 20, True),
    ("saving_kept", "eager", "geoscaffold@0.8"): (20 / 20, True),
    ("gs_vs_fastv", "eager", "geoscaffold@0.8"): (80 / 79, True),
    ("speedup_r0.8", "eager", "geoscaffold@0.8"): (1.25, True),
    ("saving_kept", "eager", "geoscaffold+drop_padding@0.8"): (24 / (25 + 3), False),
    ("speedup_r0.8_drop", "eager", "geoscaffold+drop_padding@0.8"): (1.316, False),
    # graph
    ("capture_s", "graph", "unpruned"): (12.0, True),
    ("capture_s", "graph", "geoscaffold@0.8"): (25.0, False),
    ("saving_kept", "graph", "geoscaffold@0.8"): (6 / 4, True),
    ("speedup_r0.8", "graph", "geoscaffold@0.8"): (1.25, True),
    ("graph_vs_compile", "graph", "unpruned"): (30 / 33, True),  # the faster of the two compiled modes
    # graph+blocks: its capture includes a compile, so no capture_s target; slower than compile here
    ("saving_kept", "graph+blocks", "geoscaffold@0.8"): (5 / 3, True),
    ("speedup_r0.8", "graph+blocks", "geoscaffold@0.8"): (34 / 29, True),
    ("graph_vs_compile", "graph+blocks", "unpruned"): (34 / 33, False),
    # compiled: a failed row, a pruned compile 1.75x the unpruned one; no FastV total to compare with
    ("runs", "compile:reduce-overhead", "fastv@0.8"): ("FAILED", False),
    ("compiles", "compile:reduce-overhead", "geoscaffold@0.8"): (70 / 40, False),
    ("speedup_r0.8", "compile:reduce-overhead", "geoscaffold@0.8"): (1.3, True),
}


def test_every_target_the_rows_allow_is_checked_with_the_right_ratio():
    got = {(t.name, t.engine, t.row): (t.value, t.met) for t in check_targets(rows_of(DATA))}
    assert set(got) == set(EXPECTED)
    for key, (value, met) in EXPECTED.items():
        assert got[key][1] is met, key
        assert got[key][0] == (value if isinstance(value, str) else pytest.approx(value)), key


def test_table4_orders_engines_and_methods_and_keeps_failed_rows():
    (table,) = table4(rows_of(DATA))
    assert "3 camera slots (1 masked)" in table["title"] and "B=1" in table["title"]
    order = [(r[0], r[1], r[2]) for r in table["rows"]]
    assert order == [("eager", "unpruned", "-"), ("eager", "fastv", 0.8), ("eager", "geoscaffold", 0.8),
                     ("eager", "geoscaffold+drop_padding", 0.8), ("graph", "unpruned", "-"),
                     ("graph", "geoscaffold", 0.8), ("graph+blocks", "unpruned", "-"),
                     ("graph+blocks", "geoscaffold", 0.8), ("compile:max-autotune", "unpruned", "-"),
                     ("compile:reduce-overhead", "unpruned", "-"), ("compile:reduce-overhead", "fastv", 0.8),
                     ("compile:reduce-overhead", "geoscaffold", 0.8)]
    failed = table["rows"][10]
    assert failed[table["columns"].index("total ms")] == "FAILED"


def test_over_stages_is_the_total_less_its_three_stages():
    from benchmarks.e2e_table import over_stages

    row = {"total_ms": 21.2, "encode_ms": 3.96, "prefill_ms": 3.02, "denoise_ms": 13.16}
    assert over_stages(row) == 1.06
    assert over_stages({**row, "denoise_ms": None}) is None  # compile rows time the total only
    assert over_stages({**row, "total_ms": "FAILED"}) is None
    (table,) = table4(rows_of({**DATA, "rows": [[S, 1, "graph", "unpruned", "-", 3.0, 10.0, 16.5, 30.0, 1.0, 12.0,
                                                 None]]}))
    assert table["rows"][0][table["columns"].index("over stages ms")] == 0.5


def test_report_shows_an_e2e_file_as_its_table4_and_target_tables(tmp_path):
    (tmp_path / "e2e_h100.json").write_text(json.dumps(DATA))
    tables = load_results(tmp_path)
    assert len(tables) == 2
    assert all(t["card"] == DATA["card"] and t["command"] == "bench" for t in tables)
    met = sum(m for _, m in EXPECTED.values())
    assert tables[1]["title"].startswith(f"Issue 15's targets on these rows: {met} of {len(EXPECTED)} met")
    assert e2e_tables(DATA)[1]["rows"] == tables[1]["rows"]


def test_report_names_a_malformed_e2e_file(tmp_path):
    (tmp_path / "e2e_bad.json").write_text(json.dumps({"columns": ["shape"], "rows": [["slots3_text200"]]}))
    with pytest.raises(ResultsError, match="e2e_bad.json: not an e2e results file"):
        load_results(tmp_path)


def test_check_exits_1_on_a_missed_target(tmp_path, capsys):
    path = tmp_path / "e2e_h100.json"
    path.write_text(json.dumps(DATA))
    assert main([str(path)]) == 0
    assert main([str(path), "--check"]) == 1
    met_only = {**DATA, "rows": [r for r in ROWS if r[2] == "eager" and r[3] != "geoscaffold+drop_padding"]}
    path.write_text(json.dumps(met_only))
    assert main([str(path), "--check"]) == 0
    assert "| saving_kept |" in capsys.readouterr().out


def _bench_e2e():
    spec = importlib.util.spec_from_file_location("bench_e2e", ROOT / "benchmarks" / "bench_e2e.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def counted_bench(monkeypatch):
    """bench_e2e.py as a module, and the list that each pi0.5 build it makes appends to."""
    pytest.importorskip("lerobot")
    from geoscaffold_kernels.lerobot_tools import build

    builds = []
    real_build = build.build_pi05
    monkeypatch.setattr(build, "build_pi05", lambda *a, **k: builds.append(k) or real_build(*a, **k))
    return _bench_e2e(), builds


def test_bench_e2e_runs_on_the_cpu_and_resumes(tmp_path, counted_bench, capsys):
    bench, builds = counted_bench
    args = ["--size", "tiny", "--device", "cpu", "--out", str(tmp_path), "--engines", "eager", "--shapes",
            "slots3_text200", "--batches", "1", "--steps", "2", "--iters", "1", "--resume"]
    first = args + ["--methods", "unpruned,geoscaffold@0.8+drop_padding", "--eager-rounds", "2"]
    assert bench.main(first) == 0
    # the eager methods are measured in interleaved rounds (a slow phase of the host falls on all of them)
    started = [line.split()[-1] for line in capsys.readouterr().out.splitlines() if line.startswith("-- eager")]
    assert started == ["unpruned", "geoscaffold@0.8+drop_padding"] * 2
    path = tmp_path / "e2e_cpu.json"
    data = json.loads(path.read_text())
    rows = {(r["method"], r["ratio"]): r for r in rows_of(data)}
    assert set(rows) == {("unpruned", "-"), ("geoscaffold+drop_padding", 0.8)}
    assert rows[("unpruned", "-")]["max_diff"] == 0.0
    assert all(isinstance(r["total_ms"], float) and isinstance(r["prefill_ms"], float) for r in rows.values())
    # a new method reruns the group whole (speedups against the same run's unpruned row); the command says both
    second = args + ["--methods", "unpruned,geoscaffold@0.8+drop_padding,fastv@0.8"]
    assert bench.main(second) == 0
    data = json.loads(path.read_text())
    assert len(data["rows"]) == 3 and data["command"].count("bench_e2e.py") == 2
    # everything already there: nothing reruns, nothing changes, and the model is not even built
    assert len(builds) == 2
    assert bench.main(second) == 0
    assert json.loads(path.read_text())["rows"] == data["rows"]
    assert len(builds) == 2
    # rows measured at another float32 matmul precision (a file from before it was recorded: eager at torch's
    # default) are measured again, not mixed into one table
    del data["float32_matmul_precision"]
    path.write_text(json.dumps(data))
    assert bench.main(second) == 0
    assert len(builds) == 3
    assert json.loads(path.read_text())["float32_matmul_precision"]["eager"] == "n/a (cpu)"
    assert [t[0] for t in e2e_tables(data)[0]["rows"]] == ["eager"] * 3


def test_compiled_and_replayed_rows_time_at_least_graph_iters_calls_and_eager_rows_iters():
    # a compiled call is as cheap as a graph replay: medians of 5 left two rows of identical shapes 0.8 ms apart
    bench = _bench_e2e()
    args = argparse.Namespace(iters=5, graph_iters=30)
    assert bench.timed_calls(args, "compile:reduce-overhead") == 30
    assert bench.timed_calls(args, "compile:max-autotune") == 30
    assert bench.timed_calls(args, "graph+blocks") == 30
    assert bench.timed_calls(args, "eager") == 5
    assert bench.timed_calls(argparse.Namespace(iters=40, graph_iters=30), "compile:default") == 40


def test_bench_e2e_compile_rows_resume_one_by_one_against_the_stored_unpruned_actions(tmp_path, counted_bench):
    # a cold compile of full-size pi0.5 takes minutes (436 s on an H200), so compile rows must resume row by row
    bench, builds = counted_bench
    args = ["--size", "tiny", "--device", "cpu", "--out", str(tmp_path), "--engines", "compile", "--compile-modes",
            "default", "--shapes", "slots3_text200", "--batches", "1", "--steps", "2", "--iters", "1", "--resume"]
    assert bench.main(args + ["--methods", "unpruned"]) == 0
    path = tmp_path / "e2e_cpu.json"
    first = json.loads(path.read_text())
    (stored,) = first["reference_actions"].values()
    unpruned_actions = bench._decode_actions(stored)
    assert bench.main(args + ["--methods", "unpruned,geoscaffold@0.8"]) == 0
    second = json.loads(path.read_text())
    rows = {(r["method"], r["ratio"]): r for r in rows_of(second)}
    assert len(builds) == 2  # one compile per row: the unpruned row was not compiled again
    assert rows[("unpruned", "-")] == dict(zip(bench.COLUMNS, first["rows"][0]))
    pruned = rows[("geoscaffold", 0.8)]
    assert isinstance(pruned["compile_s"], float) and pruned["max_diff"] > 0
    assert pruned["total_speedup"] == round(rows[("unpruned", "-")]["total_ms"] / pruned["total_ms"], 3)
    # what dynamo did: the first call compiled, a new observation of the same shapes compiled nothing, and
    # pruning added no graph break (the targets e2e_table checks on these records)
    checks = second["compile_checks"]
    key = "compile:default|slots3_text200|1|{}"
    unpruned_checks, pruned_checks = checks[key.format("unpruned|-")], checks[key.format("geoscaffold|0.8")]
    assert unpruned_checks["first_call"]["graphs"] >= 1 and pruned_checks["first_call"]["graphs"] >= 1
    assert unpruned_checks["new_observation"] == pruned_checks["new_observation"] == {
        "frames": 0, "graphs": 0, "graph_breaks": 0, "finite": True}
    assert pruned_checks["first_call"]["graph_breaks"] <= unpruned_checks["first_call"]["graph_breaks"]
    targets = {t.name: t for t in check_targets(rows_of(second), checks=checks)}
    assert targets["recompiles"].met and targets["graph_breaks_added"].met
    # the stored actions are the compiled unpruned call's: the eager call on the same inputs and noise agrees
    from geoscaffold_kernels.lerobot_tools import build
    from geoscaffold_kernels.lerobot_tools.inputs import make_batch

    policy = build.build_pi05("tiny", dtype="float32", device="cpu", num_cameras=3)
    cameras, masked, valid, max_length = bench.SHAPES["slots3_text200"]
    inputs = make_batch(policy, 1, cameras, masked, (valid,), seed=1, max_length=max_length)["model_inputs"]
    with torch.no_grad():
        eager = policy.model.sample_actions(**inputs, num_steps=2).float()
    torch.testing.assert_close(unpruned_actions, eager, atol=1e-4, rtol=1e-4)


def test_compile_rows_compiled_side_by_side_in_worker_processes(tmp_path, counted_bench):
    # --parallel-compiles: one process per row (a cold full-size compile is 7-8 minutes, so a group of four fits
    # one device call only side by side); each row timed alone, the parent merges rows, actions and checks
    bench, builds = counted_bench
    args = ["--size", "tiny", "--device", "cpu", "--out", str(tmp_path), "--engines", "compile", "--compile-modes",
            "default", "--shapes", "slots3_text200", "--batches", "1", "--steps", "2", "--iters", "1", "--resume",
            "--parallel-compiles", "2", "--time-budget-s", "900", "--methods", "unpruned,geoscaffold@0.8"]
    assert bench.main(args) == 0
    assert builds == []  # the parent built nothing: each worker built its own model
    data = json.loads((tmp_path / "e2e_cpu.json").read_text())
    rows = {(r["method"], r["ratio"]): r for r in rows_of(data)}
    assert set(rows) == {("unpruned", "-"), ("geoscaffold", 0.8)}
    pruned = rows[("geoscaffold", 0.8)]
    assert isinstance(pruned["compile_s"], float) and pruned["max_diff"] > 0
    assert pruned["total_speedup"] == round(rows[("unpruned", "-")]["total_ms"] / pruned["total_ms"], 3)
    key = "compile:default|slots3_text200|1|{}"
    runs = {data["compile_checks"][key.format(row)]["run"] for row in ("unpruned|-", "geoscaffold|0.8")}
    assert len(runs) == 1 and all(runs)  # one parent process: its compile times compare
    for row in ("unpruned|-", "geoscaffold|0.8"):
        checks = data["compile_checks"][key.format(row)]
        assert checks["side_by_side"] == 2
        assert checks["new_observation"]["graphs"] == 0
        # where a worker's call went besides compiling (how much room --parallel-compiles must leave a row)
        assert checks["build_s"] > 0 and checks["timing_s"] > 0 and checks["wait_s"] >= 0
        assert checks["build_wait_s"] >= 0 and "peak_reserved_gib" not in checks  # (a CUDA figure)
        # inductor's autotuning timings went through the wave's lock (a count, possibly 0 on a CPU compile)
        assert checks["autotune_benchmarks"] >= 0 and checks["autotune_wait_s"] >= 0
    # the workers' actions are the model's: another process building it again gets the same unpruned call
    from geoscaffold_kernels.lerobot_tools import build
    from geoscaffold_kernels.lerobot_tools.inputs import make_batch

    policy = build.build_pi05("tiny", dtype="float32", device="cpu", num_cameras=3)
    cameras, masked, valid, max_length = bench.SHAPES["slots3_text200"]
    inputs = make_batch(policy, 1, cameras, masked, (valid,), seed=1, max_length=max_length)["model_inputs"]
    with torch.no_grad():
        eager = policy.model.sample_actions(**inputs, num_steps=2).float()
    stored = bench._decode_actions(data["reference_actions"][key.format("unpruned|-")])
    torch.testing.assert_close(stored, eager, atol=1e-4, rtol=0)


@pytest.fixture
def stand_in_worker(tmp_path):
    """``(run_workers, write(body) -> script)``: a worker script that has ``index``, ``workdir`` and
    e2e_workers' helpers, then runs ``body`` in place of bench_e2e.py's compile."""
    import sys

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from e2e_workers import run_workers

    def write(body: str) -> Path:
        script = tmp_path / "worker.py"
        script.write_text(
            "import os, sys, time, torch\n"
            f"sys.path.insert(0, {str(ROOT / 'benchmarks')!r})\n"
            "from e2e_workers import wait_then_lock, write_result\n"
            "from pathlib import Path\n"
            "argv = sys.argv\n"
            "index, workdir = int(argv[argv.index('--worker') + 1]), Path(argv[argv.index('--worker-dir') + 1])\n"
            + body)
        return script

    return run_workers, write


def test_a_compile_worker_that_dies_is_a_failed_row_and_does_not_hold_up_the_others(tmp_path, stand_in_worker):
    run_workers, write = stand_in_worker
    # index 0 dies before compiling, index 1 waits for it, then reports a row
    script = write("if index == 0:\n"
                   "    raise SystemExit(3)\n"
                   "lock = wait_then_lock(workdir, index, 2, None)\n"
                   "write_result(workdir, index, {'method': 'fastv', 'ratio': 0.8, 'total_ms': 1.0}, torch.ones(2))\n")
    got = list(run_workers(script, [], ["unpruned", "fastv@0.8"], tmp_path / "work", 2, None))
    assert sorted((m, r is None) for m, r, _ in got) == [("fastv@0.8", False), ("unpruned", True)]
    (actions,) = [a for m, _, a in got if m == "fastv@0.8"]
    assert torch.equal(actions, torch.ones(2))


def _alone_while(doing: str, seconds: float, indent: str) -> str:
    """Stand-in worker lines that mark ``doing`` for ``seconds`` and append to ``saw_<index>`` the other workers
    found doing it meanwhile (all ``saw_*`` empty: one worker at a time)."""
    return "".join(indent + line + "\n" for line in (
        f"(workdir / f'{doing}_{{index}}').touch()",
        f"others = [p.name for p in workdir.glob('{doing}_*') if p.name != f'{doing}_{{index}}']",
        "with open(workdir / f'saw_{index}', 'a') as saw:",
        "    saw.write(','.join(others))",
        f"time.sleep({seconds})",
        f"(workdir / f'{doing}_{{index}}').unlink()"))


def test_a_waves_workers_build_their_models_one_at_a_time(tmp_path, stand_in_worker):
    # lerobot builds pi0.5 in float32 first (15.7 GiB a process): a wave of 5 building at once ran out of an H100
    run_workers, write = stand_in_worker
    script = write("from e2e_workers import build_lock\n"
                   "with build_lock(workdir):\n"
                   + _alone_while("building", 0.5, "    ")
                   + "write_result(workdir, index, {'method': 'm', 'ratio': '-', 'total_ms': 1.0}, torch.ones(1))\n")
    methods = ["unpruned", "fastv@0.8", "geoscaffold@0.8"]
    got = list(run_workers(script, [], methods, tmp_path / "work", 3, None))
    assert sorted(m for m, row, _ in got if row is not None) == sorted(methods)
    wave = tmp_path / "work" / "wave_0"
    # no worker found another one building while it built
    assert [(wave / f"saw_{i}").read_text() for i in range(3)] == ["", "", ""]


def test_a_waves_workers_time_their_autotuning_candidates_one_at_a_time(tmp_path, stand_in_worker):
    # "max-autotune" picks kernels by timing candidates on the card; side by side, one row's timings ran while the
    # others' kernels did (session 65: the same GEMM's best candidate read up to 2.9x apart within one wave)
    run_workers, write = stand_in_worker
    script = write("from e2e_workers import exclusive_benchmarks\n"
                   "from torch._inductor.runtime.benchmarking import benchmarker\n"
                   "def candidate():\n"
                   + _alone_while("timing", 0.2, "    ")
                   + "with exclusive_benchmarks(workdir) as counts:\n"
                   "    (workdir / f'ready_{index}').touch()\n"
                   "    while len(list(workdir.glob('ready_*'))) < 3:  # all three time at once without the lock\n"
                   "        time.sleep(0.01)\n"
                   "    for _ in range(2):  # inductor's own entry point, as its autotuning calls it\n"
                   "        benchmarker.benchmark(candidate, device='cpu', warmup=0, rep=0)\n"
                   "write_result(workdir, index, {'method': 'm', 'ratio': '-', 'total_ms': 1.0, **counts},\n"
                   "             torch.ones(1))\n")
    methods = ["unpruned", "fastv@0.8", "geoscaffold@0.8"]
    got = list(run_workers(script, [], methods, tmp_path / "work", 3, None))
    rows = {m: row for m, row, _ in got}
    assert sorted(rows) == sorted(methods) and all(row is not None for row in rows.values())
    wave = tmp_path / "work" / "wave_0"
    # no candidate ran while another worker's did
    assert [(wave / f"saw_{i}").read_text() for i in range(3)] == ["", "", ""]
    for row in rows.values():
        assert row["autotune_benchmarks"] == 2
        assert row["autotune_benchmark_s"] >= 2 * 2 * 0.2 - 0.05  # (warmup and rep: two candidate calls each)
    # three workers asking at once: someone waited for another one's timings
    assert max(row["autotune_wait_s"] for row in rows.values()) >= 0.3


def test_exclusive_benchmarks_gives_the_benchmarker_back_as_it_was(tmp_path):
    import sys

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from e2e_workers import exclusive_benchmarks
    from torch._inductor.runtime.benchmarking import benchmarker

    before = {name: getattr(benchmarker, name) for name in ("benchmark_gpu", "benchmark_cpu")}
    with exclusive_benchmarks(tmp_path) as counts:
        assert benchmarker.benchmark_cpu is not before["benchmark_cpu"]
        assert benchmarker.benchmark(lambda: None, device="cpu", warmup=0, rep=0) >= 0
    assert counts["autotune_benchmarks"] == 1
    assert "benchmark_cpu" not in benchmarker.__dict__ and "benchmark_gpu" not in benchmarker.__dict__
    assert {name: getattr(benchmarker, name) for name in before} == before


def test_compile_workers_do_not_outlive_a_parent_that_stops(tmp_path, stand_in_worker):
    import os
    import time

    run_workers, write = stand_in_worker
    # index 0 reports at once; index 1 would compile for ten minutes (a parent cut short by its time limit)
    script = write("(workdir / f'pid_{index}').write_text(str(os.getpid()))\n"
                   "if index == 1:\n"
                   "    time.sleep(600)\n"
                   "write_result(workdir, index, {'method': 'unpruned', 'ratio': '-', 'total_ms': 1.0}, torch.ones(1))\n")
    results = run_workers(script, [], ["unpruned", "fastv@0.8"], tmp_path / "work", 2, None)
    method, row, _ = next(results)
    assert method == "unpruned" and row["total_ms"] == 1.0
    pid_file = tmp_path / "work" / "wave_0" / "pid_1"
    for _ in range(100):
        if pid_file.exists():
            break
        time.sleep(0.1)
    sleeper = int(pid_file.read_text())
    results.close()  # what a SIGTERM's SystemExit or an error in the parent does to the generator
    try:
        os.kill(sleeper, 0)
    except ProcessLookupError:
        return
    raise AssertionError(f"worker {sleeper} outlived the parent")


def test_a_compile_worker_still_running_at_the_deadline_is_reported_unfinished_with_its_seconds(tmp_path,
                                                                                                stand_in_worker):
    import os
    import time

    run_workers, write = stand_in_worker
    # index 0 reports at once; index 1 begins its compile and would take ten minutes; a second wave never starts
    script = write("(workdir / f'pid_{index}').write_text(str(os.getpid()))\n"
                   "if index == 1:\n"
                   "    from e2e_workers import mark_compiling\n"
                   "    mark_compiling(workdir, index)\n"
                   "    time.sleep(600)\n"
                   "write_result(workdir, index, {'method': 'unpruned', 'ratio': '-', 'total_ms': 1.0}, torch.ones(1))\n")
    deadline = time.time() + 15.0
    got = list(run_workers(script, [], ["unpruned", "fastv@0.8", "geoscaffold@0.8"], tmp_path / "work", 2,
                           deadline))
    assert [m for m, _, _ in got] == ["unpruned", "fastv@0.8"]  # (geoscaffold's wave would start after the deadline)
    unfinished = got[1][1]
    assert unfinished["compiled"] is False and unfinished["side_by_side"] == 2
    # seconds since it began compiling (its marker), not since its process started: killed within a poll of the
    # deadline
    began = (tmp_path / "work" / "wave_0" / "compiling_1").stat().st_mtime
    assert -0.1 <= unfinished["unfinished_after_s"] - (deadline - began) <= 1.5
    sleeper = int((tmp_path / "work" / "wave_0" / "pid_1").read_text())
    try:
        os.kill(sleeper, 0)
    except ProcessLookupError:
        return
    raise AssertionError(f"worker {sleeper} outlived the deadline")


def test_an_unfinished_compile_row_keeps_the_groups_rows_and_records_its_lower_bound(monkeypatch):
    bench = _bench_e2e()

    def fake_measure(policy, inputs, shape, batch, engine, methods, device, args, new_inputs=None):
        yield "geoscaffold@0.8", {"unfinished_after_s": 560.0, "compiled": False, "side_by_side": 2}, None

    monkeypatch.setattr(bench, "_measure", fake_measure)
    group = ("slots3_text200", 1, "compile:reduce-overhead")
    rows = [{"shape": group[0], "batch": 1, "engine": group[2], "method": "unpruned", "ratio": "-",
             "total_ms": 36.0, "compile_s": 400.0}]
    reference = {"compile:reduce-overhead|slots3_text200|1|unpruned|-": bench._encode_actions(torch.zeros(1, 2))}
    checks, saved = {}, []
    args = type("Args", (), {"run": "2026-12-24T16:00:00Z host pid 1"})()
    bench._run_group(None, {}, *group, ["unpruned", "geoscaffold@0.8"], rows, reference, checks,
                     lambda: saved.append([dict(r) for r in rows]), torch.device("cpu"), args)
    # the kept unpruned row is in every save, and no FAILED row (the next --resume compiles the row again)
    assert saved and all([r["method"] for r in s] == ["unpruned"] for s in saved)
    assert checks == {"compile:reduce-overhead|slots3_text200|1|geoscaffold|0.8": {
        "unfinished_after_s": 560.0, "compiled": False, "side_by_side": 2, "run": args.run}}
    # e2e_table: the row's compile-time target from that lower bound, never met (the row is not measured)
    data = {**DATA, "columns": bench.COLUMNS, "rows": [[r.get(c) for c in bench.COLUMNS] for r in rows]}
    (target,) = [t for t in check_targets(rows_of(data), checks=checks) if t.name == "compiles"]
    assert (target.row, target.value, target.met) == ("geoscaffold@0.8", 1.4, False)
    assert target.needed.startswith("<= 1.5 (still compiling at the call's deadline: at least this)")


def test_compile_rows_under_a_deadline_run_in_workers_even_one_at_a_time():
    # (one row per device call, as lerobot's "max-autotune" needs: killed at the deadline, it still leaves its seconds)
    bench = _bench_e2e()

    def args(**kw):
        return argparse.Namespace(**{"parallel_compiles": 1, "compile_cache": None, "deadline": None, **kw})

    assert not bench._in_workers(args())
    assert bench._in_workers(args(deadline=1e10))
    assert bench._in_workers(args(parallel_compiles=2))
    assert bench._in_workers(args(compile_cache="cache"))


def test_a_compile_mode_whose_unpruned_row_was_killed_still_lists_its_compile_targets_unmet():
    # lerobot's "max-autotune" outlasted a device call on the H100 (session 58): both rows killed, no row at all
    # (a mode ROWS lacks, so that every row of it is one this test adds)
    mode = "compile:max-autotune-no-cudagraphs"
    checks = {f"{mode}|slots3_text200|1|unpruned|-": {"unfinished_after_s": 525.3, "compiled": False},
              f"{mode}|slots3_text200|1|geoscaffold|0.8": {"unfinished_after_s": 525.6, "compiled": True},
              f"{mode}|cams2_text48|1|fastv|0.8": {"unfinished_after_s": 10.0, "compiled": False}}
    rows = rows_of(DATA)
    targets = [t for t in check_targets(rows, checks=checks) if t.engine == mode]
    assert [(t.name, t.shape, t.row, t.value, t.met) for t in targets] == [
        ("compiles", "slots3_text200", "geoscaffold@0.8", "unpruned > 525.3 s, this compiled, not timed > 525.6 s",
         False)]  # (no unpruned record for cams2_text48: nothing to bound the FastV row against)
    assert targets[0].needed == "<= 1.5 (unpruned still compiling at the call's deadline: no ratio)"
    # and Table 4 shows both attempts, with their seconds as lower bounds (the 2-camera FastV record: not in this group)
    tables = {t["title"]: t["rows"] for t in table4(rows, checks)}
    (slots3,) = [r for title, r in tables.items() if "3 camera slots" in title]
    compile_s = TABLE4_COLUMNS.index("compile s")
    assert [(r[1], r[2], r[compile_s]) for r in slots3 if r[0] == mode] == [
        ("unpruned", "-", "> 525.3 (still compiling at the deadline)"),
        ("geoscaffold", 0.8, "> 525.6 (compiled, not timed at the deadline)")]
    # a pruned row timed beside a killed unpruned one: still no ratio, so not met
    timed = {**rows[0], "engine": mode, "method": "geoscaffold", "ratio": 0.8, "compile_s": 300.0}
    (target,) = [t for t in check_targets([*rows, timed], checks=checks) if t.engine == mode]
    assert (target.value, target.met) == ("unpruned > 525.3 s, this timed", False)


def test_compile_workers_with_compile_cache_each_get_their_own_cache_and_report_what_it_held(tmp_path,
                                                                                             stand_in_worker):
    import time

    run_workers, write = stand_in_worker
    # index 0 reports where its caches were; index 1 (its cache left by an earlier attempt) is killed at the deadline
    script = write("(workdir / f'env_{index}').write_text(os.environ['TORCHINDUCTOR_CACHE_DIR'] + ' ' + "
                   "os.environ['TRITON_CACHE_DIR'])\n"
                   "if index == 1:\n"
                   "    time.sleep(600)\n"
                   "write_result(workdir, index, {'method': 'unpruned', 'ratio': '-', 'total_ms': 1.0}, torch.ones(1))\n")
    dirs = {m: tmp_path / "cache" / m for m in ("unpruned", "fastv@0.8")}
    (dirs["fastv@0.8"] / "triton").mkdir(parents=True)
    (dirs["fastv@0.8"] / "triton" / "kernel.cubin").write_bytes(b"x")
    got = list(run_workers(script, [], ["unpruned", "fastv@0.8"], tmp_path / "work", 2, time.time() + 10.0, dirs))
    wave = tmp_path / "work" / "wave_0"
    for index, method in enumerate(dirs):
        assert (wave / f"env_{index}").read_text() == f"{dirs[method]} {dirs[method] / 'triton'}"
    assert [m for m, _, _ in got] == ["unpruned", "fastv@0.8"]
    assert got[1][1]["cache"] == {"dir": str(dirs["fastv@0.8"]), "files_before": 1}


def test_a_row_compiled_after_killed_attempts_carries_them_and_its_compile_target_is_not_met(monkeypatch):
    bench = _bench_e2e()
    attempts = iter([
        {"unfinished_after_s": 585.0, "compiled": False, "side_by_side": 2, "cache": {"dir": "d", "files_before": 0}},
        {"unfinished_after_s": 590.0, "compiled": False, "side_by_side": 2, "cache": {"dir": "d", "files_before": 7}},
        {"method": "geoscaffold", "ratio": 0.8, "total_ms": 30.0, "compile_s": 300.0,
         "compile_checks": {"new_observation": {"graphs": 0}, "cache": {"dir": "d", "files_before": 40}}},
    ])

    def fake_measure(policy, inputs, shape, batch, engine, methods, device, args, new_inputs=None):
        row = next(attempts)
        yield "geoscaffold@0.8", row, None if "unfinished_after_s" in row else torch.ones(1, 2)

    monkeypatch.setattr(bench, "_measure", fake_measure)
    group = ("slots3_text200", 1, "compile:max-autotune")
    key = "compile:max-autotune|slots3_text200|1|geoscaffold|0.8"
    rows = [{"shape": group[0], "batch": 1, "engine": group[2], "method": "unpruned", "ratio": "-",
             "total_ms": 36.0, "compile_s": 400.0}]
    reference = {"compile:max-autotune|slots3_text200|1|unpruned|-": bench._encode_actions(torch.zeros(1, 2))}
    checks = {"compile:max-autotune|slots3_text200|1|unpruned|-": {"cache": {"dir": "u", "files_before": 0},
                                                                    "run": "run"}}
    args = type("Args", (), {"run": "run"})()
    for _ in range(3):  # three --resume calls: killed, killed (warm), compiled (warm)
        bench._run_group(None, {}, *group, ["unpruned", "geoscaffold@0.8"], rows, reference, checks,
                         lambda: None, torch.device("cpu"), args)
    record = checks[key]
    assert record["cache"]["files_before"] == 40
    assert [a["unfinished_after_s"] for a in record["earlier_attempts"]] == [585.0, 590.0]
    assert all("earlier_attempts" not in a for a in record["earlier_attempts"])
    # e2e_table: 300 / 400 s would pass, but the row compiled warm: not a cold ratio, so not met, and it says why
    data = {**DATA, "columns": bench.COLUMNS, "rows": [[r.get(c) for c in bench.COLUMNS] for r in rows]}
    (target,) = [t for t in check_targets(rows_of(data), checks=checks) if t.name == "compiles"]
    assert (target.value, target.met) == (0.75, False)
    assert target.needed == ("<= 1.5 (of cold compiles, but geoscaffold compiled warm, cold attempt killed after 585.0 s)")
    # and the Table 4 cell says the compile time is a warm one, with the cold attempt's lower bound
    cells = {row[1]: row[TABLE4_COLUMNS.index("compile s")] for row in table4(rows_of(data), checks)[0]["rows"]}
    assert cells == {"unpruned": 400.0, "geoscaffold": "300.0 warm (cold > 585.0)"}
    # both cold: the same ratio is met
    record["cache"]["files_before"] = 0
    (target,) = [t for t in check_targets(rows_of(data), checks=checks) if t.name == "compiles"]
    assert (target.needed, target.met) == ("<= 1.5", True)
    # the notes of one target share its parentheses
    checks["compile:max-autotune|slots3_text200|1|unpruned|-"].update(run="another", cache={"files_before": 3})
    (target,) = [t for t in check_targets(rows_of(data), checks=checks) if t.name == "compiles"]
    assert target.needed == "<= 1.5 (in another process than the unpruned row; of cold compiles, but unpruned compiled warm)"


def test_compile_cache_rows_compile_in_their_own_process_and_cache(tmp_path, counted_bench):
    # --compile-cache: each row in a worker with its own persistent caches, so an attempt killed at a device
    # call's limit leaves its work for the next one (lerobot's "max-autotune" compiles longer than a call)
    bench, builds = counted_bench
    cache = tmp_path / "cache"
    args = ["--size", "tiny", "--device", "cpu", "--out", str(tmp_path), "--engines", "compile", "--compile-modes",
            "default", "--shapes", "slots3_text200", "--batches", "1", "--steps", "2", "--iters", "1", "--resume",
            "--compile-cache", str(cache), "--methods", "unpruned"]
    assert bench.main(args) == 0
    assert builds == []  # (the row compiled in a worker, not in this process)
    key = "compile:default|slots3_text200|1|unpruned|-"
    row_dir = bench.row_cache_dir(cache, "default", "slots3_text200", 1, "unpruned")
    first = json.loads((tmp_path / "e2e_cpu.json").read_text())["compile_checks"][key]
    assert first["cache"] == {"dir": str(row_dir), "files_before": 0}
    assert any(p.is_file() for p in row_dir.rglob("*"))  # inductor wrote into the row's own dir
    assert bench.main(args + ["--redo", "unpruned"]) == 0
    again = json.loads((tmp_path / "e2e_cpu.json").read_text())["compile_checks"][key]
    assert again["cache"]["files_before"] > 0 and again["new_observation"]["graphs"] == 0


def test_compile_rows_without_stored_unpruned_actions_run_the_pruned_rows_first(tmp_path, monkeypatch):
    # a file of session 28 kept the unpruned compile row's timing but not its actions: the pruned rows (which
    # nothing can stand in for) are measured first, the unpruned one again last, and max_diff of the earlier
    # rows is filled in once it is there
    bench = _bench_e2e()
    order = []

    def fake_measure(policy, inputs, shape, batch, engine, methods, device, args, new_inputs=None):
        for method in methods:
            order.append(method)
            name, _, _ = bench._parse_method(method)
            yield method, {"method": name, "ratio": "-" if name == "unpruned" else 0.8,
                           "total_ms": 40.0 if name == "unpruned" else 32.0, "compile_s": 100.0,
                           "compile_checks": {"new_observation": {"graphs": 0}}}, torch.full(
                (1, 2), 1.0 if name == "unpruned" else 1.5)

    monkeypatch.setattr(bench, "_measure", fake_measure)
    group = ("slots3_text200", 1, "compile:reduce-overhead")
    rows = [{"shape": group[0], "batch": 1, "engine": group[2], "method": "unpruned", "ratio": "-",
             "total_ms": 36.0, "compile_s": 436.0}]
    reference, checks, saved = {}, {}, []
    bench._run_group(None, {}, *group, ["unpruned", "geoscaffold@0.8"], rows, reference, checks,
                     lambda: saved.append([dict(r) for r in rows]), torch.device("cpu"), None)
    assert order == ["geoscaffold@0.8", "unpruned"]
    # after the first save the pruned row is against the old unpruned timing, with no max_diff yet
    (first_pruned,) = [r for r in saved[0] if r["method"] == "geoscaffold"]
    assert first_pruned["total_speedup"] == round(36.0 / 32.0, 3) and "max_diff" not in first_pruned
    final = {r["method"]: r for r in rows}
    assert final["geoscaffold"]["max_diff"] == 0.5 and final["geoscaffold"]["total_speedup"] == 1.25
    assert set(reference) == {"compile:reduce-overhead|slots3_text200|1|unpruned|-",
                              "compile:reduce-overhead|slots3_text200|1|geoscaffold|0.8"}
    assert set(checks) == set(reference)
    # with every row and its actions there, nothing is measured again
    order.clear()
    bench._run_group(None, {}, *group, ["unpruned", "geoscaffold@0.8"], rows, reference, checks,
                     lambda: None, torch.device("cpu"), None)
    assert order == [] and {r["method"] for r in rows} == {"unpruned", "geoscaffold"}


def _record_measurements(bench, monkeypatch) -> list[tuple[str, str]]:
    """Replace bench_e2e's row measurement by a stand-in (unpruned 40 ms, pruned 32 ms); returns the list of
    (engine, method) it appends each measured row to."""
    measured = []

    def fake_measure(policy, inputs, shape, batch, engine, methods, device, args, new_inputs=None):
        for method in methods:
            measured.append((engine, method))
            name, ratio, _ = bench._parse_method(method)
            yield method, {"method": name, "ratio": ratio or "-", "total_ms": 40.0 if ratio is None else 32.0,
                           "compile_s": 100.0}, torch.zeros(1)

    monkeypatch.setattr(bench, "_measure", fake_measure)
    return measured


def test_a_compile_only_run_keeps_the_other_engines_rows_their_precision_and_the_notes(tmp_path, monkeypatch,
                                                                                      counted_bench):
    # session 29's first compile call dropped every eager and graph row of the file: their recorded precision
    # differed from the one the (compile-only) run would have measured them at
    bench, _ = counted_bench
    measured = _record_measurements(bench, monkeypatch)
    eager_row = {"shape": "slots3_text200", "batch": 1, "engine": "eager", "method": "unpruned", "ratio": "-",
                 "total_ms": 300.0}
    path = tmp_path / "e2e_cpu.json"
    path.write_text(json.dumps({"command": "earlier", "notes": ["merged by hand"], "columns": bench.COLUMNS,
                                "float32_matmul_precision": {"eager": "highest", "graph": "highest",
                                                             "compile": "n/a (cpu)"},
                                "rows": [[eager_row.get(c) for c in bench.COLUMNS]]}))
    assert bench.main(["--size", "tiny", "--device", "cpu", "--out", str(tmp_path), "--engines", "compile",
                       "--compile-modes", "default", "--shapes", "slots3_text200", "--batches", "1",
                       "--methods", "unpruned", "--resume"]) == 0
    data = json.loads(path.read_text())
    assert measured == [("compile:default", "unpruned")]
    assert {r["engine"] for r in rows_of(data)} == {"eager", "compile:default"}
    assert data["float32_matmul_precision"]["eager"] == "highest" and data["notes"] == ["merged by hand"]


def test_graph_rows_from_before_prefix_in_place_are_measured_again_and_redo_reruns_named_rows(tmp_path, monkeypatch,
                                                                                              counted_bench):
    # session 42: unpruned graphs stopped paying lerobot's per-step cache copy, so a graph engine's rows recorded
    # before (no "unpruned_prefix_cache" in the file) are stale; --redo reruns named rows of a measured engine
    bench, _ = counted_bench
    measured = _record_measurements(bench, monkeypatch)

    def row(engine, method, ratio, total_ms):
        values = {"shape": "slots3_text200", "batch": 1, "engine": engine, "method": method, "ratio": ratio,
                  "total_ms": total_ms}
        return [values.get(c) for c in bench.COLUMNS]

    path = tmp_path / "e2e_cpu.json"
    path.write_text(json.dumps({"command": "earlier", "columns": bench.COLUMNS,
                                "float32_matmul_precision": dict.fromkeys(bench.PRECISION_BEFORE_IT_WAS_RECORDED
                                                                          | {"graph+blocks": 0}, "n/a (cpu)"),
                                "rows": [row("eager", "unpruned", "-", 300.0), row("graph", "unpruned", "-", 57.0),
                                         row("graph", "fastv", 0.8, 49.0),
                                         row("compile:default", "unpruned", "-", 36.0),
                                         row("compile:default", "geoscaffold", 0.8, 31.0)],
                                # the compile unpruned row's actions are stored (else it would be measured again)
                                "reference_actions": {"compile:default|slots3_text200|1|unpruned|-":
                                                      bench._encode_actions(torch.zeros(1))}}))
    common = ["--size", "tiny", "--device", "cpu", "--out", str(tmp_path), "--shapes", "slots3_text200",
              "--batches", "1", "--resume"]
    assert bench.main(common + ["--engines", "graph", "--methods", "unpruned,fastv@0.8"]) == 0
    data = json.loads(path.read_text())
    assert measured == [("graph", "unpruned"), ("graph", "fastv@0.8")]
    assert data["unpruned_prefix_cache"]["graph"] == "in place"
    assert data["unpruned_prefix_cache"]["eager"] == "lerobot's copy"
    assert {(r["engine"], r["total_ms"]) for r in rows_of(data) if r["method"] == "unpruned"} == {
        ("eager", 300.0), ("graph", 40.0), ("compile:default", 36.0)}
    measured.clear()
    assert bench.main(common + ["--engines", "graph", "--methods", "unpruned,fastv@0.8"]) == 0
    assert measured == []  # recorded in place now: nothing stale
    # a compile row named in --redo is compiled again alone; its group's other rows stay
    assert bench.main(common + ["--engines", "compile", "--compile-modes", "default", "--methods",
                                "unpruned,geoscaffold@0.8", "--redo", "geoscaffold@0.8"]) == 0
    assert measured == [("compile:default", "geoscaffold@0.8")]
    compile_rows = {r["method"]: r["total_ms"] for r in rows_of(json.loads(path.read_text()))
                    if r["engine"] == "compile:default"}
    assert compile_rows == {"unpruned": 36.0, "geoscaffold": 32.0}


def test_compile_checks_give_the_recompile_and_graph_break_targets():
    key = "compile:reduce-overhead|slots3_text200|1|{}"
    checks = {key.format("unpruned|-"): {"first_call": {"graph_breaks": 1}, "new_observation": {"graphs": 0}},
              key.format("geoscaffold|0.8"): {"first_call": {"graph_breaks": 3}, "new_observation": {"graphs": 2}}}
    got = {(t.name, t.row): (t.value, t.met) for t in check_targets(rows_of(DATA), checks=checks)
           if t.name in ("recompiles", "graph_breaks_added")}
    assert got == {("recompiles", "unpruned"): (0.0, True), ("recompiles", "geoscaffold@0.8"): (2.0, False),
                   ("graph_breaks_added", "geoscaffold@0.8"): (2.0, False)}
    # a compile-time ratio of rows compiled beside different numbers of others says so
    (compiles,) = [t for t in check_targets(rows_of(DATA), checks=checks) if t.name == "compiles"]
    assert compiles.needed == "<= 1.5"
    checks[key.format("unpruned|-")]["side_by_side"] = 3
    (compiles,) = [t for t in check_targets(rows_of(DATA), checks=checks) if t.name == "compiles"]
    assert compiles.needed == "<= 1.5 (compiled 1 side by side, the unpruned row 3)"
    assert compiles.value == 70.0 / 40.0 and not compiles.met
    # and a ratio across processes (another host, another day) says that too; one process's rows say nothing
    checks[key.format("unpruned|-")].update(side_by_side=1, run="2026-12-24T16:00:00Z host-a pid 1")
    checks[key.format("geoscaffold|0.8")]["run"] = "2026-12-20T07:08:00Z host-b pid 2"
    (compiles,) = [t for t in check_targets(rows_of(DATA), checks=checks) if t.name == "compiles"]
    assert compiles.needed == "<= 1.5 (in another process than the unpruned row)"
    checks[key.format("geoscaffold|0.8")]["run"] = checks[key.format("unpruned|-")]["run"]
    (compiles,) = [t for t in check_targets(rows_of(DATA), checks=checks) if t.name == "compiles"]
    assert compiles.needed == "<= 1.5"
    # with no unpruned record a pruned row's breaks count against none
    del checks[key.format("unpruned|-")]
    (breaks,) = [t for t in check_targets(rows_of(DATA), checks=checks) if t.name == "graph_breaks_added"]
    assert breaks.value == 3.0 and not breaks.met


def test_a_compile_rows_speedup_timed_in_another_process_than_its_unpruned_row_says_so():
    # session 62: a redone unpruned row read 4.6% slower than the wave the other rows were timed beside
    key = "compile:reduce-overhead|slots3_text200|1|{}"
    checks = {key.format("unpruned|-"): {"run": "2026-12-25T04:18:27Z vm pid 8932"},
              key.format("geoscaffold|0.8"): {"run": "2026-12-25T04:18:27Z vm pid 8932"}}

    def speedup():
        (target,) = [t for t in check_targets(rows_of(DATA), checks=checks)
                     if t.name == "speedup_r0.8" and t.engine == "compile:reduce-overhead"]
        return target

    assert (speedup().needed, speedup().value, speedup().met) == (">= 1.15", 1.3, True)
    checks[key.format("geoscaffold|0.8")]["run"] = "2026-12-25T01:58:00Z vm pid 611"
    assert speedup().needed == ">= 1.15 (timed in another process than the unpruned row)"
    assert speedup().met  # the note says what the ratio is; whether it is met stays the ratio's
    # a row with no process label (older than session 56) says nothing it cannot know
    del checks[key.format("geoscaffold|0.8")]["run"]
    assert speedup().needed == ">= 1.15"


def test_a_max_autotune_speedup_whose_rows_autotuned_beside_others_without_the_lock_says_so():
    # session 65: side by side, "max-autotune" rows picked their kernels by timings the other rows' kernels ran
    # through; since then a wave's workers take those timings one at a time (autotune_benchmarks in their checks)
    rows = [*ROWS, _row("compile:max-autotune", "geoscaffold", 0.8, total=27.0, speedup=1.222, compile_s=310.0)]
    key = "compile:max-autotune|slots3_text200|1|{}"
    checks = {key.format("unpruned|-"): {"side_by_side": 4, "autotune_benchmarks": 80},
              key.format("geoscaffold|0.8"): {"side_by_side": 4, "autotune_benchmarks": 75}}

    def speedup():
        (target,) = [t for t in check_targets(rows_of({**DATA, "rows": rows}), checks=checks)
                     if t.name == "speedup_r0.8" and t.engine == "compile:max-autotune"]
        return target

    assert speedup().needed == ">= 1.15" and speedup().met
    del checks[key.format("unpruned|-")]["autotune_benchmarks"]  # (an older row: autotuned without the lock)
    assert speedup().needed == ">= 1.15 (autotuned beside other rows' kernels)" and speedup().met
    checks[key.format("unpruned|-")]["run"] = "2026-12-25T09:43:54Z vm pid 713"  # and another process: one note
    checks[key.format("geoscaffold|0.8")]["run"] = "2026-12-25T11:12:09Z vm pid 713"
    assert speedup().needed == (">= 1.15 (timed in another process than the unpruned row; "
                                "autotuned beside other rows' kernels)")
    checks[key.format("unpruned|-")]["side_by_side"] = 1  # alone, no lock needed
    del checks[key.format("unpruned|-")]["run"]
    assert speedup().needed == ">= 1.15"
    # a mode that does not autotune GEMMs says nothing of it
    rows_ro = [*ROWS]
    checks_ro = {"compile:reduce-overhead|slots3_text200|1|unpruned|-": {"side_by_side": 4},
                 "compile:reduce-overhead|slots3_text200|1|geoscaffold|0.8": {"side_by_side": 4}}
    (reduce_overhead,) = [t for t in check_targets(rows_of({**DATA, "rows": rows_ro}), checks=checks_ro)
                          if t.name == "speedup_r0.8" and t.engine == "compile:reduce-overhead"]
    assert "autotuned" not in reduce_overhead.needed


def test_the_drop_padding_speedup_is_checked_only_where_a_camera_slot_is_masked():
    rows = [["cams2_text48", *r[1:]] for r in ROWS]  # the same rows in the shape without a masked slot
    names = {(t.name, t.engine) for t in check_targets(rows_of({**DATA, "rows": rows}))}
    assert ("speedup_r0.8", "eager") in names and ("speedup_r0.8_drop", "eager") not in names


def test_graph_vs_compile_says_when_the_two_ran_at_different_matmul_precisions():
    precision = {"eager": "highest", "graph": "highest", "compile": "high"}
    (target,) = [t for t in check_targets(rows_of(DATA), precision)
                 if t.name == "graph_vs_compile" and t.engine == "graph"]
    assert "graph at float32 matmul precision highest, compile at high" in target.needed
    same = [t for t in check_targets(rows_of(DATA), dict(precision, graph="high", **{"graph+blocks": "high"}))
            if t.name == "graph_vs_compile"]
    assert [t.needed for t in same] == ["<= 1.0", "<= 1.0"]


def test_the_rendered_tables_state_the_precision_and_the_target_table_carries_the_notes():
    from geoscaffold_kernels.markdown import render_table

    data = {**DATA, "float32_matmul_precision": {"eager": "high", "graph": "high", "compile": "high"},
            "notes": ["merged by hand from two calls"], "reference_actions": {"x": {"shape": [1]}}}
    table, targets = (render_table(t) for t in e2e_tables(data))
    assert "float32 matmul precision: eager high, graph high, compile high" in table
    assert "merged by hand" not in table and "- merged by hand from two calls" in targets
    assert "reference_actions" not in e2e_tables(data)[0]


def test_a_single_note_string_is_one_bullet():
    from geoscaffold_kernels.markdown import render_table

    text = render_table({"title": "t", "columns": ["a"], "rows": [[1]], "notes": "one note"})
    assert "- one note" in text and "- o\n" not in text


def test_both_files_name_the_same_graph_engines():
    """e2e_table.py keeps its own copy of bench_e2e.py's layout (rendering needs no torch): the two must agree."""
    from benchmarks import e2e_table

    bench = _bench_e2e()
    assert e2e_table.GRAPH_ENGINES == bench.GRAPH_ENGINES
    assert set(bench.PREFIX_CACHE) == {"eager", "compile", *bench.GRAPH_ENGINES}


def test_graph_engine_names_map_to_capture_options():
    """Each flag in an engine's name turns on its capture_sample_actions option, and only that one."""
    options = _bench_e2e().graph_options
    assert options("graph") == {"compile_blocks": False, "encode_images_together": False,
                                "precompute_time_conditioning": False, "merge_projections": False,
                                "fuse_attention": False, "suffix_in_place": False, "split_stages": False,
                                "concat_prefix_in_one_kernel": False, "compile_layers": False}
    assert options("graph+blocks+images+time+merged") == {
        "compile_blocks": True, "encode_images_together": True, "precompute_time_conditioning": True,
        "merge_projections": True, "fuse_attention": False, "suffix_in_place": False, "split_stages": False,
        "concat_prefix_in_one_kernel": False, "compile_layers": False}
    split = options("graph+blocks+images+time+merged_all+split")
    assert split["split_stages"] is True and split["merge_projections"] == "all" and not split["suffix_in_place"]
    assert not split["concat_prefix_in_one_kernel"]
    both = options("graph+blocks+images+time+merged_all+cat+split")
    assert both["concat_prefix_in_one_kernel"] is True and both["split_stages"] is True
    assert not options("graph+blocks+images+time+merged_all+cat")["split_stages"]
    layers = options("graph+blocks+images+time+merged_all+layers")
    assert layers["compile_layers"] is True and layers["compile_blocks"] is True and layers["merge_projections"] == "all"
    assert not any(options(engine)["compile_layers"] for engine in _bench_e2e().GRAPH_ENGINES if "+layers" not in engine)
    assert options("graph+blocks+images+time+merged+attn")["fuse_attention"] is True
    assert options("graph+blocks+images+time+merged_all")["merge_projections"] == "all"
    assert options("graph+blocks+images+time+merged_all+kv")["suffix_in_place"] is True
    assert options("graph+blocks+images+time+merged+autotune")["compile_blocks"] == "max-autotune-no-cudagraphs"
