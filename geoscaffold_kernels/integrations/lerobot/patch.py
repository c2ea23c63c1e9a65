"""The seam: two instance attributes of a live pi0 / pi0.5 model, restored exactly by ``disable()``.

lerobot's ``sample_actions`` is ``embed_prefix`` -> ``paligemma_with_expert.forward`` (prefix only,
``use_cache=True``) -> ``denoise_step`` x N, each calling ``paligemma_with_expert.forward`` (suffix only,
with a clone of the prefix cache). We shadow, on the instance only:

- ``model.embed_prefix``: calls the original and remembers the prefix layout (number of camera slots,
  prefix length, the ``[B, P]`` pad mask) for the prefill(s) that follow on that prefix;
- ``model.paligemma_with_expert.forward``: the prefix-only branch becomes :func:`pruned_prefill`; the
  suffix-only branch over a cache that this prefill produced becomes :func:`pruned_denoise`; every other
  call (training's joint branch, a foreign cache) goes to the original forward untouched.

``sample_actions``, ``denoise_step`` and lerobot's mask / position / cache handling run unmodified, which
is why suffix positions keep coming from the unpruned valid prefix length and why ``compile_model=True``
(which compiles the bound ``sample_actions`` at construction) traces straight through our code.
"""

from __future__ import annotations

import importlib.metadata
from collections.abc import Sequence
from typing import Any, Self

import torch
from torch import Tensor

from geoscaffold_kernels.validation import sync_checks_allowed

from .denoise import pruned_denoise
from .prefill import LENGTH_MULTIPLE, DropPlan, PrefillResult, PruningConfig, load_dependencies, pruned_prefill

SUPPORTED_LEROBOT = ("0.6.",)
_MISSING = object()
_FLAG = "_geoscaffold_pruning"


def _resolve_model(policy: Any) -> Any:
    """The inner ``PI05Pytorch`` / ``PI0Pytorch`` of a policy (or the model itself)."""
    model = policy
    if not hasattr(model, "paligemma_with_expert") and hasattr(model, "model"):
        model = model.model
    needed = ("embed_prefix", "denoise_step", "sample_actions", "paligemma_with_expert")
    if not all(hasattr(model, name) for name in needed):
        raise TypeError(f"policy must be a lerobot PI05Policy / PI0Policy or their PI05Pytorch / PI0Pytorch, "
                        f"got {type(policy).__name__}")
    return model


def _check_lerobot_version() -> str:
    try:
        version = importlib.metadata.version("lerobot")
    except importlib.metadata.PackageNotFoundError as error:
        raise RuntimeError("enable_pruning needs lerobot installed (pip install 'lerobot[pi]==0.6.1')") from error
    if not version.startswith(SUPPORTED_LEROBOT):
        raise RuntimeError(f"enable_pruning supports lerobot {', '.join(v + 'x' for v in SUPPORTED_LEROBOT)}; "
                           f"found {version}: its sample_actions / denoise_step seam may differ")
    return version


def _view_grid(model: Any) -> tuple[int, int]:
    vision = model.paligemma_with_expert.paligemma.config.vision_config
    side = vision.image_size // vision.patch_size
    return side, side


