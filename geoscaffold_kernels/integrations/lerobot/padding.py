"""``drop_padding``: tokens that are masked anyway (whole-batch dead camera slots, language padding), removed
before any work is spent on them.

Dead camera slots are left out of ``embed_prefix`` itself, so the vision tower never runs on them and every
later stage (masks, positions, prefill, the action expert's attention) sees a shorter, lossless prefix: a
slot masked in every sample contributes nothing to lerobot's position ids (``cumsum(pad) - 1``) or to any
attention. Language padding is removed by the prefill (:func:`text_columns`) before layer 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

# Rounding unit of the kept prefix length: bounds the number of distinct shapes (recompiles, graphs).
PAD_MULTIPLE = 32


@dataclass(frozen=True)
class DropPlan:
    """What ``drop_padding`` keeps: the camera slots run (indices into the policy's slots), and the text
    length kept (valid tokens first, then padding up to it).

    Slots are the model's: ``sample_actions``' ``images`` list. Through ``policy.select_action`` lerobot
    builds that list with the cameras present in the observation first, in ``config.image_features``
    order, and the missing ones (masked) last, so a run without camera 1 of 3 has slots (0, 1) valid.

    Every shape of the pruned call follows from it, so a CUDA graph captured under one plan is valid for
    every batch that fits it (:meth:`fits`); pin one with ``enable_pruning(..., drop_plan=plan)`` or
    ``handle.pin_drop_plan(plan)``.
    """

    views: tuple[int, ...]
    text_keep: int

    def __post_init__(self) -> None:
        views = self.views
        if not isinstance(views, tuple) or not views or any(isinstance(v, bool) or not isinstance(v, int)
                                                            for v in views):
            raise TypeError(f"DropPlan.views must be a non-empty tuple of ints, got {views!r}")
        if list(views) != sorted(set(views)) or views[0] < 0:
            raise ValueError(f"DropPlan.views must be distinct non-negative slot indices in ascending order, "
                             f"got {views!r}")
        if isinstance(self.text_keep, bool) or not isinstance(self.text_keep, int) or self.text_keep < 0:
            raise TypeError(f"DropPlan.text_keep must be a non-negative int, got {self.text_keep!r}")

    def fits(self, img_masks: Sequence[Tensor], text_masks: Tensor) -> Tensor:
        """``[]`` bool on the device, no host read: does this plan lose nothing of this batch? (every slot it
        drops is masked in every sample, and every sample's valid text fits ``text_keep``).

        img_masks: per camera slot ``[B]`` bool; text_masks: ``[B, L]`` bool.
        """
        fits = text_masks.new_ones((), dtype=torch.bool)  # a fill, not a host-to-device copy: capturable
        dropped = [mask for v, mask in enumerate(img_masks) if v not in self.views]
        if dropped:
            fits = fits & ~torch.stack([mask.any() for mask in dropped]).any()
        if text_masks.shape[1] > 0:
            fits = fits & (text_masks.sum(dim=1).max() <= self.text_keep)
        return fits


def plan_for_batch(img_masks: Sequence[Tensor], text_masks: Tensor, tokens_per_view: int) -> DropPlan:
    """The plan for this batch (**one host read**): the slots with a valid image in some sample, and the
    longest prompt's valid length, the kept prefix rounded up to a multiple of ``PAD_MULTIPLE``."""
    text_len = text_masks.shape[1]
    alive = torch.stack([mask.any() for mask in img_masks]).long()
    most_text = text_masks.sum(dim=1).max().long().reshape(1) if text_len else alive.new_zeros(1)
    flags = torch.cat([alive, most_text]).tolist()  # the one host read
    views = tuple(v for v in range(len(img_masks)) if flags[v]) or (0,)  # all dead: keep one (masked) slot
    run_vis = len(views) * tokens_per_view
    rounded = -(-(run_vis + max(int(flags[-1]), 1)) // PAD_MULTIPLE) * PAD_MULTIPLE
    text_keep = max(1, min(text_len, rounded - run_vis)) if text_len else 0
    return DropPlan(views, text_keep)


def text_columns(text_valid: Tensor, text_keep: int) -> Tensor:
    """``[B, text_keep]`` ascending text positions per sample: its valid tokens in order, then padding.

    text_valid: ``[B, L]`` bool. Device only (a stable sort), no host read.
    """
    order = torch.argsort((~text_valid).to(torch.int8), dim=1, stable=True)[:, :text_keep]
    return order.sort(dim=1).values
