"""Per-stage latency of lerobot's pi0.5 with and without physical visual-token pruning (paper Table 1 style).

Full-size pi0.5 (gemma_2b + gemma_300m + SigLIP-so400m) with random weights in bfloat16, 3 camera slots
(slot 2 masked) and 200 language tokens (60 valid), B = 1 and B = 8. For unpruned, FastV and GeoScaffold
at R = 0.8 / 0.875 / 0.9 it reports image encode, prefill, denoise (10 steps) and total ms, with the
prefill run eagerly and replayed from a CUDA graph, plus GeoScaffold with ``drop_padding`` (its graph is
captured under the batch's pinned plan, ``PruningHandle.pin_drop_plan``). In the same run
it rebuilds the "ideal" pruned loop of ``/work/shared/gpu/ANCHORS.md`` (a bare loop over the decoder layers
with a fixed kept set: first ``keep`` tokens of each view + all text) eager and graph-captured, and times
the selection op alone, so every comparison is on the same card and the same run.

    python benchmarks/bench_policy.py --out benchmarks/results                # GPU, full size (~4 min)
    python benchmarks/bench_policy.py --size tiny --device cpu --out /tmp/x   # smoke test on CPU

Writes ``<out>/policy_<card>.json``: ``{"title", "card", "torch", "triton", "cuda", "date", "command",
"columns", "rows", "tables": [{"title", "columns", "rows"}, ...]}``. Each section runs in its own
try/except: a failure prints its traceback and the run goes on.
"""

from __future__ import annotations

import argparse
import json
import re
import time
import traceback
from pathlib import Path
from typing import Any

import torch

RATIOS = (0.8, 0.875, 0.9)
POLICY_COLUMNS = ["batch", "method", "ratio", "prefill_mode", "prefix_tokens_after_K", "encode_ms", "prefill_ms",
                  "denoise_ms", "total_ms", "prefill_speedup", "total_speedup", "max_abs_diff_vs_eager"]
IDEAL_COLUMNS = ["batch", "variant", "ratio", "mode", "tokens_after_K", "prefill_ms", "speedup_vs_full"]
SELECT_COLUMNS = ["batch", "method", "ratio", "attn_shape", "mode", "ms"]


def _slug(card: str) -> str:
    name = card.lower().replace("nvidia", "")
    match = re.search(r"(h100|h200|a100|l40s|b200|gh200)", name)
    return match.group(1) if match else (re.sub(r"[^a-z0-9]+", "_", name).strip("_") or "gpu")


def _section(name: str, fn: Any, *args: Any, **kwargs: Any) -> Any:
    print(f"\n== {name}", flush=True)
    t0 = time.perf_counter()
    try:
        out = fn(*args, **kwargs)
        print(f"   done in {time.perf_counter() - t0:.1f}s", flush=True)
        return out
    except Exception:  # noqa: BLE001  (a benchmark section must never stop the others)
        traceback.print_exc()
        print(f"   FAILED after {time.perf_counter() - t0:.1f}s; continuing", flush=True)
        return None


def _graph(fn: Any, warmup: int = 3) -> tuple[torch.cuda.CUDAGraph, Any]:
    """Capture ``fn()`` in a CUDA graph after ``warmup`` runs on a side stream; returns (graph, outputs)."""
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):
        for _ in range(warmup):
            fn()
    torch.cuda.current_stream().wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        out = fn()
    return graph, out


