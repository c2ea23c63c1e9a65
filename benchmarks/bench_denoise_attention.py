"""The action expert's attention over the prefix, alone: how its cost depends on the prefix length's alignment.

A diagnostic for the B = 1 denoise loop (no targets, nothing in the README's tables). Session 45's profile of
the replayed call (``benchmarks/results/profile_h200.json``) shows both of the expert attention's products on
CUTLASS ``*_align2`` kernels: the unpruned suffix attends to ``968 + 50 = 1018`` keys, a length that is not a
multiple of 8, so cuBLAS may not pick its 16-byte-aligned kernels for ``attn_weights @ value`` and ``query @
key^T``. 10.9 and 5.8 us per layer and step unpruned, 7.1 and 5.4 us at R = 0.8: 3.0 and 2.1 ms of a ~30 ms
call. This times that one attention, as transformers' ``eager_attention_forward`` runs it for lerobot (one
key/value head repeated to 8, float32 softmax), replayed from a CUDA graph like the whole-call graph replays it,
in these forms, each over the same prefix + suffix:

- ``eager``: as lerobot runs it, over ``L = P + S`` keys;
- ``padded8`` / ``padded64``: keys and values padded with zeros to a multiple of 8 / 64 and the padding masked
  with the dtype's minimum (it gets probability exactly 0, so only the products' summation order can differ);
- ``folded``: the 8 query heads folded into one ``[H * S, Dh]`` operand against the single key/value head (the
  same dot products, no ``repeat_kv`` copy, two plain GEMMs instead of two batched ones);
- ``sdpa``: ``torch.nn.functional.scaled_dot_product_attention`` with the same additive mask;
- ``eager_cat``: ``eager`` with the concatenation of the prefix cache and the suffix's keys and values that
  precedes it in every layer and step (the forms above start from the concatenated keys);
- ``fused``: ``geoscaffold_kernels.expert_attention`` (``capture_sample_actions(fuse_attention=True)``), which
  reads the prefix and the suffix where they lie: compare it with ``eager_cat``;
- ``fused_best``: the fastest of its launch configurations ``--fused-configs`` (``fused_config`` says which):
  what tuning the kernel's blocks, splits and warps could give.

For each form it gives the median replay time and the largest difference to ``eager`` (0 means bit-identical on
these inputs). Prefix lengths come from ``bench_e2e.SHAPES``: unpruned, GeoScaffold at each ``--ratios`` (kept
visual tokens per view times slots, plus the padded text) and with ``drop_padding`` (visible slots, valid text).

    python benchmarks/bench_denoise_attention.py --out OUT                       # GPU, bf16
    python benchmarks/bench_denoise_attention.py --device cpu --out /tmp/x       # CPU smoke (float32, timed eagerly)

Writes ``<out>/attention_<card>.json`` (CPU: ``attention_cpu.json``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_e2e import SHAPES
from bench_policy import _slug

from geoscaffold_kernels.api import keep_count

TOKENS_PER_VIEW = 256  # pi0.5's SigLIP: a 16 x 16 patch grid per camera
FORMS = ("eager", "padded8", "padded64", "folded", "sdpa", "eager_cat", "fused", "fused_best")
# expert_attention launch configurations fused_best tries per prefix length: block_m x block_n x splits x num_warps
# [x value_split] (0: the launcher's default; splits 1: one launch, the partial kernel writes the output;
# value_split 2 / 4: the value columns shared by that many programs)
FUSED_CONFIGS = ("64x32x0x8", "64x64x0x8", "32x32x0x4", "32x64x0x4", "16x64x0x4", "16x32x0x4", "64x32x1x8",
                 "32x64x1x4", "16x64x1x4", "32x32x2x4", "64x32x0x4x2", "64x64x0x4x2", "32x64x0x4x2", "64x32x1x4x2",
                 "32x32x0x4x4", "64x64x1x4x4")


def prefix_lengths(ratios: list[float]) -> list[tuple[str, str, int]]:
    """``(shape, method, P)`` for every shape of ``bench_e2e.SHAPES``: the prefix length the suffix attends to."""
    rows = []
    for shape, (slots, masked, valid_text, text) in SHAPES.items():
        rows.append((shape, "unpruned", slots * TOKENS_PER_VIEW + text))
        for ratio in ratios:
            keep = keep_count(TOKENS_PER_VIEW, ratio)
            rows.append((shape, f"geoscaffold@{ratio:g}", slots * keep + text))
            if ratio == ratios[0]:
                rows.append((shape, f"geoscaffold+drop_padding@{ratio:g}",
                             (slots - len(masked)) * keep + valid_text))
    return rows


def attention_inputs(batch: int, heads: int, prefix: int, suffix: int, head_dim: int, dtype: torch.dtype,
                     device: torch.device, seed: int = 0) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Random ``query: [B, H, S, Dh]``, ``key`` / ``value: [B, 1, P + S, Dh]`` and lerobot's additive mask
    ``[B, 1, S, P + S]`` (the prefix and the suffix visible to every suffix query, as pi0.5's action tokens)."""
    generator = torch.Generator().manual_seed(seed)
    length = prefix + suffix

    def draw(*shape: int) -> Tensor:
        return torch.randn(*shape, generator=generator).to(device=device, dtype=dtype)

    mask = torch.zeros(batch, 1, suffix, length, device=device, dtype=dtype)
    return draw(batch, heads, suffix, head_dim), draw(batch, 1, length, head_dim), draw(batch, 1, length, head_dim), mask


