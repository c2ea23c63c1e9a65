"""Turn a local pi0.5 / pi0 checkpoint into a pruned one that lerobot's own commands load.

    geoscaffold wrap-checkpoint ./pi05_libero ./pi05_libero_gs --ratio 0.8
    lerobot-eval --policy.path=./pi05_libero_gs --policy.pruning_ratio=0.875 --env.type=libero ...

DST gets SRC's config.json with every field kept, "type" changed to pi05_geoscaffold / pi0_geoscaffold and
the pruning fields (pruning_ratio, pruning_keep, pruning_layer, pruning_method, pruning_regions,
pruning_rho, pruning_drop_padding) and the whole-call graph fields (cuda_graph, cuda_graph_compile_blocks,
cuda_graph_images_together) added; every other file of SRC (weights, processors, their stats) is
linked, not copied. Any pruning field can still be overridden on lerobot's command line
(--policy.pruning_<field>=...). Needs the plugin (pip install -e plugins/lerobot_policy_geoscaffold).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from geoscaffold_kernels.cli._common import CLIError, grid_arg, methods, ratio_arg


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "src", type=Path, metavar="SRC", help="a local pi05 / pi0 checkpoint folder (save_pretrained)"
    )
    p.add_argument("dst", type=Path, metavar="DST", help="the folder to write (must not exist or be empty)")
    budget = p.add_mutually_exclusive_group()
    budget.add_argument(
        "--ratio",
        type=ratio_arg,
        default=None,
        metavar="R",
        help="pruning ratio R in [0, 1) (default 0: lerobot's stock policy until overridden)",
    )
    budget.add_argument("--keep", type=int, default=None, metavar="N", help="tokens kept per camera instead")
    p.add_argument("--method", choices=methods(), default=None, help="selection preset (default geoscaffold)")
    p.add_argument("--layer", type=int, default=None, metavar="K", help="anchor layer K (default 2)")
    p.add_argument("--regions", type=grid_arg, default=None, metavar="RxC", help="region grid (default 4x4)")
    p.add_argument("--rho", type=float, default=None, help="GeoScaffold query fraction (default 0.2)")
    p.add_argument(
        "--drop-padding",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also drop masked camera slots and language padding (lossless; one host read a call)",
    )
    p.add_argument(
        "--cuda-graph",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="replay the whole action call from CUDA graphs (capture_sample_actions; not with compile_model)",
    )
    p.add_argument(
        "--compile-blocks",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="with --cuda-graph: record inductor-compiled SigLIP layers, MLPs and norms in the graph",
    )
    p.add_argument(
        "--compile-layers",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="with --compile-blocks: compile every Gemma decoder layer whole but for its attention",
    )
    p.add_argument(
        "--images-together",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="with --cuda-graph: record one vision-tower pass over every encoded camera slot, not one per slot",
    )
    p.add_argument(
        "--merge-projections",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="with --cuda-graph: record the action expert's q/k/v and gate/up projections as one GEMM each",
    )
    p.add_argument(
        "--merge-all-projections",
        action="store_true",
        help="with --cuda-graph: merge the prefill language model's and SigLIP's q/k/v (and gate/up) too "
             "(cuda_graph_merge_projections='all')",
    )
    p.add_argument(
        "--hardlink",
        action="store_true",
        help="hard links instead of absolute symlinks (same filesystem; survives SRC moving)",
    )
    p.add_argument("--force", action="store_true", help="replace DST if it is a wrapped checkpoint")


def run(args: argparse.Namespace) -> int:
    checkpoint = _checkpoint_module()
    fields = {
        "ratio": args.ratio,
        "keep": args.keep,
        "method": args.method,
        "layer": args.layer,
        "regions": args.regions,
        "rho": args.rho,
        "drop_padding": args.drop_padding,
    }
    if args.keep is not None:
        fields["ratio"] = 0.0  # keep replaces the ratio (a wrapped SRC may carry one)
    try:
        dst = checkpoint.wrap_checkpoint(
            args.src,
            args.dst,
            link="hardlink" if args.hardlink else "symlink",
            overwrite=args.force,
            cuda_graph=args.cuda_graph,
            cuda_graph_compile_blocks=args.compile_blocks,
            cuda_graph_images_together=args.images_together,
            cuda_graph_merge_projections="all" if args.merge_all_projections else args.merge_projections,
            cuda_graph_compile_layers=args.compile_layers,
            **{k: v for k, v in fields.items() if v is not None},
        )
    except (FileNotFoundError, FileExistsError, ValueError, TypeError, OSError) as error:
        raise CLIError(str(error), prog="geoscaffold wrap-checkpoint") from None
    config = checkpoint.read_config(dst)
    budget = (
        f"keep={config['pruning_keep']}"
        if config["pruning_keep"] is not None
        else f"ratio={config['pruning_ratio']}"
    )
    print(
        f"wrote {dst}: type {config['type']}, {budget}, method {config['pruning_method']}, "
        f"layer {config['pruning_layer']}{', whole-call CUDA graph' if config['cuda_graph'] else ''}"
        f"{' with compiled blocks' if config['cuda_graph_compile_blocks'] else ''}"
        f"{' and layers' if config.get('cuda_graph_compile_layers') else ''}"
        f"{', images encoded together' if config.get('cuda_graph_images_together') else ''}"
        f"{', projections merged' if config.get('cuda_graph_merge_projections') else ''}"
        f"{' (all)' if config.get('cuda_graph_merge_projections') == 'all' else ''} "
        f"(weights linked from {args.src.resolve()})"
    )
    print(
        f"run: lerobot-eval --policy.path={dst} [--policy.pruning_ratio=R] --env.type=libero --env.task=..."
    )
    return 0


def _checkpoint_module():
    from geoscaffold_kernels.cli._plugin import import_plugin

    return import_plugin("checkpoint")
