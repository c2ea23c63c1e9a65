"""A compile group's cold compiles side by side: one process per row, each timed alone (``bench_e2e.py
--parallel-compiles N``).

A cold compile of full-size pi0.5 takes 7-8 minutes (H200: 436 s unpruned, 478 s GeoScaffold R = 0.8), nearly
all of it inductor's single-threaded Python passes over one graph (``compile_checks`` in the results file). One
after the other, the four rows of a compile group need four 600 s device calls, and their compile_s ratios then
compare processes on different hosts. Side by side on one 16-core host they fit one call:

- the parent (:func:`run_workers`) starts one ``bench_e2e.py --worker I`` process per row, at most N at once;
- each worker builds the model (one worker of a wave at a time: :func:`build_lock`), compiles its row (its first
  call: ``compile_s``), then waits in :func:`wait_then_lock` until every worker of its wave has compiled or exited
  (or the time left would not cover the timing), and times its row holding a file lock, so that no row is timed
  while another one compiles or is timed;
- inductor's autotuning timings (``"max-autotune"``'s GEMM templates, each kernel's configs) are taken one
  process of the wave at a time (:func:`exclusive_benchmarks`), so that no row picks its kernels by timings
  that another row's kernels on the same card distorted;
- each worker writes its row and actions with :func:`write_result`; the parent yields them as they come, so the
  results file is saved after every row, as in a sequential run.

Rows of one wave compile on a shared host alike, so their compile_s ratio is one inside a run; each compile_s is
longer than it would be alone (the row count of a wave goes into ``compile_checks`` as ``side_by_side``).

At the parent's deadline the workers still running are killed and each is reported as unfinished: the row is
``{"unfinished_after_s": S, "compiled": C, "side_by_side": N}``: S the seconds of its compiled first call so far
(from :func:`mark_compiling`, or from its start where it had not got there), or its whole compile where it had
compiled (C) and was waiting or timing. A compile cut short by the device call's
limit is then a lower bound on its compile time rather than nothing (session 56: a GeoScaffold row still
compiling when the unpruned one beside it had finished in 489 s left no trace in the file).
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

TIMING_RESERVE_S = 30.0  # what one worker's timing may take once compiled (warm calls, iters, a new observation)
POLL_S = 1.0


def _marker(workdir: Path, kind: str, index: int) -> Path:
    return workdir / f"{kind}_{index}"


def mark_compiling(workdir: Path, index: int) -> None:
    """Worker ``index`` begins its compiled first call (the parent's clock for an unfinished compile)."""
    _marker(workdir, "compiling", index).touch()


def _unfinished(workdir: Path, index: int, started: float, workers: int,
                cache: dict[str, Any] | None = None) -> dict[str, Any]:
    """What a worker killed at the deadline had done: seconds of compiling (until it compiled, if it had and was
    waiting or timing: then the compile time itself, untimed row), from its start where it never began.
    ``cache``: its own compile cache as it was when it started (``dir``, ``files_before``)."""
    begun, compiled = _marker(workdir, "compiling", index), _marker(workdir, "compiled", index)
    since = begun.stat().st_mtime if begun.exists() else started
    until = compiled.stat().st_mtime if compiled.exists() else time.time()
    return {"unfinished_after_s": round(until - since, 1), "compiled": compiled.exists(), "side_by_side": workers,
            **({"cache": cache} if cache is not None else {})}


@contextlib.contextmanager
def build_lock(workdir: Path) -> Iterator[None]:
    """Hold the wave's build lock: its workers build their models one at a time. lerobot initialises pi0.5's
    weights in float32 before casting them to bfloat16, 15.7 GiB a process at full size, and a wave of 5 building
    at once ran out of an H100's 79 GiB (session 61). One at a time, each building worker adds that peak to the
    bfloat16 models already built beside it (the builder returns the float32 blocks to the driver before it lets
    go: ``bench_e2e._worker``). A build is seconds against minutes of compiling."""
    with open(workdir / "build.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


@contextlib.contextmanager
def exclusive_benchmarks(workdir: Path) -> Iterator[dict[str, float]]:
    """Time inductor's autotuning candidates one worker of the wave at a time; yields this worker's counts
    (``autotune_benchmarks``, ``autotune_benchmark_s``: seconds timing, ``autotune_wait_s``: seconds waiting for
    the others), which go into its ``compile_checks``.

    lerobot's ``"max-autotune"`` picks each GEMM's kernel (and inductor each kernel's launch config) by timing the
    candidates on the card during the compile. Four rows compiling side by side timed them while the others ran
    their own: in session 65 the same GEMM shape's best candidate read up to 2.9x apart between the rows of one
    wave and they picked different kernels for it, and GeoScaffold R = 0.8 ran 9.7% slower than FastV R = 0.8 at
    B = 8 with the same GEMM shapes (both are identical but for a ~10 us selection). Holding the card alone while
timing takes the other rows' kernels out of those timings (not the host load of their compiles). Every timing inductor takes
    goes through ``benchmarker.benchmark_gpu`` / ``benchmark_cpu`` (``torch._inductor.runtime.benchmarking``),
    so those two are wrapped on the process's benchmarker instance, each call under the wave's
    ``benchmark.lock``; a timing lasts milliseconds, so the wave's compiles still overlap everywhere else. The
    wait is part of the row's compile_s (a user compiling alone does not wait): it is recorded to be read apart."""
    from torch._inductor.runtime.benchmarking import benchmarker

    counts = {"autotune_benchmarks": 0, "autotune_benchmark_s": 0.0, "autotune_wait_s": 0.0}
    lock_path = workdir / "benchmark.lock"

    def locked(timing: Any) -> Any:
        @functools.wraps(timing)
        def one_at_a_time(*args: Any, **kwargs: Any) -> Any:
            asked = time.perf_counter()
            with open(lock_path, "w") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)
                got = time.perf_counter()
                try:
                    return timing(*args, **kwargs)
                finally:
                    fcntl.flock(lock, fcntl.LOCK_UN)
                    counts["autotune_benchmarks"] += 1
                    counts["autotune_wait_s"] += got - asked
                    counts["autotune_benchmark_s"] += time.perf_counter() - got
        return one_at_a_time

    names = ("benchmark_gpu", "benchmark_cpu")
    shadowed = {name: benchmarker.__dict__[name] for name in names if name in benchmarker.__dict__}
    for name in names:
        setattr(benchmarker, name, locked(getattr(benchmarker, name)))
    try:
        yield counts
    finally:
        for name in names:
            if name in shadowed:
                setattr(benchmarker, name, shadowed[name])
            else:
                delattr(benchmarker, name)
        counts["autotune_wait_s"] = round(counts["autotune_wait_s"], 1)
        counts["autotune_benchmark_s"] = round(counts["autotune_benchmark_s"], 1)


def wait_then_lock(workdir: Path, index: int, workers: int, deadline: float | None) -> Any:
    """Worker ``index`` has compiled: wait for the wave, then take the timing lock. Returns the open lock file
    (the lock is held until it is closed or the process exits)."""
    _marker(workdir, "compiled", index).touch()
    while True:
        settled = sum(_marker(workdir, "compiled", i).exists() or _marker(workdir, "exited", i).exists()
                      for i in range(workers))
        if settled >= workers:
            break
        if deadline is not None and time.time() > deadline - TIMING_RESERVE_S * workers:
            break  # the rows still compiling would not be timed anyway; time this one while there is time
        time.sleep(POLL_S)
    lock = open(workdir / "timing.lock", "w")  # noqa: SIM115 - held past this function, closed at exit
    fcntl.flock(lock, fcntl.LOCK_EX)
    return lock


def write_result(workdir: Path, index: int, row: dict[str, Any] | None, actions: torch.Tensor | None) -> None:
    """Worker ``index``'s row (None where it failed) for the parent; marks the worker exited."""
    if row is not None:
        torch.save({"row": row, "actions": actions}, workdir / f"result_{index}.pt")
    _marker(workdir, "exited", index).touch()


def cache_env(cache_dir: Path) -> dict[str, str]:
    """The environment that gives one worker its own persistent inductor and Triton caches under ``cache_dir``
    (``bench_e2e.py --compile-cache``): read when the worker's first compile starts, so it is set at spawn."""
    return {"TORCHINDUCTOR_CACHE_DIR": str(cache_dir), "TRITON_CACHE_DIR": str(cache_dir / "triton")}


def cache_files(cache_dir: Path) -> int:
    """How many files a row's compile cache holds (0: a cold compile)."""
    return sum(1 for p in cache_dir.rglob("*") if p.is_file()) if cache_dir.is_dir() else 0


def run_workers(script: Path, base_argv: list[str], methods: list[str], workdir: Path, parallel: int,
                deadline: float | None, cache_dirs: dict[str, Path] | None = None
                ) -> Iterator[tuple[str, dict[str, Any] | None, torch.Tensor | None]]:
    """``(method, row, actions)`` per method as its worker finishes (``row=None`` where it failed), in waves of
    ``parallel`` workers. ``base_argv``: ``bench_e2e.py`` arguments naming the engine, shape and batch. At
    ``deadline`` (``time.time()``) the workers still running are killed and reported as unfinished (module
    docstring), and no further wave starts. ``cache_dirs``: method -> that worker's own persistent compile cache
    (:func:`cache_env`; None: the worker's caches are off, every compile cold)."""
    workdir.mkdir(parents=True, exist_ok=True)
    threads = str(max(1, (os.cpu_count() or 1) // max(1, min(parallel, len(methods)))))
    for start in range(0, len(methods), parallel):
        if deadline is not None and time.time() > deadline:
            return  # (a wave started now would be killed at once: its rows stay missing, not "unfinished")
        wave = methods[start:start + parallel]
        wave_dir = workdir / f"wave_{start // parallel}"
        wave_dir.mkdir()
        env = {**os.environ, "TORCHINDUCTOR_COMPILE_THREADS": threads}  # the host's cores shared by the wave
        procs, started, caches = {}, time.time(), {}
        for index, method in enumerate(wave):
            argv = [sys.executable, str(script), *base_argv, "--methods", method, "--worker", str(index),
                    "--worker-dir", str(wave_dir), "--workers", str(len(wave))]
            if deadline is not None:
                argv += ["--deadline", repr(deadline)]
            own = {}
            if cache_dirs:
                own = cache_env(cache_dirs[method])
                caches[index] = {"dir": str(cache_dirs[method]), "files_before": cache_files(cache_dirs[method])}
            procs[index] = subprocess.Popen(argv, env={**env, **own}, start_new_session=True)
        try:
            while procs:
                for index, proc in list(procs.items()):
                    if proc.poll() is None:
                        continue
                    del procs[index]
                    _marker(wave_dir, "exited", index).touch()  # (a worker killed before it could say so)
                    result = wave_dir / f"result_{index}.pt"
                    if proc.returncode == 0 and result.exists():
                        saved = torch.load(result, weights_only=False)
                        yield wave[index], saved["row"], saved["actions"]
                    else:
                        print(f"   worker {index} ({wave[index]}) exited with {proc.returncode}", flush=True)
                        yield wave[index], None, None
                if deadline is not None and time.time() > deadline:  # (the finished ones reported first)
                    for index in sorted(procs):
                        _kill(procs.pop(index))
                        row = _unfinished(wave_dir, index, started, len(wave), caches.get(index))
                        print(f"   worker {index} ({wave[index]}) still running at the deadline: killed {row}",
                              flush=True)
                        yield wave[index], row, None
                    return
                time.sleep(POLL_S)
        finally:  # the parent stopped (its time limit, an error): no worker outlives it
            for proc in procs.values():
                _kill(proc)


def _kill(proc: subprocess.Popen) -> None:
    try:  # the worker's whole session: its inductor compile pool too
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:  # it exited since the last poll
        pass
    proc.wait()
