"""Shared helpers of the CLI subcommands: argument parsing, validation, tables, output files."""

from __future__ import annotations

import argparse
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any


class CLIError(argparse.ArgumentTypeError):
    """An error the user can fix; printed as one line ``<prog>: error: <message>``, exit code 2.

    It subclasses ``ArgumentTypeError`` so that argparse ``type=`` functions may raise it and argparse adds
    the argument's name to the message.
    """

    def __init__(self, message: str, *, prog: str = "geoscaffold"):
        super().__init__(message)
        self.prog = prog


def package_version() -> str:
    try:
        from importlib.metadata import version

        return version("geoscaffold-kernels")
    except Exception:  # noqa: BLE001 - not installed (running from a checkout): any failure means no metadata
        return "0.1.0 (source)"


# --------------------------------------------------------------------------------------------- parsing

# Bounds on what an argument can ask for, so that no value runs for minutes or exhausts memory (each is
# named in the --help of the options it bounds).
MAX_RATIOS = 100  # values of one --ratios list or range
MAX_GRID_CELLS = 65536  # --grid / --regions: 256x256
MAX_SEED = 2**31 - 1


def bounded_int(lo: int, hi: int):
    """argparse type: an int in ``[lo, hi]`` (argparse prefixes the message with the option's name)."""

    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            raise CLIError(f"{text!r} is not an integer") from None
        if not lo <= n <= hi:
            raise CLIError(f"{n} is out of range: at least {lo}, at most {hi}")
        return n

    return parse


def device_arg(text: str) -> str:
    """argparse type: ``auto``, ``cpu``, ``cuda`` or ``cuda:N`` (whether it exists: ``resolve_device``)."""
    kind, _, index = text.partition(":")
    if text in ("auto", "cpu", "cuda") or (kind == "cuda" and index.isdigit()):
        return text
    raise CLIError(f"unknown device {text!r}: choose auto, cpu, cuda or cuda:N")


def ratio_arg(text: str) -> float:
    """argparse type: a pruning ratio R in [0, 1)."""
    try:
        r = float(text)
    except ValueError:
        raise CLIError(f"ratio {text!r} is not a number") from None
    if not (0.0 <= r < 1.0) or math.isnan(r):
        raise CLIError(f"ratio {text!r} is out of range: a pruning ratio R must satisfy 0 <= R < 1")
    return r


def ratios_arg(text: str) -> list[float]:
    """argparse type: comma separated ratios ``0.8,0.875`` or a range ``start:stop:step`` (stop included)."""
    text = text.strip()
    if ":" in text:
        parts = text.split(":")
        if len(parts) != 3:
            raise CLIError(f"ratio range {text!r} must look like start:stop:step, e.g. 0.7:0.95:0.025")
        start, stop = ratio_arg(parts[0]), ratio_arg(parts[1])
        try:
            step = float(parts[2])
        except ValueError:
            raise CLIError(f"ratio step {parts[2]!r} is not a number") from None
        if not step > 0:
            raise CLIError(f"ratio step must be positive, got {parts[2]!r}")
        if stop < start:
            raise CLIError(f"ratio range {text!r} is empty (stop < start)")
        n = math.floor((stop - start) / step + 1e-9) + 1
        _check_ratio_count(text, n)
        return [round(start + i * step, 6) for i in range(n)]
    parts = [p for p in text.split(",") if p.strip()]
    _check_ratio_count(text, len(parts))
    out = [ratio_arg(p) for p in parts]
    if not out:
        raise CLIError("no ratio given")
    return out


def _check_ratio_count(text: str, n: int) -> None:
    if n > MAX_RATIOS:
        raise CLIError(f"ratios {text[:40]!r} give {n} values; at most {MAX_RATIOS} are allowed")


def grid_arg(text: str) -> tuple[int, int]:
    """argparse type: ``16x16`` (rows x columns) or ``16``."""
    parts = text.lower().replace("*", "x").split("x")
    try:
        dims = tuple(int(p) for p in parts)
    except ValueError:
        raise CLIError(f"grid {text!r} must look like ROWSxCOLS, e.g. 16x16") from None
    if len(dims) == 1:
        dims = (dims[0], dims[0])
    if len(dims) != 2 or min(dims) < 1:
        raise CLIError(f"grid {text!r} must look like ROWSxCOLS with positive sizes, e.g. 16x16")
    if dims[0] * dims[1] > MAX_GRID_CELLS:
        raise CLIError(f"grid {text!r} is too large (at most {MAX_GRID_CELLS} cells)")
    return dims  # type: ignore[return-value]


PAPER_RATIOS = (0.8, 0.875, 0.9)  # the pruning ratios of the paper's tables


def add_paper_ratios_argument(p: argparse.ArgumentParser, *, extra: str = "") -> None:
    """``--ratios``, defaulting to the paper's R = 0.8 / 0.875 / 0.9 (demo, libero-table); ``extra`` is added
    to the help (a command's own bounds)."""
    p.add_argument(
        "--ratios",
        type=ratios_arg,
        default=list(PAPER_RATIOS),
        metavar="R[,R..]",
        help="pruning ratios (default " + ",".join(map(str, PAPER_RATIOS)) + extra + ")",
    )


