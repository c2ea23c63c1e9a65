"""lerobot's per-step copy of an *unpruned* prefix cache, skipped while a whole-call graph records.

Every lerobot denoise step copies the whole prefix KV cache (``clone_past_key_values``: 10 copies a call,
2.1 ms of the 37.6 ms unpruned ``graph+blocks`` call on an H200) only so that the suffix's cache ``update``
grows a throwaway object. The pruned denoise step already reads the prefix in place (:mod:`.denoise`); this
does the same for a plain cache, so an unpruned graph does not pay a copy its pruned graphs skip (pruning's
measured speedup would otherwise include it). Same shortcut, same proof: lerobot's clone gets zero-length
stand-ins, the action expert's own layers read ``[prefix, suffix]`` through :class:`~.denoise.PrefixKV`, bit for
bit the keys and values the clone would have held (``tests/test_prefix_in_place.py``, against lerobot's step).

Used by :class:`~.graphs.WholeCallGraph` around its warm-up and capture when no pruning handle is enabled; the
recorded graph then has no copy, and calls outside a recording (eager fallbacks) run lerobot's own step.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

from torch import Tensor

from .calls import argument_index, argument_of, replace_argument
from .denoise import PrefixKV, empty_stand_in, is_stand_in_clone, pruned_denoise
from .shadows import shadowed


@contextlib.contextmanager
def prefix_read_in_place(model: Any) -> Iterator[None]:
    """Inside the block, ``model``'s denoise steps over a plain prefix cache read it in place (no per-step copy).

    Args:
        model: the inner ``PI05Pytorch`` / ``PI0Pytorch``, with no pruning handle enabled (a pruned cache
            already takes this path through the handle's own seam).

    Shadows ``model.denoise_step`` and ``model.paligemma_with_expert.forward`` on the instance and restores both
    on exit (raising if something replaced them meanwhile, which would otherwise be undone silently).
    """
    pwe = model.paligemma_with_expert
    expert = pwe.gemma_expert.model
    depth = len(expert.layers)
    original_forward, original_denoise_step = pwe.forward, model.denoise_step
    cache_index = argument_index(original_denoise_step, "past_key_values")
    reading: list[PrefixKV] = []  # the prefix of the denoise step running now (steps do not nest; a stack anyway)

    def denoise_step(*args: Any, **kwargs: Any):
        cache = argument_of(args, kwargs, cache_index, "past_key_values")
        if len(getattr(cache, "layers", ())) != depth:  # not a prefix cache of this model: lerobot's step
            return original_denoise_step(*args, **kwargs)
        args, kwargs = replace_argument(args, kwargs, cache_index, "past_key_values", empty_stand_in(cache))
        reading.append(PrefixKV(cache))
        try:
            return original_denoise_step(*args, **kwargs)
        finally:
            reading.pop()

    def forward(attention_mask: Tensor | None = None, position_ids: Tensor | None = None,
                past_key_values: Any = None, inputs_embeds: list[Tensor | None] | None = None,
                use_cache: bool | None = None, adarms_cond: list[Tensor | None] | None = None):
        if (reading and inputs_embeds is not None and inputs_embeds[0] is None
                and is_stand_in_clone(past_key_values, depth)):
            cond = adarms_cond[1] if adarms_cond is not None else None
            suffix = pruned_denoise(expert, inputs_embeds[1], attention_mask, position_ids, reading[-1],
                                    [None] * depth, cond, None)
            return [None, suffix], None
        return original_forward(attention_mask=attention_mask, position_ids=position_ids,
                                past_key_values=past_key_values, inputs_embeds=inputs_embeds,
                                use_cache=use_cache, adarms_cond=adarms_cond)

    with shadowed([(model, "denoise_step", denoise_step), (pwe, "forward", forward)], "the prefix was read in place"):
        yield
