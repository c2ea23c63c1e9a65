"""The action expert's attention as one fused kernel over ``[prefix, suffix]``, while a whole-call graph records.

In a B = 1 denoise step each action-expert layer attends 50 suffix queries (8 heads, one key/value head of 256)
to the prefix cache plus the suffix. lerobot runs that as transformers' ``eager_attention_forward``: a
concatenation of the prefix and suffix keys and values (two copies of the whole prefix per layer and step), a
score GEMM, the mask and a float32 softmax, a value GEMM and a transpose copy. In the graph those are 6-7
kernels of a few microseconds each, about 25 us per layer and step (H100 profile of the fastest engine,
``benchmarks/results/profile_h100.json``: 180 of each a call), for a problem that reads under 1 MB.
:func:`~geoscaffold_kernels.expert_attention.expert_attention` does it in one or two launches (split-key partials
and their combination) and reads the prefix and the suffix where they lie, so the concatenation goes too.

How it is routed, narrowly:

- inside :meth:`FusedExpertAttention.active`, our denoise step (:func:`~.denoise.pruned_denoise`, which runs the
  action expert's own layers for pruned calls and for the in-place unpruned ones a graph records) runs the
  layers under the attention implementation :data:`ATTENTION_NAME` (:func:`fused_implementation`), registered in
  transformers' ``AttentionInterface`` (the documented way to add an attention function). lerobot's own
  denoise step sets the expert's ``_attn_implementation`` to ``"eager"`` on every call, so the setting is ours
  only for the while our step runs its layers, and PaliGemma's prefill never sees it;
- our prefix reader (:class:`~.denoise.PrefixKV`) asks :func:`stash_prefix` first: while active, it leaves the
  prefix with us for the layer's attention call and returns the suffix alone instead of the concatenation;
- :func:`fused_expert_attention` takes that layer's prefix back and runs the kernel. With nothing stashed (a
  plain cache whose ``update`` concatenated already) the prefix is empty and the keys are the whole sequence.

Not bit for bit: the kernel rounds the scores to bfloat16 like the score GEMM does, but sums the softmax and the
value product in another order and does not round the weights to bfloat16 before the value product (the eager
code does), so outputs agree to bfloat16 rounding. Opt-in and experimental:
``capture_sample_actions(fuse_attention=True)``. Measured on an H200 (session 48, ``results/e2e_attn_h200.json``)
it is 0.2-1.3 ms *slower* per call than the inductor-compiled eager attention it replaces: the kernel's own floor
(~18 us per layer and step) is the problem, and ``benchmarks/bench_denoise_attention.py`` sweeps its launch
configurations for the tuning. Calls outside a recording run lerobot's attention unchanged.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from typing import Any

from torch import Tensor

ATTENTION_NAME = "geoscaffold_fused_expert"  # the key in transformers' AttentionInterface
# block_m x block_n x splits x num_warps [x value_split] of the kernel's launches (0: the launcher's default),
# e.g. the best_overall_config of benchmarks/bench_denoise_attention.py on the card; unset: every default
CONFIG_VARIABLE = "GEOSCAFFOLD_EXPERT_ATTENTION_CONFIG"
# One dict per active recording (a stack: contexts may nest), layer index -> (prefix keys, prefix values) that
# PrefixKV left for that layer's attention call.
_stashes: list[dict[int, tuple[Tensor, Tensor]]] = []
_options: dict[str, int | None] = {}  # launch_options() of the innermost active block


def fused_implementation() -> str | None:
    """:data:`ATTENTION_NAME` inside a :meth:`FusedExpertAttention.active` block, else None (keep the config's)."""
    return ATTENTION_NAME if _stashes else None


def stash_prefix(layer_idx: int, keys: Tensor, values: Tensor) -> bool:
    """Keep ``keys`` / ``values`` (``[B, Hkv, P, D]``, layer ``layer_idx``'s prefix) for the layer's fused
    attention call; False (nothing kept) when no :meth:`FusedExpertAttention.active` block is running."""
    if not _stashes:
        return False
    _stashes[-1][layer_idx] = (keys, values)
    return True


def launch_options(config: str | None = None) -> dict[str, int | None]:
    """``expert_attention`` keyword arguments from ``config`` (default: the environment's
    :data:`CONFIG_VARIABLE`): ``"64x32x1x8"`` or ``"64x32x0x4x2"`` (``block_m x block_n x splits x num_warps
    [x value_split]``, 0 for the launcher's default); ``{}`` when unset. Raises ``ValueError`` naming the
    variable for anything else."""
    if config is None:
        config = os.environ.get(CONFIG_VARIABLE, "")
    if not config:
        return {}
    fields = config.lower().split("x")
    if len(fields) not in (4, 5) or not all(f.isdigit() for f in fields):
        raise ValueError(f"{CONFIG_VARIABLE} must be block_m x block_n x splits x num_warps [x value_split] "
                         f"(integers, 0: default), e.g. 64x32x1x8; got {config!r}")
    values = [int(f) for f in fields]
    options: dict[str, int | None] = dict(zip(("block_m", "block_n", "splits", "num_warps"),
                                              (v or None for v in values[:4])))
    options["value_split"] = values[4] if len(values) == 5 and values[4] else 1
    return options


def fused_expert_attention(module: Any, query: Tensor, key: Tensor, value: Tensor, attention_mask: Tensor | None,
                           scaling: float | None = None, dropout: float = 0.0, **kwargs: Any) -> tuple[Tensor, None]:
    """transformers' attention-function signature (``AttentionInterface``) over the fused kernel.

    Args:
        module: the calling ``GemmaAttention`` (its ``layer_idx`` finds the stashed prefix).
        query: ``[B, H, S, D]``.
        key, value: ``[B, Hkv, Sk, D]``, the suffix (the prefix stashed) or the whole sequence.
        attention_mask: ``[B, 1, S, P + Sk]`` additive (lerobot's float32 mask).
        scaling: the score scale (``module.scaling`` when None).
        dropout: must be 0 (inference).

    Returns: ``([B, S, H, D], None)`` (no attention weights).
    """
    from transformers.models.gemma.modeling_gemma import eager_attention_forward

    from ...expert_attention import expert_attention

    stash = _stashes[-1] if _stashes else {}
    prefix = stash.pop(getattr(module, "layer_idx", None), None)
    if attention_mask is None or dropout != 0.0 or getattr(module, "training", False):
        if prefix is not None:  # what PrefixKV would have returned
            import torch

            key, value = torch.cat([prefix[0], key], dim=-2), torch.cat([prefix[1], value], dim=-2)
        return eager_attention_forward(module, query, key, value, attention_mask, scaling=scaling,
                                       dropout=dropout, **kwargs)
    prefix_key, prefix_value = prefix if prefix is not None else (key[..., :0, :], value[..., :0, :])
    out = expert_attention(query, prefix_key, prefix_value, key, value, attention_mask,
                           module.scaling if scaling is None else scaling, **_options)
    return out, None


def _register() -> None:
    from transformers import AttentionInterface

    if AttentionInterface._global_mapping.get(ATTENTION_NAME) is not fused_expert_attention:
        AttentionInterface.register(ATTENTION_NAME, fused_expert_attention)


class FusedExpertAttention:
    """The action expert of a pi0.5 / pi0 model with its attention routed to the fused kernel inside
    :meth:`active` (see the module docstring).

    Args:
        policy: a ``PI05Policy`` / ``PI0Policy`` or the inner model.
    """

    def __init__(self, policy: Any) -> None:
        from .seam import (
            resolve_model,  # (the seam imports the denoise step, which imports stash_prefix from here)
        )

        self.model = resolve_model(policy)
        _register()

    @contextlib.contextmanager
    def active(self) -> Iterator[None]:
        """Inside the block, our denoise step's expert layers (and our prefix reader) use the fused kernel,
        launched as :data:`CONFIG_VARIABLE` says (read here, on entry: a bad value raises before any call)."""
        global _options
        outer, _options = _options, launch_options()
        _stashes.append({})
        try:
            yield
        finally:
            _stashes.pop()
            _options = outer

    def __repr__(self) -> str:
        return f"FusedExpertAttention({ATTENTION_NAME!r})"
