"""The prefix embeddings concatenated by one kernel (the whole-call graph's ``concat_prefix_in_one_kernel=True``).

lerobot's ``embed_prefix`` concatenates each camera slot's image features with the language embeddings along the
token axis. They come in two dtypes: the features in the images' float32 (lerobot keeps the vision tower and its
projector in float32), the language embeddings in the model's bfloat16. Given inputs of mixed dtypes, CUDA's
``torch.cat`` leaves its one batched kernel for one copy per input into the promoted (float32) result; at B = 1
each float32 slot's copy is a plain device-to-device ``cudaMemcpyAsync``, which a CUDA graph records as a memcpy
node. In session 51's profiles (H200) the pruned whole-call graph ran those two nodes on a copy engine, and the
replay's idle time gathered right after them.

Inside :func:`prefix_concatenated_in_one_kernel`, the language embeddings reach ``embed_prefix`` already in the
dtype ``torch.cat`` would promote them to (that of the image features embedded before them in the same call), so
its inputs share one dtype and the concatenation is one kernel. Bit for bit the same prefix: bfloat16 to float32
is exact, and it is the conversion ``torch.cat`` made itself.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator
from typing import Any

import torch
from torch import Tensor

from .shadows import shadowed


@contextlib.contextmanager
def prefix_concatenated_in_one_kernel(model: Any) -> Iterator[None]:
    """Inside the block, ``model``'s language embeddings come in the dtype of the image features embedded before
    them (``torch.promote_types`` of both), so ``embed_prefix``'s concatenation has inputs of one dtype.

    Args:
        model: the inner ``PI05Pytorch`` / ``PI0Pytorch``; its ``paligemma_with_expert.embed_image`` and
            ``embed_language_tokens`` (what lerobot's ``embed_prefix`` calls, images first) are shadowed on the
            instance and restored on exit (raising if something replaced them meanwhile).

    A language embedding with no image features before it (since the previous one) keeps its dtype.
    """
    pwe = model.paligemma_with_expert
    embed_image, embed_language_tokens = pwe.embed_image, pwe.embed_language_tokens
    image_dtypes: list[torch.dtype] = []  # of the features embedded since the last language embedding

    def embed_image_noting_its_dtype(image: Tensor) -> Tensor:
        features = embed_image(image)
        image_dtypes.append(features.dtype)
        return features

    def embed_language_in_the_images_dtype(tokens: Tensor) -> Tensor:
        embeddings = embed_language_tokens(tokens)
        promoted = functools.reduce(torch.promote_types, image_dtypes, embeddings.dtype)
        image_dtypes.clear()
        return embeddings.to(promoted)

    with shadowed([(pwe, "embed_image", embed_image_noting_its_dtype),
                   (pwe, "embed_language_tokens", embed_language_in_the_images_dtype)],
                  "the prefix was concatenated in one dtype"):
        yield
