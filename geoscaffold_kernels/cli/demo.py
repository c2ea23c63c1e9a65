"""The main job: a pi0.5 policy unpruned, with GeoScaffold and with FastV, side by side.

Builds a pi0.5 policy through lerobot with random weights (--size: full on a GPU, small on CPU so the demo
takes a few minutes at most; tiny for CI) or loads a real pi0 / pi0.5 checkpoint from a local folder
(--policy). Runs it unpruned, then with each --methods at each --ratios (default GeoScaffold and FastV at
R = 0.8, 0.875, 0.9), on the same observation and the same denoising noise, and prints:

- latency per stage (image encode = lerobot's embed_prefix, prefill, denoise, total = sample_actions end to
  end; see lerobot_tools.timing), over --repeats round-robin rounds: the median on a GPU, the
  fastest run on a CPU (a shared CPU's other load only ever adds time), and the speedups over the unpruned
  run (numbers from this machine and this run only; random weights time like real ones);
- the action difference to the unpruned policy (relative L2 and max |da| over the action chunk);
- the coverage radius of the kept tokens (patches; mean over views).

On a GPU it also times every configuration's whole call replayed from one CUDA graph (--cuda-graph, default
on for CUDA: ``capture_sample_actions``, the engine users run for speed without torch.compile), in the columns
"graph ms" and "graph x"; the stage columns stay lerobot's eager call, where the GPU mostly waits for the host.

Writes kept_R<ratio>.png (kept tokens over each camera image, the anchor-layer attention on the left) and
demo.json (every number, with device, dtype, versions and the command) to --out.
Camera images: --image FILE [FILE ...] (one per camera), else a drawn tabletop scene per camera.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path
from typing import Any

from geoscaffold_kernels.cli._common import (
    MAX_SEED,
    CLIError,
    add_paper_ratios_argument,
    bounded_int,
    checkpoint_dir,
    device_arg,
    existing_file,
    format_table,
    out_dir,
    presets_arg,
    resolve_device,
    resolve_dtype,
    write_json,
)
from geoscaffold_kernels.provenance import card_name, provenance, versions

STAGES = ("image_encode", "prefill", "denoise", "total")
# Bounds, so that no argument makes the demo run for hours: timed and untimed rounds (each runs every
# configuration once), the anchor layer and the prompt length (both also checked against the model).
MAX_REPEATS = 100
MAX_WARMUP = 20
MAX_LAYER = 1000
MAX_PROMPT_TOKENS = 100_000
MAX_POLICY_RUNS = 200  # the default: 7 configurations x 14 runs + 1 on a GPU, x 5 + 1 on a CPU
STAGE_LABELS = {"image_encode": "image enc", "prefill": "prefill", "denoise": "denoise", "total": "total"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--size",
        choices=("auto", "tiny", "small", "full"),
        default="auto",
        help="random-weight model size: full = real pi0.5 (gemma_2b + gemma_300m), small / tiny = "
        "reduced for CPU / CI (default auto: full on a GPU, small on CPU)",
    )
    p.add_argument(
        "--policy",
        type=checkpoint_dir,
        default=None,
        metavar="CHECKPOINT",
        help="local pi0 / pi0.5 checkpoint folder to load instead of random weights",
    )
    add_paper_ratios_argument(p, extra=f"; with --methods, --repeats and --warmup at most {MAX_POLICY_RUNS} "
                                 "policy runs in all")
    p.add_argument(
        "--methods",
        type=presets_arg,
        default=None,
        metavar="NAME[,NAME..]",
        help="presets to compare (default geoscaffold,fastv)",
    )
    p.add_argument(
        "--layer",
        type=bounded_int(1, MAX_LAYER),
        default=2,
        metavar="N",
        help="anchor layer K: layers >= K run pruned (default 2; below the model's decoder layers)",
    )
    p.add_argument(
        "--image",
        type=existing_file,
        nargs="+",
        default=None,
        metavar="FILE",
        help="camera images, one per camera slot (default: a drawn tabletop scene per camera)",
    )
    p.add_argument(
        "--task",
        default="pick up the red cube",
        help="language prompt (tokenized for --policy; random-weight models get random tokens)",
    )
    p.add_argument(
        "--prompt-tokens",
        type=bounded_int(1, MAX_PROMPT_TOKENS),
        default=60,
        metavar="N",
        help="valid prompt tokens of a random-weight model (default 60; at most its prompt slots, 200 for "
        "pi0.5; more is an error, not clamped)",
    )
    p.add_argument(
        "--repeats",
        type=bounded_int(1, MAX_REPEATS),
        default=None,
        metavar="N",
        help=f"timed runs per configuration (default 10 GPU, 3 CPU; at most {MAX_REPEATS})",
    )
    p.add_argument(
        "--warmup",
        type=bounded_int(0, MAX_WARMUP),
        default=None,
        metavar="N",
        help=f"untimed runs first (default 3 GPU, 1 CPU; at most {MAX_WARMUP})",
    )
    p.add_argument(
        "--device", type=device_arg, default="auto", help="auto, cpu, cuda or cuda:N (default auto)"
    )
    p.add_argument(
        "--dtype",
        choices=("auto", "float32", "bfloat16"),
        default="auto",
        help="model dtype (default bfloat16 on GPU, float32 on CPU)",
    )
    p.add_argument(
        "--attn", choices=("eager", "sdpa"), default="eager", help="attention implementation (default eager)"
    )
    p.add_argument(
        "--cuda-graph",
        choices=("auto", "on", "off"),
        default="auto",
        help="also time each configuration's whole call replayed from a CUDA graph (capture_sample_actions); "
        "auto: on for a CUDA device, off on CPU (default auto)",
    )
    p.add_argument(
        "--seed",
        type=bounded_int(0, MAX_SEED),
        default=0,
        metavar="N",
        help=f"seed of the weights, the observation and the noise (0 .. {MAX_SEED})",
    )
    p.add_argument("--out", default="geoscaffold-out", help="output folder (default ./geoscaffold-out)")


# --------------------------------------------------------------------------------------------- helpers


def time_configs(
    policy,
    model_inputs: dict,
    configs: list[tuple[str, float]],
    *,
    layer: int,
    repeats: int,
    warmup: int,
    integ,
) -> list[dict[str, list[float]]]:
    """Every timed sample (ms) per stage for every (method, ratio) configuration ("unpruned" = none).

    Each sample is one ``lerobot_tools.timing.time_stages(..., warmup=0, iters=1)`` call (CUDA
    events on a GPU). Round robin: every round times each configuration once, so a machine whose load
    drifts (a shared CPU, GPU clocks) affects all configurations alike; the first ``warmup`` rounds are
    discarded."""
    import contextlib

    from geoscaffold_kernels.cli.progress import Progress
    from geoscaffold_kernels.lerobot_tools.timing import time_stages

    keys = {
        "image_encode": "encode_ms",
        "prefill": "prefill_ms",
        "denoise": "denoise_ms",
        "total": "total_ms",
    }
    samples: list[dict[str, list[float]]] = [{k: [] for k in STAGES} for _ in configs]
    with Progress("timing", total=(warmup + repeats) * len(configs)) as bar:
        for rep in range(warmup + repeats):
            for i, (method, ratio) in enumerate(configs):
                ctx = (
                    contextlib.nullcontext()
                    if method == "unpruned"
                    else integ.enable_pruning(policy, ratio=ratio, layer=layer, method=method)
                )
                with ctx:
                    ms = time_stages(policy, model_inputs, warmup=0, iters=1)
                if rep >= warmup:
                    for k in STAGES:
                        samples[i][k].append(float(ms[keys[k]]))
                bar.update()
    return samples


def time_graph_configs(
    policy, model_inputs: dict, configs: list[tuple[str, float]], *, layer: int, repeats: int, warmup: int, integ
) -> list[Any]:
    """Per configuration a ``lerobot_tools.timing.WholeCallTiming``: ``sample_actions`` captured once in a
    CUDA graph and replayed ``warmup`` + ``repeats`` times. One configuration after the other, not round
    robin: a replay runs no host code between its kernels, so it does not drift with the host's load."""
    import contextlib

    from geoscaffold_kernels.cli.progress import track
    from geoscaffold_kernels.lerobot_tools.timing import time_whole_call_graph

    timings = []
    for method, ratio in track(configs, "whole-call CUDA graph (capture, replays)"):
        ctx = (
            contextlib.nullcontext()
            if method == "unpruned"
            else integ.enable_pruning(policy, ratio=ratio, layer=layer, method=method)
        )
        with ctx:
            timings.append(time_whole_call_graph(policy, model_inputs, warmup=warmup, iters=repeats))
    return timings


