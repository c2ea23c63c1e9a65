"""Where the pruned prefill spends time beyond the ideal loop (a diagnostic, not a results table).

    python benchmarks/prefill_breakdown.py                       # GPU
    python benchmarks/prefill_breakdown.py --size tiny --device cpu   # smoke test (eager timings)

Full-size pi0.5, random weights, bfloat16, B = 1, 3 camera slots (1 masked), 200 text tokens (60 valid),
R = 0.8. Every row is a CUDA-graph replay (median ms, CUDA events) on the same card in the same run:
the ideal loop of ANCHORS.md (fixed first-keep set), the same loop on GeoScaffold's own kept set,
``pruned_prefill`` for several presets, and each extra piece of the pruned prefill on its own (scores
from the anchor layer, the selection op, the gathers, the final norm).
"""

from __future__ import annotations

import pathlib
import sys

import torch

HERE = pathlib.Path(__file__).resolve().parent
sys.path[:0] = [str(HERE.parent), str(HERE)]
from bench_policy import _graph


def main() -> None:
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", choices=("tiny", "small", "full"), default="full")
    parser.add_argument("--device", default="cuda")
    args = parser.parse_args()
    from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d
    from transformers.cache_utils import DynamicCache

    from geoscaffold_kernels import keep_count, select
    from geoscaffold_kernels.integrations.lerobot import prefill as pf
    from geoscaffold_kernels.lerobot_tools.build import build_pi05
    from geoscaffold_kernels.lerobot_tools.inputs import make_batch
    from geoscaffold_kernels.lerobot_tools.timing import StageRunner, measure
    from geoscaffold_kernels.text_visual_attention import text_visual_attention

    device = torch.device(args.device)
    policy = build_pi05(args.size, dtype="bfloat16", device=args.device, seed=0)
    backbone = policy.model.paligemma_with_expert.paligemma.model.language_model
    layers = backbone.layers
    batch = make_batch(policy, 1, 3, (2,), [60], seed=0, max_length=200)
    with torch.no_grad():
        embs, pad, att = StageRunner(policy, batch["model_inputs"]).encode()
    mask = prepare_attention_masks_4d(make_att_2d_masks(pad, att))
    pos = torch.cumsum(pad, dim=1) - 1
    hidden0 = embs.to(torch.bfloat16)
    T, V = 256, 3
    vis, total = V * T, hidden0.shape[1]
    keep = keep_count(T, 0.8)
    pf.load_dependencies()

    def loop(kept: torch.Tensor | None, gather_rotary: bool = False) -> torch.Tensor:
        h, p, m = hidden0, pos, mask
        cos, sin = backbone.rotary_emb(h, p)
        cache = DynamicCache()
        for i, layer in enumerate(layers):
            if i == 2 and kept is not None:
                h, p, m = h[:, kept], p[:, kept], m[:, :, kept][:, :, :, kept]
                cos, sin = (cos[:, kept], sin[:, kept]) if gather_rotary else backbone.rotary_emb(h, p)
            h = layer(h, attention_mask=m, position_ids=p, past_key_values=cache, use_cache=True,
                      position_embeddings=(cos, sin))
        return h

    def timed(name: str, fn) -> None:
        with torch.no_grad():
            if device.type == "cuda":
                graph, _ = _graph(fn)
                fn = graph.replay
            ms = measure(fn, device=device, warmup=3, iters=20)
        print(f"{name:<58s} {ms:8.3f} ms", flush=True)

    first_keep = torch.cat([torch.arange(v * T, v * T + keep) for v in range(V)]
                           + [torch.arange(vis, total)]).to(device)
    config = pf.PruningConfig(ratio=0.8, method="geoscaffold")
    with torch.no_grad():
        result = pf.pruned_prefill(backbone, embs, mask, pos, pad, num_views=V, grid=(16, 16), config=config)
    geo_kept = torch.cat([result.indices[0], torch.arange(vis, total, device=device)])

    timed("ideal loop, all tokens", lambda: loop(None))
    timed("ideal loop, first-keep set (ANCHORS)", lambda: loop(first_keep))
    timed("ideal loop, GeoScaffold's kept set", lambda: loop(geo_kept))
    # Length alignment: the same loop with a few more tokens kept in view 0, so layers >= 2 run on
    # lengths that are multiples of 8 / 16 / 32 (the H200 table had R = 0.9, 275 tokens, slower than
    # R = 0.875, 296 tokens).
    for ratio in (0.8, 0.9):
        k = keep_count(T, ratio)
        base = V * k + total - vis
        for length in sorted({base, -(-base // 8) * 8, -(-base // 16) * 16, -(-base // 32) * 32}):
            kept = torch.cat([torch.arange(v * T, v * T + k + (length - base if v == 0 else 0)) for v in range(V)]
                             + [torch.arange(vis, total)]).to(device)
            timed(f"ideal loop, R={ratio}, {length} tokens after layer 2", lambda kept=kept: loop(kept))
    timed("ideal loop, first-keep set, cos/sin gathered", lambda: loop(first_keep, gather_rotary=True))
    def pruned(cfg: pf.PruningConfig) -> torch.Tensor:
        return pf.pruned_prefill(backbone, embs, mask, pos, pad, num_views=V, grid=(16, 16), config=cfg).hidden

    for method in ("fastv", "geoscaffold", "stride"):
        timed(f"pruned_prefill {method}", lambda method=method: pruned(pf.PruningConfig(ratio=0.8, method=method)))
    timed("pruned_prefill geoscaffold, length_multiple=1 (no fillers)",
          lambda: pruned(pf.PruningConfig(ratio=0.8, method="geoscaffold", length_multiple=1)))
    # Same compute as the unpruned loop: what the pruning machinery costs at a fixed token count.
    timed("pruned_prefill geoscaffold, ratio=0 (keeps all)", lambda: pruned(pf.PruningConfig(ratio=0.0)))
    # In context, with one piece swapped for a precomputed result: the gap each piece accounts for.
    fixed_pick = result.indices.clone()

    def swapped(name: str, value) -> None:
        saved = pf._DEPS[name]
        pf._DEPS[name] = value
        try:
            timed(f"pruned_prefill geoscaffold, {name} precomputed", lambda: pruned(config))
        finally:
            pf._DEPS[name] = saved

    swapped("select", lambda *args, **kwargs: fixed_pick)

    # the pieces, on layer 1's real inputs
    with torch.no_grad():
        cos, sin = backbone.rotary_emb(hidden0, pos)
        cache = DynamicCache()
        h1 = layers[0](hidden0, attention_mask=mask, position_ids=pos, past_key_values=cache, use_cache=True,
                       position_embeddings=(cos, sin))
        layers[1](h1, attention_mask=mask, position_ids=pos, past_key_values=cache, use_cache=True,
                  position_embeddings=(cos, sin))
        keys = cache.layers[1].keys
    text = slice(vis, total)

    def scores() -> torch.Tensor:
        query = pf._text_queries(layers[1], h1[:, text], cos[:, text], sin[:, text])
        return text_visual_attention(query, keys, mask[:, :, text, :], layers[1].self_attn.scaling, 0, vis, True)

    with torch.no_grad():
        attn = scores()
    swapped("text_visual_attention", lambda *args: attn)
    query_mask = pad[:, vis:]
    timed("piece: anchor scores (text queries + text_visual_attention)", scores)
    for method in ("fastv", "geoscaffold"):
        timed(f"piece: select {method}", lambda method=method: select(
            attn, keep=keep, grid=(16, 16), num_views=V, method=method, query_mask=query_mask, check_finite=False))
    cols = geo_kept[None]

    def gathers() -> torch.Tensor:
        g = [pf._gather_tokens(hidden0, cols), torch.gather(pos, 1, cols), pf._gather_tokens(cos, cols),
             pf._gather_tokens(sin, cols), pf.gather_mask(mask, cols, cols)]
        return g[-1]

    timed("piece: gathers (hidden, pos, cos, sin, mask)", gathers)
    timed("piece: final norm", lambda: pf._norm(backbone.norm, h1[:, : cols.shape[1]]))


if __name__ == "__main__":
    main()
