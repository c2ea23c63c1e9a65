"""Random-weight pi0.5 / pi0 policies built through lerobot's own classes, offline.

lerobot 0.6.1 hard-codes the model size: ``get_gemma_config`` knows only ``gemma_2b`` / ``gemma_300m``
and ``PaliGemmaWithExpertModel`` always asks for SigLIP-so400m with a 2048-wide projector. For the
"tiny" and "small" sizes :func:`lerobot_architecture` swaps, only while a policy is being constructed,
the two module-level names lerobot looks up (``get_gemma_config`` and the PaliGemma class) for
versions that return shrunken Gemma configs and a tiny vision tower whose projector matches the text
width. Everything else (embedding, masks, layers, denoising) is lerobot's unmodified code. "full" is
the real pi0.5 / pi0 size (gemma_2b + gemma_300m, SigLIP-so400m at 224 px: 16 x 16 = 256 tokens a view).

Reloading a saved tiny/small checkpoint needs the same architecture, so wrap ``from_pretrained`` in
``with lerobot_architecture(size):`` (or use :func:`load_policy`).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch

from geoscaffold_kernels.integrations.inductor_fixes import fix_for_compile_mode

Size = Literal["tiny", "small", "full"]


@dataclass(frozen=True)
class _Gemma:
    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int


@dataclass(frozen=True)
class _Arch:
    vlm: _Gemma
    expert: _Gemma
    vision_hidden: int
    vision_layers: int
    vision_heads: int
    vision_mlp: int
    vocab_size: int
    chunk_size: int


# The VLM and the expert share every attention (the expert reads the VLM's KV cache), so heads,
# KV heads, head_dim and depth must agree between the two.
_ARCHS: dict[str, _Arch] = {
    "tiny": _Arch(
        vlm=_Gemma(width=64, depth=4, mlp_dim=128, num_heads=4, num_kv_heads=1, head_dim=16),
        expert=_Gemma(width=32, depth=4, mlp_dim=64, num_heads=4, num_kv_heads=1, head_dim=16),
        vision_hidden=32, vision_layers=1, vision_heads=2, vision_mlp=64, vocab_size=1024, chunk_size=10,
    ),
    "small": _Arch(
        vlm=_Gemma(width=256, depth=6, mlp_dim=1024, num_heads=8, num_kv_heads=1, head_dim=32),
        expert=_Gemma(width=128, depth=6, mlp_dim=512, num_heads=8, num_kv_heads=1, head_dim=32),
        vision_hidden=128, vision_layers=2, vision_heads=4, vision_mlp=256, vocab_size=8192, chunk_size=50,
    ),
}


def _lerobot_modules() -> list[Any]:
    from lerobot.policies.pi0 import modeling_pi0
    from lerobot.policies.pi0_fast import modeling_pi0_fast
    from lerobot.policies.pi05 import modeling_pi05

    return [modeling_pi05, modeling_pi0, modeling_pi0_fast]


@contextlib.contextmanager
def lerobot_architecture(size: Size) -> Iterator[None]:
    """Construct lerobot pi0 / pi0.5 policies at ``size`` inside this block (no-op for "full").

    Swaps ``get_gemma_config`` and ``PaliGemmaForConditionalGenerationWithPiGemma`` in lerobot's
    pi0 / pi05 modeling modules for the duration of the block and restores them on exit.
    """
    if size == "full":
        yield
        return
    if size not in _ARCHS:
        raise ValueError(f"size must be 'tiny', 'small' or 'full', got {size!r}")
    arch = _ARCHS[size]
    modules = _lerobot_modules()
    saved = [(m, m.get_gemma_config, m.PaliGemmaForConditionalGenerationWithPiGemma) for m in modules]
    try:
        for module, _, paligemma_cls in saved:
            gemma_config_cls = module.GemmaConfig

            def get_gemma_config(variant: str, _cls=gemma_config_cls) -> Any:
                spec = arch.vlm if variant == "gemma_2b" else arch.expert
                return _cls(spec.width, spec.depth, spec.mlp_dim, spec.num_heads, spec.num_kv_heads,
                            spec.head_dim)

            def make_paligemma(config: Any, _cls=paligemma_cls) -> Any:
                # lerobot has just written SigLIP-so400m sizes into config.vision_config; shrink them
                # and make the projector emit the (shrunken) text width.
                vision = config.vision_config
                vision.hidden_size = arch.vision_hidden
                vision.num_hidden_layers = arch.vision_layers
                vision.num_attention_heads = arch.vision_heads
                vision.intermediate_size = arch.vision_mlp
                vision.projection_dim = config.text_config.hidden_size
                config.text_config.vocab_size = arch.vocab_size
                return _cls(config)

            module.get_gemma_config = get_gemma_config
            module.PaliGemmaForConditionalGenerationWithPiGemma = make_paligemma
        yield
    finally:
        for module, gemma_fn, paligemma_cls in saved:
            module.get_gemma_config = gemma_fn
            module.PaliGemmaForConditionalGenerationWithPiGemma = paligemma_cls


def _make_config(kind: str, size: Size, *, dtype: str, device: str, num_cameras: int, action_dim: int,
                 compile_model: bool, compile_mode: str, **overrides: Any) -> Any:
    from lerobot.configs.types import FeatureType, PolicyFeature

    if kind == "pi05":
        from lerobot.policies.pi05.configuration_pi05 import PI05Config as config_cls
    else:
        from lerobot.policies.pi0.configuration_pi0 import PI0Config as config_cls
    chunk = _ARCHS[size].chunk_size if size in _ARCHS else 50
    input_features = {
        f"observation.images.camera{i}": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 224, 224))
        for i in range(num_cameras)
    }
    input_features["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(8,))
    output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))}
    kwargs: dict[str, Any] = {
        "dtype": dtype, "device": device, "chunk_size": chunk, "n_action_steps": chunk,
        "input_features": input_features, "output_features": output_features,
        "compile_model": compile_model, "compile_mode": compile_mode,
    }
    kwargs.update(overrides)
    return config_cls(**kwargs)


def _set_attn_implementation(policy: Any, attn_implementation: str) -> None:
    pwe = policy.model.paligemma_with_expert
    pwe.paligemma.model.language_model.config._attn_implementation = attn_implementation
    pwe.gemma_expert.model.config._attn_implementation = attn_implementation


def _build(kind: str, size: Size, *, dtype: str, device: str, seed: int, attn_implementation: str,
           num_cameras: int, action_dim: int, compile_model: bool, compile_mode: str,
           **config_overrides: Any) -> Any:
    if dtype not in ("float32", "bfloat16"):
        raise ValueError(f"dtype must be 'float32' or 'bfloat16', got {dtype!r}")
    if attn_implementation not in ("eager", "sdpa"):
        raise ValueError(f"attn_implementation must be 'eager' or 'sdpa', got {attn_implementation!r}")
    if kind == "pi05":
        from lerobot.policies.pi05.modeling_pi05 import PI05Policy as policy_cls
    else:
        from lerobot.policies.pi0.modeling_pi0 import PI0Policy as policy_cls
    config = _make_config(kind, size, dtype=dtype, device=device, num_cameras=num_cameras,
                          action_dim=action_dim, compile_model=compile_model, compile_mode=compile_mode,
                          **config_overrides)
    # the unpruned baselines compile exactly like the pruned policies (enable_pruning applies the same fix)
    fix_for_compile_mode(config)
    torch.manual_seed(seed)
    # Allocate (and randomly initialise) the weights directly on the target device: building the full
    # 3B-parameter model on the CPU first and moving it would take minutes.
    with lerobot_architecture(size), torch.device(device):
        policy = policy_cls(config)
    if size != "full":
        # Gemma initialises with std 0.02, which leaves a 4-layer toy model's attention almost uniform;
        # wider weights make the anchor layer's attention (and therefore the selection) content-driven.
        generator = torch.Generator().manual_seed(seed + 1)
        with torch.no_grad():
            for name, param in policy.named_parameters():
                if param.dim() >= 2 and "embed" not in name:
                    fan_in = param.shape[-1] if param.dim() == 2 else param[0].numel()
                    scale = 1.0 / fan_in**0.5
                    param.copy_(torch.randn(param.shape, generator=generator) * scale)
    _set_attn_implementation(policy, attn_implementation)
    return policy.eval()


def build_pi05(size: Size = "tiny", *, dtype: str = "float32", device: str = "cpu", seed: int = 0,
               attn_implementation: str = "eager", num_cameras: int = 3, action_dim: int = 7,
               compile_model: bool = False, compile_mode: str = "default", **config_overrides: Any) -> Any:
    """A random-weight ``PI05Policy`` built through lerobot's own classes, in eval mode.

    Args:
        size: "tiny" (CI: 4 layers, width 64), "small" (CPU demo: 6 layers, width 256) or "full"
            (the real pi0.5: gemma_2b + gemma_300m + SigLIP-so400m). Every size uses 224 px images,
            so each view is a 16 x 16 grid of T = 256 visual tokens.
        dtype: lerobot's ``config.dtype`` ("float32" or "bfloat16").
        attn_implementation: written into the backbone and expert configs. lerobot 0.6.1 resets it to
            "eager" inside ``sample_actions``; ``enable_pruning(attn_implementation=...)`` overrides.
        num_cameras: camera slots declared in ``config.image_features``.
        config_overrides: any other ``PI05Config`` field.
    """
    return _build("pi05", size, dtype=dtype, device=device, seed=seed, attn_implementation=attn_implementation,
                  num_cameras=num_cameras, action_dim=action_dim, compile_model=compile_model,
                  compile_mode=compile_mode, **config_overrides)


def build_pi0(size: Size = "tiny", *, dtype: str = "float32", device: str = "cpu", seed: int = 0,
              attn_implementation: str = "eager", num_cameras: int = 3, action_dim: int = 7,
              compile_model: bool = False, compile_mode: str = "default", **config_overrides: Any) -> Any:
    """A random-weight ``PI0Policy``; arguments as :func:`build_pi05`."""
    return _build("pi0", size, dtype=dtype, device=device, seed=seed, attn_implementation=attn_implementation,
                  num_cameras=num_cameras, action_dim=action_dim, compile_model=compile_model,
                  compile_mode=compile_mode, **config_overrides)


def load_policy(path: str | Path, size: Size = "tiny") -> Any:
    """Reload a policy saved with ``save_pretrained`` from a local folder (pi0 or pi0.5, by its config)."""
    import lerobot.policies.pi0.configuration_pi0
    import lerobot.policies.pi05.configuration_pi05  # noqa: F401  (registers config type "pi05")
    from lerobot.configs import PreTrainedConfig

    config = PreTrainedConfig.from_pretrained(str(path), local_files_only=True)
    if config.type == "pi05":
        from lerobot.policies.pi05.modeling_pi05 import PI05Policy as policy_cls
    elif config.type == "pi0":
        from lerobot.policies.pi0.modeling_pi0 import PI0Policy as policy_cls
    else:
        raise ValueError(f"{path} holds a {config.type!r} policy, expected 'pi05' or 'pi0'")
    with lerobot_architecture(size):
        policy = policy_cls.from_pretrained(str(path), config=config, local_files_only=True)
    return policy.eval()
