"""Run the kernel and policy benchmarks and regenerate the README's results table.

On a machine with a CUDA GPU this runs benchmarks/bench_kernel.py and benchmarks/bench_policy.py (from a
checkout of the repository, see --root) with --out benchmarks/results, then rewrites the part of README.md
between <!-- results:begin --> and <!-- results:end --> from every benchmarks/results/*.json.
Without a GPU only --report-only works: it regenerates the table from the results already there.
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
from pathlib import Path

from geoscaffold_kernels.cli._common import CLIError

SCRIPTS = {"kernel": "benchmarks/bench_kernel.py", "policy": "benchmarks/bench_policy.py"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--report-only",
        action="store_true",
        help="do not run anything; regenerate the README table from existing results (any machine)",
    )
    p.add_argument("--only", choices=tuple(SCRIPTS), default=None, help="run only one of the benchmarks")
    p.add_argument(
        "--root", default=".", help="repository checkout holding benchmarks/ and README.md (default .)"
    )
    p.add_argument("--results", default=None, help="results folder (default ROOT/benchmarks/results)")
    p.add_argument("--readme", default=None, help="README to update (default ROOT/README.md)")
    p.add_argument("--no-readme", action="store_true", help="print the tables, do not touch the README")
    p.add_argument(
        "--quick", action="store_true", help="pass --quick to both benchmarks (fewer shapes / repeats)"
    )
    p.add_argument(
        "--kernel-args", default="", help="extra arguments for bench_kernel.py (one quoted string)"
    )
    p.add_argument(
        "--policy-args", default="", help="extra arguments for bench_policy.py (one quoted string)"
    )


def _split_args(option: str, text: str) -> list[str]:
    try:
        return shlex.split(text)
    except ValueError as e:  # an unbalanced quote
        raise CLIError(f"{option} {text!r}: {e}") from None


def run(args: argparse.Namespace) -> int:
    from geoscaffold_kernels.results_table import ResultsError, load_results, render_markdown, update_readme

    root = Path(args.root).expanduser()
    if not root.is_dir():
        raise CLIError(f"--root {args.root}: no such folder")
    # absolute: the benchmark scripts run with cwd = root
    results = (Path(args.results).expanduser() if args.results else root / "benchmarks" / "results").resolve()
    readme = Path(args.readme).expanduser() if args.readme else root / "README.md"

    if not args.report_only:
        import torch

        if not torch.cuda.is_available():
            raise CLIError(
                "bench needs a CUDA GPU and none was found; "
                "'geoscaffold bench --report-only' regenerates the README table from existing results"
            )
        names = [args.only] if args.only else list(SCRIPTS)
        for name in names:
            script = root / SCRIPTS[name]
            if not script.is_file():
                raise CLIError(
                    f"{script} not found: run bench from a checkout of the repository (or pass --root)"
                )
        extras = {name: _split_args(f"--{name}-args", getattr(args, f"{name}_args") or "") for name in names}
        results.mkdir(parents=True, exist_ok=True)
        for name in names:
            extra = extras[name]
            cmd = [
                sys.executable,
                str(root / SCRIPTS[name]),
                "--out",
                str(results),
                *(["--quick"] if args.quick else []),
                *extra,
            ]
            print(f"$ {shlex.join(cmd)}", flush=True)
            rc = subprocess.call(cmd, cwd=root)
            if rc != 0:
                raise CLIError(f"{SCRIPTS[name]} failed with exit code {rc}")

    try:
        tables = load_results(results)
        md = render_markdown(tables)
        print(md)
        if not args.no_readme:
            changed = update_readme(readme, md)
            print(
                f"{'updated' if changed else 'unchanged'}: {readme} ({len(tables)} table(s) from {results})"
            )
    except ResultsError as e:
        raise CLIError(str(e)) from None
    return 0