def resolve_cuda_graph(choice: str, device: str) -> bool:
    """Whether the demo times the whole-call CUDA graph: ``auto`` on CUDA only; ``on`` without CUDA is an error
    (a graph cannot replay on a CPU, and timing its eager fallback under that name would mislead)."""
    gpu = device.startswith("cuda")
    if choice == "on" and not gpu:
        raise CLIError(f"--cuda-graph on needs a CUDA --device (got {device}): CUDA graphs replay only on a GPU")
    return gpu and choice != "off"


def latency_statistic(device: str) -> str:
    """How the samples of one configuration become its latency: the median on a GPU; on a CPU the
    minimum, since other processes' load only ever adds time there (one busy neighbour can triple a
    median of a few runs on a small shared box, the fastest run stays close to the quiet-machine time)."""
    return "median" if device.startswith("cuda") else "min"


def _actions(policy, model_inputs: dict):
    import torch

    with torch.no_grad():
        return policy.model.sample_actions(**model_inputs).float().cpu()


def _action_diff(a, ref) -> dict[str, float]:
    diff = (a - ref).abs()
    rel = (a - ref).norm() / ref.norm().clamp_min(1e-12)
    return {"rel_l2": float(rel), "max_abs": float(diff.max()), "mean_abs": float(diff.mean())}


