"""The prefix + suffix keys and values of each action-expert layer built once per call, while a graph records.

In every denoise step each expert layer attends its suffix (the action tokens) to ``[prefix cache, suffix]``:
:class:`~.denoise.PrefixKV` hands the attention ``torch.cat([prefix, suffix])`` of the keys and of the values,
two copies of the whole prefix per layer and step (180 of each in a 10-step B = 1 call; on an H100 the two
``CatArrayBatchedCopy`` kernels took 4.0 and 2.0 us each, ``benchmarks/results/profile_h100.json``). The prefix is
the same in all ten steps; only the suffix changes.

Inside :func:`suffix_written_in_place` the first step of a call builds that concatenation as before and keeps
it; every later step of the same call writes its suffix keys / values into the kept tensors' last rows
(``copy_`` of the suffix alone, ``[B, Hkv, S, D]``) and hands the attention the same tensors. The attention
reads the same values in the same layout: bit for bit what the concatenation gives (``tests/test_suffix_in_place.py``).
A kept pair is reused only for the very prefix tensors it was built from and the same suffix length, so a new
prefill (a new call, eager or replayed) or another shape starts a new pair. Step ``t + 1`` overwrites the rows
step ``t``'s attention read; on one stream that attention has run by then, and nothing keeps the pair between
steps (lerobot's step discards the keys and values the layer saw).

Used by :class:`~.graphs.WholeCallGraph` around its warm-up and capture with ``suffix_in_place=True`` (opt-in
until timed on a GPU); calls outside a recording concatenate as before.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import torch
from torch import Tensor

# One dict per active block (a stack: blocks may nest): id(cache layer) -> (its prefix keys, its prefix values,
# the kept [prefix, suffix] keys, values). The prefix tensors are kept so a reused id can never match.
_kept: list[dict[int, tuple[Tensor, Tensor, Tensor, Tensor]]] = []


@contextlib.contextmanager
def suffix_written_in_place() -> Iterator[None]:
    """Inside the block, :func:`joined_keys_values` keeps each layer's concatenation and writes later suffixes
    into it; on exit every kept tensor is let go."""
    _kept.append({})
    try:
        yield
    finally:
        _kept.pop()


def joined_keys_values(layer: Any, key_states: Tensor, value_states: Tensor) -> tuple[Tensor, Tensor] | None:
    """``(cat([layer.keys, key_states]), cat([layer.values, value_states]))`` along the sequence, from a kept
    pair when the block has one for these prefix tensors, else built and kept; None outside the block.

    Args:
        layer: a prefix cache layer (``.keys`` / ``.values``: ``[B, Hkv, P, D]``).
        key_states, value_states: this step's suffix, ``[B, Hkv, S, D]``.

    Returns: ``[B, Hkv, P + S, D]`` keys and values.
    """
    if not _kept:
        return None
    kept = _kept[-1]
    prefix_keys, prefix_values = layer.keys, layer.values
    entry = kept.get(id(layer))
    rows = prefix_keys.shape[-2]
    if (entry is not None and entry[0] is prefix_keys and entry[1] is prefix_values
            and entry[2].shape[-2] == rows + key_states.shape[-2] and entry[2].dtype == key_states.dtype
            and entry[3].shape[-2] == rows + value_states.shape[-2] and entry[3].dtype == value_states.dtype):
        keys, values = entry[2], entry[3]
        keys[..., rows:, :].copy_(key_states)
        values[..., rows:, :].copy_(value_states)
        return keys, values
    keys = torch.cat([prefix_keys, key_states], dim=-2)
    values = torch.cat([prefix_values, value_states], dim=-2)
    kept[id(layer)] = (prefix_keys, prefix_values, keys, values)
    return keys, values
