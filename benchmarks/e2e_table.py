"""The e2e results file as the paper's Table 4, and issue 15's targets checked on it (any machine, no GPU).

    python benchmarks/e2e_table.py benchmarks/results/e2e_<card>.json          # the tables and the target check
    python benchmarks/e2e_table.py benchmarks/results/e2e_<card>.json --check  # exit 1 when a target is missed

``benchmarks/report.py`` renders every ``e2e_*.json`` through :func:`e2e_tables`, so the README shows one
Table-4-shaped table per (shape, batch) and the target check, not the raw 16-column rows (those stay in the file).

The targets, each a ratio of two rows of one run on one card (issue 15), one line per (shape, batch, engine):

- ``runs``: listed (as missed) for every row that failed, of any engine;
- ``compiles``: a pruned ``compile:<mode>`` row's ``compile_s`` is at most 1.5x the same mode's unpruned one,
  both cold. A row compiled from a cache that its own earlier, killed attempts filled (``bench_e2e.py
  --compile-cache``: ``compile_checks[...]["cache"]["files_before"] > 0``) is not a cold compile, so a target
  with such a row on either side is listed as not met, with its warm ratio and the killed attempts' seconds;
- ``saving_kept``: the pruned row's total saving over the same engine's unpruned row is at least 90% of the saving
  its stage timings predict. Predicted saving = the prefill stage's saving, plus the encode stage's for
  ``drop_padding`` rows (the masked-camera skip). The denoise stage's saving is left out of the prediction on
  purpose: the issue asks that nothing of the prefill's saving is lost in integration, and the denoise saving (a
  shorter prefix, no cache clone) comes on top. Engines with stage timings only (eager and the graph engines);
- ``gs_vs_fastv``: GeoScaffold's total at most 1.02x FastV's at the same ratio;
- ``speedup_r0.8`` / ``speedup_r0.8_drop``: total speedup over the same engine unpruned at R = 0.8 at least 1.15x,
  and with ``drop_padding`` at least 1.35x (only in shapes with a masked camera slot: the issue's 1.35x is for
  "drop_padding and the masked-camera skip", and with no masked slot there is nothing to skip);
- ``graph_vs_compile``: our whole-call graph's unpruned total no slower than the fastest unpruned
  ``compile:<mode>`` row of the same shape and batch (only where such a row exists), for ``graph``,
  ``graph+blocks`` (``compile_blocks=True``), ``graph+blocks+images`` (and ``encode_images_together=True``) and
  the ``+time`` / ``+merged`` / ``+autotune`` / ``+attn`` engines (``precompute_time_conditioning`` /
  ``merge_projections`` / ``compile_blocks="max-autotune-no-cudagraphs"`` / ``fuse_attention``) each;
- ``capture_s``: capturing the whole call (``graph``, nothing compiled) takes at most 20 s;
- ``recompiles`` / ``graph_breaks_added`` (from the file's ``compile_checks``): a ``compile:<mode>`` row compiles
  no graph on a new observation of the same shapes, and a pruned row's first call breaks the graph no more often
  than the same mode's unpruned one (lerobot's own breaks are not ours to count; with no unpruned record, than 0).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

# the results file's layout, kept here rather than imported from bench_e2e.py so that rendering needs no torch
SHAPE_TITLES = {
    "slots3_text200": "3 camera slots (1 masked), 200 prompt tokens (60 valid)",
    "cams2_text48": "2 cameras, 48 prompt tokens (40 valid)",
}
# the camera slots masked for the whole batch in each shape: the masked-camera skip that speedup_r0.8_drop
# presumes exists only where there is one (cams2_text48 has none, so its drop_padding rows only drop text padding)
MASKED_SLOTS = {"slots3_text200": 1, "cams2_text48": 0}
GRAPH_ENGINES = ("graph", "graph+blocks", "graph+blocks+images", "graph+time",  # bench_e2e.py's whole-call graph
                 "graph+blocks+images+time", "graph+blocks+images+time+merged",  # engines
                 "graph+blocks+images+time+merged+autotune", "graph+blocks+images+time+merged+attn",
                 "graph+blocks+images+time+merged_all", "graph+blocks+images+time+merged_all+kv",
                 "graph+blocks+images+time+merged_all+split", "graph+blocks+images+time+merged_all+cat",
                 "graph+blocks+images+time+merged_all+cat+split", "graph+blocks+images+time+merged_all+layers")
METHOD_ORDER = ["unpruned", "fastv", "geoscaffold", "geoscaffold+drop_padding"]
TABLE4_COLUMNS = ["engine", "method", "R", "encode ms", "prefill ms", "denoise ms", "total ms", "over stages ms",
                  "total x", "prefill x", "compile s", "capture s", "max diff"]
TARGET_COLUMNS = ["target", "shape", "B", "engine", "row", "value", "needed", "met"]
COMPILE_TIME_LIMIT = 1.5
SAVING_KEPT_MIN = 0.9
GS_VS_FASTV_MAX = 1.02
SPEEDUP_R08_MIN = 1.15
SPEEDUP_R08_DROP_MIN = 1.35
CAPTURE_S_MAX = 20.0


@dataclass(frozen=True)
class Target:
    """One checked target: ``value`` against ``needed`` (``"<= 1.5"``), and whether it is ``met``."""

    name: str
    shape: str
    batch: int
    engine: str
    row: str
    value: float | str
    needed: str
    met: bool

    def cells(self) -> list[Any]:
        value = round(self.value, 3) if isinstance(self.value, float) else self.value
        return [self.name, self.shape, self.batch, self.engine, self.row, value, self.needed, self.met]


def rows_of(data: dict) -> list[dict[str, Any]]:
    """The results file's rows as dicts keyed by its ``columns``."""
    return [dict(zip(data["columns"], r)) for r in data["rows"]]


