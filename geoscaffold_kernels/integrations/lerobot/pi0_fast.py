"""pi0-FAST: visual-token pruning of lerobot's ``PI0FastPytorch`` backbone, in both of its sampling paths.

pi0-FAST has no action expert: ``sample_actions_fast_kv_cache`` prefills ``[V camera slots x T, prompt, BOS]``
through the PaliGemma backbone (``paligemma.model.language_model``, a ``PiGemmaModel``) with
``use_cache=True`` and then decodes up to ``max_decoding_steps`` FAST tokens one at a time over that cache;
``sample_actions_fast`` re-runs the whole growing sequence each step without a cache. Both call the
backbone's ``forward``, whose layer loop is the seam of the transformers-decoder integration
(``geoscaffold_kernels.integrations.transformers``), so that integration prunes it unchanged: layers ``>= K``
run on (and cache) the kept prefix only, and every decode step attends to the pruned cache.

The queries are the prompt and BOS rows of the prefix (never the generated tokens), so the plain path
selects, at every step, the tokens the KV-cache path selects once: the prefix rows do not attend to later
tokens, so their anchor-layer attention is the same at every step. This handle shadows one more attribute,
``model.embed_prefix_fast``, to read the prefix length of each call (and check the visual span).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Self

from torch import Tensor

from .seam import inner_model

_MISSING = object()


def _resolve(policy: Any) -> Any:
    return inner_model(policy, ("embed_prefix_fast", "sample_actions_fast", "sample_actions_fast_kv_cache",
                                "paligemma_with_expert"), "a lerobot PI0FastPolicy or its PI0FastPytorch")


class Pi0FastPruningHandle:
    """Pruning enabled on one live pi0-FAST model; ``disable()`` or leaving the ``with`` block restores it.

    ``last_indices`` / ``last_columns`` / ``last_attention`` / ``last_query_mask`` are the backbone handle's
    (see ``geoscaffold_kernels.integrations.transformers.PruningHandle``): the last prefill's selection.
    Ownership as there: ``disable()`` undoes only this handle's shadows, is a no-op once disabled, and raises
    without restoring anything if another patch sits on one of them.
    """

    def __init__(self, model: Any, backbone_handle: Any, tokens_per_view: int, num_views: int) -> None:
        self.model = model
        self.backbone = backbone_handle
        self._visual = tokens_per_view * num_views
        original = model.embed_prefix_fast

        def embed_prefix_fast(*args: Any, **kwargs: Any) -> Any:
            out = original(*args, **kwargs)
            embs, total_images = out[0], out[3]
            if total_images != self._visual:
                raise ValueError(f"this prefix has {total_images} image tokens; pruning was enabled for "
                                 f"{num_views} camera slots of {tokens_per_view} tokens ({self._visual})")
            # queries: the prompt + BOS rows of this prefix, whatever is appended after it
            self.backbone.config = dataclasses.replace(self.backbone.config, queries=(self._visual, embs.shape[1]))
            return out

        self._saved = model.__dict__.get("embed_prefix_fast", _MISSING)
        self._ours: Any = embed_prefix_fast
        model.embed_prefix_fast = embed_prefix_fast

    @property
    def enabled(self) -> bool:
        return self._ours is not None

    def __getattr__(self, name: str) -> Tensor | None:
        if name in ("last_indices", "last_columns", "last_attention", "last_query_mask", "config"):
            return getattr(self.backbone, name)
        raise AttributeError(name)

    def disable(self) -> None:
        """Restore ``embed_prefix_fast`` and the backbone; a no-op once disabled.

        Raises:
            RuntimeError: one of the shadowed attributes was patched again after this handle (nothing changed).
        """
        if self._ours is None:
            return
        if self.model.__dict__.get("embed_prefix_fast") is not self._ours:
            raise RuntimeError("cannot disable pruning: embed_prefix_fast was patched again after enable_pruning; "
                               "undo that patch first (nothing was restored)")
        self.backbone.disable()  # raises, changing nothing, if a backbone shadow is not its own any more
        if self._saved is _MISSING:
            del self.model.__dict__["embed_prefix_fast"]
        else:
            self.model.__dict__["embed_prefix_fast"] = self._saved
        self._ours = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.disable()

    def __repr__(self) -> str:
        return f"Pi0Fast{self.backbone!r}"


def enable_pruning_fast(policy: Any, *, ratio: float | None = None, keep: int | None = None, layer: int = 2,
                        method: str = "geoscaffold", regions: tuple[int, int] = (4, 4), rho: float = 0.2,
                        record: bool = False, generator: Any = None) -> Pi0FastPruningHandle:
    """Prune the visual tokens of a live pi0-FAST model's prefill, and decode over the pruned cache.

    Every camera slot of ``policy.config.image_features`` is one view of ``h x w`` patch tokens
    (``image_size // patch_size`` of the vision config: 16 x 16 at 224 px); the arguments are those of
    ``geoscaffold_kernels.integrations.transformers.enable_pruning`` (the queries are fixed: prompt + BOS).

    Args:
        policy: a ``PI0FastPolicy`` or its ``PI0FastPytorch``.

    Returns: a :class:`Pi0FastPruningHandle` (also a context manager).

    Raises:
        TypeError: ``policy`` is not a pi0-FAST model, or an argument has the wrong type.
        ValueError: an argument is out of range.
        RuntimeError: pruning is already enabled on this model.
    """
    from geoscaffold_kernels.integrations.transformers import enable_pruning

    model = _resolve(policy)
    vision = model.paligemma_with_expert.paligemma.config.vision_config
    side = vision.image_size // vision.patch_size
    num_views = len(model.config.image_features)
    backbone = model.paligemma_with_expert.paligemma.model.language_model
    handle = enable_pruning(backbone, visual_start=0, num_views=num_views, grid=(side, side), ratio=ratio,
                            keep=keep, layer=layer, method=method, regions=regions, rho=rho,
                            queries=(side * side * num_views, None), record=record, generator=generator)
    return Pi0FastPruningHandle(model, handle, side * side, num_views)
