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
        # on the launch path: one dict lookup with the arguments as given (building a torch.device from
        # them costs more than the rest of the lookup); normalized only on a miss
        found = copies.get(key_and_device)
        if found is None:
            *key, device = key_and_device
            normalized = (*key, torch.device(device))
            found = copies.get(normalized)
            if found is None:
                found = copies[normalized] = host(*key).to(normalized[-1])
            copies[key_and_device] = found
        return found

    return on_device