def _engine_rank(engine: str) -> tuple[int, str]:
    return ({"eager": 0, "graph": 1, "graph+time": 2, "graph+blocks": 3, "graph+blocks+images": 4,
             "graph+blocks+images+time": 5, "graph+blocks+images+time+merged": 6,
             "graph+blocks+images+time+merged+autotune": 7, "graph+blocks+images+time+merged+attn": 8,
             "graph+blocks+images+time+merged_all": 9, "graph+blocks+images+time+merged_all+kv": 10,
             "graph+blocks+images+time+merged_all+split": 11, "graph+blocks+images+time+merged_all+cat": 12,
             "graph+blocks+images+time+merged_all+cat+split": 13,
             "graph+blocks+images+time+merged_all+layers": 14}.get(engine, 15),
            engine)


def _method_rank(row: dict[str, Any]) -> tuple[int, float]:
    ratio = row.get("ratio")
    return (METHOD_ORDER.index(row["method"]) if row["method"] in METHOD_ORDER else len(METHOD_ORDER),
            ratio if isinstance(ratio, (int, float)) else 0.0)


def _number(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def _label(row: dict[str, Any]) -> str:
    return row["method"] if row["method"] == "unpruned" else f"{row['method']}@{row['ratio']}"


def _groups(rows: list[dict[str, Any]]) -> list[tuple[tuple[str, int], list[dict[str, Any]]]]:
    """Rows by (shape, batch): the paper's shape first, then by batch size."""
    groups: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["shape"], r["batch"]), []).append(r)
    shapes = list(SHAPE_TITLES)
    return sorted(groups.items(), key=lambda kv: (shapes.index(kv[0][0]) if kv[0][0] in shapes else len(shapes),
                                                  kv[0][0], kv[0][1]))


def over_stages(row: dict[str, Any]) -> float | None:
    """How much longer the whole call took than its three stages timed alone (ms; None where a stage or the
    total is missing). About 0 unpruned in every graph file; the ``drop_padding`` rows' 0.6-1.1 ms (sessions
    47-49) is what ``profile_call.py --stages`` looks into."""
    parts = [_number(row.get(key)) for key in ("total_ms", "encode_ms", "prefill_ms", "denoise_ms")]
    if any(part is None for part in parts):
        return None
    total, *stages = parts
    return round(total - sum(stages), 2)


def _compile_cell(row: dict[str, Any], checks: dict[str, Any]) -> Any:
    """A row's ``compile s`` cell: its seconds, marked where it compiled from a cache its own killed attempts had
    filled (``bench_e2e.py --compile-cache``), with the earliest (cold) attempt's seconds as a lower bound."""
    seconds = row.get("compile_s")
    record = checks.get(f"{row['engine']}|{row['shape']}|{row['batch']}|{row['method']}|{row['ratio']}", {})
    if seconds is None and "unfinished_after_s" in record:  # a row of _killed_rows
        return f"> {record['unfinished_after_s']} ({_killed_state(record)} at the deadline)"
    if seconds is None or record.get("cache", {}).get("files_before", 0) <= 0:
        return seconds
    cold = (record.get("earlier_attempts") or [{}])[0].get("unfinished_after_s")
    return f"{seconds} warm" + (f" (cold > {cold})" if cold else "")


