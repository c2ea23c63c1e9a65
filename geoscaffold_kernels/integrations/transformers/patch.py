"""The seam: the ``forward`` of decoder layers ``K-1 ..`` and of the final norm of one live decoder.

The decoder's own ``forward`` runs unmodified (embeddings, cache creation, ``create_causal_mask``, the
rotary table, output capture); only what its layer loop hands each layer changes:

- layer ``K-1`` remembers its input, mask, rotary table and keys (from the cache, or recorded in passing
  when there is none) whenever the call holds the visual span and nothing is cached yet (a prefill);
- layer ``K`` scores the visual tokens from them, selects ``keep`` per view and runs on the kept tokens
  (gathered hidden states, mask, rotary table, position ids: original positions); layers ``> K`` get the
  same gathered inputs; their cache entries are physically shorter;
- the final norm scatters the kept rows back over layer K's input, so the decoder's output keeps its
  ``[B, S, D]`` shape and every fixed position (OpenVLA-OFT's action positions, the last token for
  generation) reads what it would read in the masked model;
- a later call over the cache that this prefill filled (``generate``'s decode steps) gathers the key
  axis of its mask to the kept positions at layers ``>= K``.

Any other call (no visual span, a foreign or already-filled cache) runs the original layers untouched.
"""

from __future__ import annotations

import sys
import weakref
from typing import Any, Self

import torch
from torch import Tensor

from geoscaffold_kernels.api import select

from ..gather import gather_tokens
from .anchor import ForwardState, PruningConfig, anchor_scores, kept_columns

_MISSING = object()
_FLAG = "_geoscaffold_transformers_pruning"


class _KeyRecorder:
    """Stands in for the cache of layer ``K-1`` when the call has none: keeps the rotated keys."""

    keys: Tensor | None = None

    def update(self, key_states: Tensor, value_states: Tensor, *args: Any, **kwargs: Any) -> tuple[Tensor, Tensor]:
        self.keys = key_states
        return key_states, value_states


def resolve_decoder(model: Any) -> Any:
    """The decoder stack (``LlamaModel`` & co.) of ``model``: itself, ``.model`` (``*ForCausalLM``) or
    ``.language_model`` (VLM wrappers such as OpenVLA-OFT's ``OpenVLAForActionPrediction``)."""
    current = model
    for _ in range(4):
        if all(hasattr(current, name) for name in ("layers", "norm", "rotary_emb", "config")):
            return current
        current = getattr(current, "language_model", None) or getattr(current, "model", None)
        if current is None:
            break
    raise TypeError(f"model must be a transformers decoder (LlamaModel, LlamaForCausalLM, Qwen2..., Gemma...) "
                    f"or a model holding one as .language_model / .model, got {type(model).__name__}")


def _rotary_function(layer: Any) -> Any:
    module = sys.modules.get(type(layer.self_attn).__module__)
    rotate = getattr(module, "apply_rotary_pos_emb", None)
    if rotate is None:
        raise TypeError(f"{type(layer.self_attn).__name__} has no apply_rotary_pos_emb in its module: "
                        "only rotary decoders (Llama, Qwen2, Gemma, Mistral, ...) are supported")
    return rotate


