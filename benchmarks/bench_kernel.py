"""Selection latency on a GPU: fused Triton kernel vs the PyTorch path vs FastV in plain torch vs the oracle.

    python benchmarks/bench_kernel.py --out benchmarks/results [--config best_config.json]

Medians of ``triton.testing.do_bench`` (plain launches) and ``do_bench_cudagraph`` (graph replays), bf16
attention ``[B, 8, Tq, V*T]``, keep = 20% of each view. GB/s counts the attention bytes read once, against
a measured device-to-device copy (bytes read + written). The kernel runs with ``--config`` (a
``LaunchConfig`` JSON as ``tune_kernel.py`` writes it), else the card's default from
``geoscaffold_kernels/launch_configs.json``; the results file records the configuration under ``launch_config``. Writes ``kernel_<card>.json`` (the generic
results form read by ``benchmarks/report.py``) and prints the table.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import torch
from triton.testing import do_bench, do_bench_cudagraph

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
import reference
from geoscaffold_kernels import keep_count, select
from geoscaffold_kernels.launch_config import LaunchConfig, current_config, load_config, use_config
from geoscaffold_kernels.provenance import provenance

# (B, V, Tq, grid): the grid of shapes, the headline shape (pi0.5 at B = 1) first
SHAPES = [(B, V, Tq, grid) for B in (1, 8, 64) for V in (3, 2) for Tq in (200, 48) for grid in ((16, 16), (24, 24))]
H = 8


def fastv_torch(attn: torch.Tensor, keep: int, V: int) -> torch.Tensor:
    """FastV selection as the paper's baseline does it: mean, topk, sort."""
    B, _, _, VT = attn.shape
    scores = attn.float().mean(dim=(1, 2)).reshape(B, V, VT // V)
    top = scores.topk(keep, dim=-1).indices.sort(dim=-1).values
    return (top + (torch.arange(V, device=attn.device) * (VT // V))[:, None]).reshape(B, V * keep)


def copy_bandwidth() -> float:
    src = torch.empty(1 << 28, dtype=torch.float32, device="cuda")  # 1 GiB
    dst = torch.empty_like(src)
    ms = do_bench(lambda: dst.copy_(src), warmup=50, rep=300, return_mode="median")
    return 2 * src.numel() * 4 / (ms * 1e-3) / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument("--quick", action="store_true", help="fewer shapes and repetitions")
    parser.add_argument("--config", default=None, help="LaunchConfig JSON (default: the card's default)")
    args = parser.parse_args()
    if not torch.cuda.is_available():
        raise SystemExit("bench_kernel.py needs a CUDA GPU")
    config = load_config(args.config) if args.config else current_config(torch.device("cuda"))
    with use_config(config):
        run(args, config)


def run(args: argparse.Namespace, config: LaunchConfig) -> None:
    header = provenance("cuda")
    card = header["card"]
    copy_gbs = copy_bandwidth()
    print(f"{card}: device-to-device copy {copy_gbs:.0f} GB/s (read + write)", flush=True)
    rows: list[dict] = []
    shapes = SHAPES[:3] if args.quick else SHAPES
    columns = ["B", "V", "Tq", "grid", "keep", "parity", "fused", "fused_graph", "torch_path", "torch_path_graph",
               "fastv_torch", "fastv_graph", "oracle_cpu", "fused_GBps", "copy_frac", "graph_copy_frac",
               "speedup_vs_torch_path", "graph_speedup"]
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / ("kernel_" + card.replace(" ", "_").replace("/", "_") + ".json")
    for B, V, Tq, grid in shapes:
        T = grid[0] * grid[1]
        keep = keep_count(T, 0.8)
        g = torch.Generator(device="cuda").manual_seed(0)
        attn = torch.randn(B, H, Tq, V * T, device="cuda", generator=g).softmax(-1).to(torch.bfloat16)
        qmask = torch.ones(B, Tq, dtype=torch.bool, device="cuda")
        qmask[:, Tq * 3 // 4:] = False  # padded prompts
        kw = {"keep": keep, "grid": grid, "num_views": V, "query_mask": qmask, "check_finite": False}

        def fused(attn=attn, kw=kw):
            return select(attn, backend="triton", **kw)

        def torch_path(attn=attn, kw=kw):
            return select(attn, backend="torch", **kw)

        def fastv(attn=attn, keep=keep, V=V):
            return fastv_torch(attn, keep, V)

        parity = bool(torch.equal(fused(), torch_path()))  # recorded, not asserted: timings still come back
        t = {}
        t["fused"] = do_bench(fused, warmup=25, rep=100, return_mode="median")
        t["fused_graph"] = do_bench_cudagraph(fused, rep=100, return_mode="median")
        t["torch_path"] = do_bench(torch_path, warmup=5, rep=50, return_mode="median")
        try:
            t["torch_path_graph"] = do_bench_cudagraph(torch_path, rep=50, return_mode="median")
        except Exception as exc:  # noqa: BLE001  (a capture failure of the fallback path must not lose the row)
            print(f"torch path graph capture failed: {type(exc).__name__}: {exc}", flush=True)
        t["fastv_torch"] = do_bench(fastv, warmup=25, rep=100, return_mode="median")
        t["fastv_graph"] = do_bench_cudagraph(fastv, rep=100, return_mode="median")
        if B == 1 and Tq == 200 and grid == (16, 16):
            cpu_attn, cpu_mask = attn.cpu(), qmask.cpu()
            start = time.perf_counter()
            expected = reference.select(cpu_attn, query_mask=cpu_mask, keep=keep, grid=grid, num_views=V)
            t["oracle_cpu"] = (time.perf_counter() - start) * 1e3
            parity = parity and bool(torch.equal(fused().cpu(), expected))
        gbs = attn.numel() * attn.element_size() / (t["fused"] * 1e-3) / 1e9
        row = dict(B=B, V=V, Tq=Tq, grid=f"{grid[0]}x{grid[1]}", keep=keep, parity=parity,
                   **{k: round(v * 1e3, 2) for k, v in t.items()},  # microseconds
                   fused_GBps=round(gbs, 1), copy_frac=round(gbs / copy_gbs, 3),
                   graph_copy_frac=round(gbs * t["fused"] / t["fused_graph"] / copy_gbs, 3),
                   speedup_vs_torch_path=round(t["torch_path"] / t["fused_graph"], 1),
                   graph_speedup=round(t["torch_path_graph"] / t["fused_graph"], 1) if "torch_path_graph" in t else "")
        rows.append(row)
        print(row, flush=True)
        result = {
            "title": "Selection latency, microseconds (median), bf16 attention, H=8, keep 20%",
            **header,
            "launch_config": config.as_dict(),
            "notes": f"device-to-device copy {copy_gbs:.0f} GB/s; parity = fused kernel == PyTorch path (and == "
                     "oracle where oracle_cpu is timed); fused_GBps = attention bytes / fused time; *_graph = "
                     "CUDA-graph replay; oracle_cpu = loop oracle on the host CPU; copy_frac / graph_copy_frac = "
                     "fused_GBps of the plain launch / of the graph replay over the copy bandwidth; "
                     "speedup_vs_torch_path = torch_path / fused_graph; graph_speedup = torch_path_graph / "
                     "fused_graph (both replayed)",
            "columns": columns,
            "rows": [[r.get(c, "") for c in columns] for r in rows],
        }
        path.write_text(json.dumps(result, indent=1))  # after every shape: a killed run keeps what it measured
    print("\n" + " | ".join(columns))
    for r in rows:
        print(" | ".join(str(r.get(c, "")) for c in columns))
    if not all(r["parity"] for r in rows):
        raise SystemExit("kernel and PyTorch path disagree on some shape (parity column)")

if __name__ == "__main__":
    main()