def table4(rows: list[dict[str, Any]], checks: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """One table per (shape, batch): engine x method, stage times (ms), speedups, compile / capture time.
    ``checks``: the file's ``compile_checks`` (a compile time from a warm cache says so)."""
    tables = []
    for (shape, batch), group in _groups(rows):
        group = sorted([*group, *_killed_rows(shape, batch, group, checks or {})],
                       key=lambda r: (_engine_rank(r["engine"]), _method_rank(r)))
        cells = [[r["engine"], r["method"], r.get("ratio"), r.get("encode_ms"), r.get("prefill_ms"),
                  r.get("denoise_ms"), r.get("total_ms"), over_stages(r), r.get("total_speedup"),
                  r.get("prefill_speedup"), _compile_cell(r, checks or {}), r.get("capture_s"), r.get("max_diff")]
                 for r in group]
        tables.append({"title": f"pi0.5 action call, {SHAPE_TITLES.get(shape, shape)}, B={batch} (ms; x: speedup "
                                "over the same engine unpruned; max diff: actions against it, same noise)",
                       "columns": TABLE4_COLUMNS, "rows": cells})
    return tables


def _killed_rows(shape: str, batch: int, group: list[dict[str, Any]],
                 checks: dict[str, Any]) -> list[dict[str, Any]]:
    """A row for each compile worker killed at a deadline (``unfinished_after_s`` in its checks) that no measured
    row of the group replaces: Table 4 then shows the attempt (its ``compile s`` cell a lower bound) rather than
    leaving the row out, as lerobot's ``"max-autotune"`` would have been on the H100 (session 58)."""
    measured = {(r["engine"], r["method"], str(r["ratio"])) for r in group}
    out = []
    for name, record in checks.items():
        engine, row_shape, row_batch, method, ratio = name.split("|")
        if ((row_shape, row_batch) == (shape, str(batch)) and "unfinished_after_s" in record
                and (engine, method, ratio) not in measured):
            out.append({"engine": engine, "shape": shape, "batch": batch, "method": method,
                        "ratio": ratio if ratio == "-" else float(ratio)})
    return out


def _at_least(name: str, key: tuple, row: dict[str, Any], value: float | None, bound: float) -> Target | None:
    if value is None:
        return None
    return Target(name, *key, _label(row), value, f">= {bound}", value >= bound)


def _at_most(name: str, key: tuple, row: dict[str, Any], value: float | None, bound: float) -> Target | None:
    if value is None:
        return None
    return Target(name, *key, _label(row), value, f"<= {bound}", value <= bound)


def _engine_targets(key: tuple[str, int, str], group: list[dict[str, Any]]) -> list[Target | None]:
    engine = key[2]
    base = next((r for r in group if r["method"] == "unpruned"), None)
    out: list[Target | None] = []
    for r in group:
        failed = r.get("total_ms") == "FAILED"
        if failed:
            out.append(Target("runs", *key, _label(r), "FAILED", "no error", False))
        elif engine.startswith("compile:") and r is not base and base is not None and _number(base.get("compile_s")):
            ratio = (_number(r.get("compile_s")) or 0.0) / float(base["compile_s"])
            out.append(_at_most("compiles", key, r, ratio, COMPILE_TIME_LIMIT))
        if engine == "graph" and not failed:
            out.append(_at_most("capture_s", key, r, _number(r.get("capture_s")), CAPTURE_S_MAX))
        if failed or base is None or r is base or base.get("total_ms") == "FAILED":
            continue
        if engine in ("eager", *GRAPH_ENGINES) and _number(r.get("prefill_ms")) is not None:
            predicted = float(base["prefill_ms"]) - float(r["prefill_ms"])
            if r["method"].endswith("+drop_padding"):
                predicted += float(base["encode_ms"]) - float(r["encode_ms"])
            if predicted > 0:
                saved = float(base["total_ms"]) - float(r["total_ms"])
                out.append(_at_least("saving_kept", key, r, saved / predicted, SAVING_KEPT_MIN))
        if r["method"] == "geoscaffold":
            fastv = next((f for f in group if f["method"] == "fastv" and f.get("ratio") == r.get("ratio")), None)
            if fastv is not None and _number(fastv.get("total_ms")):
                out.append(_at_most("gs_vs_fastv", key, r, float(r["total_ms"]) / float(fastv["total_ms"]),
                                    GS_VS_FASTV_MAX))
        if r.get("ratio") == 0.8 and r["method"] == "geoscaffold":
            out.append(_at_least("speedup_r0.8", key, r, _number(r.get("total_speedup")), SPEEDUP_R08_MIN))
        if r.get("ratio") == 0.8 and r["method"] == "geoscaffold+drop_padding" and MASKED_SLOTS.get(key[0], 1):
            out.append(_at_least("speedup_r0.8_drop", key, r, _number(r.get("total_speedup")), SPEEDUP_R08_DROP_MIN))
    return out


def _compile_check_targets(key: tuple[str, int, str], group: list[dict[str, Any]],
                           checks: dict[str, Any]) -> list[Target | None]:
    shape, batch, engine = key

    def of(row: dict[str, Any]) -> dict[str, Any]:
        return checks.get(f"{engine}|{shape}|{batch}|{row['method']}|{row['ratio']}", {})

    base = next((of(r) for r in group if r["method"] == "unpruned"), {})
    out: list[Target | None] = _unfinished_compiles(key, group, checks)
    for r in group:
        mine = of(r)
        if "new_observation" in mine:
            out.append(_at_most("recompiles", key, r, float(mine["new_observation"]["graphs"]), 0))
        if r["method"] != "unpruned" and "first_call" in mine:
            # no unpruned record (a row of before bench_e2e kept them): against none, which lerobot's pi0.5 call
            # has (one graph, 0 breaks, in every unpruned record so far)
            added = mine["first_call"]["graph_breaks"] - base.get("first_call", {}).get("graph_breaks", 0)
            out.append(_at_most("graph_breaks_added", key, r, float(added), 0))
    return out


def _unfinished_compiles(key: tuple[str, int, str], group: list[dict[str, Any]],
                         checks: dict[str, Any]) -> list[Target | None]:
    """A compile row whose worker was killed at the call's deadline (``unfinished_after_s`` in its checks, no
    row; ``e2e_workers``): its ``compiles`` target, never met (the row is not measured). With the unpruned row
    measured, the value is the lower bound the killed row gives (a bound above 1.5x is a miss either way); with
    the unpruned row killed too, no ratio is known and the value says how long each ran before it was killed."""
    shape, batch, engine = key
    base = next((r for r in group if r["method"] == "unpruned"), None)
    base_killed = checks.get(f"{engine}|{shape}|{batch}|unpruned|-", {}).get("unfinished_after_s")
    if (base is None or not _number(base.get("compile_s"))) and base_killed is None:
        return []
    measured = {(r["method"], str(r["ratio"])) for r in group}
    out: list[Target | None] = []
    for name, record in checks.items():
        row_engine, row_shape, row_batch, method, ratio = name.split("|")
        if (row_engine, row_shape, row_batch) != (engine, shape, str(batch)) or method == "unpruned":
            continue
        killed = record.get("unfinished_after_s")
        if base_killed is not None and ((method, ratio) in measured or killed is not None):
            mine = "timed" if (method, ratio) in measured else f"{_killed_state(record)} > {killed} s"
            out.append(Target("compiles", shape, batch, engine, f"{method}@{ratio}",
                              f"unpruned > {base_killed} s, this {mine}",
                              f"<= {COMPILE_TIME_LIMIT} (unpruned still compiling at the call's deadline: no ratio)",
                              False))
        elif killed is not None and (method, ratio) not in measured:
            out.append(Target("compiles", shape, batch, engine, f"{method}@{ratio}",
                              round(float(killed) / float(base["compile_s"]), 3),
                              f"<= {COMPILE_TIME_LIMIT} ({_killed_state(record)} at the call's deadline: "
                              "at least this)", False))
    return out


def _killed_state(record: dict[str, Any]) -> str:
    """What a killed compile worker had reached (``e2e_workers``: ``compiled`` once its first call returned)."""
    return "compiled, not timed" if record.get("compiled") else "still compiling"


def _side_by_side_note(target: Target | None, checks: dict[str, Any]) -> Target | None:
    """A ``compiles`` target whose two rows compiled beside different numbers of other rows (``side_by_side``;
    missing: alone), or in different processes (``run``; recorded since session 56, so missing on older rows),
    says so: the ratio is then not one of like conditions."""
    if target is None or target.name != "compiles":
        return target
    method, _, ratio = target.row.partition("@")

    def of(label: str, r: str) -> dict[str, Any]:
        return checks.get(f"{target.engine}|{target.shape}|{target.batch}|{label}|{r}", {})

    mine, base = of(method, ratio), of("unpruned", "-")
    notes = []
    if mine.get("side_by_side", 1) != base.get("side_by_side", 1):
        notes.append(f"compiled {mine.get('side_by_side', 1)} side by side, the unpruned row "
                     f"{base.get('side_by_side', 1)}")
    if (mine.get("run") or base.get("run")) and mine.get("run") != base.get("run"):
        notes.append("in another process than the unpruned row")
    if not notes:
        return target
    return replace(target, needed=f"{target.needed} ({'; '.join(notes)})")


def _other_run_note(target: Target | None, checks: dict[str, Any]) -> Target | None:
    """A compile row's speed target (``speedup_*`` against the unpruned row, ``gs_vs_fastv`` against FastV at its
    ratio) whose two rows were timed in different processes (``run``) says so: waves on one card type differed by
    up to ~5% in the unpruned call (session 62: 37.35 ms against session 61's 35.70 ms), so such a ratio is not
    one of like conditions. The met flag stays the ratio's."""
    if target is None or not (target.name.startswith("speedup_") or target.name == "gs_vs_fastv"):
        return target
    method, _, ratio = target.row.partition("@")
    other = ("fastv", ratio) if target.name == "gs_vs_fastv" else ("unpruned", "-")
    mine = checks.get(f"{target.engine}|{target.shape}|{target.batch}|{method}|{ratio}", {})
    base = checks.get(f"{target.engine}|{target.shape}|{target.batch}|{other[0]}|{other[1]}", {})
    if not (mine.get("run") and base.get("run")) or mine["run"] == base["run"]:
        return target
    return replace(target, needed=f"{target.needed} (timed in another process than the {other[0]} row)")


def _autotuned_beside_note(target: Target | None, checks: dict[str, Any]) -> Target | None:
    """A speed target (``speedup_*``, ``gs_vs_fastv``) of a mode that autotunes (``"max-autotune"``,
    ``"max-autotune-no-cudagraphs"``) with a row that autotuned beside other rows without the wave's lock on its
    timings (``side_by_side`` > 1 and no ``autotune_benchmarks``: compiled before session 65's
    ``e2e_workers.exclusive_benchmarks``) says so: its kernels were picked by timings other rows' kernels ran
    through (session 65, 3 slots B = 8: GeoScaffold R = 0.8 9.7% slower than FastV R = 0.8 with the same GEMM
    shapes). The met flag stays the ratio's."""
    if target is None or "max-autotune" not in target.engine or not (
            target.name.startswith("speedup_") or target.name == "gs_vs_fastv"):
        return target
    method, _, ratio = target.row.partition("@")
    other = ("fastv", ratio) if target.name == "gs_vs_fastv" else ("unpruned", "-")
    records = [checks.get(f"{target.engine}|{target.shape}|{target.batch}|{label}|{r}", {})
               for label, r in ((method, ratio), other)]
    if not any(record.get("side_by_side", 1) > 1 and "autotune_benchmarks" not in record for record in records):
        return target
    note = "autotuned beside other rows' kernels"
    if target.needed.endswith(")"):  # (one parenthesis for every note on the target)
        return replace(target, needed=f"{target.needed[:-1]}; {note})")
    return replace(target, needed=f"{target.needed} ({note})")


def _warm_cache_note(target: Target | None, checks: dict[str, Any]) -> Target | None:
    """A ``compiles`` target with a row on either side that compiled from a cache its earlier attempts had filled
    (``cache.files_before > 0`` in its checks): not a ratio of cold compiles, so not met; it says which rows and
    how long their earliest, cold attempt ran before it was killed (a lower bound on the cold compile)."""
    if target is None or target.name != "compiles":
        return target
    method, _, ratio = target.row.partition("@")
    warm = []
    for label, r in ((method, ratio), ("unpruned", "-")):
        record = checks.get(f"{target.engine}|{target.shape}|{target.batch}|{label}|{r}", {})
        if record.get("cache", {}).get("files_before", 0) > 0:
            earlier = record.get("earlier_attempts") or [{}]
            cold = earlier[0].get("unfinished_after_s")
            warm.append(f"{label} compiled warm" + (f", cold attempt killed after {cold} s" if cold else ""))
    if not warm:
        return target
    note = f"of cold compiles, but {'; '.join(warm)}"
    needed = f"{target.needed[:-1]}; {note})" if target.needed.endswith(")") else f"{target.needed} ({note})"
    return replace(target, needed=needed, met=False)


def check_targets(rows: list[dict[str, Any]], precision: dict[str, str] | None = None,
                  checks: dict[str, Any] | None = None) -> list[Target]:
    """Every target of issue 15 that the rows allow checking (module docstring), in table order. ``precision``:
    the file's float32 matmul precision per engine; ``graph_vs_compile`` says when the two differ. ``checks``:
    the file's ``compile_checks`` (``bench_e2e.py``)."""
    targets: list[Target | None] = []
    for (shape, batch), group in _groups(rows):
        # (a compile mode whose every row was killed at a deadline has checks but no rows: its targets still say so)
        killed = {name.split("|")[0] for name, record in (checks or {}).items()
                  if "unfinished_after_s" in record and name.split("|")[1:3] == [shape, str(batch)]}
        engines = sorted({r["engine"] for r in group} | killed, key=_engine_rank)
        for engine in engines:
            mine = _engine_targets((shape, batch, engine), [r for r in group if r["engine"] == engine])
            if engine.startswith("compile:") and checks:
                mine += _compile_check_targets((shape, batch, engine),
                                               [r for r in group if r["engine"] == engine], checks)
                # (this engine's targets only: a note is added once, however many compile modes follow)
                mine = [_autotuned_beside_note(_other_run_note(_warm_cache_note(_side_by_side_note(t, checks), checks), checks),
                                               checks) for t in mine]
            targets += mine
        compiled = [float(r["total_ms"]) for r in group if r["engine"].startswith("compile:")
                    and r["method"] == "unpruned" and _number(r.get("total_ms"))]
        for engine in GRAPH_ENGINES:  # the whole-call graph, without and with compiled blocks
            graph = next((r for r in group if r["engine"] == engine and r["method"] == "unpruned"), None)
            if graph is None or not compiled or not _number(graph.get("total_ms")):
                continue
            target = _at_most("graph_vs_compile", (shape, batch, engine), graph,
                              float(graph["total_ms"]) / min(compiled), 1.0)
            if target is not None and precision is not None and precision.get(engine) != precision.get("compile"):
                target = replace(target, needed=f"{target.needed} ({engine} at float32 matmul precision "
                                                f"{precision.get(engine)}, compile at {precision['compile']})")
            targets.append(target)
    return [t for t in targets if t is not None]


def e2e_tables(data: dict) -> list[dict[str, Any]]:
    """The Table-4 tables and the target table of one e2e results file (keys of the file inherited by each)."""
    rows = rows_of(data)
    meta = {k: v for k, v in data.items()
            if k not in ("title", "columns", "rows", "tables", "notes", "reference_actions", "compile_checks")}
    targets = check_targets(rows, data.get("float32_matmul_precision"), data.get("compile_checks"))
    met = sum(t.met for t in targets)
    target_table = {"title": f"Issue 15's targets on these rows: {met} of {len(targets)} met "
                             "(value: the ratio each target bounds; benchmarks/e2e_table.py)",
                    "columns": TARGET_COLUMNS, "rows": [t.cells() for t in targets], "notes": data.get("notes")}
    return [{**meta, **t} for t in (*table4(rows, data.get("compile_checks")), target_table)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("results", type=Path, help="an e2e_<card>.json written by benchmarks/bench_e2e.py")
    parser.add_argument("--check", action="store_true", help="exit 1 when a target is missed")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from geoscaffold_kernels.markdown import render_table

    data = json.loads(args.results.read_text())
    print("\n\n".join(render_table(t) for t in e2e_tables(data)))
    missed = [t for t in check_targets(rows_of(data), data.get("float32_matmul_precision"),
                                       data.get("compile_checks")) if not t.met]
    return 1 if args.check and missed else 0


if __name__ == "__main__":
    raise SystemExit(main())