def _camera_images(paths: list[Path] | None, num: int, size: tuple[int, int], seed: int):
    """The camera images as ``[1, 3, H, W]`` float tensors in [0, 1]: the files given (at most ``num``, the
    policy's camera slots), else one drawn tabletop scene per slot."""
    from geoscaffold_kernels.cli._policy import images_to_tensors, read_images
    from geoscaffold_kernels.viz import synthetic_scene

    if paths is None:
        return images_to_tensors([synthetic_scene(v, size=size[0], seed=seed) for v in range(num)], size)
    if len(paths) > num:
        raise CLIError(f"--image got {len(paths)} file(s) but the policy has {num} camera slot(s)")
    return images_to_tensors(read_images(paths), size)


def _anchor_map(attention, query_mask, views: int, T: int) -> list[list[float]]:
    """Per view, mean over valid text queries of the head-averaged anchor-layer attention [T]."""
    a = attention[0].float()  # [Tq, V*T]
    if query_mask is not None and query_mask.shape[-1] == a.shape[0]:
        m = query_mask[0].to(a.dtype).to(a.device)[:, None]
        row = (a * m).sum(0) / m.sum().clamp_min(1)
    else:
        row = a.mean(0)
    return [row[v * T : (v + 1) * T].tolist() for v in range(views)]


# -------------------------------------------------------------------------------------------------- run


def check_policy_runs(pruned_configs: int, *, repeats: int, warmup: int) -> None:
    """Raise if the demo would run the policy more than ``MAX_POLICY_RUNS`` times: every configuration
    (unpruned + pruned) once for its actions and once per warm-up and timed round, plus one unpruned rerun."""
    runs = (pruned_configs + 1) * (1 + warmup + repeats) + 1
    if runs > MAX_POLICY_RUNS:
        raise CLIError(
            f"{pruned_configs} pruned configuration(s) (methods x ratios) with --warmup {warmup} and "
            f"--repeats {repeats} would run the policy {runs} times; at most {MAX_POLICY_RUNS}: use fewer "
            "methods, ratios or rounds"
        )


