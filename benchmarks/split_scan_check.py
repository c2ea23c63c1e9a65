"""GPU check of inductor's split-scan overflow and its fix (``geoscaffold_kernels.integrations.inductor_fixes``).

Compiles lerobot's prefix position ids (``torch.cumsum(torch.cat(masks, 1), 1) - 1``, the scan a compiled pi0.5
call crashed in, session 42) in ``"max-autotune-no-cudagraphs"``, with coordinate descent tuning made to pick a
small ``R0_BLOCK`` (what its timings may pick on their own: the crash of session 42 did not need forcing), and
compares with eager. Without ``--fixed`` the launch grid outgrows the scratch buffer (a CUDA error or wrong sums
expected); with it, the sums must be exact. Prints one JSON line; a CUDA error poisons the process, so the
test runs each case in its own process (``tests/test_gpu_fast_path.py``).

    python benchmarks/split_scan_check.py [--fixed] [--rblock 16] [--batch 2] [--views 768] [--text 24]
"""

from __future__ import annotations

import argparse
import copy
import json

import torch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fixed", action="store_true", help="apply inductor_fixes.widen_split_scan_workspace")
    parser.add_argument("--rblock", type=int, default=16, help="R0_BLOCK the tuner is made to pick")
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--views", type=int, default=768, help="image tokens (3 slots x 256 in the tiny model)")
    parser.add_argument("--text", type=int, default=24, help="language tokens")
    args = parser.parse_args()

    from torch._inductor import config as inductor_config
    from torch._inductor.runtime import coordinate_descent_tuner

    from geoscaffold_kernels.integrations.inductor_fixes import widen_split_scan_workspace

    inductor_config.force_disable_caches = True  # a cached kernel would skip the tuner this check drives
    if args.fixed:
        widen_split_scan_workspace()
    forced: list[int] = []

    def small_block(self, func, baseline_config, baseline_timing=None):  # the tuner's choice, made for it
        if "R0_BLOCK" not in baseline_config.kwargs:
            return baseline_config
        config = copy.deepcopy(baseline_config)
        config.kwargs["R0_BLOCK"] = args.rblock
        forced.append(baseline_config.kwargs["R0_BLOCK"])
        return config

    coordinate_descent_tuner.CoordescTuner.autotune = small_block

    def position_ids(image_masks: torch.Tensor, text_masks: torch.Tensor) -> torch.Tensor:
        return torch.cumsum(torch.cat([image_masks, text_masks], dim=1), dim=1) - 1

    generator = torch.Generator("cuda").manual_seed(0)
    image = torch.rand(args.batch, args.views, device="cuda", generator=generator) > 0.3
    text = torch.rand(args.batch, args.text, device="cuda", generator=generator) > 0.5
    result = {"fixed": args.fixed, "min_split_scan_rblock": inductor_config.triton.min_split_scan_rblock}
    try:
        got = torch.compile(position_ids, mode="max-autotune-no-cudagraphs", dynamic=False)(image, text)
        torch.cuda.synchronize()
        result["equal"] = bool(torch.equal(got, position_ids(image, text)))
    except RuntimeError as error:
        result["error"] = str(error).splitlines()[0]
    result["forced_from"] = forced  # the R0_BLOCK of each tuned scan before it was forced (empty: no scan tuned)
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
