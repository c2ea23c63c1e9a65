"""The seam: three instance attributes of a live pi0 / pi0.5 model, restored exactly by ``disable()``.

lerobot's ``sample_actions`` is ``embed_prefix`` -> ``paligemma_with_expert.forward`` (prefix only,
``use_cache=True``) -> ``denoise_step`` x N, each calling ``paligemma_with_expert.forward`` (suffix only,
with a clone of the prefix cache). We shadow, on the instance only:

- ``model.embed_prefix``: calls the original (with ``drop_padding``: on the live camera slots only, so the
  vision tower skips dead ones) and tells the prefill that follows the prefix layout, as Python ints;
- ``model.paligemma_with_expert.forward``: the prefix-only branch becomes :func:`pruned_prefill`, whose
  cache carries how it was pruned (:class:`PrunedPrefix`); the suffix-only branch inside a denoise step
  over such a cache becomes :func:`pruned_denoise`; every other call (training's joint branch, a foreign
  cache) goes to the original forward untouched;
- ``model.denoise_step``: calls the original, telling the forward inside it which pruned prefix to read,
  and handing lerobot's per-step cache clone zero-length stand-ins instead of the prefix (nothing to copy;
  the forward reads the shared prefix without writing it: :class:`~.denoise.PrefixKV`).

No tensor of a call outlives it on the handle in compiled or graph-captured calls (unless ``record=True``),
so nothing pins memory of a CUDA-graph pool. ``sample_actions``, ``denoise_step`` and lerobot's mask /
position / cache handling run unmodified, which is why suffix positions keep coming from the unpruned valid
prefix length and why ``compile_model=True`` (which compiles the bound ``sample_actions`` at construction)
traces straight through our code.
"""

from __future__ import annotations

import importlib.metadata
from collections.abc import Sequence
from typing import Any, Self

import torch
from torch import Tensor

from geoscaffold_kernels.integrations.inductor_fixes import fix_for_compile_mode
from geoscaffold_kernels.validation import sync_checks_allowed

from .calls import argument_index, argument_of, replace_argument
from .config import LENGTH_MULTIPLE, PruningConfig, check_drop_plan, resolve_config
from .denoise import PrefixKV, empty_stand_in, is_stand_in_clone, pruned_denoise
from .padding import DropPlan, plan_for_batch
from .prefill import PRUNED_CACHE_ATTRIBUTE, PrefixLayout, PrunedPrefix, load_dependencies, pruned_prefill

SUPPORTED_LEROBOT = ("0.6.",)
_MISSING = object()
_FLAG = "_geoscaffold_pruning"


def inner_model(policy: Any, needed: Sequence[str], expected: str) -> Any:
    """``policy`` if it has every attribute in ``needed``, else its ``.model`` (a lerobot policy's inner model).

    Raises ``TypeError`` naming ``expected`` (what ``policy`` should have been) when neither has them all.
    """
    def fits(model: Any) -> bool:
        return all(hasattr(model, name) for name in needed)

    model = policy if fits(policy) or not hasattr(policy, "model") else policy.model
    if not fits(model):
        raise TypeError(f"policy must be {expected}, got {type(policy).__name__}")
    return model


def resolve_model(policy: Any) -> Any:
    """The inner ``PI05Pytorch`` / ``PI0Pytorch`` of a policy (or the model itself)."""
    return inner_model(policy, ("embed_prefix", "denoise_step", "sample_actions", "paligemma_with_expert"),
                       "a lerobot PI05Policy / PI0Policy or their PI05Pytorch / PI0Pytorch")


def _check_lerobot_version() -> str:
    try:
        version = importlib.metadata.version("lerobot")
    except importlib.metadata.PackageNotFoundError as error:
        raise RuntimeError("enable_pruning needs lerobot installed (pip install 'lerobot[pi]==0.6.1')") from error
    if not version.startswith(SUPPORTED_LEROBOT):
        raise RuntimeError(f"enable_pruning supports lerobot {', '.join(v + 'x' for v in SUPPORTED_LEROBOT)}; "
                           f"found {version}: its sample_actions / denoise_step seam may differ")
    return version


def pruning_handle(model: Any) -> PruningHandle | None:
    """The handle that currently prunes ``model`` (a policy or its inner model), or None."""
    return resolve_model(model).__dict__.get(_FLAG)