def run(args: argparse.Namespace) -> int:
    import torch

    from geoscaffold_kernels.cli._policy import integration

    methods = args.methods or ["geoscaffold", "fastv"]
    device = resolve_device(args.device)
    dtype = resolve_dtype(args.dtype, device)
    gpu = device.startswith("cuda")
    cuda_graph = resolve_cuda_graph(args.cuda_graph, device)
    repeats = args.repeats if args.repeats is not None else (10 if gpu else 3)
    warmup = args.warmup if args.warmup is not None else (3 if gpu else 1)
    check_policy_runs(len(methods) * len(args.ratios), repeats=repeats, warmup=warmup)
    integ = integration()
    out = out_dir(args.out)
    torch.manual_seed(args.seed)

    policy, size = _load_policy(args, integ, device=device, dtype=dtype)
    depth = len(policy.model.paligemma_with_expert.paligemma.model.language_model.layers)
    if args.layer >= depth:
        raise CLIError(f"--layer {args.layer} must be below the model's {depth} decoder layers")
    cams, mi = _observation(args, policy, integ, size=size, device=device)
    text_mask = mi.get("masks", mi.get("lang_masks"))
    print(
        f"{len(cams)} of {len(policy.config.image_features)} camera slot(s) valid, "
        f"{int(text_mask.sum())} prompt tokens; timing: {repeats} round-robin run(s) per configuration after {warmup} warm-up round(s), "
        f"{'median' if gpu else 'fastest'} reported",
        flush=True,
    )
    configs = [("unpruned", 0.0)] + [(m, r) for r in args.ratios for m in methods]
    runs, pictures, grid, actions = _accuracy_runs(policy, mi, configs, layer=args.layer, views=len(cams),
                                                   integ=integ)
    # latency without record=True: keeping the attention around costs nothing there
    samples = time_configs(policy, mi, configs, layer=args.layer, repeats=repeats, warmup=warmup, integ=integ)
    stat = latency_statistic(device)
    _attach_latency(runs, samples, stat)
    if cuda_graph:
        graph_timings = time_graph_configs(policy, mi, configs, layer=args.layer, repeats=repeats, warmup=warmup,
                                           integ=integ)
        _attach_graph_latency(runs, graph_timings, actions)

    _print_table(runs, stat)
    files = _write_pictures(out, pictures, grid, args=args, policy=policy, size=size, cams=cams)
    data = {
        **_header(args, policy, device=device, dtype=dtype, size=size, depth=depth),
        "cameras": len(policy.config.image_features),
        "valid_cameras": len(cams),
        "grid": list(grid) if grid else None,
        "tokens_per_view": grid[0] * grid[1] if grid else None,
        "prompt_tokens": int(text_mask.sum()),
        "layer": args.layer,
        "latency_statistic": stat,
        "cuda_graph": cuda_graph,
        "repeats": repeats,
        "warmup": warmup,
        "seed": args.seed,
        "images": [str(p) for p in args.image] if args.image else "synthetic",
        "runs": runs,
        "pictures": files,
    }
    write_json(out / "demo.json", data)
    for f in files:
        print(f"wrote {out / f}")
    print(f"wrote {out / 'demo.json'}")
    return 0


def _load_policy(args: argparse.Namespace, integ, *, device: str, dtype: str):
    """(policy, size): the --policy checkpoint, else a random-weight pi0.5 of --size."""
    from geoscaffold_kernels.cli._policy import load_checkpoint
    from geoscaffold_kernels.cli.progress import Progress

    gpu = device.startswith("cuda")
    if args.policy is not None:
        print(f"policy: {args.policy} (checkpoint)")
        print(f"device: {device} [{card_name(device)}], dtype: {dtype}", flush=True)
        with Progress("loading checkpoint"):
            return load_checkpoint(args.policy, device=device, dtype=dtype)
    size = args.size if args.size != "auto" else ("full" if gpu else "small")
    if size == "full" and not gpu:
        print("note: --size full on CPU takes many minutes per run (3B parameters)", file=sys.stderr)
    print(f"policy: pi0.5, random weights, size {size}")
    print(f"device: {device} [{card_name(device)}], dtype: {dtype}", flush=True)
    with Progress(f"building pi0.5 ({size})"):
        policy = integ.build.build_pi05(size, dtype=dtype, device=device, seed=args.seed,
                                        attn_implementation=args.attn)
    return policy, size


def _observation(args: argparse.Namespace, policy, integ, *, size: str, device: str):
    """(camera images, model inputs): one observation that every configuration sees (same noise too)."""
    import torch

    from geoscaffold_kernels.cli._policy import policy_inputs

    cfg = policy.config
    n_cams = len(cfg.image_features)
    cams = _camera_images(args.image, n_cams, tuple(cfg.image_resolution), args.seed)
    if args.policy is not None:
        return cams, policy_inputs(policy, cams, task=args.task, path=args.policy, size=size, seed=args.seed)
    slots = cfg.tokenizer_max_length
    if args.prompt_tokens > slots:  # an error, not a silent clamp
        raise CLIError(f"--prompt-tokens {args.prompt_tokens} exceeds the model's {slots} prompt slots")
    batch = integ.inputs.make_batch(policy, 1, prompt_lengths=[args.prompt_tokens], seed=args.seed)
    mi = batch["model_inputs"]
    for v in range(n_cams):  # the given images, then masked slots (pixels -1, as lerobot fills them)
        valid = v < len(cams)
        mi["images"][v] = cams[v].to(device) * 2 - 1 if valid else -torch.ones_like(mi["images"][v])
        mi["img_masks"][v] = torch.full((1,), valid, dtype=torch.bool, device=device)
    return cams, mi


