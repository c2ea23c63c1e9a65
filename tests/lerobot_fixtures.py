"""Shared helpers for the lerobot integration tests: tiny random-weight policies and independent references.

The references never go through the integration's code: the keep-all and drop-padding references are the
unpatched model itself, and the pruning reference is the unpatched model with the pruned tokens' key
columns masked out (lerobot's own mask value) of every attention at layers >= K, prefix and action expert,
by forward pre-hooks on those layers' attention modules.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator
from typing import Any

import torch

NUM_STEPS = 3  # denoising steps per call: enough to exercise the per-step cache handling, cheap on CPU
MAX_LENGTH = 24  # padded prompt length L
PROMPTS = (7, 15)  # valid prompt lengths of the two samples (different, so padding differs per sample)
CAMERAS = 3
MASKED = (1,)  # the camera slot whose image mask is False for the whole batch


@functools.cache
def tiny_policy(kind: str = "pi05", dtype: str = "float32") -> Any:
    """A cached tiny random-weight policy (tests must leave it unpatched: use ``with enable_pruning``)."""
    from geoscaffold_kernels.lerobot_tools.build import build_pi0, build_pi05

    build = build_pi05 if kind == "pi05" else build_pi0
    return build("tiny", dtype=dtype, num_cameras=CAMERAS, seed=0 if kind == "pi05" else 1)


def batch_for(policy: Any, seed: int = 0, batch_size: int = 2, prompts: tuple[int, ...] = PROMPTS,
              masked: tuple[int, ...] = MASKED) -> dict[str, Any]:
    from geoscaffold_kernels.lerobot_tools.inputs import make_batch

    return make_batch(policy, batch_size, CAMERAS, masked, prompts, seed, max_length=MAX_LENGTH)


def sample(policy: Any, batch: dict[str, Any]) -> torch.Tensor:
    """``sample_actions`` with the batch's fixed noise: ``[B, chunk, max_action_dim]`` float32."""
    return policy.model.sample_actions(**batch["model_inputs"], num_steps=NUM_STEPS)


def layers_of(policy: Any) -> tuple[Any, Any]:
    pwe = policy.model.paligemma_with_expert
    return pwe.paligemma.model.language_model.layers, pwe.gemma_expert.model.layers


def tokens_per_view(policy: Any) -> int:
    vision = policy.model.paligemma_with_expert.paligemma.config.vision_config
    return (vision.image_size // vision.patch_size) ** 2


def pruned_mask(policy: Any, indices: torch.Tensor, prefix_len: int, views: int = CAMERAS) -> torch.Tensor:
    """``[B, P]`` bool, True for the visual tokens that ``indices`` (``[B, V*keep]``) does not keep."""
    vis = views * tokens_per_view(policy)
    pruned = torch.zeros(indices.shape[0], prefix_len, dtype=torch.bool)
    pruned[:, :vis] = True
    return pruned.scatter(1, indices.cpu(), False)


@contextlib.contextmanager
def masked_from_layer(policy: Any, layer: int, pruned: torch.Tensor) -> Iterator[None]:
    """Mask the ``pruned`` ``[B, P]`` prefix tokens out of every attention at layers >= ``layer``.

    Applies to the prefill (``[B, 1, P, P]`` masks) and to the action expert (``[B, 1, S, P + S]``):
    the prefix occupies the first P key columns of both.
    """
    from lerobot.utils.constants import OPENPI_ATTENTION_MASK_VALUE

    def hook(module: Any, args: tuple, kwargs: dict) -> tuple[tuple, dict]:
        mask = kwargs["attention_mask"]
        cols = torch.zeros(mask.shape[0], mask.shape[-1], dtype=torch.bool, device=mask.device)
        cols[:, : pruned.shape[1]] = pruned.to(mask.device)
        kwargs["attention_mask"] = mask.masked_fill(cols[:, None, None, :], OPENPI_ATTENTION_MASK_VALUE)
        return args, kwargs

    handles = []
    try:
        for stack in layers_of(policy):
            for decoder_layer in stack[layer:]:
                handles.append(decoder_layer.self_attn.register_forward_pre_hook(hook, with_kwargs=True))
        yield
    finally:
        for handle in handles:
            handle.remove()


@contextlib.contextmanager
def capture_eager_weights(policy: Any, layer: int) -> Iterator[list[torch.Tensor]]:
    """Collect the materialized eager attention weights ``[B, H, P, P]`` of backbone layer ``layer``."""
    captured: list[torch.Tensor] = []

    def hook(module: Any, args: tuple, output: tuple) -> None:
        if output[1] is not None:
            captured.append(output[1].detach().clone())

    handle = layers_of(policy)[0][layer].self_attn.register_forward_hook(hook)
    try:
        yield captured
    finally:
        handle.remove()


def clone_inputs(batch: dict[str, Any]) -> dict[str, Any]:
    def clone(x: Any) -> Any:
        if isinstance(x, torch.Tensor):
            return x.clone()
        if isinstance(x, list):
            return [clone(v) for v in x]
        if isinstance(x, dict):
            return {k: clone(v) for k, v in x.items()}
        return x

    return clone(batch)


def assert_same_inputs(a: dict[str, Any], b: dict[str, Any]) -> None:
    for key, x in a.items():
        y = b[key]
        if isinstance(x, dict):
            assert_same_inputs(x, y)
        elif isinstance(x, list):
            for u, v in zip(x, y, strict=True):
                assert torch.equal(u, v), f"{key} was modified"
        elif isinstance(x, torch.Tensor):
            assert torch.equal(x, y), f"{key} was modified"


@contextlib.contextmanager
def vision_tower_batches(model: Any) -> Iterator[list[int]]:
    """Inside the block, the batch size of each vision-tower forward of ``model`` (a hook, removed on exit)."""
    sizes: list[int] = []
    tower = model.paligemma_with_expert.paligemma.model.vision_tower

    def count(module: Any, args: tuple, kwargs: dict) -> None:
        sizes.append((args[0] if args else kwargs["pixel_values"]).shape[0])

    hook = tower.register_forward_pre_hook(count, with_kwargs=True)
    try:
        yield sizes
    finally:
        hook.remove()