class PruningHandle:
    """Pruning enabled on one live model; ``disable()`` (or leaving the ``with`` block) restores it.

    Ownership: a model has at most one enabled handle (``enable_pruning`` on a pruned model raises); a
    handle only ever undoes its own patch; ``disable()`` of a disabled handle is a no-op; if something else
    replaced one of the shadowed attributes after us, ``disable()`` raises and changes nothing.

    Attributes:
        config: the resolved :class:`PruningConfig`.
        last_lengths: per decoder layer, the prefix length the last prefill ran on (python ints).
        last_drop_plan: the ``drop_padding`` plan (camera slots run, text length kept) of the last call.
        last_indices: ``[B, V*keep]`` int64 kept visual tokens of the last call, as columns ``slot*T + t``
            of the policy's visual axis (all camera slots), per view ascending.
        last_attention: ``[B, Tq, slots*T]`` float32 head-averaged text -> visual attention of the anchor
            layer ``K-1`` (``record=True`` only; slots dropped by ``drop_padding`` read 0).
        last_query_mask: ``[B, Tq]`` bool, valid rows of ``last_attention`` (``record=True`` only).
        last_plan_fits: ``[]`` bool, while a plan is pinned: whether the last batch fit it.

    What is kept costs nothing in eager calls (ordinary memory, replaced by the next call). Inside a
    ``torch.compile``'d or CUDA-graph-captured call the tensors are kept only with ``record=True``: they are
    then that graph's outputs, living in its memory pool and overwritten by its next replay (clone what you
    keep); without ``record`` a compiled or captured call leaves only the Python ints above behind.

    ``drop_padding`` reads its plan from each batch on the host, which a compiled or captured call cannot.
    Pin one instead (``enable_pruning(..., drop_plan=plan)`` or ``handle.pin_drop_plan(plan)``, e.g. the
    ``last_drop_plan`` of an eager call): every later call uses it without a host read, so its shapes are
    fixed, and a graph captured then stays valid for every batch that fits the plan (same dead camera slots,
    no prompt longer than its text length). Eager calls under a pinned plan check the fit (one host read)
    and raise if a batch does not fit; compiled / captured calls cannot raise, see ``last_plan_fits``
    (``record=True``) or the whole-call graph's own check (``capture_sample_actions``).
    """

    def __init__(self, model: Any, config: PruningConfig, drop_plan: DropPlan | None = None) -> None:
        self.model = model
        self.config = config
        self.grid = config.grid
        self.last_indices: Tensor | None = None
        self.last_attention: Tensor | None = None
        self.last_query_mask: Tensor | None = None
        self.last_lengths: list[int] = []
        self.last_drop_plan: DropPlan | None = None
        self.last_plan_fits: Tensor | None = None
        self._pinned_plan = check_drop_plan(model, config, drop_plan)
        self._layout: PrefixLayout | None = None  # python ints only
        # set only for the duration of one denoise step: the pruned prefix and its cache, read in place
        self._active: tuple[PrunedPrefix, PrefixKV] | None = None
        self._active_masks: dict | None = None  # that step's call_masks (PrunedPrefix.step_masks)
        self._saved: list[tuple[Any, str, Any, Any]] = []  # (object, name, previous, ours)
        self._install()

    @property
    def enabled(self) -> bool:
        return bool(self._saved)

    @property
    def pinned_drop_plan(self) -> DropPlan | None:
        return self._pinned_plan

    # -- the seam -------------------------------------------------------------------------------------
    def _shadow(self, obj: Any, name: str, value: Any) -> None:
        self._saved.append((obj, name, obj.__dict__.get(name, _MISSING), value))
        setattr(obj, name, value)

    def _install(self) -> None:
        model = self.model
        pwe = model.paligemma_with_expert
        original_embed_prefix = model.embed_prefix
        original_forward = pwe.forward
        original_denoise_step = model.denoise_step
        cache_index = argument_index(original_denoise_step, "past_key_values")
        pad_index = argument_index(original_denoise_step, "prefix_pad_masks")

        def embed_prefix(images: Sequence[Tensor], img_masks: Sequence[Tensor], *args: Any, **kwargs: Any):
            tokens = args[0] if args else kwargs.get("tokens", kwargs.get("lang_tokens"))
            text_masks = args[1] if len(args) > 1 else kwargs.get("masks", kwargs.get("lang_masks"))
            slots = len(images)
            views, text_keep = tuple(range(slots)), None
            if self.config.drop_padding and isinstance(text_masks, Tensor):
                plan = self._drop_plan(img_masks, text_masks, slots)
                views, text_len = plan.views, text_masks.shape[1]
                # a plan that keeps the whole prompt moves no text: the prefill runs it as the plain pruned one
                # does (no reordering gathers, no per-layer mask gathers below the anchor), bit for bit
                text_keep = plan.text_keep if plan.text_keep < text_len else None
                images, img_masks = [images[v] for v in views], [img_masks[v] for v in views]
            embs, pad_masks, att_masks = original_embed_prefix(images, img_masks, *args, **kwargs)
            text_len = tokens.shape[1] if isinstance(tokens, Tensor) else None
            self._layout = PrefixLayout(views, slots, embs.shape[1], text_len, text_keep)
            return embs, pad_masks, att_masks

        def forward(attention_mask: Tensor | None = None, position_ids: Tensor | None = None,
                    past_key_values: Any = None, inputs_embeds: list[Tensor | None] | None = None,
                    use_cache: bool | None = None, adarms_cond: list[Tensor | None] | None = None):
            if inputs_embeds is not None and inputs_embeds[1] is None and use_cache and past_key_values is None:
                layout = self._layout
                if layout is not None and layout.length == inputs_embeds[0].shape[1]:
                    return self._prefill(inputs_embeds[0], attention_mask, position_ids, layout)
            active = self._active
            if (active is not None and inputs_embeds is not None and inputs_embeds[0] is None
                    and is_stand_in_clone(past_key_values, len(active[0].layer_cols))):
                pruned, prefix = active
                cond = adarms_cond[1] if adarms_cond is not None else None
                suffix = pruned_denoise(pwe.gemma_expert.model, inputs_embeds[1], attention_mask, position_ids,
                                        prefix, pruned.layer_cols, cond,
                                        self.config.attn_implementation, fillers=pruned.fillers > 0,
                                        call_masks=self._active_masks)
                return [None, suffix], None
            return original_forward(attention_mask=attention_mask, position_ids=position_ids,
                                    past_key_values=past_key_values, inputs_embeds=inputs_embeds,
                                    use_cache=use_cache, adarms_cond=adarms_cond)

        def denoise_step(*args: Any, **kwargs: Any):
            cache = argument_of(args, kwargs, cache_index, "past_key_values")
            pruned = getattr(cache, PRUNED_CACHE_ATTRIBUTE, None)
            if pruned is None:
                return original_denoise_step(*args, **kwargs)
            # compiled: inductor fuses each step's mask gathers, and the call's masks would be state it traces
            pad_masks = argument_of(args, kwargs, pad_index, "prefix_pad_masks")
            masks = None if torch.compiler.is_compiling() else pruned.step_masks(pad_masks)
            args, kwargs = replace_argument(args, kwargs, cache_index, "past_key_values", empty_stand_in(cache))
            outer, self._active = (self._active, self._active_masks), (pruned, PrefixKV(cache))
            self._active_masks = masks
            try:
                return original_denoise_step(*args, **kwargs)
            finally:
                self._active, self._active_masks = outer

        self._shadow(model, "embed_prefix", embed_prefix)
        self._shadow(pwe, "forward", forward)
        self._shadow(model, "denoise_step", denoise_step)
        model.__dict__[_FLAG] = self

    def _keeps_tensors(self, probe: Tensor) -> bool:
        """Whether this call may leave tensors on the handle: eager calls, or any call with ``record``."""
        return self.config.record or sync_checks_allowed(probe)

    def _drop_plan(self, img_masks: Sequence[Tensor], text_masks: Tensor, slots: int) -> DropPlan:
        plan = self._pinned_plan
        if plan is None:
            if not sync_checks_allowed(text_masks):
                raise RuntimeError("drop_padding inside torch.compile or CUDA-graph capture needs a pinned plan "
                                   "(its plan is otherwise read from each batch on the host): pass "
                                   "enable_pruning(..., drop_plan=DropPlan(views, text_keep)) or call "
                                   "handle.pin_drop_plan(handle.last_drop_plan) after one eager call")
            plan = plan_for_batch(img_masks, text_masks, self.config.tokens_per_view)
            self.last_plan_fits = None
        else:
            if plan.views[-1] >= slots:
                raise ValueError(f"the pinned drop_padding plan {plan} keeps camera slot {plan.views[-1]}, "
                                 f"but this batch has {slots} slots")
            fits = plan.fits(img_masks, text_masks)
            if sync_checks_allowed(fits) and not bool(fits):
                raise ValueError(f"this batch does not fit the pinned drop_padding plan {plan} (a camera slot "
                                 "it drops has valid images, or a prompt is longer than its text length; "
                                 "select_action puts the cameras an observation has first, missing ones "
                                 "last); pin_drop_plan(None) to read the plan from each batch again")
            if self._keeps_tensors(fits):
                self.last_plan_fits = fits
        self.last_drop_plan = plan
        return plan

    def _prefill(self, embeds: Tensor, attention_mask: Tensor, position_ids: Tensor, layout: PrefixLayout):
        backbone = self.model.paligemma_with_expert.paligemma.model.language_model
        result = pruned_prefill(backbone, embeds, attention_mask, position_ids, layout=layout, config=self.config)
        # self._layout is kept (ints only): a prefill replayed on the same prefix without a new
        # embed_prefix call (timing loops, CUDA-graph warm-up and capture) must prune the same way.
        self.last_lengths = result.lengths
        if self._keeps_tensors(result.indices):
            self.last_indices = result.indices
            self.last_attention = result.attention
            self.last_query_mask = result.query_mask
        return [result.hidden, None], result.cache

    def pin_drop_plan(self, plan: DropPlan | None) -> None:
        """Use ``plan`` for every later ``drop_padding`` call instead of reading one per batch (no host read:
        compilable and CUDA-graph capturable); None goes back to reading it from each batch."""
        if not self.config.drop_padding:
            raise RuntimeError("pin_drop_plan needs pruning enabled with drop_padding=True")
        self._pinned_plan = check_drop_plan(self.model, self.config, plan)

    # -- lifecycle ------------------------------------------------------------------------------------
    def disable(self) -> None:
        """Restore the model's original attributes exactly. A no-op once disabled; raises (changing nothing)
        if another patch replaced one of our attributes after us: undo that one first."""
        if not self._saved:
            return
        for obj, name, _, ours in self._saved:
            if obj.__dict__.get(name, _MISSING) is not ours:
                raise RuntimeError(f"cannot disable pruning: {type(obj).__name__}.{name} was replaced after "
                                   "enable_pruning patched it; undo that patch first")
        while self._saved:
            obj, name, previous, _ = self._saved.pop()
            if previous is _MISSING:
                obj.__dict__.pop(name, None)
            else:
                setattr(obj, name, previous)
        if self.model.__dict__.get(_FLAG) is self:
            del self.model.__dict__[_FLAG]
        self._layout = self._active = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.disable()

    def __repr__(self) -> str:
        c = self.config
        budget = f"keep={c.keep}" if c.ratio is None else f"ratio={c.ratio} (keep={c.keep})"
        state = "enabled" if self.enabled else "disabled"
        return f"PruningHandle({state}, {budget}, layer={c.layer}, method={c.method!r})"