# ---------------------------------------------------------------------------------------------------------
# Policy-level stages
# ---------------------------------------------------------------------------------------------------------
def bench_policy(policy: Any, batch_size: int, args: argparse.Namespace, device: torch.device) -> list[list]:
    from geoscaffold_kernels.integrations.lerobot import enable_pruning
    from geoscaffold_kernels.lerobot_tools.inputs import make_batch
    from geoscaffold_kernels.lerobot_tools.timing import StageRunner, measure, time_stages

    text_len = min(200, policy.config.tokenizer_max_length)
    batch = make_batch(policy, batch_size, 3, (2,), [min(60, text_len)] * batch_size, seed=0, max_length=text_len)
    inputs = batch["model_inputs"]
    warmup, iters = (1, 3) if batch_size > 1 or args.quick else (2, 5)
    variants: list[tuple[str, float | None, dict[str, Any]]] = [("unpruned", None, {})]
    for method in ("fastv", "geoscaffold"):
        variants += [(method, r, {"ratio": r, "method": method}) for r in RATIOS]
    variants.append(("geoscaffold+drop_padding", 0.8, {"ratio": 0.8, "method": "geoscaffold", "drop_padding": True}))
    rows: list[list] = []
    base: dict[str, dict[str, float]] = {}
    for name, ratio, kwargs in variants:
        handle = enable_pruning(policy, **kwargs) if kwargs else None
        try:
            runner = StageRunner(policy, inputs)
            eager_actions = runner.total()
            stages = time_stages(policy, inputs, warmup=warmup, iters=iters)
            after_k = handle.last_lengths[-1] if handle is not None else None
            modes = [("eager", stages, 0.0)]
            if device.type == "cuda":
                if kwargs.get("drop_padding"):  # its per-batch plan is a host read: pin this batch's plan
                    handle.pin_drop_plan(handle.last_drop_plan)
                # the prefill replayed from a CUDA graph; encode and denoise stay eager. Without no_grad the
                # captured prefill and the denoise after it keep their autograd graphs alive (every
                # activation, SigLIP's included): at B = 8 that filled an 80 GB H100 (2026-12-15)
                try:
                    with torch.no_grad():
                        prefix = runner.encode()
                        prefill_kwargs = runner.prefill_inputs(prefix)
                        pwe = policy.model.paligemma_with_expert
                        graph, (_, cache) = _graph(lambda fwd=pwe.forward, kw=prefill_kwargs: fwd(**kw))
                        graph.replay()
                        graph_actions = runner.denoise(prefix[1], cache)
                        diff = float((graph_actions.float() - eager_actions.float()).abs().max())
                        prefill_ms = measure(graph.replay, device=device, warmup=warmup, iters=max(iters, 10))
                        graphed = dict(stages, prefill_ms=prefill_ms,
                                       total_ms=stages["encode_ms"] + prefill_ms + stages["denoise_ms"])
                        modes.append(("cuda_graph", graphed, diff))
                        del graph, cache
                except Exception:  # noqa: BLE001
                    traceback.print_exc()
                    print(f"   [{name} R={ratio} B={batch_size}] CUDA-graph prefill failed; eager row kept")
            for mode, result, diff in modes:
                if name == "unpruned":
                    base[mode] = result
                ref = base.get(mode, result)
                rows.append([batch_size, name, ratio, mode, after_k, *(round(result[k], 3) for k in
                             ("encode_ms", "prefill_ms", "denoise_ms", "total_ms")),
                             round(ref["prefill_ms"] / result["prefill_ms"], 3),
                             round(ref["total_ms"] / result["total_ms"], 3), diff])
                print("   ", rows[-1], flush=True)
        finally:
            if handle is not None:
                handle.disable()
    return rows