class PruningHandle:
    """Pruning enabled on one live model; ``disable()`` (or leaving the ``with`` block) restores it.

    Attributes (written on every pruned call without a host sync; under CUDA graphs / compiled
    ``reduce-overhead`` they may be overwritten by the next replay: clone what you keep):
        last_indices: ``[B, V*keep]`` int64 kept visual tokens of the last call, as columns ``v*T + t``
            of the original visual axis (with ``drop_padding``, only the views that were run).
        last_attention: ``[B, Tq, V*T]`` float32 head-averaged text -> visual attention of the anchor layer
            ``K-1`` (only with ``record=True``; else None). Rows are the text queries the prefill ran.
        last_query_mask: ``[B, Tq]`` bool, valid rows of ``last_attention`` (``record=True``).
        last_lengths: per decoder layer, the prefix length it ran on (python ints).
        last_drop_plan: the ``drop_padding`` plan (camera slots run, text length kept) of the last call.
        last_plan_fits: ``[]`` bool on the device, while a plan is pinned: whether the last batch fit it.

    ``drop_padding`` reads its plan from each batch on the host, which a CUDA graph cannot contain. To
    capture it, run one eager call, then ``handle.pin_drop_plan(handle.last_drop_plan)``: later prefills
    use that plan without a host read (so their shapes are fixed), and a graph captured then stays valid
    for every batch that fits the plan (same dead camera slots, no prompt longer than its text length).
    Eager calls under a pinned plan still check the fit (one host read) and raise if a batch does not
    fit; under capture / ``torch.compile`` the check is ``last_plan_fits``, to read when convenient.
    """

    def __init__(self, model: Any, config: PruningConfig) -> None:
        self.model = model
        self.config = config
        self.grid = _view_grid(model)
        self.last_indices: Tensor | None = None
        self.last_attention: Tensor | None = None
        self.last_query_mask: Tensor | None = None
        self.last_lengths: list[int] = []
        self.last_drop_plan: DropPlan | None = None
        self.last_plan_fits: Tensor | None = None
        self._pinned_plan: DropPlan | None = None
        self._prefix: tuple[int, int, Tensor, int | None] | None = None  # views, length, pad masks, L
        self._result: PrefillResult | None = None
        self._saved: list[tuple[Any, str, Any]] = []
        self._install()

    @property
    def enabled(self) -> bool:
        return bool(self._saved)

    # -- the seam -------------------------------------------------------------------------------------
    def _shadow(self, obj: Any, name: str, value: Any) -> None:
        self._saved.append((obj, name, obj.__dict__.get(name, _MISSING)))
        setattr(obj, name, value)

    def _install(self) -> None:
        model = self.model
        pwe = model.paligemma_with_expert
        original_embed_prefix = model.embed_prefix
        original_forward = pwe.forward

        def embed_prefix(images: Sequence[Tensor], img_masks: Sequence[Tensor], *args: Any, **kwargs: Any):
            embs, pad_masks, att_masks = original_embed_prefix(images, img_masks, *args, **kwargs)
            tokens = args[0] if args else kwargs.get("tokens", kwargs.get("lang_tokens"))
            text_len = tokens.shape[1] if isinstance(tokens, Tensor) else None
            self._prefix = (len(images), embs.shape[1], pad_masks, text_len)
            return embs, pad_masks, att_masks

        def forward(attention_mask: Tensor | None = None, position_ids: Tensor | None = None,
                    past_key_values: Any = None, inputs_embeds: list[Tensor | None] | None = None,
                    use_cache: bool | None = None, adarms_cond: list[Tensor | None] | None = None):
            if inputs_embeds is not None and inputs_embeds[1] is None and use_cache and past_key_values is None:
                prefix = self._prefix
                if prefix is not None and prefix[1] == inputs_embeds[0].shape[1]:
                    return self._prefill(inputs_embeds[0], attention_mask, position_ids, prefix)
            if (inputs_embeds is not None and inputs_embeds[0] is None and past_key_values is not None
                    and self._owns(past_key_values)):
                cond = adarms_cond[1] if adarms_cond is not None else None
                suffix = pruned_denoise(pwe.gemma_expert.model, inputs_embeds[1], attention_mask, position_ids,
                                        past_key_values, self._result.layer_cols, cond,
                                        self.config.attn_implementation, fillers=self._result.fillers > 0)
                return [None, suffix], None
            return original_forward(attention_mask=attention_mask, position_ids=position_ids,
                                    past_key_values=past_key_values, inputs_embeds=inputs_embeds,
                                    use_cache=use_cache, adarms_cond=adarms_cond)

        self._shadow(model, "embed_prefix", embed_prefix)
        self._shadow(pwe, "forward", forward)
        model.__dict__[_FLAG] = self

    def _prefill(self, embeds: Tensor, attention_mask: Tensor, position_ids: Tensor,
                 prefix: tuple[int, int, Tensor, int | None]):
        num_views, _, pad_masks, text_len = prefix
        backbone = self.model.paligemma_with_expert.paligemma.model.language_model
        plan = self._pinned_plan if self.config.drop_padding else None
        result = pruned_prefill(backbone, embeds, attention_mask, position_ids, pad_masks, num_views=num_views,
                                grid=self.grid, config=self.config, text_len=text_len, drop_plan=plan)
        if result.plan_fits is not None and sync_checks_allowed(result.plan_fits) and not bool(result.plan_fits):
            raise ValueError(f"this batch does not fit the pinned drop_padding plan {plan} (a camera slot it "
                             "drops has valid images, or a prompt is longer than its text length); "
                             "pin_drop_plan(None) to read the plan from each batch again")
        # self._prefix is kept (not consumed): a prefill replayed on the same prefix without a new
        # embed_prefix call (timing loops, CUDA-graph warm-up and capture) must prune the same way.
        self._result = result
        self.last_indices = result.indices
        self.last_attention = result.attention
        self.last_query_mask = result.query_mask
        self.last_lengths = result.lengths
        self.last_drop_plan = result.drop_plan
        self.last_plan_fits = result.plan_fits
        return [result.hidden, None], result.cache

    def pin_drop_plan(self, plan: DropPlan | None) -> None:
        """Use ``plan`` for every later ``drop_padding`` prefill instead of reading one per batch (no host
        read: CUDA-graph capturable); None goes back to reading it from each batch."""
        if not self.config.drop_padding:
            raise RuntimeError("pin_drop_plan needs pruning enabled with drop_padding=True")
        if plan is not None and not isinstance(plan, DropPlan):
            raise TypeError(f"plan must be a DropPlan (handle.last_drop_plan) or None, got {type(plan).__name__}")
        self._pinned_plan = plan

    def _owns(self, cache: Any) -> bool:
        """Whether ``cache`` (lerobot's clone of our last prefill's cache) has its per-layer lengths.

        Shapes only: static under compile, no host sync.
        """
        result = self._result
        if result is None or not hasattr(cache, "layers") or len(cache.layers) != len(result.lengths):
            return False
        return all(layer.keys.shape[-2] == length for layer, length in zip(cache.layers, result.lengths))

    # -- lifecycle ------------------------------------------------------------------------------------
    def disable(self) -> None:
        """Restore the model's original attributes exactly (idempotent)."""
        while self._saved:
            obj, name, value = self._saved.pop()
            if value is _MISSING:
                obj.__dict__.pop(name, None)
            else:
                setattr(obj, name, value)
        self.model.__dict__.pop(_FLAG, None)
        self._prefix = self._result = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.disable()

    def __repr__(self) -> str:
        c = self.config
        budget = f"keep={c.keep}" if c.keep is not None else f"ratio={c.ratio}"
        state = "enabled" if self.enabled else "disabled"
        return f"PruningHandle({state}, {budget}, layer={c.layer}, method={c.method!r})"


