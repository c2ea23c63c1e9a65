"""Where a number came from: the card, the library versions, the date and the command, written once.

Every JSON this repository writes (``geoscaffold demo``, ``benchmarks/bench_*.py``,
``benchmarks/tune_kernel.py``) records these fields, so no measurement appears without its machine and software.
"""

from __future__ import annotations

import datetime
import os
import platform
import shlex
import sys
from collections.abc import Sequence

import torch


def card_name(device: str | torch.device | None = None) -> str:
    """The GPU's name for a CUDA device (default: the current one when CUDA is available), else the CPU's."""
    dev = torch.device(device) if device is not None else None
    if (dev is None and torch.cuda.is_available()) or (dev is not None and dev.type == "cuda"):
        return torch.cuda.get_device_name(dev)
    return f"CPU ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"


def versions() -> dict[str, str | None]:
    """Versions of python, torch, CUDA, triton, lerobot and transformers (None where not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    found: dict[str, str | None] = {
        "python": platform.python_version(), "torch": torch.__version__, "cuda": torch.version.cuda,
    }
    for name in ("triton", "lerobot", "transformers"):
        try:
            found[name] = version(name)
        except PackageNotFoundError:
            found[name] = None
    return found


def provenance(device: str | torch.device | None = None, *, command: Sequence[str] | None = None) -> dict:
    """``card``, every entry of ``versions()``, ``date`` (UTC, seconds) and ``command`` (default: this
    process's command line): the header fields of a results file (``benchmarks/report.py`` prints them with
    each table)."""
    argv = list(command) if command is not None else [os.path.basename(sys.executable), *sys.argv]
    return {
        "card": card_name(device),
        **versions(),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": shlex.join(argv),
    }