def enable_pruning(policy: Any, *, ratio: float | None = None, keep: int | None = None, layer: int = 2,
                   method: str = "geoscaffold", regions: tuple[int, int] = (4, 4), rho: float = 0.2,
                   drop_padding: bool = False, drop_plan: DropPlan | None = None, record: bool = False,
                   attn_implementation: str | None = None, generator: torch.Generator | None = None,
                   length_multiple: int = LENGTH_MULTIPLE) -> PruningHandle:
    """Prune visual tokens physically inside a live lerobot pi0.5 / pi0 model's ``sample_actions``.

    Decoder layers ``0 .. layer-1`` run on the full prefix; ``layer-1``'s text -> visual attention scores
    the visual tokens; ``geoscaffold_kernels.select`` keeps ``keep`` per camera slot; layers ``layer ..``
    and the action expert's attention at those layers run on the kept prefix only (shorter hidden states,
    masks and KV cache; original position ids). Language tokens are never pruned. Works eagerly, under
    lerobot's ``compile_model=True`` (every ``compile_mode``) and in CUDA graphs (``capture_sample_actions``).
    In the compile modes that tune block sizes (``"max-autotune"``, ``"max-autotune-no-cudagraphs"``) it also
    applies a process-wide inductor fix that lerobot's compiled call needs on torch 2.11, pruned or not
    (:mod:`geoscaffold_kernels.integrations.inductor_fixes`; not undone by ``disable()``).

    Args:
        policy: a ``PI05Policy`` / ``PI0Policy`` or their inner ``PI05Pytorch`` / ``PI0Pytorch``. A pi0-FAST
            ``PI0FastPolicy`` / ``PI0FastPytorch`` is handed to ``enable_pruning_fast`` (prefill and every decode
            step over the pruned cache; ``drop_padding``, ``drop_plan``, ``attn_implementation`` and
            ``length_multiple`` are not supported there).
        ratio: pruning ratio R in [0, 1); ``keep = keep_count(T, R)`` tokens per view (R = 0 keeps all).
        keep: tokens kept per view, 1 <= keep <= T (give exactly one of ``ratio`` / ``keep``).
        layer: anchor layer K, 1 <= K < number of backbone decoder layers.
        method: a selection preset from ``geoscaffold_kernels.METHODS``.
        regions, rho: GeoScaffold's region grid (at most the patch grid) and query fraction (see SPEC).
        drop_padding: also remove tokens that are masked anyway, losslessly: camera slots whose image mask
            is False for the whole batch (the vision tower does not run on them either) and language padding
            (the kept prefix is rounded up to a multiple of 32 tokens, bounding recompiles and graph
            variants). Without a pinned plan this costs **one host read per call** and cannot run inside
            ``torch.compile`` / CUDA-graph capture (a clear error says so).
        drop_plan: pin a :class:`DropPlan` from the start (same as ``handle.pin_drop_plan(plan)``).
        record: also keep the anchor attention (``handle.last_attention``) for pictures, and keep tensors on
            the handle in compiled / captured calls too (see :class:`PruningHandle` for what that costs).
        attn_implementation: "eager" or "sdpa" for the pruned prefill and the action expert; None keeps
            the model config's value at call time (lerobot 0.6.1 forces "eager" in ``sample_actions``).
            Scores never need materialized weights (``torch.ops.geoscaffold.text_visual_attention``).
        generator: ``torch.Generator`` of the random presets.
        length_multiple: layers ``layer ..`` run on the kept length rounded up to a multiple of this, the
            difference made up by masked filler tokens (lossless: no query attends to them). The default
            8 keeps bfloat16 attention GEMMs on their aligned kernels; 1 runs the exact kept length.

    Returns:
        a :class:`PruningHandle`; ``handle.disable()`` or ``with enable_pruning(...):`` restores the model.

    Raises (all at enable time, never on the first call):
        TypeError: ``policy`` is not a pi0 / pi0.5 model, or an argument has the wrong type.
        ValueError: an argument is out of range (``layer`` outside the backbone, ``ratio``, ``keep``,
            ``regions`` larger than the patch grid, a ``drop_plan`` that does not fit the policy, ...).
        RuntimeError: pruning is already enabled on this model, or the lerobot version is unsupported.
    """
    _check_lerobot_version()
    inner = policy.model if hasattr(policy, "model") and not hasattr(policy, "paligemma_with_expert") else policy
    if hasattr(inner, "sample_actions_fast"):  # pi0-FAST: its own handle, same one-line call
        defaults = (("drop_padding", drop_padding, False), ("drop_plan", drop_plan, None),
                    ("attn_implementation", attn_implementation, None),
                    ("length_multiple", length_multiple, LENGTH_MULTIPLE))
        unsupported = [name for name, value, default in defaults if value != default]
        if unsupported:
            raise ValueError(f"pi0-FAST pruning does not take {', '.join(unsupported)}")
        from .pi0_fast import enable_pruning_fast

        return enable_pruning_fast(policy, ratio=ratio, keep=keep, layer=layer,  # type: ignore[return-value]
                                   method=method, regions=regions, rho=rho, record=record, generator=generator)
    load_dependencies()
    model = resolve_model(policy)
    current = model.__dict__.get(_FLAG)
    if current is not None:
        raise RuntimeError(f"pruning is already enabled on this model ({current!r}); call its disable() first")
    config = resolve_config(model, ratio=ratio, keep=keep, layer=layer, method=method, regions=regions, rho=rho,
                            drop_padding=drop_padding, record=record, attn_implementation=attn_implementation,
                            generator=generator, length_multiple=length_multiple)
    handle = PruningHandle(model, config, drop_plan)
    # lerobot compiles sample_actions at its first call, after this: the one process-wide inductor fix it needs
    # in the block-tuning compile modes goes in first (kept after disable(): see inductor_fixes)
    fix_for_compile_mode(getattr(model, "config", None))
    return handle
