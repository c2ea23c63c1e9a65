"""Device copies of host-built tables, made once per (arguments, device).

Every derived table (layouts, order tables, ``m(n)``) is built on the CPU from plain arguments and never
changes; the paths need it on the tensors' device. Copies happen at the first call for a device, so warm
up once before CUDA-graph capture (a capture must not contain host-to-device copies).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Hashable
from typing import Protocol, TypeVar

import torch


class _Movable(Protocol):
    def to(self, device): ...


T = TypeVar("T", bound=_Movable)


def device_copies(build: Callable[..., T]) -> Callable[..., T]:
    """``build(*key)`` makes a host object with ``.to(device)`` (a tensor, a ``ViewLayout``); the result,
    called as ``f(*key, device)``, returns its copy on ``device``, cached. ``build`` itself is cached too."""
    host = functools.cache(build)
    copies: dict[tuple[Hashable, ...], T] = {}

    @functools.wraps(build)
    def on_device(*key_and_device):
        *key, device = key_and_device
        full_key = (*key, torch.device(device))
        found = copies.get(full_key)
        if found is None:
            found = copies[full_key] = host(*key).to(full_key[-1])
        return found

    return on_device
