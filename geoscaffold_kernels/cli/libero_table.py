"""The paper's Table 1 on LIBERO: success per suite for each method x pruning ratio, with latencies.

    geoscaffold libero-table ./pi05_libero --out ./table1          # 4 suites x {geoscaffold, fastv} x 3 R

CHECKPOINT is a local pi0.5 / pi0 checkpoint fine-tuned on LIBERO. For the unpruned policy and every
method x ratio it writes a wrapped copy (links, as wrap-checkpoint) under OUT/checkpoints/, then runs
lerobot's own evaluation on every suite, one process per cell:

    lerobot-eval --policy.path=OUT/checkpoints/<row> --env.type=libero --env.task=<suite>
                 --eval.n_episodes=<episodes> --eval.batch_size=<batch> --policy.device=<device> ...

and reads the suite's success rate from the eval_info.json lerobot writes. Latencies come from the same
checkpoint in this process: prefill and total (sample_actions end to end) ms of one observation of the
checkpoint's shape (every camera, a full-length prompt), median of --latency-iters runs on --device.

Resumable: a finished cell is OUT/cells/<suite>/<row>/result.json and is never run again; an interrupted
cell has none and is run again from scratch; latencies are cached the same way under OUT/latency/. Rerun
the same command after an interruption. Each cell's lerobot-eval log is OUT/cells/<suite>/<row>/eval.log.

Writes OUT/table.md (also printed) and OUT/table.json. Rows: "unpruned" (ratio 0; --no-baseline drops
it) and each method x ratio with lerobot's other pruning defaults (layer 2, 4x4 regions, rho 0.2).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

from geoscaffold_kernels.cli._common import (
    CLIError,
    add_paper_ratios_argument,
    checkpoint_dir,
    format_table,
    out_dir,
    presets_arg,
    resolve_device,
    write_json,
)

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
BASELINE = "unpruned"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "checkpoint",
        type=checkpoint_dir,
        metavar="CHECKPOINT",
        help="a local pi05 / pi0 checkpoint folder (fine-tuned on LIBERO)",
    )
    p.add_argument("--out", default="./geoscaffold-out/libero-table", help="output folder (and resume state)")
    p.add_argument(
        "--suites",
        type=_names,
        default=list(SUITES),
        metavar="S[,S..]",
        help=f"LIBERO suites, lerobot's --env.task (default {','.join(SUITES)})",
    )
    p.add_argument(
        "--methods",
        type=presets_arg,
        default=["geoscaffold", "fastv"],
        metavar="NAME[,NAME..]",
        help="selection presets (default geoscaffold,fastv)",
    )
    add_paper_ratios_argument(p)
    p.add_argument("--no-baseline", dest="baseline", action="store_false", help="no unpruned row")
    p.add_argument(
        "--episodes",
        type=_positive,
        default=50,
        metavar="N",
        help="episodes per task of a suite (lerobot's --eval.n_episodes; default 50)",
    )
    p.add_argument(
        "--batch-size",
        type=_positive,
        default=1,
        metavar="B",
        help="parallel envs (lerobot's --eval.batch_size; default 1)",
    )
    p.add_argument("--device", default="auto", help="cuda / cpu / auto (default: cuda if available)")
    p.add_argument("--env-type", default="libero", help="lerobot --env.type (default libero)")
    p.add_argument(
        "--lerobot-eval",
        default="lerobot-eval",
        metavar="CMD",
        help="the evaluation command, split like a shell line (default lerobot-eval)",
    )
    p.add_argument(
        "--eval-arg",
        action="append",
        default=[],
        metavar="ARG",
        help="one more lerobot-eval argument, e.g. --eval-arg=--env.max_parallel_tasks=1 (repeatable)",
    )
    p.add_argument(
        "--latency-iters",
        type=_positive,
        default=10,
        metavar="N",
        help="timed runs per row for the latencies (default 10)",
    )


def _names(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise CLIError("no suite given")
    return list(dict.fromkeys(names))


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise CLIError(f"{text!r} is not an integer") from None
    if value < 1:
        raise CLIError(f"{text!r} must be at least 1")
    return value


def grid_rows(methods: list[str], ratios: list[float], baseline: bool) -> list[dict[str, Any]]:
    """``[{"row": name, "method": m | None, "ratio": r}]``, the unpruned row first."""
    rows = [{"row": BASELINE, "method": None, "ratio": 0.0}] if baseline else []
    return rows + [{"row": f"{m}_r{r:g}", "method": m, "ratio": r} for m in methods for r in ratios]


def _pruning_fields(row: dict[str, Any]) -> dict[str, Any]:
    return {"ratio": row["ratio"], **({"method": row["method"]} if row["method"] else {})}


def _write_atomic(path: Path, data: Any) -> None:
    """Write JSON so that an interruption leaves either no file or the whole file (resume relies on it)."""
    partial = path.with_name(path.name + ".partial")
    write_json(partial, data)
    os.replace(partial, path)


def run_cell(args: argparse.Namespace, checkpoint: Path, suite: str, row: str, cell: Path) -> dict[str, Any]:
    """One lerobot-eval run of ``checkpoint`` on ``suite``; its result (success %), also saved in ``cell``."""
    run_dir = cell / "run"
    shutil.rmtree(run_dir, ignore_errors=True)  # an interrupted earlier attempt
    cell.mkdir(parents=True, exist_ok=True)
    command = [
        *shlex.split(args.lerobot_eval),
        f"--policy.path={checkpoint}",
        f"--policy.device={args.device}",
        f"--env.type={args.env_type}",
        f"--env.task={suite}",
        f"--eval.n_episodes={args.episodes}",
        f"--eval.batch_size={args.batch_size}",
        f"--output_dir={run_dir}",
        f"--job_name={suite}_{row}",
        *args.eval_arg,
    ]
    print(f"[{suite} / {row}] {shlex.join(command)}", flush=True)
    with open(cell / "eval.log", "w") as log:
        code = subprocess.call(command, stdout=log, stderr=subprocess.STDOUT)
    info_path = run_dir / "eval_info.json"
    if code != 0 or not info_path.is_file():
        raise CLIError(
            f"lerobot-eval failed on {suite} / {row} (exit {code}); its log: {cell / 'eval.log'}",
            prog="geoscaffold libero-table",
        )
    overall = json.loads(info_path.read_text())["overall"]
    result = {
        "suite": suite,
        "row": row,
        "pc_success": overall["pc_success"],
        "n_episodes": overall["n_episodes"],
        "eval_s": overall.get("eval_s"),
        "command": shlex.join(command),
        "settings": _settings(args),
    }
    _write_atomic(cell / "result.json", result)
    return result


def _settings(args: argparse.Namespace) -> dict[str, Any]:
    """What a finished cell must share with this run to be reused."""
    checkpoint = str(args.checkpoint.resolve())
    return {"episodes": args.episodes, "env_type": args.env_type, "checkpoint": checkpoint}


def _finished(args: argparse.Namespace, path: Path) -> dict[str, Any]:
    result = json.loads(path.read_text())
    if result.get("settings") != _settings(args):
        raise CLIError(f"{path} was run with {result.get('settings')}, this run asks for {_settings(args)}: "
                       "use another --out (or delete that folder) to start a new table",
                       prog="geoscaffold libero-table")
    return result


def measure_latency(args: argparse.Namespace, rows: list[dict[str, Any]], out: Path) -> dict[str, dict]:
    """``{row: {"prefill_ms", "total_ms", ...}}``, measured once per row and cached in ``out/latency``."""
    cache = out / "latency"
    cache.mkdir(exist_ok=True)
    device = _device_name(args.device)
    latency = {}
    for r in rows:  # a cached row is reused only if it was measured on this device
        path = cache / f"{r['row']}.json"
        if path.is_file() and (measured := json.loads(path.read_text())).get("device") == device:
            latency[r["row"]] = measured
    todo = [r for r in rows if r["row"] not in latency]
    if not todo:
        return latency
    from geoscaffold_kernels.cli._policy import integration, load_checkpoint

    integ = integration()
    from geoscaffold_kernels.lerobot_tools.timing import time_stages

    dtype = json.loads((args.checkpoint / "config.json").read_text()).get("dtype", "float32")
    policy, _ = load_checkpoint(args.checkpoint, device=args.device, dtype=dtype)
    inputs = integ.inputs.make_batch(policy, 1, seed=0)["model_inputs"]
    for r in todo:
        print(f"[latency / {r['row']}] {args.latency_iters} runs on {args.device}", flush=True)
        handle = integ.enable_pruning(policy, **_pruning_fields(r)) if r["method"] else None
        try:
            stages = time_stages(policy, inputs, warmup=2, iters=args.latency_iters)
        finally:
            if handle is not None:
                handle.disable()
        latency[r["row"]] = {**stages, "device": device, "dtype": dtype, "batch": 1}
        _write_atomic(cache / f"{r['row']}.json", latency[r["row"]])
    return latency


def _device_name(device: str) -> str:
    import torch

    return torch.cuda.get_device_name(device) if device.startswith("cuda") else "cpu"


def build_table(
    rows: list[dict[str, Any]],
    suites: list[str],
    results: dict[tuple[str, str], dict],
    latency: dict[str, dict],
) -> tuple[list[str], list[list[Any]]]:
    """Columns and rows of the table: success % per suite, their average, prefill / total ms."""
    columns = ["method", "ratio", *suites, "average", "prefill_ms", "total_ms"]
    table = []
    for r in rows:
        success = [results[(s, r["row"])]["pc_success"] if (s, r["row"]) in results else None for s in suites]
        done = [v for v in success if v is not None]
        average = sum(done) / len(done) if len(done) == len(suites) else None
        lat = latency.get(r["row"], {})
        table.append(
            [
                r["method"] or BASELINE,
                r["ratio"],
                *success,
                average,
                lat.get("prefill_ms"),
                lat.get("total_ms"),
            ]
        )
    return columns, table


def run(args: argparse.Namespace) -> int:
    from geoscaffold_kernels.cli._plugin import import_plugin

    wrapping = import_plugin("checkpoint")
    args.device = resolve_device(args.device)
    out = out_dir(args.out)
    rows = grid_rows(args.methods, args.ratios, args.baseline)
    wrapped: dict[str, Path] = {}
    for r in rows:
        dst = out / "checkpoints" / r["row"]
        if not (dst / "config.json").is_file():
            wrapping.wrap_checkpoint(args.checkpoint, dst, overwrite=True, **_pruning_fields(r))
        wrapped[r["row"]] = dst
    latency = measure_latency(args, rows, out)
    results: dict[tuple[str, str], dict] = {}
    for suite in args.suites:
        for r in rows:
            cell = out / "cells" / suite / r["row"]
            if (cell / "result.json").is_file():
                results[(suite, r["row"])] = _finished(args, cell / "result.json")
            else:
                results[(suite, r["row"])] = run_cell(args, wrapped[r["row"]], suite, r["row"], cell)
    from geoscaffold_kernels.markdown import render_table

    columns, table = build_table(rows, args.suites, results, latency)
    summary = {
        "title": f"{args.env_type} success (%) per suite, {args.episodes} episodes per task; latency of one "
        "sample_actions call (ms, batch 1)",
        "card": _device_name(args.device),
        "checkpoint": str(args.checkpoint.resolve()),
        "command": shlex.join(["geoscaffold", *getattr(args, "_argv", sys.argv[1:])]),
        "columns": columns,
        "rows": table,
        "cells": [results[(s, r["row"])] for s in args.suites for r in rows],
        "latency": latency,
    }
    (out / "table.md").write_text(render_table(summary) + "\n")
    write_json(out / "table.json", summary)
    print(format_table(columns, table, floatfmt=".1f"))
    print(f"wrote {out / 'table.md'} and {out / 'table.json'}")
    return 0