class PruningHandle:
    """Pruning enabled on one live decoder; ``disable()`` (or leaving the ``with`` block) restores it.

    Attributes (written on every pruned forward without a host sync; under CUDA-graph replay they are the
    capture's tensors, overwritten by each replay: clone what you keep):
        last_indices: ``[B, V*keep]`` int64 kept visual tokens, as columns ``v*T + t`` of the visual axis.
        last_columns: ``[B, S']`` int64 sequence positions layers ``>= K`` ran on, ascending.
        last_attention: ``[B, Tq, V*T]`` float32 anchor attention (``record=True``; else None).
        last_query_mask: ``[B, Tq]`` bool valid query rows of it, or None when the mask had none.

    Ownership: a handle only ever undoes its own shadows. ``disable()`` of a disabled handle does nothing;
    if something else shadowed one of the same attributes after this handle, ``disable()`` raises and
    leaves every attribute as it is (never half-restored). Enabling twice on one decoder raises.
    """

    def __init__(self, decoder: Any, config: PruningConfig) -> None:
        self.decoder = decoder
        self.config = config
        self.last_indices: Tensor | None = None
        self.last_columns: Tensor | None = None
        self.last_attention: Tensor | None = None
        self.last_query_mask: Tensor | None = None
        self._rotate = _rotary_function(decoder.layers[config.layer - 1])
        # resolved here, not in the forward: imports inside traced code are graph breaks for torch.compile
        from transformers.cache_utils import DynamicCache, DynamicLayer

        self._cache_types = (DynamicCache, DynamicLayer)
        self._anchor: tuple[Tensor, Tensor, Tensor | None, tuple[Tensor, Tensor]] | None = None
        self._state: ForwardState | None = None
        self._cache: weakref.ref | None = None  # the cache of the last pruned prefill
        self._cache_layout: tuple[int, int, Tensor] | None = None  # its S, S' and [B, S'] kept columns
        self._installed: list[tuple[Any, str, Any, Any]] = []  # (object, name, saved, ours)
        self._install()

    @property
    def enabled(self) -> bool:
        return bool(self._installed)

    # -- the seam -------------------------------------------------------------------------------------
    def _shadow(self, obj: Any, name: str, value: Any) -> None:
        self._installed.append((obj, name, obj.__dict__.get(name, _MISSING), value))
        setattr(obj, name, value)

    def _install(self) -> None:
        layers, anchor = self.decoder.layers, self.config.layer
        self._shadow(layers[anchor - 1], "forward", self._anchor_forward(layers[anchor - 1].forward))
        self._shadow(layers[anchor], "forward", self._first_pruned_forward(layers[anchor].forward))
        for layer in layers[anchor + 1:]:
            self._shadow(layer, "forward", self._pruned_forward(layer.forward))
        self._shadow(self.decoder.norm, "forward", self._norm_forward(self.decoder.norm.forward))
        self.decoder.__dict__[_FLAG] = self

    def _prefill_cache(self, cache: Any) -> bool:
        """Whether ``cache`` (None, or the call's cache) holds nothing for layer K-1 yet (shapes only)."""
        if cache is None:
            return True
        return cache.get_seq_length(self.config.layer - 1) == 0

    def _anchor_forward(self, original: Any) -> Any:
        def forward(hidden_states: Tensor, *args: Any, **kwargs: Any) -> Tensor:
            self._anchor = None
            cache = kwargs.get("past_key_values")
            if args or hidden_states.shape[1] <= self.config.visual_end or not self._prefill_cache(cache):
                return original(hidden_states, *args, **kwargs)
            if not isinstance(kwargs.get("position_embeddings"), tuple):
                raise TypeError(f"{type(self.decoder).__name__} does not pass position_embeddings=(cos, sin) to its "
                                "layers (transformers < 5 computes rotary inside the attention): unsupported")
            recorder = None
            if cache is None:
                recorder = kwargs["past_key_values"] = _KeyRecorder()
            out = original(hidden_states, **kwargs)
            keys = recorder.keys if recorder is not None else cache.layers[self.config.layer - 1].keys
            self._anchor = (hidden_states, keys, kwargs.get("attention_mask"), kwargs["position_embeddings"])
            return out

        return forward

    def _first_pruned_forward(self, original: Any) -> Any:
        def forward(hidden_states: Tensor, *args: Any, **kwargs: Any) -> Tensor:
            anchor, self._anchor, self._state = self._anchor, None, None
            if args:  # decoder loops pass everything but the hidden states by name; anything else runs as is
                return original(hidden_states, *args, **kwargs)
            cache = kwargs.get("past_key_values")
            if anchor is not None and anchor[0].shape[1] == hidden_states.shape[1]:
                self._state = self._prune(hidden_states, anchor, cache)
            elif cache is not None and self._owns(cache, hidden_states.shape[1]):
                self._state = self._decode_state(kwargs.get("attention_mask"), hidden_states.shape[1])
            if self._state is None:
                return original(hidden_states, *args, **kwargs)
            return self._run(original, hidden_states, kwargs)

        return forward

    def _pruned_forward(self, original: Any) -> Any:
        def forward(hidden_states: Tensor, *args: Any, **kwargs: Any) -> Tensor:
            state = self._state
            if state is None or args or hidden_states.shape[1] != state.run_len:
                return original(hidden_states, *args, **kwargs)
            return original(hidden_states, **state.layer_inputs(kwargs))

        return forward

    def _norm_forward(self, original: Any) -> Any:
        def forward(hidden_states: Tensor, *args: Any, **kwargs: Any) -> Any:
            state, self._state = self._state, None
            if state is not None and state.residual is not None and hidden_states.shape[1] == state.run_len:
                hidden_states = state.scatter_back(hidden_states)
            return original(hidden_states, *args, **kwargs)

        return forward

    def _run(self, original: Any, hidden: Tensor, kwargs: dict[str, Any]) -> Tensor:
        state = self._state
        if state.rows is not None:
            hidden = gather_tokens(hidden, state.rows)
        return original(hidden, **state.layer_inputs(kwargs))

    # -- one pruned prefill ---------------------------------------------------------------------------
    def _prune(self, hidden: Tensor, anchor: tuple, cache: Any) -> ForwardState:
        config = self.config
        implementation = self.decoder.config._attn_implementation
        if implementation not in ("eager", "sdpa"):
            raise ValueError(f"pruning supports the 'eager' and 'sdpa' attention implementations, the decoder "
                             f"runs {implementation!r} (set model.config._attn_implementation)")
        if cache is not None:
            self._check_cache(cache)
        layer_input, keys, mask, table = anchor
        attn, query_mask = anchor_scores(config, self.decoder.layers[config.layer - 1], self._rotate,
                                         layer_input, keys, mask, table)
        picked = select(attn, keep=config.keep_per_view(), grid=config.grid, num_views=config.num_views,
                        method=config.method, regions=config.regions, rho=config.rho, query_mask=query_mask,
                        generator=config.generator,
                        check_finite=False)  # softmax output is finite; the check would be a host sync
        length = hidden.shape[1]
        cols = kept_columns(picked, config, length)
        self.last_indices, self.last_columns = picked, cols
        if config.record:
            self.last_attention, self.last_query_mask = attn, query_mask
        if cache is not None:
            self._cache = weakref.ref(cache)
            self._cache_layout = (length, cols.shape[1], cols)
        return ForwardState(cols=cols, rows=cols, run_len=cols.shape[1], residual=hidden)

    def _check_cache(self, cache: Any) -> None:
        dynamic_cache, dynamic_layer = self._cache_types
        layers = getattr(cache, "layers", [])
        if not isinstance(cache, dynamic_cache) or not all(type(layer) is dynamic_layer for layer in layers):
            raise ValueError(f"a pruned forward needs a DynamicCache of full-attention layers (its layers >= K "
                             f"hold fewer entries), got {type(cache).__name__} with "
                             f"{sorted({type(layer).__name__ for layer in layers})}")

    # -- decode steps over the pruned cache -----------------------------------------------------------
    def _owns(self, cache: Any, new_tokens: int) -> bool:
        """Whether ``cache`` is the one our last pruned prefill filled (shapes only, no host sync)."""
        if self._cache is None or self._cache() is not cache:
            return False
        full, kept, _ = self._cache_layout
        # Layer 0 already took this call's tokens; layer K has not yet.
        added_full = cache.get_seq_length(0) - full - new_tokens
        added_kept = cache.get_seq_length(self.config.layer) - kept
        if added_full != added_kept:
            raise RuntimeError(f"the pruned cache was modified outside the decoder (layer 0 holds {added_full} "
                               f"tokens beyond the prefill, layer {self.config.layer} {added_kept}): cropping "
                               "or editing a pruned cache is not supported")
        return True

    def _decode_state(self, mask: Tensor | None, new_tokens: int) -> ForwardState:
        full, _, cols = self._cache_layout
        if isinstance(mask, Tensor):
            later = torch.arange(full, mask.shape[-1], device=cols.device).expand(cols.shape[0], -1)
            cols = torch.cat([cols, later], dim=1)
        return ForwardState(cols=cols, rows=None, run_len=new_tokens)

    # -- lifecycle ------------------------------------------------------------------------------------
    def disable(self) -> None:
        """Restore every attribute this handle shadowed; a no-op once disabled.

        Raises:
            RuntimeError: one of them was shadowed again after this handle (another patch sits on top of
                ours); nothing is changed, so disable that patch first.
        """
        if not self._installed:
            return
        foreign = [f"{type(obj).__name__}.{name}" for obj, name, _, ours in self._installed
                   if obj.__dict__.get(name, _MISSING) is not ours]
        if foreign:
            raise RuntimeError(f"cannot disable pruning: {', '.join(foreign)} was patched again after "
                               "enable_pruning; undo that patch first (nothing was restored)")
        while self._installed:
            obj, name, saved, _ = self._installed.pop()
            if saved is _MISSING:
                del obj.__dict__[name]
            else:
                obj.__dict__[name] = saved
        if self.decoder.__dict__.get(_FLAG) is self:
            del self.decoder.__dict__[_FLAG]
        self._anchor = self._state = self._cache = self._cache_layout = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.disable()

    def __repr__(self) -> str:
        c = self.config
        budget = f"keep={c.keep}" if c.keep is not None else f"ratio={c.ratio}"
        state = "enabled" if self.enabled else "disabled"
        return (f"PruningHandle({state}, {budget}, layer={c.layer}, method={c.method!r}, "
                f"visual=[{c.visual_start}, {c.visual_end}))")


