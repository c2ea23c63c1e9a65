"""Regenerate the README's results section from the benchmark results files (any machine, no GPU needed).

    python benchmarks/report.py                # rewrite README.md between the results markers
    python benchmarks/report.py --no-readme    # only print the tables
    python benchmarks/report.py --run          # GPU: run bench_kernel.py and bench_policy.py first


A results file (``benchmarks/results/*.json``) is one table, or several under ``"tables"``::

    {"title": "...", "card": "NVIDIA H200", "torch": "2.11.0", "triton": "3.5.0", "cuda": "13.0",
     "date": "2026-12-14", "command": "python benchmarks/bench_kernel.py --out benchmarks/results",
     "columns": ["shape", "torch ms", "triton ms"], "rows": [["B1 V3", 0.41, 0.05], ...],
     "tables": [{"title": ..., "columns": ..., "rows": ...}, ...]}   # optional

Keys of a file that a sub-table lacks (card, versions, date, command) are inherited from the file. Every
table is headed by its card, versions, date and command, so no number appears without where it came from.
An ``e2e_*.json`` (``bench_e2e.py``) is shown as its Table-4 tables and issue 15's target check
(``e2e_table.py``), not as its raw rows.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from collections.abc import Iterable
from pathlib import Path

from geoscaffold_kernels.markdown import render_table

sys.path.insert(0, str(Path(__file__).resolve().parent))
from e2e_table import e2e_tables

BEGIN = "<!-- results:begin -->"
END = "<!-- results:end -->"
META_KEYS = ("card", "torch", "triton", "cuda", "date", "command", "launch_config")
ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = {"kernel": "benchmarks/bench_kernel.py", "policy": "benchmarks/bench_policy.py"}


class ResultsError(ValueError):
    """A results file or the README is not in the expected form (message names the file)."""


def _tables_of(data: dict, source: str) -> list[dict]:
    if not isinstance(data, dict):
        raise ResultsError(f"{source}: expected a JSON object")
    base = {k: data[k] for k in (*META_KEYS, "title") if k in data}
    subs = data.get("tables")
    if subs is None:
        tables = [data]
    elif isinstance(subs, list):
        # the file's own columns/rows are a table too, unless they repeat one of "tables" (a summary copy)
        own = "columns" in data and not any(
            isinstance(t, dict) and t.get("columns") == data["columns"] and t.get("rows") == data.get("rows")
            for t in subs
        )
        tables = ([data] if own else []) + [{**base, **t} if isinstance(t, dict) else t for t in subs]
    else:
        raise ResultsError(f"{source}: 'tables' must be a list")
    out = []
    for i, t in enumerate(tables):
        where = source if subs is None else f"{source} table {i}"
        if not isinstance(t, dict):
            raise ResultsError(f"{where}: expected a JSON object")
        cols, rows = t.get("columns"), t.get("rows")
        if not isinstance(cols, list) or not cols:
            raise ResultsError(f"{where}: 'columns' must be a non-empty list")
        if not isinstance(rows, list) or not all(isinstance(r, list) for r in rows):
            raise ResultsError(f"{where}: 'rows' must be a list of lists")
        for j, r in enumerate(rows):
            if len(r) != len(cols):
                raise ResultsError(f"{where}: row {j} has {len(r)} cells for {len(cols)} columns")
        out.append({**t, "_source": source})
    return out


def load_results(results_dir: str | Path) -> list[dict]:
    """Every table of every ``*.json`` in ``results_dir`` (sorted by file name)."""
    d = Path(results_dir)
    if not d.is_dir():
        return []
    tables = []
    for f in sorted(d.glob("*.json")):
        try:
            data = json.loads(f.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ResultsError(f"{f}: not valid JSON ({e})") from None
        if f.name.startswith("e2e_"):
            try:
                views = e2e_tables(_tables_of(data, f.name)[0])
            except (KeyError, TypeError, ValueError) as e:
                raise ResultsError(f"{f}: not an e2e results file of bench_e2e.py ({e!r})") from None
            for view in views:
                tables += _tables_of(view, f.name)
        else:
            tables += _tables_of(data, f.name)
    return tables


def render_markdown(tables: Iterable[dict], *, level: int = 3) -> str:
    """All tables, or a note saying how to produce them when there are none."""
    tables = list(tables)
    if not tables:
        return (
            "No benchmark results yet: run `python benchmarks/report.py --run` on a machine with a CUDA GPU "
            "(results go to `benchmarks/results/`)."
        )
    return "\n\n".join(render_table(t, level=level) for t in tables)


def update_readme(readme: str | Path, markdown: str) -> bool:
    """Replace the text between the results markers of ``readme``; returns whether the file changed."""
    p = Path(readme)
    if not p.is_file():
        raise ResultsError(f"{p}: no such file")
    text = p.read_text()
    b, e = text.find(BEGIN), text.find(END)
    if b < 0 or e < 0 or e < b:
        raise ResultsError(f"{p} has no '{BEGIN}' ... '{END}' section to fill")
    new = text[: b + len(BEGIN)] + "\n" + markdown.strip() + "\n" + text[e:]
    if new == text:
        return False
    p.write_text(new)
    return True


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="report.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--run", action="store_true",
                   help="GPU: run the benchmarks first (else only regenerate the tables from existing results)")
    p.add_argument("--only", choices=tuple(SCRIPTS), default=None,
                   help="with --run: run only one of the benchmarks")
    p.add_argument("--root", type=Path, default=ROOT,
                   help="repository checkout holding benchmarks/ and README.md")
    p.add_argument("--results", type=Path, default=None,
                   help="results folder (default ROOT/benchmarks/results)")
    p.add_argument("--readme", type=Path, default=None, help="README to update (default ROOT/README.md)")
    p.add_argument("--no-readme", action="store_true", help="print the tables, do not touch the README")
    p.add_argument("--quick", action="store_true", help="with --run: pass --quick to the benchmarks")
    p.add_argument("--kernel-args", default="",
                   help="with --run: extra arguments for bench_kernel.py (one string)")
    p.add_argument("--policy-args", default="",
                   help="with --run: extra arguments for bench_policy.py (one string)")
    return p


def _split_args(option: str, text: str) -> list[str]:
    try:
        return shlex.split(text)
    except ValueError as e:  # an unbalanced quote
        raise ResultsError(f"{option} {text!r}: {e}") from None


def _run_benchmarks(args: argparse.Namespace, root: Path, results: Path) -> None:
    import torch

    if not torch.cuda.is_available():
        raise ResultsError("--run needs a CUDA GPU and none was found; without --run the README tables are "
                           "regenerated from the existing results")
    names = [args.only] if args.only else list(SCRIPTS)
    for name in names:
        if not (root / SCRIPTS[name]).is_file():
            raise ResultsError(f"{root / SCRIPTS[name]} not found (pass --root: a checkout of the repository)")
    extras = {name: _split_args(f"--{name}-args", getattr(args, f"{name}_args") or "") for name in names}
    results.mkdir(parents=True, exist_ok=True)
    for name in names:
        cmd = [sys.executable, str(root / SCRIPTS[name]), "--out", str(results),
               *(["--quick"] if args.quick else []), *extras[name]]
        print(f"$ {shlex.join(cmd)}", flush=True)
        rc = subprocess.call(cmd, cwd=root)
        if rc != 0:
            raise ResultsError(f"{SCRIPTS[name]} failed with exit code {rc}")


def main(argv: list[str] | None = None) -> int:
    """Exit code 0, or 2 after one line ``report.py: error: ...`` (a bad results file, no README markers)."""
    args = _parser().parse_args(argv)
    root = args.root.expanduser()
    # absolute: the benchmark scripts run with cwd = root
    results = (args.results.expanduser() if args.results else root / "benchmarks" / "results").resolve()
    readme = args.readme.expanduser() if args.readme else root / "README.md"
    try:
        if args.run:
            _run_benchmarks(args, root, results)
        tables = load_results(results)
        md = render_markdown(tables)
        print(md)
        if not args.no_readme:
            changed = update_readme(readme, md)
            state = "updated" if changed else "unchanged"
            print(f"{state}: {readme} ({len(tables)} table(s) from {results})")
    except ResultsError as e:
        print(f"report.py: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
