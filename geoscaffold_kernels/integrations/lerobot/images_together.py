"""Every camera of an action call through the vision tower in one batch, instead of lerobot's one call per camera.

lerobot's ``embed_prefix`` encodes the camera slots one after another (``embed_image`` per slot, each
``[B, 3, H, W]``). At B = 1 that is three SigLIP passes over 256 tokens each, whose GEMMs fill a fraction of a
large GPU: on an H100 at TF32 the 3-slot encode took 10.5 ms at B = 1 (3.5 ms an image) and 34.8 ms at B = 8
(1.45 ms an image; ``benchmarks/results/e2e_h100.json``, ``graph+blocks``). Concatenating the slots into one
``[V * B, 3, H, W]`` batch gives the tower the work of the B = 8 rows in a single pass.

The tower treats every image on its own (patch embedding, attention within an image, per-token norms), so
each image's features are the same computation either way; what can differ is the GEMM kernel the library
picks for the larger batch, and with it the last bits of the float32 sums. On the CPU test model the actions
come out bit for bit the same (the test allows 1e-5, ``tests/test_images_together.py``); on a GPU that is not
promised, which is why :func:`~.graphs.capture_sample_actions` takes it only when asked
(``encode_images_together=True``; the plugin's ``cuda_graph_images_together``). Measured on an H200 (session 44,
``graph+blocks+images`` rows of ``benchmarks/results/e2e_h200.json``): the 3-slot B = 1 encode from 10.3 to
5.1 ms, the whole unpruned call from 35.9 to 30.3 ms in one process, with the actions' difference to the eager
call unchanged (1.7e-3 against 1.8e-3 for ``graph+blocks`` alone, bfloat16 full-size model).

Used by :class:`~.graphs.WholeCallGraph` around its warm-up and capture: the recorded graph then holds one
vision-tower pass. ``views`` are the slots the call encodes (a pinned ``drop_padding`` plan's ``views``; None:
all), so slots the pruning seam drops are not encoded. A slot requested that was not encoded in advance (other
shapes, a seam that picks other slots) goes through lerobot's own ``embed_image``, so the result never depends on
``views`` being right, only the speed does.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from typing import Any

import torch
from torch import Tensor

from .shadows import shadowed


def _batchable(images: list[Tensor]) -> bool:
    first = images[0]
    return len(images) > 1 and all(isinstance(image, Tensor) and image.shape == first.shape
                                   and image.dtype == first.dtype and image.device == first.device
                                   for image in images)


@contextlib.contextmanager
def images_encoded_together(model: Any, views: Sequence[int] | None = None) -> Iterator[None]:
    """Inside the block, each ``model.embed_prefix`` call encodes its camera slots in one vision-tower pass.

    Args:
        model: the inner ``PI05Pytorch`` / ``PI0Pytorch`` (its ``paligemma_with_expert.embed_image`` is what
            lerobot calls per slot).
        views: the slot indices the call will encode (``DropPlan.views`` under a pinned ``drop_padding`` plan);
            None: every slot.

    Shadows ``model.embed_prefix`` and ``model.paligemma_with_expert.embed_image`` on the instance and restores
    both on exit (raising if something replaced them meanwhile, which would otherwise be undone silently).
    """
    pwe = model.paligemma_with_expert
    original_embed_prefix, original_embed_image = model.embed_prefix, pwe.embed_image
    encoded: list[tuple[Tensor, Tensor]] = []  # (image, its features) of the embed_prefix call running now

    def embed_image(image: Tensor) -> Tensor:
        for index, (source, features) in enumerate(encoded):
            if source is image:
                del encoded[index]
                return features
        return original_embed_image(image)

    def embed_prefix(images: Sequence[Tensor], img_masks: Sequence[Tensor], *args: Any, **kwargs: Any):
        slots = range(len(images)) if views is None else [v for v in views if v < len(images)]
        chosen = [images[v] for v in slots]
        outer = list(encoded)
        if chosen and _batchable(chosen):
            features = original_embed_image(torch.cat(chosen, dim=0)).split(chosen[0].shape[0], dim=0)
            encoded[:] = list(zip(chosen, features, strict=True))
        try:
            return original_embed_prefix(images, img_masks, *args, **kwargs)
        finally:
            encoded[:] = outer

    with shadowed([(model, "embed_prefix", embed_prefix), (pwe, "embed_image", embed_image)],
                  "the images were encoded together"):
        yield
