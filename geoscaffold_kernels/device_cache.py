"""Tables derived once per device (layout tables, ``m(n)``, the kernel's arrival counters), kept for the process.

Every such table is created **outside any CUDA-graph memory pool**. Inside a compiled
``mode="reduce-overhead"`` function, cudagraph trees run the first (warm-up) call with every allocation of
the calling thread routed into the graph's private pool; a table first created there would live in memory
the pool reuses on later replays (cudagraph trees refuse to go on: "Detected N tensor(s) in the cudagraph
pool not tracked as outputs"). Pools capture per thread (warm-up) or per capturing stream (recording), so a
table is made on a short-lived worker thread, on that thread's default stream, and synchronized before
use. During an actual capture nothing new may be created at all: the error says to run once first.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Hashable
from typing import Any, TypeVar

import torch

T = TypeVar("T")

_tables: dict[tuple[Hashable, ...], Any] = {}
_lock = threading.Lock()


def cached_on_device(key: tuple[Hashable, ...], make: Callable[[], T], device: torch.device | str) -> T:
    """``make()`` once per ``(key, device)``; later calls return the same object.

    ``make`` builds the value on ``device`` (e.g. ``lambda: table_cpu.to(device)``). On CUDA it runs outside
    every CUDA-graph memory pool (see the module docstring); called for the first time while the current
    stream is capturing, this raises (warm up once before capture).
    """
    device = torch.device(device)
    full_key = (*key, device)
    value = _tables.get(full_key)
    if value is None:
        with _lock:
            value = _tables.get(full_key)
            if value is None:
                value = _tables[full_key] = _make_outside_graph_pools(make, device)
    return value


def _make_outside_graph_pools(make: Callable[[], T], device: torch.device) -> T:
    if device.type != "cuda":
        return make()
    if torch.cuda.is_current_stream_capturing():
        raise RuntimeError(
            "geoscaffold: a device table was first needed during CUDA-graph capture; run the same call once "
            "before capturing it (warm-up), so tables exist outside the graph's memory pool"
        )
    result: dict[str, Any] = {}

    def build() -> None:
        try:
            with torch.cuda.device(device):
                value = make()
                torch.cuda.current_stream(device).synchronize()  # ready before any other stream reads it
            result["value"] = value
        except BaseException as error:  # re-raised on the caller's thread
            result["error"] = error

    worker = threading.Thread(target=build, name="geoscaffold-device-table", daemon=True)
    worker.start()
    worker.join()
    if "error" in result:
        raise result["error"]
    return result["value"]


def clear() -> None:
    """Forget every cached table (tests)."""
    with _lock:
        _tables.clear()