def _accuracy_runs(policy, mi: dict, configs: list[tuple[str, float]], *, layer: int, views: int, integ):
    """(runs, pictures, grid, actions): per configuration the action difference to the unpruned run, the kept tokens
    and their coverage radius (the unpruned row's diff is a second unpruned run: the noise floor); per ratio
    what the kept-token picture needs. Only the ``views`` valid camera slots (they come first) are
    reported. ``actions``: each configuration's eager actions (``[1, chunk, A]`` float32, CPU)."""
    from geoscaffold_kernels import coverage_radius
    from geoscaffold_kernels.cli.progress import Progress, track

    n_cams = len(policy.config.image_features)
    with Progress("unpruned"):
        ref = _actions(policy, mi)
        again = _actions(policy, mi)
    runs: list[dict[str, Any]] = [
        {"method": "unpruned", "ratio": 0.0, "keep": None, "action_diff": _action_diff(again, ref),
         "coverage_radius": None}
    ]
    pictures: dict[float, dict[str, Any]] = {}
    grid: tuple[int, int] | None = None
    actions = [ref]
    for method, ratio in track(configs[1:], "pruned runs (actions, kept tokens)"):
        with integ.enable_pruning(policy, ratio=ratio, layer=layer, method=method, record=True) as h:
            acts = _actions(policy, mi)
            actions.append(acts)
            idx = h.last_indices.detach().cpu()
            att = h.last_attention.detach().float().cpu() if h.last_attention is not None else None
            qmask = (
                h.last_query_mask.detach().cpu() if getattr(h, "last_query_mask", None) is not None else None
            )
            grid = tuple(h.grid)
        keep = idx.shape[-1] // n_cams
        T = grid[0] * grid[1]
        rad = coverage_radius(idx, grid=grid, num_views=n_cams)[0, :views].tolist()
        kept = [[t - v * T for t in idx[0, v * keep : (v + 1) * keep].tolist()] for v in range(views)]
        runs.append({"method": method, "ratio": ratio, "keep": keep, "action_diff": _action_diff(acts, ref),
                     "coverage_radius": [round(r, 4) for r in rad], "kept": kept})
        pic = pictures.setdefault(ratio, {"kept": {}, "radius": {}, "attention": None, "keep": keep})
        pic["kept"][method] = kept
        pic["radius"][method] = runs[-1]["coverage_radius"]
        if att is not None and pic["attention"] is None:
            pic["attention"] = _anchor_map(att, qmask, views, T)
    return runs, pictures, grid, actions


def _attach_latency(runs: list[dict[str, Any]], samples: list[dict[str, list[float]]], stat: str) -> None:
    """Each run's latency per stage (``stat`` of its samples), the samples, and the speedup over unpruned."""
    reduce = statistics.median if stat == "median" else min
    lats = [{k: reduce(v) for k, v in smp.items()} for smp in samples]
    base = lats[0]
    for r, lat, smp in zip(runs, lats, samples, strict=True):
        r["latency_ms"] = lat
        r["latency_samples_ms"] = smp
        r["speedup"] = {k: base[k] / lat[k] if lat[k] > 0 else None for k in STAGES}


def _attach_graph_latency(runs: list[dict[str, Any]], timings: list[Any], actions: list[Any]) -> None:
    """Each run's ``whole_call_graph``: median total, samples, capture seconds, the speedup over the unpruned
    graph, ``eager_reason`` (``None``: every timed call replayed the graph) and ``max_diff_vs_eager``, the
    largest action difference of the last replay to the same configuration's eager call (``actions``; same
    observation and noise: the graph replays the eager kernels, so 0 is expected)."""
    medians = [statistics.median(t.total_ms) for t in timings]
    for r, t, ms, eager in zip(runs, timings, medians, actions, strict=True):
        r["whole_call_graph"] = {
            "total_ms": ms,
            "total_samples_ms": t.total_ms,
            "capture_s": t.capture_s,
            "speedup": medians[0] / ms if ms > 0 else None,
            "eager_reason": t.eager_reason,
            "max_diff_vs_eager": float((t.actions - eager).abs().max()),
        }


