"""A process-wide workaround for an inductor bug that crashes lerobot's compiled pi0 / pi0.5 (torch 2.11).

The bug (read from torch 2.11's source; seen on an H200 in session 42, ``benchmarks/NOTES.md``): a cumulative
sum over a long, narrow tensor becomes a *split scan* (``torch/_inductor/codegen/triton_split_scan.py``), one
program per ``R0_BLOCK`` elements along the scan, chained by a decoupled look-back through a scratch buffer.
Inductor sizes that buffer for ``ceil(numel / config.triton.min_split_scan_rblock)`` programs (256 by default),
and the kernel's configs are clamped to ``R0_BLOCK >= 256``. The compile modes with
``coordinate_descent_tuning`` (``"max-autotune"``, lerobot's default, and ``"max-autotune-no-cudagraphs"``)
then tune ``R0_BLOCK`` further, halving it with no lower bound (``runtime/coordinate_descent_tuner.py``); the
launch grid follows the tuned block (``SplitScanGrid``), the scratch buffer does not, and the look-back writes
past its end: ``RuntimeError: CUDA driver error: operation not supported on global/shared address space``, or
silently wrong sums. lerobot's ``sample_actions`` has such a scan (``torch.cumsum(prefix_pad_masks, dim=1)``,
the prefix position ids: 1 to 8 rows of ~1000 tokens), so whether a compiled call crashes depends on what the
tuner's timings pick, pruned or not.

The fix: ``min_split_scan_rblock = 1``. The buffer is then sized for any ``R0_BLOCK >= 1`` (24 bytes per scanned
element of an int64 scan: 23 KB for one pi0.5 prefix), so no tuned block can overrun it. It also lifts the
clamp of the kernel's starting configs, so the tuner starts from inductor's plain reduction configs; every
choice it makes is still timed. Integer scans (lerobot's) are exact whatever the split. The setting is read
when a kernel is generated, so it must be in place before the compiled function's first call: lerobot compiles
lazily, at the first call after the constructor, which is why ``enable_pruning`` and the lerobot plugin apply it
when the policy compiles in such a mode. It is not undone by ``disable()``: the unpruned program compiled after
a ``disable()`` has the same scan and needs the same fix.
"""

from __future__ import annotations

import logging
from typing import Any

# the value that sizes the split-scan scratch buffer for any block size (see the module docstring)
WIDE_SPLIT_SCAN_RBLOCK = 1


def tunes_block_sizes(mode: str | None) -> bool:
    """Whether ``torch.compile(mode=mode)`` runs inductor's coordinate descent tuning: by the mode (torch's own
    table, ``torch._inductor.list_mode_options``) or because the process turned it on for every mode."""
    import torch._inductor
    from torch._inductor import config as inductor_config

    if inductor_config.coordinate_descent_tuning:
        return True
    if not mode:
        return False
    try:
        options = torch._inductor.list_mode_options(mode)
    except RuntimeError:  # torch raises for modes it does not know; lerobot passes any string through
        return False
    return bool(options.get("coordinate_descent_tuning"))


def widen_split_scan_workspace() -> int:
    """Size inductor's split-scan scratch buffers for any block size, process-wide (see the module docstring).

    Returns: the previous ``torch._inductor.config.triton.min_split_scan_rblock`` (to restore it in a test).
    """
    from torch._inductor import config as inductor_config

    previous = inductor_config.triton.min_split_scan_rblock
    if previous > WIDE_SPLIT_SCAN_RBLOCK:
        inductor_config.triton.min_split_scan_rblock = WIDE_SPLIT_SCAN_RBLOCK
        logging.getLogger(__name__).info(
            "geoscaffold: inductor's min_split_scan_rblock %d -> %d (coordinate descent tuning can shrink a split "
            "scan's block below the size its scratch buffer was made for; geoscaffold_kernels.integrations."
            "inductor_fixes)", previous, WIDE_SPLIT_SCAN_RBLOCK)
    return previous


def fix_for_compile_mode(config: Any) -> bool:
    """Apply :func:`widen_split_scan_workspace` if a lerobot policy config compiles in a block-tuning mode.

    Args:
        config: a lerobot policy config (``compile_model``, ``compile_mode``), or anything without them.

    Returns: whether the fix was needed (it is applied once; later calls change nothing).
    """
    if not (getattr(config, "compile_model", False) and tunes_block_sizes(getattr(config, "compile_mode", None))):
        return False
    widen_split_scan_workspace()
    return True