def add_layout_arguments(p, *, grid_default: tuple[int, int] | None, grid_help: str) -> None:
    """``--grid``, ``--regions``, ``--rho`` and ``--seed``, shared by the drawing subcommands."""
    p.add_argument("--grid", type=grid_arg, default=grid_default, metavar="HxW",
                   help=f"{grid_help}; at most {MAX_GRID_CELLS} cells")
    p.add_argument("--regions", type=grid_arg, default=(4, 4), metavar="RxC",
                   help="region grid (default 4x4), at most the grid")
    p.add_argument("--rho", type=float, default=0.2, metavar="F",
                   help="query fraction of semantic aggregation (default 0.2)")
    p.add_argument("--seed", type=bounded_int(0, MAX_SEED), default=0, metavar="N",
                   help=f"seed of the synthetic attention and the random presets (0 .. {MAX_SEED})")


def methods() -> tuple[str, ...]:
    from geoscaffold_kernels import METHODS

    return tuple(METHODS)


def presets_arg(text: str) -> list[str]:
    """argparse type: comma separated preset names, or ``all``."""
    known = methods()
    names = [p.strip() for p in text.split(",") if p.strip()]
    if names == ["all"]:
        return list(known)
    if not names:
        raise CLIError("no preset given")
    for n in names:
        if n not in known:
            raise CLIError(f"unknown preset {n!r}; choose from: {', '.join(known)} (or 'all')")
    return list(dict.fromkeys(names))


def check_regions(regions: tuple[int, int], grid: tuple[int, int]) -> None:
    if regions[0] > grid[0] or regions[1] > grid[1]:
        raise CLIError(f"regions {regions[0]}x{regions[1]} do not fit a {grid[0]}x{grid[1]} grid")


def existing_file(text: str) -> Path:
    """argparse type: a file that exists."""
    p = Path(text).expanduser()
    if not p.exists():
        raise CLIError(f"file not found: {text}")
    if not p.is_file():
        raise CLIError(f"not a file: {text}")
    return p


def checkpoint_dir(text: str) -> Path:
    """argparse type: a local pi0 / pi0.5 checkpoint folder (``config.json`` with ``"type"`` pi0 or pi05)."""
    p = Path(text).expanduser()
    if not p.exists():
        raise CLIError(f"checkpoint folder not found: {text}")
    if not p.is_dir():
        raise CLIError(f"--policy expects a checkpoint folder (with config.json), got a file: {text}")
    cfg = p / "config.json"
    if not cfg.is_file():
        raise CLIError(f"{text} is not a lerobot checkpoint: it has no config.json")
    try:
        kind = json.loads(cfg.read_text()).get("type")
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        raise CLIError(f"{cfg} is not valid JSON") from None
    if kind not in ("pi0", "pi05"):
        raise CLIError(
            f"{text} holds a {kind!r} policy; only pi0 and pi0.5 (type 'pi0' or 'pi05') are supported"
        )
    if not any(p.glob("*.safetensors")):
        raise CLIError(f"{text} has no *.safetensors weights")
    return p


def out_dir(path: str | os.PathLike) -> Path:
    p = Path(path).expanduser()
    if p.exists() and not p.is_dir():
        raise CLIError(f"--out {path} exists and is not a folder")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CLIError(f"cannot create output folder {path}: {e.strerror}") from None
    except ValueError as e:  # e.g. an embedded NUL byte
        raise CLIError(f"--out {path!r}: {e}") from None
    return p


# --------------------------------------------------------------------------------------------- devices


def resolve_device(name: str) -> str:
    import torch

    name = device_arg(name)
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise CLIError(f"--device {name}: no CUDA device is available on this machine")
    index = name.partition(":")[2]
    if index and int(index) >= torch.cuda.device_count():
        raise CLIError(f"--device {name}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return name


def resolve_dtype(name: str, device: str) -> str:
    if name == "auto":
        return "bfloat16" if device.startswith("cuda") else "float32"
    return name


# --------------------------------------------------------------------------------------------- output


def format_table(columns: Sequence[str], rows: Sequence[Sequence[Any]], *, floatfmt: str = ".3f") -> str:
    """A plain monospace table (right-aligned numbers, left-aligned text)."""

    def cell(v: Any) -> str:
        if v is None:
            return "-"
        if isinstance(v, float):
            return "nan" if math.isnan(v) else format(v, floatfmt)
        return str(v)

    body = [[cell(v) for v in r] for r in rows]
    widths = [
        max(len(str(c)), *(len(r[i]) for r in body)) if body else len(str(c)) for i, c in enumerate(columns)
    ]
    numeric = [all(isinstance(r[i], (int, float)) or r[i] is None for r in rows) for i in range(len(columns))]

    def line(vals: Sequence[str]) -> str:
        return "  ".join(
            v.rjust(w) if num else v.ljust(w) for v, w, num in zip(vals, widths, numeric)
        ).rstrip()

    sep = "  ".join("-" * w for w in widths)
    return "\n".join([line([str(c) for c in columns]), sep, *(line(r) for r in body)])


def write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=False, allow_nan=False) + "\n")