def enable_pruning(model: Any, *, visual_start: int, num_views: int, grid: tuple[int, int],
                   ratio: float | None = None, keep: int | None = None, layer: int = 2,
                   method: str = "geoscaffold", regions: tuple[int, int] = (4, 4), rho: float = 0.2,
                   queries: tuple[int | None, int | None] | None = None, record: bool = False,
                   generator: Any = None) -> PruningHandle:
    """Prune the visual tokens of every forward of a live transformers decoder from layer ``layer`` on.

    The sequence holds ``num_views`` images of ``grid[0] x grid[1]`` patch tokens each, side by side from
    position ``visual_start`` (OpenVLA-OFT: 1, after BOS; 2 views of 16 x 16). Layers ``0 .. layer-1`` run
    on every token; layer ``layer-1``'s text -> visual attention (from ``queries``) scores the visual
    tokens; ``geoscaffold_kernels.select`` keeps ``keep`` per view; layers ``layer ..`` run on every
    non-visual token plus the kept ones, with their original positions, and (``use_cache=True``) store
    only those in their cache. The output keeps its length: kept positions hold the pruned model's states,
    pruned visual positions their anchor-layer state (both after the final norm).

    Args:
        model: a decoder (``LlamaModel``, ``Qwen2Model``, ``GemmaModel``, ...), a ``*ForCausalLM``, or a
            model that holds one as ``.language_model`` (OpenVLA-OFT).
        visual_start, num_views, grid: the visual span ``[visual_start, visual_start + V*h*w)``.
        ratio: pruning ratio R in [0, 1); ``keep = keep_count(h*w, R)`` (R = 0 keeps all).
        keep: tokens kept per view, 1 <= keep <= h*w (give exactly one of ``ratio`` / ``keep``).
        layer: anchor layer K, 1 <= K < number of decoder layers.
        method, regions, rho: the selection preset and GeoScaffold's parameters (see SPEC).
        queries: ``(start, stop)`` positions of the text queries, Python slice semantics (negative counts
            from the end, None is open); default: every position after the visual span, of which the
            attention mask marks the valid ones. For OFT's prompt only, see the README.
        record: also keep ``handle.last_attention`` / ``handle.last_query_mask``.
        generator: torch generator for the random presets.

    Returns: a :class:`PruningHandle` (also a context manager).

    Raises:
        TypeError: ``model`` holds no supported decoder, or an argument has the wrong type.
        ValueError: an argument is out of range, or the decoder uses sliding-window attention.
        RuntimeError: pruning is already enabled on this decoder.
    """
    from geoscaffold_kernels.validation import check_method, check_pair, check_ratio, check_rho

    decoder = resolve_decoder(model)
    if decoder.__dict__.get(_FLAG) is not None:
        raise RuntimeError("pruning is already enabled on this decoder; call handle.disable() first")
    grid = check_pair("grid", grid)
    tokens = grid[0] * grid[1]
    for name, value, low in (("visual_start", visual_start, 0), ("num_views", num_views, 1), ("layer", layer, 1)):
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"{name} must be an int, got {type(value).__name__}")
        if value < low:
            raise ValueError(f"{name} must be >= {low}, got {value}")
    if (ratio is None) == (keep is None):
        raise ValueError("give exactly one of ratio= or keep=")
    if ratio is not None:
        ratio = check_ratio(ratio)
    if keep is not None:
        if isinstance(keep, bool) or not isinstance(keep, int):
            raise TypeError(f"keep must be an int, got {type(keep).__name__}")
        if not 1 <= keep <= tokens:
            raise ValueError(f"keep must lie in 1..{tokens} (tokens per view), got {keep}")
    depth = len(decoder.layers)
    if not layer < depth:
        raise ValueError(f"layer must lie in 1..{depth - 1} (the decoder has {depth} layers), got {layer}")
    check_method(method)
    regions = check_pair("regions", regions)
    rho = check_rho(rho)
    if queries is not None:
        if not (isinstance(queries, (tuple, list)) and len(queries) == 2 and all(
                q is None or (isinstance(q, int) and not isinstance(q, bool)) for q in queries)):
            raise TypeError(f"queries must be None or a pair (start, stop) of ints or None, got {queries!r}")
        queries = (queries[0], queries[1])
    sliding = [i for i, block in enumerate(decoder.layers) if getattr(block.self_attn, "sliding_window", None)]
    if sliding:
        raise ValueError(f"layers {sliding} use sliding-window attention, whose cache and masks this "
                         "integration does not prune; only full-attention decoders are supported")
    config = PruningConfig(visual_start=visual_start, num_views=num_views, grid=grid, layer=layer, keep=keep,
                           ratio=ratio, method=method, regions=regions, rho=rho, queries=queries,
                           record=bool(record), generator=generator)
    return PruningHandle(decoder, config)