def enable_pruning(policy: Any, *, ratio: float | None = None, keep: int | None = None, layer: int = 2,
                   method: str = "geoscaffold", regions: tuple[int, int] = (4, 4), rho: float = 0.2,
                   drop_padding: bool = False, record: bool = False, attn_implementation: str | None = None,
                   generator: torch.Generator | None = None,
                   length_multiple: int = LENGTH_MULTIPLE) -> PruningHandle:
    """Prune visual tokens physically inside a live lerobot pi0.5 / pi0 model's ``sample_actions``.

    Decoder layers ``0 .. layer-1`` run on the full prefix; ``layer-1``'s text -> visual attention scores
    the visual tokens; ``geoscaffold_kernels.select`` keeps ``keep`` per camera slot; layers ``layer ..``
    and the action expert's attention at those layers run on the kept prefix only (shorter hidden states,
    masks and KV cache; original position ids). Language tokens are never pruned.

    Args:
        policy: a ``PI05Policy`` / ``PI0Policy`` or their inner ``PI05Pytorch`` / ``PI0Pytorch``.
        ratio: pruning ratio R in [0, 1); ``keep = keep_count(T, R)`` tokens per view (R = 0 keeps all).
        keep: tokens kept per view, 1 <= keep <= T (give exactly one of ``ratio`` / ``keep``).
        layer: anchor layer K, 1 <= K < number of backbone decoder layers.
        method: a selection preset from ``geoscaffold_kernels.METHODS``.
        regions, rho: GeoScaffold's region grid and query-selection fraction (see SPEC).
        drop_padding: before layer 0, also remove tokens that are masked anyway (language padding, and
            camera slots whose image mask is False for the whole batch). Lossless. The remaining length is
            data-dependent, rounded up to a multiple of 32 tokens (bounding recompiles and graph variants);
            it costs **one host read per call**, so that call is not CUDA-graph capturable, unless a plan
            is pinned (``handle.pin_drop_plan(handle.last_drop_plan)``, see :class:`PruningHandle`).
        record: also keep ``handle.last_attention`` (the anchor layer's head-averaged text -> visual
            attention, ``[B, Tq, V*T]``) for visualisation.
        attn_implementation: "eager" or "sdpa" for the pruned prefill and the action expert; None keeps
            the model config's value at call time (lerobot 0.6.1 forces "eager" in ``sample_actions``).
            Scores never need materialized weights (``torch.ops.geoscaffold.text_visual_attention``).
        generator: torch generator for the random presets.
        length_multiple: layers ``layer ..`` run on the kept length rounded up to a multiple of this, the
            difference made up by masked filler tokens (lossless: no query attends to them). The default
            8 keeps bfloat16 attention GEMMs on their aligned kernels; 1 runs the exact kept length.

    Returns:
        a :class:`PruningHandle`; ``handle.disable()`` or ``with enable_pruning(...):`` restores the model.

    Raises:
        TypeError: ``policy`` is not a pi0 / pi0.5 model, or an argument has the wrong type.
        ValueError: an argument is out of range (``layer`` outside the backbone, ``ratio``, ``keep``, ...).
        RuntimeError: pruning is already enabled on this model, or the lerobot version is unsupported.
    """
    from geoscaffold_kernels.validation import check_method, check_pair, check_ratio, check_rho

    _check_lerobot_version()
    load_dependencies()
    model = _resolve_model(policy)
    if model.__dict__.get(_FLAG) is not None:
        raise RuntimeError("pruning is already enabled on this model; call handle.disable() first")
    if (ratio is None) == (keep is None):
        raise ValueError("give exactly one of ratio= or keep=")
    if ratio is not None:
        check_ratio(ratio)
    if keep is not None:
        if isinstance(keep, bool) or not isinstance(keep, int):
            raise TypeError(f"keep must be an int, got {type(keep).__name__}")
        tokens = _view_grid(model)[0] * _view_grid(model)[1]
        if not 1 <= keep <= tokens:
            raise ValueError(f"keep must lie in 1..{tokens} (tokens per view), got {keep}")
    depth = len(model.paligemma_with_expert.paligemma.model.language_model.layers)
    if isinstance(layer, bool) or not isinstance(layer, int):
        raise TypeError(f"layer must be an int, got {type(layer).__name__}")
    if not 1 <= layer < depth:
        raise ValueError(f"layer must lie in 1..{depth - 1} (the backbone has {depth} decoder layers), got {layer}")
    check_method(method)
    regions = check_pair("regions", regions)
    check_rho(rho)
    if isinstance(length_multiple, bool) or not isinstance(length_multiple, int):
        raise TypeError(f"length_multiple must be an int, got {type(length_multiple).__name__}")
    if not 1 <= length_multiple <= 1024:
        raise ValueError(f"length_multiple must lie in 1..1024, got {length_multiple}")
    if attn_implementation not in (None, "eager", "sdpa"):
        raise ValueError(f"attn_implementation must be None, 'eager' or 'sdpa', got {attn_implementation!r}")
    config = PruningConfig(layer=layer, keep=keep, ratio=None if ratio is None else float(ratio), method=method,
                           regions=(int(regions[0]), int(regions[1])), rho=float(rho),
                           drop_padding=bool(drop_padding), record=bool(record), generator=generator,
                           attn_implementation=attn_implementation, length_multiple=length_multiple)
    return PruningHandle(model, config)
