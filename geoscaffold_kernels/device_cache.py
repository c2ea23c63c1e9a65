"""Device copies of host-built tables, made once per (arguments, device).

Every derived table (layouts, order tables, ``m(n)``) is built on the CPU from plain arguments and never
changes; the paths need it on the tensors' device. Copies happen at the first call for a device, so warm
up once before CUDA-graph capture (a capture must not contain host-to-device copies).

Every such copy (and every persistent workspace, :func:`cached_on_device`) is made **outside any CUDA-graph
memory pool**. Inside a compiled ``mode="reduce-overhead"`` function, cudagraph trees run the first
(warm-up) call with every allocation of the calling thread routed into the graph's private pool; a table
first created there would live in memory the pool reuses on later replays (cudagraph trees refuse to go on:
"Detected N tensor(s) in the cudagraph pool not tracked as outputs"). Pools capture per thread (warm-up) or
per capturing stream (recording), so a table is made on a short-lived worker thread, on that thread's
default stream, and synchronized before use. During an actual capture no table may be created: the error
says to run once first. A workspace whose caller says what to use instead (``in_capture``: the kernel's
arrival counters) is then made inside the capture, uncached, and lives in the graph's own pool.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable, Hashable
from typing import Any, Protocol

import torch


class _Movable(Protocol):
    def to(self, device): ...


def device_copies[T: _Movable](build: Callable[..., T]) -> Callable[..., T]:
    """``build(*key)`` makes a host object with ``.to(device)`` (a tensor, a ``ViewLayout``); the result,
    called as ``f(*key, device)``, returns its copy on ``device``, cached. ``build`` itself is cached too."""
    host = functools.cache(build)
    copies: dict[tuple[Hashable, ...], T] = {}

    @functools.wraps(build)
    def on_device(*key_and_device):
        # on the launch path: one dict lookup with the arguments as given (building a torch.device from
        # them costs more than the rest of the lookup); normalized only on a miss
        found = copies.get(key_and_device)
        if found is None:
            *key, device = key_and_device
            normalized = (*key, torch.device(device))
            found = copies.get(normalized)
            if found is None:
                target = normalized[-1]
                found = copies[normalized] = outside_graph_pools(lambda: host(*key).to(target), target)
            copies[key_and_device] = found
        return found

    return on_device


_workspaces: dict[tuple[Hashable, ...], Any] = {}
_lock = threading.Lock()


def cached_on_device(key: tuple[Hashable, ...], make: Callable[[], Any], device: torch.device | str, *,
                     in_capture: Callable[[], Any] | None = None) -> Any:
    """``make()`` once per ``(key, device)`` (a persistent workspace made on ``device``), outside every
    CUDA-graph memory pool; later calls return the same object.

    ``in_capture``: what to return, uncached, when the workspace is first needed while the current stream
    captures a CUDA graph (it is then made inside the capture and lives in the graph's pool, as long as the
    graph). None: raise, as for a table (see the module docstring).
    """
    full_key = (*key, torch.device(device))
    value = _workspaces.get(full_key)
    if value is None:
        if in_capture is not None and stream_is_capturing(full_key[-1]):
            return in_capture()
        with _lock:
            value = _workspaces.get(full_key)
            if value is None:
                value = _workspaces[full_key] = outside_graph_pools(make, full_key[-1])
    return value


def stream_is_capturing(device: torch.device) -> bool:
    """Whether the current stream of ``device`` is capturing a CUDA graph (never on other devices)."""
    return device.type == "cuda" and torch.cuda.is_current_stream_capturing()


def outside_graph_pools(make: Callable[[], Any], device: torch.device) -> Any:
    """``make()``, on CUDA run on a worker thread so that no CUDA-graph pool of this thread or of a capturing
    stream receives its allocations (see the module docstring); raises while the current stream captures."""
    if device.type != "cuda":
        return make()
    if stream_is_capturing(device):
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
        except BaseException as error:  # noqa: BLE001 - re-raised on the caller's thread
            result["error"] = error

    worker = threading.Thread(target=build, name="geoscaffold-device-table", daemon=True)
    worker.start()
    worker.join()
    if "error" in result:
        raise result["error"]
    return result["value"]