def eager(query: Tensor, key: Tensor, value: Tensor, mask: Tensor) -> Tensor:
    """transformers' ``eager_attention_forward`` math for one key/value head: ``[B, H, S, Dh]``."""
    heads, scaling = query.shape[1], query.shape[-1] ** -0.5
    key = key.expand(-1, heads, -1, -1).reshape(key.shape[0], heads, *key.shape[2:])  # repeat_kv
    value = value.expand(-1, heads, -1, -1).reshape(value.shape[0], heads, *value.shape[2:])
    weights = torch.matmul(query, key.transpose(2, 3)) * scaling + mask
    weights = F.softmax(weights, dim=-1, dtype=torch.float32).to(query.dtype)
    return torch.matmul(weights, value)


def padded(multiple: int) -> Callable[[Tensor, Tensor, Tensor, Tensor], Tensor]:
    """:func:`eager` over keys / values zero-padded to a multiple of ``multiple``, the padding masked."""
    def run(query: Tensor, key: Tensor, value: Tensor, mask: Tensor) -> Tensor:
        extra = -key.shape[-2] % multiple
        key = F.pad(key, (0, 0, 0, extra))
        value = F.pad(value, (0, 0, 0, extra))
        mask = F.pad(mask, (0, extra), value=torch.finfo(mask.dtype).min)
        return eager(query, key, value, mask)
    return run


def folded(query: Tensor, key: Tensor, value: Tensor, mask: Tensor) -> Tensor:
    """The same attention with the query heads folded into rows: ``[B, 1, H * S, Dh] @ [B, 1, Dh, L]``."""
    batch, heads, suffix, head_dim = query.shape
    rows = query.reshape(batch, 1, heads * suffix, head_dim)
    weights = torch.matmul(rows, key.transpose(2, 3)) * head_dim ** -0.5
    weights = weights.view(batch, heads, suffix, -1) + mask
    weights = F.softmax(weights, dim=-1, dtype=torch.float32).to(query.dtype)
    return torch.matmul(weights.view(batch, 1, heads * suffix, -1), value).view(batch, heads, suffix, head_dim)


def sdpa(query: Tensor, key: Tensor, value: Tensor, mask: Tensor) -> Tensor:
    """``scaled_dot_product_attention`` with the key/value head expanded (no copy) and the same mask."""
    heads = query.shape[1]
    return F.scaled_dot_product_attention(query, key.expand(-1, heads, -1, -1), value.expand(-1, heads, -1, -1),
                                          attn_mask=mask)


