"""A results table as markdown: heading, provenance line (card, versions, date), command, then the grid.

Used by ``geoscaffold libero-table`` and by ``benchmarks/report.py`` (the README's results section), so a
number is never shown without where it came from.
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["render_table"]


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        if v.is_integer() and abs(v) < 1e15:
            return str(int(v))
        if abs(v) >= 1000:
            return f"{v:.0f}"
        return f"{v:.4g}" if abs(v) >= 1 else f"{v:.3g}"
    return str(v).replace("|", "\\|").replace("\n", " ")


def _numeric_column(values: list[Any]) -> bool:
    """Right-align a column whose cells are all numbers (missing cells allowed)."""
    present = [v for v in values if v is not None]
    return bool(present) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present)


def render_table(t: dict, *, level: int = 3) -> str:
    """One table as markdown: a heading, a provenance line, the command, the grid."""
    lines = []
    title = t.get("title") or t.get("_source", "results")
    lines.append(f"{'#' * level} {title}")
    meta = []
    if t.get("card"):
        meta.append(str(t["card"]))
    for k, label in (("torch", "torch"), ("triton", "triton"), ("cuda", "CUDA")):
        if t.get(k):
            meta.append(f"{label} {t[k]}")
    if t.get("date"):
        meta.append(str(t["date"]))
    lines.append("")
    if meta:
        lines.append(", ".join(meta))
    if t.get("command"):
        lines.append("")
        lines.append(f"`{t['command']}`")
    if t.get("launch_config"):
        lines.append("")
        lines.append("launch config: " + ", ".join(f"{k}={v}" for k, v in t["launch_config"].items()))
    if t.get("float32_matmul_precision"):
        lines.append("")
        lines.append("float32 matmul precision: "
                     + ", ".join(f"{k} {v}" for k, v in t["float32_matmul_precision"].items()))
    notes = t.get("notes") or ()
    for note in [notes] if isinstance(notes, str) else notes:
        lines.append("")
        lines.append(f"- {_fmt(note)}")
    lines.append("")
    cols = [_fmt(c) for c in t["columns"]]
    lines.append("| " + " | ".join(cols) + " |")
    numeric = [_numeric_column([r[i] for r in t["rows"]]) for i in range(len(cols))]
    lines.append("|" + "|".join("---:" if n else "---" for n in numeric) + "|")
    for r in t["rows"]:
        lines.append("| " + " | ".join(_fmt(v) for v in r) + " |")
    return "\n".join(lines)
