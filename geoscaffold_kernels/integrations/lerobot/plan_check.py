"""A pinned ``drop_padding`` plan's fit check, run beside the whole-call graph's replay instead of inside it.

A graph captured for a pinned plan must not hand back actions for a batch the plan loses live tokens of (a
masked camera slot that became live, a longer prompt). Until session 55 the graph computed that flag in its first
kernels and the host read it after the replay was queued, which made the host wait for the whole replay: the call
returned ~0.2 ms after the GPU finished (the sync's wake-up and the Python after it, H200 session 54:
``results/raw/2026-12-24_h200_s54/launch_*.json``), where a call without a pinned plan returns right after the
launch and lets the caller's own host work (lerobot's action queue, the postprocessor) overlap the replay.

Here the check's few small kernels run on a high-priority side stream that waits only for the static inputs'
copies, so they run while the replay does, and the host waits for them alone. They read the same static inputs
the replay reads (read only by both), and the host has waited for them before the call returns, so the next
call's copies never overwrite inputs they still read. A replay found to have run on a misfit batch is discarded
by the caller (``graphs.WholeCallGraph.__call__``), as before.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from .padding import DropPlan


class PlanCheck:
    """Whether each replayed batch fits the pinned ``plan`` its graph was captured for.

    img_masks: per camera slot ``[B]`` bool, text_masks: ``[B, L]`` bool: the graph's static inputs (what each
    call copies the batch into). On a GPU the check runs on a side stream beside the replay; elsewhere (the CPU
    stand-ins of the tests) it runs when launched.

    Per call: :meth:`inputs_copied` after the static inputs' copies and before the replay's launch (one event
    record), :meth:`launch` after it, :meth:`fits` for the answer.
    """

    def __init__(self, plan: DropPlan, img_masks: Sequence[Tensor], text_masks: Tensor) -> None:
        self.plan, self.img_masks, self.text_masks = plan, list(img_masks), text_masks
        self._on_gpu = text_masks.device.type == "cuda"
        # the last answer, on the host: pinned so that the side stream's copy into it is asynchronous
        self.flag = torch.ones((), dtype=torch.bool, pin_memory=self._on_gpu)
        self._pending = False
        if self._on_gpu:
            # high priority: its kernels take the next free SM ahead of the replay's queued blocks
            self._stream = torch.cuda.Stream(text_masks.device, priority=-1)
            self._inputs_ready = torch.cuda.Event()
            self._done = torch.cuda.Event()

    def inputs_copied(self) -> None:
        """Mark, on the current stream, the point where this call's static inputs hold the batch."""
        if self._on_gpu:
            self._inputs_ready.record()

    def launch(self) -> None:
        """Queue the check (after the replay's launch, so that nothing waits for the host here)."""
        if not self._on_gpu:
            self.flag.copy_(self.plan.fits(self.img_masks, self.text_masks))
            return
        with torch.cuda.stream(self._stream):
            self._stream.wait_event(self._inputs_ready)
            self.flag.copy_(self.plan.fits(self.img_masks, self.text_masks), non_blocking=True)
            self._done.record(self._stream)
        self._pending = True

    def wait(self) -> None:
        """Wait for the check's kernels (not the replay's)."""
        if self._pending:
            self._done.synchronize()
            self._pending = False

    def fits(self) -> bool:
        """Whether the batch of the call last launched fits the plan (waits for the check alone)."""
        self.wait()
        return bool(self.flag)
