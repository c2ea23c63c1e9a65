"""One-pass latency of an OpenVLA-OFT-shaped Llama decoder, unpruned vs FastV vs GeoScaffold, against the ideal loop.

A Llama-2-7B-shaped ``LlamaForCausalLM`` (32 layers, d = 4096, 32 heads, vocab 32064 as OFT pads it) with
random bfloat16 weights, initialised directly on the GPU, reads the OFT input once:
``[BOS, 2 x 256 patch embeddings, proprio, 40 prompt tokens, 56 action placeholders, stop]`` (S = 611) with
``use_cache=False`` and no attention mask (all tokens valid; a 2-D mask would make transformers' SDPA mask
code read it on the host, which no CUDA graph can contain, pruned or not). For B = 1 and 8 it times the
forward eagerly and replayed from a CUDA graph: unpruned, FastV and GeoScaffold at R = 0.75 / 0.875
(``geoscaffold_kernels.integrations.transformers.enable_pruning``, anchor layer K = 2, OFT's prompt as
queries), and in the same run two references with a fixed kept set (first ``keep`` tokens of each view + every
non-visual token) given in advance, no scoring and no selection, and the same output (scattered back to S rows,
final norm, logits of every row): *ideal*, the model's own forward through the same seam with the selection
replaced by that set, and *ideal_loop*, a bare loop over the layers without the model's forward around it.
``vs_ideal_pct`` is the pruned forward's overhead over *ideal*: what scoring and selection cost. Rows are
timed round by round (every row once per round, medians of the rounds), since a launch-bound B = 1 forward
drifts by more than the overhead being measured.

    python benchmarks/bench_transformers.py --out benchmarks/results     # GPU (~3 min with model init)
    python benchmarks/bench_transformers.py --smoke --out /tmp/x         # tiny config on CPU (seconds)

Writes ``<out>/transformers_<card>.json`` (the ``benchmarks/report.py`` format, so
``python benchmarks/report.py`` puts it in the README) after every batch size.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_policy import _graph, _print_table, _slug  # benchmarks/ is no package

RATIOS = (0.75, 0.875)
LAYER = 2
VIEWS, GRID = 2, (16, 16)
PROMPT, ACTIONS = 40, 56  # OFT LIBERO: 8 x 7 action placeholders
FAST_CAMERAS, FAST_PROMPT, FAST_VALID, FAST_STEPS = 2, 48, 40, 256
FAST_ROUNDS = 3  # timed rounds of the pi0-FAST table (--smoke: 1)
OFT_ROUNDS = 5  # timed rounds of the OFT table, each 5 calls of every row (--smoke: 1)
FAST_COLUMNS = ["batch", "method", "ratio", "prefix_tokens_after_K", "decode_steps", "first_token_ms", "total_ms",
                "ms_per_decode_step", "first_token_speedup", "decode_step_speedup", "total_speedup"]
COLUMNS = ["batch", "method", "ratio", "mode", "tokens_after_K", "ms", "speedup_vs_unpruned", "ideal_ms",
           "vs_ideal_pct", "max_abs_diff_vs_eager"]


def build(smoke: bool, device: torch.device, dtype: torch.dtype) -> Any:
    from transformers import LlamaConfig, LlamaForCausalLM

    if smoke:
        config = LlamaConfig(hidden_size=64, intermediate_size=128, num_hidden_layers=4, num_attention_heads=4,
                             num_key_value_heads=4, vocab_size=256, max_position_embeddings=1024)
    else:  # Llama-2-7B (OpenVLA's backbone), OFT's padded vocabulary
        config = LlamaConfig(hidden_size=4096, intermediate_size=11008, num_hidden_layers=32, num_attention_heads=32,
                             num_key_value_heads=32, vocab_size=32064, max_position_embeddings=2048)
    config._attn_implementation = "sdpa"
    torch.manual_seed(0)
    with torch.device(device):  # weights are created on the device: no 7B CPU init
        model = LlamaForCausalLM._from_config(config, dtype=dtype)
    return model.eval()


def oft_layout() -> tuple[int, int, int]:
    """(visual_start, prompt_start, sequence length)."""
    visual_end = 1 + VIEWS * GRID[0] * GRID[1]
    return 1, visual_end + 1, visual_end + 1 + PROMPT + ACTIONS + 1


def ideal_loop(model: Any, embeds: torch.Tensor, kept: torch.Tensor | None) -> torch.Tensor:
    """The layers with a fixed kept set ``[S']`` from layer K on (None: every token), same outputs."""
    decoder = model.model
    length = embeds.shape[1]
    positions = torch.arange(length, device=embeds.device)[None]
    hidden = embeds
    cos, sin = decoder.rotary_emb(hidden, positions)
    residual = None
    for i, layer in enumerate(decoder.layers):
        if i == LAYER and kept is not None:
            residual = hidden
            hidden, cos, sin, positions = hidden[:, kept], cos[:, kept], sin[:, kept], positions[:, kept]
        hidden = layer(hidden, attention_mask=None, position_ids=positions, past_key_values=None, use_cache=False,
                       position_embeddings=(cos, sin))
    if residual is not None:
        hidden = residual.index_copy(1, kept, hidden)
    return model.lm_head(decoder.norm(hidden))


def first_keep(keep: int, length: int, device: torch.device) -> torch.Tensor:
    tokens = GRID[0] * GRID[1]
    visual_end = 1 + VIEWS * tokens
    parts = [torch.arange(0, 1)] + [torch.arange(1 + v * tokens, 1 + v * tokens + keep) for v in range(VIEWS)]
    return torch.cat(parts + [torch.arange(visual_end, length)]).to(device)


def fixed_selection(handle: Any, kept: torch.Tensor) -> None:
    """Make ``handle`` run layers ``>= K`` on the fixed kept set ``kept: [S']`` with no scoring and no
    selection: the ideal row goes through the model's own forward and the same gathers / scatter as the
    pruned rows, so ``vs_ideal_pct`` is what scoring + selection cost (benchmark-only; shadows a private
    method of this handle instance)."""
    from geoscaffold_kernels.integrations.transformers.anchor import ForwardState

    def prune(hidden: torch.Tensor, anchor: tuple, cache: Any) -> ForwardState:
        cols = kept.expand(hidden.shape[0], -1)
        return ForwardState(cols=cols, rows=cols, run_len=cols.shape[1], residual=hidden)

    handle._prune = prune


def bench_batch(model: Any, batch: int, args: argparse.Namespace, device: torch.device) -> list[list]:
    """Every variant x mode of one batch size, timed round by round (medians of ``OFT_ROUNDS`` rounds).

    A B = 1 eager forward is launch-bound and drifts by more than a ms over a run; timing the variants one
    after another would let that drift decide the ``vs_ideal_pct`` column.
    """
    from geoscaffold_kernels import keep_count
    from geoscaffold_kernels.integrations.transformers import enable_pruning
    from geoscaffold_kernels.lerobot_tools.timing import measure

    visual_start, prompt_start, length = oft_layout()
    gen = torch.Generator(device=device).manual_seed(batch)
    embeds = torch.randn(batch, length, model.config.hidden_size, device=device, generator=gen,
                         dtype=model.dtype)
    embeds[:, -ACTIONS - 1:-1] = 0  # OFT zeroes the placeholders' embeddings
    rounds, iters = (1, 2) if args.smoke else (OFT_ROUNDS, 5)
    tokens = GRID[0] * GRID[1]

    def forward() -> torch.Tensor:
        return model(inputs_embeds=embeds, use_cache=False).logits

    variants: list[tuple[str, float | None]] = [("unpruned", None)]
    variants += [(name, r) for name in ("ideal", "ideal_loop", "fastv", "geoscaffold") for r in RATIOS]

    def enable(name: str, ratio: float | None) -> Any:
        if name in ("unpruned", "ideal_loop"):
            return None
        handle = enable_pruning(model, visual_start=visual_start, num_views=VIEWS, grid=GRID, ratio=ratio,
                                layer=LAYER, method="geoscaffold" if name == "ideal" else name,
                                queries=(prompt_start, -(ACTIONS + 1)))
        if name == "ideal":
            fixed_selection(handle, first_keep(keep_count(tokens, ratio), length, device))
        return handle

    def call(name: str, ratio: float | None) -> Any:
        if name == "ideal_loop":
            kept = first_keep(keep_count(tokens, ratio), length, device)
            return lambda: ideal_loop(model, embeds, kept)
        return forward

    # Set-up: each variant's eager output and (CUDA) its graph, captured while its handle is enabled; a
    # replay only replays kernels, so the graphs are timed later with any handle state.
    runs: dict[tuple[str, float | None, str], tuple[Any, float]] = {}
    graphs = []
    with torch.no_grad():
        for name, ratio in variants:
            handle = enable(name, ratio)
            try:
                fn = call(name, ratio)
                eager_out = fn().float()
                runs[(name, ratio, "eager")] = (fn, 0.0)
                if device.type == "cuda":
                    try:
                        graph, graph_out = _graph(fn)
                        graph.replay()
                        graphs.append(graph)
                        runs[(name, ratio, "cuda_graph")] = (graph.replay, float((graph_out.float() - eager_out).abs().max()))
                    except Exception:  # noqa: BLE001  (keep the eager row)
                        traceback.print_exc()
                del eager_out
            finally:
                if handle is not None:
                    handle.disable()
        timed: dict[tuple[str, float | None, str], list[float]] = {key: [] for key in runs}
        for _ in range(rounds + 1):  # round 0 warms up and is dropped
            for name, ratio in variants:
                handle = enable(name, ratio)
                try:
                    for key in [k for k in runs if k[:2] == (name, ratio)]:
                        timed[key].append(measure(runs[key][0], device=device, warmup=1, iters=iters))
                finally:
                    if handle is not None:
                        handle.disable()
    rows: list[list] = []
    for (name, ratio, mode), times in timed.items():
        ms = statistics.median(times[1:])
        base = statistics.median(timed.get(("unpruned", None, mode), times)[1:])
        ideal_times = timed.get(("ideal", ratio, mode)) if name in ("fastv", "geoscaffold") else None
        ideal = None if ideal_times is None else statistics.median(ideal_times[1:])
        after = length if ratio is None else length - VIEWS * (tokens - keep_count(tokens, ratio))
        rows.append([batch, name, ratio, mode, after, round(ms, 3), round(base / ms, 3),
                     None if ideal is None else round(ideal, 3),
                     None if ideal is None else round(100 * (ms / ideal - 1), 2), runs[(name, ratio, mode)][1]])
        print("   ", rows[-1], flush=True)
    del graphs
    if device.type == "cuda":
        torch.cuda.empty_cache()
    return rows


def profile_decode(model: Any, decode: Any, variants: tuple, path: Path) -> None:
    """``torch.profiler`` tables (time per op: CUDA where there is one, else CPU) of 8 decode steps of each
    variant, to ``path``."""
    from torch.profiler import ProfilerActivity, profile

    from geoscaffold_kernels.integrations.lerobot.pi0_fast import enable_pruning_fast

    cuda = next(model.parameters()).is_cuda
    activities = [ProfilerActivity.CPU, ProfilerActivity.CUDA] if cuda else [ProfilerActivity.CPU]
    sections = []
    for name, ratio in variants:
        handle = enable_pruning_fast(model, ratio=ratio, method=name) if ratio is not None else None
        try:
            with torch.no_grad():
                decode(9)
                with profile(activities=activities) as prof:
                    decode(9)
                    if cuda:
                        torch.cuda.synchronize()
        finally:
            if handle is not None:
                handle.disable()
        table = prof.key_averages().table(sort_by="cuda_time_total" if cuda else "cpu_time_total", row_limit=30)
        sections.append(f"== {name} ratio={ratio}: sample_actions_fast_kv_cache, 9 tokens\n{table}")
    path.write_text("\n\n".join(sections))
    print(f"    wrote {path}", flush=True)


def bench_pi0_fast(args: argparse.Namespace, device: torch.device, dtype: torch.dtype, rows: list[list],
                   save: Any) -> None:
    """lerobot pi0-FAST: ``sample_actions_fast_kv_cache`` (encode + prefill + sampled decode), pruned or not.

    Appends to ``rows`` and calls ``save()`` after every batch size (a call cut short keeps what it timed).

    Sampled (temperature 1), not greedy: lerobot's greedy decode stops once every sequence has emitted the
    end-of-action token, and with random weights that happens after a token-dependent number of steps, so a
    pruned and an unpruned call would time different step counts. Sampling always runs ``max_decoding_steps``
    (lerobot's contract); softmax + multinomial cost the same for every method.
    """
    from geoscaffold_kernels import keep_count
    from geoscaffold_kernels.integrations.lerobot.pi0_fast import enable_pruning_fast
    from geoscaffold_kernels.lerobot_tools.build_pi0_fast import build_pi0_fast
    from geoscaffold_kernels.lerobot_tools.timing import measure

    model = build_pi0_fast("tiny" if args.smoke else "full", dtype=str(dtype).split(".")[-1], device=str(device),
                           num_cameras=FAST_CAMERAS, prompt_length=FAST_PROMPT)
    steps = 4 if args.smoke else FAST_STEPS
    vision = model.paligemma_with_expert.paligemma.config.vision_config
    tokens = (vision.image_size // vision.patch_size) ** 2
    prefix = FAST_CAMERAS * tokens + FAST_PROMPT + 1
    for batch in args.batch_sizes:
        gen = torch.Generator(device=device).manual_seed(batch)
        masks = torch.arange(FAST_PROMPT, device=device)[None].expand(batch, -1) < FAST_VALID
        call = {"images": [torch.rand(batch, 3, 224, 224, device=device, generator=gen) * 2 - 1
                           for _ in range(FAST_CAMERAS)],
                "img_masks": [torch.ones(batch, dtype=torch.bool, device=device)] * FAST_CAMERAS,
                "tokens": torch.randint(4, 1000, (batch, FAST_PROMPT), device=device, generator=gen), "masks": masks}
        variants = (("unpruned", None), ("fastv", 0.875), ("geoscaffold", 0.75), ("geoscaffold", 0.875))

        def decode(n: int, call: dict = call) -> Any:
            return model.sample_actions_fast_kv_cache(**call, max_decoding_steps=n, temperature=1.0)

        # Round by round, every variant once per round (round 0 warms up and is dropped): a 256-step call takes
        # seconds, and timing the variants one after another lets clock or thermal drift favour the first.
        timed: dict[tuple[str, float | None], tuple[list[float], list[float]]] = {v: ([], []) for v in variants}
        for round_ in range((1 if args.smoke else FAST_ROUNDS) + 1):
            for name, ratio in variants:
                handle = enable_pruning_fast(model, ratio=ratio, method=name) if ratio is not None else None
                try:
                    with torch.no_grad():
                        first = measure(lambda: decode(1), device=device, warmup=0, iters=2)
                        total = measure(lambda: decode(steps), device=device, warmup=0, iters=1)
                finally:
                    if handle is not None:
                        handle.disable()
                if round_:
                    timed[(name, ratio)][0].append(first)
                    timed[(name, ratio)][1].append(total)
        base = None
        for name, ratio in variants:
            first, total = (statistics.median(times) for times in timed[(name, ratio)])
            after = prefix if ratio is None else prefix - FAST_CAMERAS * (tokens - keep_count(tokens, ratio))
            per_step = (total - first) / (steps - 1)
            base = base or (first, total, per_step)
            rows.append([batch, name, ratio, after, steps, round(first, 3), round(total, 3), round(per_step, 4),
                         round(base[0] / first, 3), round(base[2] / per_step, 3), round(base[1] / total, 3)])
            print("   ", rows[-1], flush=True)
        save()  # before the profile: a call that runs out while profiling keeps this batch size's rows
        if args.profile_decode:
            profile_decode(model, decode, variants, args.out / f"pi0_fast_decode_profile_b{batch}.txt")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    parser.add_argument("--smoke", action="store_true", help="tiny random Llama on the CPU (checks the script)")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--skip-pi0-fast", action="store_true", help="only the OFT-shaped decoder table")
    parser.add_argument("--profile-decode", action="store_true",
                        help="also write torch.profiler tables of pi0-FAST decode steps per variant to --out")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    device = torch.device("cpu" if args.smoke or not torch.cuda.is_available() else "cuda")
    dtype = torch.float32 if device.type == "cpu" else torch.bfloat16
    from geoscaffold_kernels.provenance import provenance

    header = provenance(device, command=["python", "benchmarks/bench_transformers.py",
                                         *(argv if argv is not None else sys.argv[1:])])
    card = header["card"] if device.type == "cuda" else "cpu"
    size = "tiny (smoke)" if args.smoke else "Llama-2-7B-shaped"
    print(f"card: {card}  model: {size}  dtype: {dtype}  torch {header['torch']}", flush=True)
    _, _, length = oft_layout()
    title = (f"OpenVLA-OFT one-pass forward ({size} LlamaForCausalLM, {str(dtype).split('.')[-1]}, random weights, "
             f"SDPA), S = {length}: BOS + 2 x 256 visual + proprio + {PROMPT} prompt + {ACTIONS} action + stop, "
             f"anchor layer K = {LAYER}, queries = the prompt. ms = median forward incl. logits of every row; "
             "ideal = the model's forward on a fixed kept set, no scoring / selection; ideal_loop = the bare layer loop on it; "
             f"medians of {1 if args.smoke else OFT_ROUNDS} rounds, each timing every row")
    rows: list[list] = []
    fast_rows: list[list] = []
    fast_title = (f"lerobot pi0-FAST ({'tiny' if args.smoke else 'full'}, {str(dtype).split('.')[-1]}, random weights), "
                  f"{FAST_CAMERAS} camera slots + {FAST_PROMPT}-token prompt ({FAST_VALID} valid) + BOS, "
                  "sample_actions_fast_kv_cache, sampled at temperature 1 (runs every step). first_token = encode + prefill + 1 token; "
                  f"ms_per_decode_step = (total - first_token) / (steps - 1); anchor layer K = 2; eager; medians of "
                  f"{1 if args.smoke else FAST_ROUNDS} rounds, each timing every row once")
    result = {"title": title, **header, "card": card, "columns": COLUMNS, "rows": rows,
              "tables": [{"title": title, "columns": COLUMNS, "rows": rows},
                         {"title": fast_title, "columns": FAST_COLUMNS, "rows": fast_rows}]}
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"transformers_{_slug(card)}.json"
    t0 = time.perf_counter()
    model = build(args.smoke, device, dtype)
    print(f"model built in {time.perf_counter() - t0:.1f}s", flush=True)
    for batch in args.batch_sizes:
        print(f"\n== B={batch}", flush=True)
        try:
            rows += bench_batch(model, batch, args, device)
        except Exception:  # noqa: BLE001  (one batch size failing must not lose the other)
            traceback.print_exc()
        path.write_text(json.dumps(result, indent=1))
    del model
    if device.type == "cuda":
        torch.cuda.empty_cache()
    if not args.skip_pi0_fast:
        print("\n== pi0-FAST", flush=True)
        try:
            bench_pi0_fast(args, device, dtype, fast_rows, lambda: path.write_text(json.dumps(result, indent=1)))
        except Exception:  # noqa: BLE001  (keep the decoder table)
            traceback.print_exc()
        path.write_text(json.dumps(result, indent=1))
    _print_table(title, COLUMNS, rows)
    _print_table(fast_title, FAST_COLUMNS, fast_rows)
    print(f"\nwrote {path} in {time.perf_counter() - started:.0f}s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