def _write_pictures(out: Path, pictures: dict[float, dict[str, Any]], grid, *, args, policy, size: str,
                    cams) -> list[str]:
    """kept_R<ratio>.png per ratio (kept tokens over each camera image, the anchor attention on the left)."""
    from geoscaffold_kernels.cli.viz import draw_layouts

    cfg = policy.config
    kind = getattr(cfg, "type", "pi05")
    label = f"pi0.5 {size}" if args.policy is None else f"{kind} {args.policy.name}"
    note = (
        "random weights: the attention is untrained, so which tokens score high means little; "
        "load a real checkpoint with --policy"
        if args.policy is None
        else f"task: {args.task!r}"
    )
    files = []
    for ratio, pic in pictures.items():
        fig = draw_layouts(
            pic["kept"],
            grid,
            ratio=ratio,
            keep=pic["keep"],
            images=cams,
            attention=pic["attention"],
            attention_label=f"layer {args.layer - 1} attention",
            radius=pic["radius"],
            regions=(4, 4),
            row_titles=[k.split(".")[-1] for k in cfg.image_features][: len(cams)],
            title=f"{label}: kept tokens at R = {ratio:g} ({pic['keep']} of {grid[0] * grid[1]} per camera)",
            footer=note + "; blue lines: 4x4 regions",
        )
        path = out / f"kept_R{ratio:g}.png"
        fig.save(path)
        files.append(path.name)
    return files


def _header(args: argparse.Namespace, policy, *, device: str, dtype: str, size: str, depth: int) -> dict:
    """demo.json's provenance (command, date, device, versions) and the policy's description."""
    prov = provenance(device, command=["geoscaffold", *getattr(args, "_argv", [])])
    cfg = policy.config
    return {
        "command": prov["command"],
        "date": prov["date"],
        "device": device,
        "device_name": prov["card"],
        "dtype": dtype,
        "attn_implementation": args.attn,
        "policy": {
            "type": getattr(cfg, "type", "pi05"),
            "size": size,
            "checkpoint": str(args.policy) if args.policy else None,
            "decoder_layers": depth,
            "denoise_steps": cfg.num_inference_steps,
            "chunk_size": cfg.chunk_size,
        },
        "versions": {k: prov[k] for k in versions()},
    }


def _print_table(runs: list[dict[str, Any]], stat: str) -> None:
    graph = "whole_call_graph" in runs[0]
    cols = [
        "method",
        "R",
        "keep",
        *(f"{STAGE_LABELS[s]} ms" for s in STAGES),
        "prefill x",
        "total x",
        *(("graph ms", "graph x") if graph else ()),
        "action rel.diff",
        "max |da|",
        "radius",
    ]
    rows = []
    for r in runs:
        lat, sp = r["latency_ms"], r["speedup"]
        rad = r["coverage_radius"]
        g = r.get("whole_call_graph")
        rows.append(
            [
                r["method"],
                f"{r['ratio']:g}",
                r["keep"] if r["keep"] is not None else "all",
                *(round(lat[s], 2) for s in STAGES),
                f"{sp['prefill']:.2f}x",
                f"{sp['total']:.2f}x",
                *((round(g["total_ms"], 2), f"{g['speedup']:.2f}x") if g else ()),
                f"{r['action_diff']['rel_l2']:.3g}",
                f"{r['action_diff']['max_abs']:.3g}",
                f"{sum(rad) / len(rad):.2f}" if rad else "-",
            ]
        )
    print()
    print(format_table(cols, rows, floatfmt=".2f"))
    how = "median" if stat == "median" else "fastest"
    n = len(runs[0].get("latency_samples_ms", {}).get("total", [])) or "?"
    print(
        f"latency: {how} of {n} round-robin run(s) per row; x: speedup over unpruned; action diffs: against"
    )
    print(
        "the unpruned actions (same observation, same noise); the unpruned row's diff is a second unpruned run"
    )
    print("(the noise floor); radius: coverage radius in patches, mean over cameras")
    if graph:
        diff = max(r["whole_call_graph"]["max_diff_vs_eager"] for r in runs)
        print("graph: the whole sample_actions replayed from a CUDA graph (capture_sample_actions), median of "
              f"{len(runs[0]['whole_call_graph']['total_samples_ms'])} replays; its actions against the eager "
              f"call of the same row: max |da| {diff:.3g}")
        for r in runs:
            why = r["whole_call_graph"]["eager_reason"]
            if why is not None:
                print(f"note: {r['method']} R = {r['ratio']:g} ran eagerly, not from the graph: {why}")
