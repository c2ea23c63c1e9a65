"""The repeated blocks of a pi0.5 / pi0 model compiled by inductor, switched on only while a graph is recorded.

The whole-call CUDA graph (:mod:`.graphs`) replays lerobot's eager kernels: no launch overhead, but none of
inductor's fusion either (RMSNorm, the MLP's gated GELU and SigLIP's layer norms stay separate memory-bound
kernels). Compiling the whole call costs minutes; compiling the blocks that repeat costs a handful of small
graphs shared by every layer. This module does that, narrowly:

- which blocks: every SigLIP encoder layer, and in both Gemma towers (PaliGemma's language model and the action
  expert) every layer's MLP and every RMSNorm (lerobot's adaptive ones included). The KV cache and lerobot's
  mask / position code stay eager: transformers' ``DynamicCache.update`` guards on the layer index, so
  compiling whole decoder layers recompiles per layer and hits dynamo's recompile limit;
- which functions (``functions=True``, the default): the module-level functions every Gemma layer calls around
  the cache, :data:`FUNCTION_SEAMS` (transformers' eager attention, i.e. scores, mask, float32 softmax and the
  value product, and its rotary embedding; lerobot's gated residual). In the graph each is a chain of small
  kernels per layer and per denoise step (the action expert's 10 steps are launch-bound at B = 1), which
  inductor fuses. They are looked up as module globals at call time, so ``active()`` swaps the module
  attribute and puts the previous one back: for that while, any other model in the process calling them gets
  the compiled version too (same arithmetic up to fusion's rounding);
- when: only inside :meth:`CompiledBlocks.active`, which the whole-call graph enters around its warm-up and
  capture. The warm-up compiles (static shapes, ``dynamic=False``: a graph has one shape anyway), the capture
  records the compiled kernels, and every replay runs them. Calls outside a capture (eager fallbacks, CPU
  tensors, RTC) run the blocks uncompiled, exactly as before;
- how: each block's ``_compiled_call_impl`` (what ``nn.Module.compile`` sets) holds our compiled callable
  inside ``active()`` and its previous value outside, so nothing about the module changes between captures;
- whole decoder layers (``layers=True``, opt-in): every Gemma decoder layer of both towers compiled as one block
  too, its attention module excluded (inside ``active()`` its ``forward`` is a ``torch.compiler.disable``d call:
  the KV cache's Python object and its update stay eager, as above, and its compiled functions still run
  compiled). Dynamo then splits each layer at its attention: the input norm before it, and the gated residual,
  the post-attention norm, the MLP and the second gated residual after it, each part one graph. Apart, those are
  4 compiled blocks and functions of 1-3 kernels each; together inductor fuses a residual into the norm that
  follows it. At B = 1 the action expert's 10 steps x 18 layers are launch-bound, so the kernels a layer saves
  are saved 180 times a call, in pruned and unpruned calls alike (not yet timed on a GPU).

The compiled blocks share dynamo's cache entries by block type and shape (not per layer): one entry per
(block, shape), e.g. 5 on the tiny test model, 3 more once pruning shortens the prefix. ``active()`` raises
dynamo's per-code recompile limit (default 8) to :data:`RECOMPILE_LIMIT` while it compiles, because every block
compiles through ``nn.Module._call_impl``'s one code object and a few shapes x batch sizes x pruned lengths
exceed 8; past the limit a block would silently run eagerly.
"""

from __future__ import annotations

import contextlib
import importlib
import warnings
from collections.abc import Callable, Iterator
from typing import Any

import torch
from torch.utils._python_dispatch import any_torch_dispatch_mode_on_stack

from .seam import resolve_model

# Blocks compiled, by class name: lerobot's pi0 / pi0.5 build them from transformers' SigLIP and Gemma classes
# and its own RMSNorm (``PiGemmaRMSNorm``; ``GemmaRMSNorm`` where a build uses transformers').
BLOCK_CLASSES = ("SiglipEncoderLayer", "GemmaMLP", "PiGemmaRMSNorm", "GemmaRMSNorm")
# Decoder layers compiled whole with ``layers=True``, by class name (lerobot 0.6 makes both Gemma towers' layers
# from one class its ``pi_gemma`` module defines in a function), each with its attention module left out
LAYER_CLASSES = ("_PiGemmaDecoderLayerBase",)
# Functions compiled, as (module, attribute): called as globals of their module by transformers' GemmaAttention
# and lerobot's PiGemma decoder layer (and lerobot's pi0.5 prefill helpers through ``modeling_gemma.<name>``).
FUNCTION_SEAMS = (
    ("transformers.models.gemma.modeling_gemma", "eager_attention_forward"),
    ("transformers.models.gemma.modeling_gemma", "apply_rotary_pos_emb"),
    ("lerobot.policies.pi_gemma", "_gated_residual"),
)
# torch.compile modes a block may compile in: the whole-call graph around the blocks is the CUDA graph, so not the
# modes that make their own ("reduce-overhead", "max-autotune")
BLOCK_MODES = ("default", "max-autotune-no-cudagraphs")
RECOMPILE_LIMIT = 256  # dynamo entries per code object while blocks compile (see the module docstring)


def find_blocks(model: torch.nn.Module) -> list[torch.nn.Module]:
    """The modules of ``model`` that :class:`CompiledBlocks` compiles, in module order."""
    return [module for module in model.modules() if type(module).__name__ in BLOCK_CLASSES]


