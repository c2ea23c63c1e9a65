"""Time to compile lerobot's ``compile_model=True`` pi0.5, unpruned against pruned (issue 15: at most 1.5x).

One variant per process (inductor keeps state between compiles in one process; run with
``TORCHINDUCTOR_FORCE_DISABLE_CACHES=1`` so that no earlier run's cache answers):

    TORCHINDUCTOR_FORCE_DISABLE_CACHES=1 python benchmarks/compile_time.py unpruned        # tiny, CPU
    TORCHINDUCTOR_FORCE_DISABLE_CACHES=1 python benchmarks/compile_time.py pruned
    TORCHINDUCTOR_FORCE_DISABLE_CACHES=1 python benchmarks/compile_time.py drop_padding
    python benchmarks/compile_time.py pruned --size full --device cuda --mode reduce-overhead

Prints the first call's time (the compile), the second call's, and dynamo's graph and graph-break counts.
On the GPU, ``benchmarks/bench_e2e.py --engines compile`` records the same first-call time as ``compile_s``.
"""

from __future__ import annotations

import argparse
import time

import torch

SLOTS, MASKED, PROMPT, MAX_LENGTH = 3, (1,), 15, 24


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("variant", choices=["unpruned", "pruned", "drop_padding"])
    parser.add_argument("--size", default="tiny", choices=["tiny", "small", "full"])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--mode", default="default", help="lerobot compile_mode")
    parser.add_argument("--steps", type=int, default=10)
    args = parser.parse_args(argv)

    from torch._dynamo.utils import counters

    from geoscaffold_kernels.integrations.lerobot import DropPlan, enable_pruning
    from geoscaffold_kernels.lerobot_tools.build import build_pi05
    from geoscaffold_kernels.lerobot_tools.inputs import make_batch

    dtype = "bfloat16" if args.device.startswith("cuda") else "float32"
    policy = build_pi05(args.size, dtype=dtype, device=args.device, num_cameras=SLOTS, compile_model=True,
                        compile_mode=args.mode)
    if args.variant != "unpruned":
        drop = args.variant == "drop_padding"
        plan = DropPlan(tuple(v for v in range(SLOTS) if v not in MASKED), MAX_LENGTH) if drop else None
        enable_pruning(policy, ratio=0.8, drop_padding=drop, drop_plan=plan)

    def call(seed: int) -> float:
        inputs = make_batch(policy, 1, SLOTS, MASKED, (PROMPT,), seed, max_length=MAX_LENGTH)["model_inputs"]
        started = time.perf_counter()
        with torch.no_grad():
            policy.model.sample_actions(**inputs, num_steps=args.steps)
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        return time.perf_counter() - started

    counters.clear()
    first, second = call(1), call(2)
    print(f"{args.variant} ({args.size}, {args.device}, {args.mode}): compile (first call) {first:.1f} s, "
          f"second call {second:.3f} s, graphs {counters['stats']['unique_graphs']}, "
          f"graph breaks {sum(counters['graph_break'].values())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
