"""Launch configurations of the fused kernel: frozen records, per-architecture defaults from a data file.

``launch_configs.json`` (next to this module) holds the defaults. ``benchmarks/tune_kernel.py`` sweeps
configurations and ``benchmarks/bench_kernel.py --config FILE`` runs one explicitly; both pass them with
``use_config``, and the results files record the configuration that ran. No environment variable changes them.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import functools
import json
from collections.abc import Iterator
from importlib import resources
from pathlib import Path

import torch


@dataclasses.dataclass(frozen=True)
class LaunchConfig:
    """How the kernel is launched; any value here gives the same indices, only the speed changes.

    num_warps: warps per program.
    tile_elements: elements per [BLOCK_Q, BLOCK_H, BLOCK_T] attention load and per phase-2 work tile, for
        grids of at most 256 tokens (enough bytes in flight per program without register spills).
    large_grid_tile_elements: the same for grids of more than 256 tokens.
    programs_per_sm: phase-1 programs aimed at per SM when each view's queries are split into chunks.
    unroll_heads: sum the heads of phase 1 as unrolled 2-D loads (True) or as one 3-D tile reduced over
        its head axis (False).
    """

    num_warps: int
    tile_elements: int
    large_grid_tile_elements: int
    programs_per_sm: int
    unroll_heads: bool

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.type == "bool" and not isinstance(value, bool):
                raise TypeError(f"LaunchConfig.{f.name} must be a bool, got {value!r}")
            if f.type == "int" and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ValueError(f"LaunchConfig.{f.name} must be a positive int, got {value!r}")
        for name in ("num_warps", "tile_elements", "large_grid_tile_elements"):
            value = getattr(self, name)
            if value & (value - 1):
                raise ValueError(f"LaunchConfig.{name} must be a power of two, got {value}")
        # a key of the launcher's plan cache, hashed at every launch: hash the fields once
        object.__setattr__(self, "_hash", hash(dataclasses.astuple(self)))

    def __hash__(self) -> int:
        return self._hash

    def tile_for(self, block_t: int) -> int:
        """Work-tile size for a grid padded to ``block_t`` tokens."""
        return self.tile_elements if block_t <= 256 else self.large_grid_tile_elements

    def as_dict(self) -> dict[str, int | bool]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> LaunchConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown launch config field(s) {sorted(unknown)}; expected {sorted(names)}")
        missing = names - set(data)
        if missing:
            raise ValueError(f"launch config lacks {sorted(missing)}")
        return cls(**data)


def load_config(path: str | Path) -> LaunchConfig:
    """A configuration from a JSON file holding its fields (as ``tune_kernel.py`` writes its winner)."""
    return LaunchConfig.from_dict(json.loads(Path(path).read_text()))


@functools.cache
def _table() -> dict:
    return json.loads(resources.files(__package__).joinpath("launch_configs.json").read_text())


def architecture(device: torch.device) -> str:
    """``sm_<major><minor>`` of a CUDA device; "default" elsewhere (the interpreter)."""
    if device.type != "cuda":
        return "default"
    major, minor = torch.cuda.get_device_capability(device)
    return f"sm_{major}{minor}"


@functools.cache
def config_for(arch: str) -> LaunchConfig:
    """The data file's configuration of ``arch``: its ``default`` updated with the architecture's entry."""
    table = _table()
    return LaunchConfig.from_dict({**table["default"], **table["architectures"].get(arch, {})})


_chosen: contextvars.ContextVar[LaunchConfig | None] = contextvars.ContextVar("launch_config", default=None)


@contextlib.contextmanager
def use_config(config: LaunchConfig) -> Iterator[LaunchConfig]:
    """Launch the kernel with ``config`` inside the block (this thread / task only); benchmarks and the tuner
    pass their configurations this way, through the public ``select``."""
    if not isinstance(config, LaunchConfig):
        raise TypeError(f"config must be a LaunchConfig, got {type(config).__name__}")
    token = _chosen.set(config)
    try:
        yield config
    finally:
        _chosen.reset(token)


_device_defaults: dict[torch.device, LaunchConfig] = {}


def current_config(device: torch.device) -> LaunchConfig:
    """The configuration a launch on ``device`` uses now: ``use_config``'s, else the device's default.

    Read at every launch: a context variable and one dict lookup.
    """
    chosen = _chosen.get()
    if chosen is not None:
        return chosen
    found = _device_defaults.get(device)
    if found is None:
        found = _device_defaults[device] = config_for(architecture(torch.device(device)))
    return found