class CompiledBlocks:
    """Inductor-compiled versions of a model's repeated blocks, used only inside :meth:`active`.

    Args:
        policy: a ``PI05Policy`` / ``PI0Policy`` or the inner model.
        mode: ``torch.compile`` mode for the blocks (``"default"``: the CUDA graph around them already removes
            launch overhead, so ``"reduce-overhead"``'s own graphs would only nest).
        backend: ``torch.compile`` backend (inductor; the tests pass a counting one).
        functions: also compile the module-level functions of :data:`FUNCTION_SEAMS` (those this install
            has; see the module docstring). ``False``: the blocks only.
        layers: also compile every decoder layer of :data:`LAYER_CLASSES` whole but for its attention (module
            docstring). Not bit for bit the blocks apart: fusion changes float rounding.

    Raises ``ValueError`` when the model has none of :data:`BLOCK_CLASSES` (not a pi0 / pi0.5 model lerobot 0.6
    builds), or with ``layers=True`` none of :data:`LAYER_CLASSES` with a ``self_attn``.
    """

    def __init__(self, policy: Any, *, mode: str | None = "default",
                 backend: str | Callable[..., Any] = "inductor", functions: bool = True, layers: bool = False) -> None:
        if mode is not None and mode not in BLOCK_MODES:
            raise ValueError(f"mode must be None or one of {BLOCK_MODES} (not one that makes CUDA graphs inside the "
                             f"whole-call graph), got {mode!r}")
        model = resolve_model(policy)
        self.blocks = find_blocks(model)
        if not self.blocks:
            raise ValueError(f"model {type(model).__name__} has none of the blocks to compile {BLOCK_CLASSES}")
        self.mode = mode
        # one compiled callable per block, made once: its dynamo cache entries then serve every later capture
        options = {"mode": mode} if backend == "inductor" else {}  # modes are inductor's
        self._compiled = [torch.compile(block._call_impl, backend=backend, dynamic=False, **options)
                          for block in self.blocks]
        # (module, attribute, the function found there now, its compiled version)
        self.functions = [(module, name, original, torch.compile(original, backend=backend, dynamic=False,
                                                                 **options))
                          for module, name, original in _function_seams()] if functions else []
        self.layers = [module for module in model.modules()
                       if type(module).__name__ in LAYER_CLASSES and hasattr(module, "self_attn")] if layers else []
        if layers and not self.layers:
            raise ValueError(f"model {type(model).__name__} has no decoder layers {LAYER_CLASSES} to compile whole")
        self._compiled_layers = [torch.compile(layer._call_impl, backend=backend, dynamic=False, **options)
                                 for layer in self.layers]

    def belongs_to(self, model: torch.nn.Module) -> bool:
        """Whether these are ``model``'s blocks."""
        mine = {id(block) for block in self.blocks}
        return any(id(module) in mine for module in model.modules())

    @contextlib.contextmanager
    def active(self) -> Iterator[None]:
        """The blocks run compiled inside this block (compiling on first use of a shape), as before after it.

        Not under another ``TorchDispatchMode`` (a user's ``FlopCounterMode``, say): dynamo skips compiled
        frames under such a mode and marks their code skipped for the rest of the process, which for
        ``nn.Module._call_impl`` would turn off ``module.compile()`` everywhere (torch 2.11;
        pytorch/pytorch#190286). There it warns and leaves the blocks eager."""
        if any_torch_dispatch_mode_on_stack():
            warnings.warn("geoscaffold: a TorchDispatchMode is active around the capture, under which torch.compile "
                          "skips compiled code; this capture records the blocks uncompiled", RuntimeWarning,
                          stacklevel=3)
            yield
            return
        previous = [block._compiled_call_impl for block in self.blocks + self.layers]
        previous_functions = [getattr(module, name) for module, name, _, _ in self.functions]
        attentions = [layer.self_attn for layer in self.layers]
        attention_forwards = [attention.__dict__.get("forward") for attention in attentions]  # a patch of someone's
        limits = torch._dynamo.config.patch(
            recompile_limit=max(RECOMPILE_LIMIT, torch._dynamo.config.recompile_limit),
            accumulated_recompile_limit=max(RECOMPILE_LIMIT, torch._dynamo.config.accumulated_recompile_limit))
        try:
            with limits:
                for block, compiled in zip(self.blocks + self.layers, self._compiled + self._compiled_layers):
                    block._compiled_call_impl = compiled
                for (module, name, original, compiled), now in zip(self.functions, previous_functions):
                    if now is original:  # a function someone patched since stays theirs
                        setattr(module, name, compiled)
                for attention, own in zip(attentions, attention_forwards):  # the layer's graph stops there
                    attention.forward = torch.compiler.disable(own or type(attention).forward.__get__(attention))
                yield
        finally:
            for block, before in zip(self.blocks + self.layers, previous):
                block._compiled_call_impl = before
            for (module, name, _, _), before in zip(self.functions, previous_functions):
                setattr(module, name, before)
            for attention, own in zip(attentions, attention_forwards):
                if own is None:
                    attention.__dict__.pop("forward", None)
                else:
                    attention.forward = own

    def __repr__(self) -> str:
        kinds: dict[str, int] = {}
        for block in self.blocks:
            kinds[type(block).__name__] = kinds.get(type(block).__name__, 0) + 1
        listed = ", ".join(f"{count} {name}" for name, count in kinds.items())
        functions = "".join(f", {name}" for _, name, _, _ in self.functions)
        layers = f", {len(self.layers)} whole decoder layers" if self.layers else ""
        return f"CompiledBlocks({listed}{functions}{layers}; mode={self.mode!r})"


def _function_seams() -> list[tuple[Any, str, Callable[..., Any]]]:
    """The :data:`FUNCTION_SEAMS` this install has, as (module, attribute, current function)."""
    found = []
    for module_name, name in FUNCTION_SEAMS:
        try:
            module = importlib.import_module(module_name)
        except ImportError:  # another transformers / lerobot layout: that seam is simply not compiled
            continue
        function = getattr(module, name, None)
        if callable(function):
            found.append((module, name, function))
    return found