def _split(key: Tensor, value: Tensor, suffix: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    prefix = key.shape[-2] - suffix
    return key[..., :prefix, :], value[..., :prefix, :], key[..., prefix:, :], value[..., prefix:, :]


def eager_cat(query: Tensor, key: Tensor, value: Tensor, mask: Tensor) -> Tensor:
    """:func:`eager` after concatenating the prefix cache and the suffix's keys / values, as the denoise step
    does every layer and step (the other forms start from the concatenation)."""
    prefix_key, prefix_value, suffix_key, suffix_value = _split(key, value, query.shape[2])
    return eager(query, torch.cat([prefix_key, suffix_key], dim=-2), torch.cat([prefix_value, suffix_value], dim=-2),
                 mask)


def fused(query: Tensor, key: Tensor, value: Tensor, mask: Tensor, config: str = "0x0x0x0x1") -> Tensor:
    """``geoscaffold_kernels.expert_attention`` (``fuse_attention=True``): the prefix and the suffix read where
    they lie, ``[B, S, H, Dh]`` returned as a ``[B, H, S, Dh]`` view. ``config``: one of :data:`FUSED_CONFIGS`'
    ``block_m x block_n x splits x num_warps [x value_split]`` (0: the launcher's default)."""
    from geoscaffold_kernels.expert_attention import expert_attention

    fields = [int(v) for v in config.split("x")]
    block_m, block_n, splits, num_warps = (v or None for v in fields[:4])
    value_split = fields[4] if len(fields) > 4 else 1
    prefix_key, prefix_value, suffix_key, suffix_value = _split(key, value, query.shape[2])
    out = expert_attention(query, prefix_key, prefix_value, suffix_key, suffix_value, mask, query.shape[-1] ** -0.5,
                           block_m=block_m, block_n=block_n, splits=splits, num_warps=num_warps,
                           value_split=value_split)
    return out.transpose(1, 2)


FORM_FUNCTIONS: dict[str, Callable[[Tensor, Tensor, Tensor, Tensor], Tensor]] = {
    "eager": eager, "padded8": padded(8), "padded64": padded(64), "folded": folded, "sdpa": sdpa,
    "eager_cat": eager_cat, "fused": fused}  # fused_best: measure() tries FUSED_CONFIGS


def median_us(fn: Callable[[], Any], device: torch.device, repeats: int) -> float:
    """Median time of ``fn`` in microseconds: on a GPU, replays of a CUDA graph of 20 calls (the whole-call
    graph's regime, no launch overhead); on a CPU, plain calls."""
    if device.type == "cuda":
        import triton.testing

        return 1e3 * triton.testing.do_bench_cudagraph(fn, rep=repeats, return_mode="median")
    times = []
    for _ in range(max(repeats // 10, 3)):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e6 * statistics.median(times)


def measure(prefix: int, args: argparse.Namespace, dtype: torch.dtype, device: torch.device) -> dict[str, Any]:
    """Every form of ``args.forms`` (default :data:`FORMS`) over one prefix length: ``{form: {"us", "max_diff"}}``
    plus ``P`` and ``L``."""
    query, key, value, mask = attention_inputs(args.batch, args.heads, prefix, args.suffix, args.head_dim, dtype,
                                               device)
    reference = eager(query, key, value, mask)
    row: dict[str, Any] = {"P": prefix, "L": prefix + args.suffix}
    for form in args.forms:
        if form == "fused_best":
            row[form], row["fused_config"] = fused_best(query, key, value, mask, reference, args, device)
            continue
        fn = FORM_FUNCTIONS[form]
        out = fn(query, key, value, mask)
        row[form] = {"us": round(median_us(lambda fn=fn: fn(query, key, value, mask), device, args.rep), 2),
                     "max_diff": float((out.float() - reference.float()).abs().max())}
    return row


def fused_best(query: Tensor, key: Tensor, value: Tensor, mask: Tensor, reference: Tensor, args: argparse.Namespace,
               device: torch.device) -> tuple[dict[str, Any], str]:
    """The fastest of ``args.fused_configs`` on these inputs: ``({"us", "max_diff", "sweep"}, its config)``;
    ``sweep`` maps every config tried to its time (``best_overall_config`` picks one config for all lengths)."""
    best: tuple[float, str, float] | None = None
    sweep: dict[str, float] = {}
    for config in args.fused_configs:
        out = fused(query, key, value, mask, config)
        us = median_us(lambda config=config: fused(query, key, value, mask, config), device, args.rep)
        sweep[config] = round(us, 2)
        if best is None or us < best[0]:
            best = (us, config, float((out.float() - reference.float()).abs().max()))
    return {"us": round(best[0], 2), "max_diff": best[2], "sweep": sweep}, best[1]


def best_overall_config(results: list[dict[str, Any]]) -> str | None:
    """The one fused configuration with the least total time over every measured prefix length (each length's
    call runs 180 times a call alike), or None without a sweep. What ``fuse_attention`` should launch with
    (``GEOSCAFFOLD_EXPERT_ATTENTION_CONFIG``)."""
    sweeps = [r["fused_best"]["sweep"] for r in results if "sweep" in r.get("fused_best", {})]
    if not sweeps:
        return None
    common = set(sweeps[0]).intersection(*sweeps[1:])
    return min(sorted(common), key=lambda config: sum(s[config] for s in sweeps))


def results_table(results: list[dict[str, Any]], forms: tuple[str, ...] = FORMS) -> dict[str, Any]:
    """``columns`` / ``rows`` of the results, as ``benchmarks/report.py`` renders a results file: one row per
    prefix length, per form of ``forms`` its median us and max |diff| to eager."""
    columns = ["shape", "method", "B", "keys L"] + [f"{form} {unit}" for form in forms for unit in ("us", "diff")] + [
        "fused_best config"]
    rows = [[r["shape"], r["method"], r["batch"], r["L"],
             *(v for form in forms for v in (r[form]["us"], float(f"{r[form]['max_diff']:.2g}"))),
             r.get("fused_config", "-")] for r in results]
    return {"columns": columns, "rows": rows}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--heads", type=int, default=8, help="query heads (pi0.5's expert: 8, one key/value head)")
    parser.add_argument("--head-dim", type=int, default=256)
    parser.add_argument("--suffix", type=int, default=50, help="action tokens (pi0.5's chunk)")
    parser.add_argument("--ratios", default="0.8,0.875,0.9")
    parser.add_argument("--rep", type=int, default=200, help="milliseconds of replays per form (GPU)")
    parser.add_argument("--fused-configs", default=",".join(FUSED_CONFIGS),
                        help="block_m x block_n x splits x num_warps [x value_split] of the fused kernel fused_best "
                             "tries (0: default)")
    parser.add_argument("--forms", default=",".join(FORMS),
                        help="comma-separated forms to time (default: all); the eager reference is computed anyway")
    args = parser.parse_args(argv)
    args.fused_configs = args.fused_configs.split(",")
    args.forms = tuple(args.forms.split(","))
    unknown = sorted(set(args.forms) - set(FORMS))
    if unknown:
        parser.error(f"--forms: unknown {unknown}; choose from {FORMS}")
    device = torch.device(args.device)
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    from geoscaffold_kernels.provenance import provenance

    header = provenance(device, command=["python", "benchmarks/bench_denoise_attention.py",
                                         *(argv if argv is not None else sys.argv[1:])])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"attention_{_slug(header['card']) if device.type == 'cuda' else 'cpu'}.json"
    results = []
    for shape, method, prefix in prefix_lengths([float(r) for r in args.ratios.split(",")]):
        results.append({"shape": shape, "method": method, "batch": args.batch,
                        **measure(prefix, args, dtype, device)})
        row = results[-1]
        print(f"{shape:15s} {method:32s} L={row['L']:5d} "
              + " ".join(f"{form}={row[form]['us']:7.2f}us(d{row[form]['max_diff']:.1e})" for form in args.forms)
              + (f" fused_config={row['fused_config']}" if "fused_config" in row else ""), flush=True)
        # after every prefix length: a step cut short by its time limit (session 49) still leaves what it measured
        path.write_text(json.dumps({
            "title": "the action expert's attention over the prefix alone, by form (median us per call; max "
                     "|diff| to eager)", **header, "dtype": str(dtype).removeprefix("torch."), "heads": args.heads,
            "head_dim": args.head_dim, "suffix": args.suffix, "forms": list(args.forms),
            "best_overall_config": best_overall_config(results), "results": results,
            **results_table(results, args.forms)}, indent=1))
    overall = best_overall_config(results)
    if overall is not None:
        print(f"best overall fused config: {overall}")
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