# ---------------------------------------------------------------------------------------------------------
# The "ideal" pruned loop of ANCHORS.md
# ---------------------------------------------------------------------------------------------------------
def bench_ideal(policy: Any, batch_size: int, args: argparse.Namespace, device: torch.device) -> list[list]:
    from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d
    from transformers.cache_utils import DynamicCache

    from geoscaffold_kernels import keep_count
    from geoscaffold_kernels.integrations.lerobot.config import LENGTH_MULTIPLE
    from geoscaffold_kernels.lerobot_tools.inputs import make_batch
    from geoscaffold_kernels.lerobot_tools.timing import StageRunner, measure

    model = policy.model
    backbone = model.paligemma_with_expert.paligemma.model.language_model
    text_len = min(200, policy.config.tokenizer_max_length)
    batch = make_batch(policy, batch_size, 3, (2,), [min(60, text_len)] * batch_size, seed=0, max_length=text_len)
    with torch.no_grad():
        embs, pad, att = StageRunner(policy, batch["model_inputs"]).encode()
    mask = prepare_attention_masks_4d(make_att_2d_masks(pad, att))
    pos = torch.cumsum(pad, dim=1) - 1
    hidden0 = embs.to(backbone.layers[0].self_attn.q_proj.weight.dtype)
    vision = model.paligemma_with_expert.paligemma.config.vision_config
    tokens = (vision.image_size // vision.patch_size) ** 2
    vis = 3 * tokens

    def loop(kept: torch.Tensor | None, kept0: torch.Tensor | None = None) -> Any:
        h, p, m = hidden0, pos, mask
        if kept0 is not None:  # drop padding before layer 0 (kept is then relative to kept0)
            h, p, m = h[:, kept0], p[:, kept0], m[:, :, kept0][:, :, :, kept0]
        cos, sin = backbone.rotary_emb(h, p)
        cache = DynamicCache()
        for i, layer in enumerate(backbone.layers):
            if i == 2 and kept is not None:
                h, p, m = h[:, kept], p[:, kept], m[:, :, kept][:, :, :, kept]
                cos, sin = backbone.rotary_emb(h, p)
            h = layer(h, attention_mask=m, position_ids=p, past_key_values=cache, use_cache=True,
                      position_embeddings=(cos, sin))
        return h, cache

    def first_keep(views: int, keep: int, text_start: int, text_len: int) -> torch.Tensor:
        return torch.cat([torch.arange(v * tokens, v * tokens + keep) for v in range(views)]
                         + [torch.arange(text_start, text_start + text_len)]).to(device)

    total = hidden0.shape[1]
    valid_text = int(pad[0, vis:].sum())
    drop_text = min(total - vis, -(-(2 * tokens + valid_text) // 32) * 32 - 2 * tokens)  # as drop_padding rounds
    kept0 = first_keep(2, tokens, vis, drop_text)  # camera slot 2 is the masked one
    cases: list[tuple[str, float | None, Any, Any]] = [("full", None, None, None)]
    cases += [("ideal_first_keep", r, first_keep(3, keep_count(tokens, r), vis, total - vis), None) for r in RATIOS]
    # The same at the length the integration runs (rounded up to LENGTH_MULTIPLE; the extra tokens here are
    # simply more of view 0: only the shape matters for time).
    for r in RATIOS:
        keep = keep_count(tokens, r)
        extra = -(3 * keep + total - vis) % LENGTH_MULTIPLE
        if extra:
            kept = torch.cat([torch.arange(keep + extra).to(device), first_keep(3, keep, vis, total - vis)[keep:]])
            cases.append((f"ideal_first_keep_x{LENGTH_MULTIPLE}", r, kept, None))
    cases += [("full_drop_padding", None, None, kept0),
              ("ideal_first_keep_drop_padding", 0.8, first_keep(2, keep_count(tokens, 0.8), 2 * tokens, drop_text),
               kept0)]
    rows: list[list] = []
    full_ms: dict[str, float] = {}
    for name, ratio, kept, k0 in cases:
        after = kept.numel() if kept is not None else (k0.numel() if k0 is not None else total)
        with torch.no_grad():
            modes = [("eager", lambda kept=kept, k0=k0: loop(kept, k0))]
            if device.type == "cuda":
                graph, _ = _graph(lambda kept=kept, k0=k0: loop(kept, k0))
                modes.append(("cuda_graph", graph.replay))
            for mode, fn in modes:
                ms = measure(fn, device=device, warmup=3, iters=10 if not args.quick else 3)
                if name == "full":
                    full_ms[mode] = ms
                rows.append([batch_size, name, ratio, mode, after, round(ms, 3), round(full_ms.get(mode, ms) / ms, 3)])
                print("   ", rows[-1], flush=True)
    return rows


# ---------------------------------------------------------------------------------------------------------
# The selection op alone
# ---------------------------------------------------------------------------------------------------------
def bench_select(batch_size: int, args: argparse.Namespace, device: torch.device) -> list[list]:
    from geoscaffold_kernels import keep_count, select
    from geoscaffold_kernels.lerobot_tools.timing import measure

    shape = (batch_size, 8, 200, 3 * 256)
    attn = torch.rand(shape, device=device).softmax(-1)
    query_mask = torch.arange(200, device=device)[None].expand(batch_size, -1) < 60
    rows: list[list] = []
    for method in ("fastv", "geoscaffold"):
        for ratio in (0.8, 0.9):
            keep = keep_count(256, ratio)

            def run(keep: int = keep, method: str = method) -> torch.Tensor:
                return select(attn, keep=keep, grid=(16, 16), num_views=3, method=method, query_mask=query_mask,
                              check_finite=False)  # as the integration calls it: no host sync

            modes = [("eager", run)]
            if device.type == "cuda":
                graph, _ = _graph(run)
                modes.append(("cuda_graph", graph.replay))
            for mode, fn in modes:
                ms = measure(fn, device=device, warmup=3, iters=20 if not args.quick else 3)
                rows.append([batch_size, method, ratio, list(shape), mode, round(ms, 4)])
                print("   ", rows[-1], flush=True)
    return rows


def _print_table(title: str, columns: list[str], rows: list[list]) -> None:
    print(f"\n{title}")
    cells = [columns] + [["" if v is None else (f"{v:.3g}" if isinstance(v, float) else str(v)) for v in row]
                         for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(columns))]
    for r in cells:
        print("  ".join(c.rjust(w) for c, w in zip(r, widths)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    parser.add_argument("--size", choices=("tiny", "small", "full"), default="full")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--dtype", choices=("bfloat16", "float32"), default="bfloat16")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--quick", action="store_true", help="fewer timed iterations")
    parser.add_argument("--config", default=None,
                        help="LaunchConfig JSON of the selection kernel (default: the card's default)")
    args = parser.parse_args(argv)
    from geoscaffold_kernels.launch_config import current_config, load_config, use_config

    device = torch.device(args.device)
    config = load_config(args.config) if args.config else current_config(device)
    with use_config(config):
        return run(args, device, config)


def run(args: argparse.Namespace, device: torch.device, config: Any) -> int:
    """Every section; ``config`` is the selection kernel's launch configuration (recorded in the results)."""
    from geoscaffold_kernels.provenance import provenance

    started = time.perf_counter()
    header = provenance(device)
    card = header["card"] if device.type == "cuda" else "cpu"
    print(f"card: {card}  size: {args.size}  dtype: {args.dtype}  torch {header['torch']}  triton "
          f"{header['triton']}  cuda {header['cuda']}", flush=True)
    title = (f"pi0.5 ({args.size}, {args.dtype}, random weights) per-stage latency, 3 camera slots (1 masked), "
             f"200 text tokens (60 valid), 10 denoise steps, anchor layer K=2. eager rows: total = sample_actions "
             f"end to end; cuda_graph rows: prefill = CUDA-graph replay, total = encode + prefill + denoise medians")
    policy_rows: list[list] = []
    ideal_rows: list[list] = []
    select_rows: list[list] = []
    result = {
        "title": title, **header, "card": card, "launch_config": config.as_dict(),
        "columns": POLICY_COLUMNS, "rows": policy_rows,
        "tables": [
            {"title": title, "columns": POLICY_COLUMNS, "rows": policy_rows},
            {"title": "ideal pruned prefill loop (ANCHORS.md recipe): layers 0-1 on all tokens, 2.. on the first "
                      "keep tokens of each view + all text", "columns": IDEAL_COLUMNS, "rows": ideal_rows},
            {"title": "selection op alone on [B, 8, 200, 768] attention, grid 16x16, 3 views",
             "columns": SELECT_COLUMNS, "rows": select_rows},
        ],
    }
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"policy_{_slug(card)}.json"

    def save() -> None:  # after every section, so a run stopped at its time limit keeps what it measured
        path.write_text(json.dumps(result, indent=1))

    for batch_size in args.batch_sizes:
        select_rows += _section(f"selection op B={batch_size}", bench_select, batch_size, args, device) or []
    save()
    from geoscaffold_kernels.lerobot_tools.build import build_pi05

    policy = _section("build pi0.5", build_pi05, args.size, dtype=args.dtype, device=str(device), seed=0)
    if policy is not None:
        for batch_size in args.batch_sizes:
            ideal_rows += _section(f"ideal loop B={batch_size}", bench_ideal, policy, batch_size, args,
                                   device) or []
            save()
            policy_rows += _section(f"policy stages B={batch_size}", bench_policy, policy, batch_size, args,
                                    device) or []
            save()
    for table in result["tables"]:
        _print_table(table["title"], table["columns"], table["rows"])
    print(f"\nwrote {path} in {time.perf_counter() - started:.0f}s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
