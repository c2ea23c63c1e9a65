"""What to prune, validated and resolved once, when pruning is enabled (never on the first call)."""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import Any

import torch

from .padding import DropPlan

# Default rounding unit of the length layers >= K run on (masked filler tokens make up the difference).
# bfloat16 GEMMs over the sequence axis (eager attention's scores @ values) need rows of a multiple of 8
# elements (16 bytes) for their fast kernels: on the H200, 275 kept tokens ran slower than 296.
LENGTH_MULTIPLE = 8

ATTN_IMPLEMENTATIONS = (None, "eager", "sdpa")


@dataclass(frozen=True)
class PruningConfig:
    """A resolved pruning setting of one model.

    Attributes:
        layer: anchor layer K (layers < K run on the full prefix).
        keep: tokens kept per camera slot (resolved from ``ratio`` at enable time).
        ratio: the ratio asked for, or None when ``keep`` was given.
        grid: ``(h, w)`` patch grid of a camera slot (from the vision config); ``tokens_per_view = h * w``.
        method, regions, rho, generator: the selection's arguments (``geoscaffold_kernels.select``).
        drop_padding, record, attn_implementation, length_multiple: see ``enable_pruning``.
    """

    layer: int
    keep: int
    ratio: float | None
    grid: tuple[int, int]
    method: str = "geoscaffold"
    regions: tuple[int, int] = (4, 4)
    rho: float = 0.2
    drop_padding: bool = False
    record: bool = False
    generator: torch.Generator | None = None
    attn_implementation: str | None = None
    length_multiple: int = LENGTH_MULTIPLE

    @property
    def tokens_per_view(self) -> int:
        return self.grid[0] * self.grid[1]


def view_grid(model: Any) -> tuple[int, int]:
    """``(h, w)`` patch grid of one camera slot of a pi0 / pi0.5 model."""
    vision = model.paligemma_with_expert.paligemma.config.vision_config
    side = vision.image_size // vision.patch_size
    return side, side


def camera_slots(model: Any) -> int | None:
    """Camera slots the policy feeds ``embed_prefix`` (its visual input features), or None if unknown."""
    features = getattr(getattr(model, "config", None), "image_features", None)
    return len(features) if features else None


def _int(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an int, got {type(value).__name__} {value!r}")
    return int(value)


def resolve_config(model: Any, *, ratio: object, keep: object, layer: object, method: object, regions: object,
                   rho: object, drop_padding: object, record: object, attn_implementation: object,
                   generator: object, length_multiple: object) -> PruningConfig:
    """Validate ``enable_pruning``'s arguments against ``model`` and resolve them (TypeError / ValueError
    naming the argument)."""
    from geoscaffold_kernels import keep_count
    from geoscaffold_kernels.validation import check_method, check_pair, check_ratio, check_rho

    grid = view_grid(model)
    tokens = grid[0] * grid[1]
    if (ratio is None) == (keep is None):
        raise ValueError("give exactly one of ratio= or keep=")
    if ratio is not None:
        ratio = check_ratio(ratio)
        keep = keep_count(tokens, ratio)
    keep = _int("keep", keep)
    if not 1 <= keep <= tokens:
        raise ValueError(f"keep must lie in 1..{tokens} (tokens per camera slot), got {keep}")
    depth = len(model.paligemma_with_expert.paligemma.model.language_model.layers)
    layer = _int("layer", layer)
    if not 1 <= layer < depth:
        raise ValueError(f"layer must lie in 1..{depth - 1} (the backbone has {depth} decoder layers), got {layer}")
    check_method(method)
    regions = check_pair("regions", regions)
    if regions[0] > grid[0] or regions[1] > grid[1]:
        raise ValueError(f"regions {regions[0]}x{regions[1]} is larger than the {grid[0]}x{grid[1]} patch grid")
    rho = check_rho(rho)
    length_multiple = _int("length_multiple", length_multiple)
    if not 1 <= length_multiple <= 1024:
        raise ValueError(f"length_multiple must lie in 1..1024, got {length_multiple}")
    if attn_implementation not in ATTN_IMPLEMENTATIONS:
        raise ValueError(f"attn_implementation must be None, 'eager' or 'sdpa', got {attn_implementation!r}")
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
    for name, flag in (("drop_padding", drop_padding), ("record", record)):
        if not isinstance(flag, bool):
            raise TypeError(f"{name} must be a bool, got {type(flag).__name__} {flag!r}")
    return PruningConfig(layer=layer, keep=keep, ratio=ratio, grid=grid, method=method,  # type: ignore[arg-type]
                         regions=regions, rho=rho, drop_padding=drop_padding, record=record,  # type: ignore[arg-type]
                         generator=generator, attn_implementation=attn_implementation,  # type: ignore[arg-type]
                         length_multiple=length_multiple)


def check_drop_plan(model: Any, config: PruningConfig, plan: object) -> DropPlan | None:
    """A plan to pin: None, or a :class:`DropPlan` that fits the model's camera slots and prompt length."""
    if plan is None:
        return None
    if not config.drop_padding:
        raise ValueError("a drop_plan needs drop_padding=True")
    if not isinstance(plan, DropPlan):
        raise TypeError(f"drop_plan must be a DropPlan (e.g. handle.last_drop_plan) or None, "
                        f"got {type(plan).__name__}")
    slots = camera_slots(model)
    if slots is not None and plan.views[-1] >= slots:
        raise ValueError(f"drop_plan keeps camera slot {plan.views[-1]}, but the policy has {slots} slots")
    max_text = getattr(getattr(model, "config", None), "tokenizer_max_length", None)
    if isinstance(max_text, int) and plan.text_keep > max_text:
        raise ValueError(f"drop_plan keeps {plan.text_keep} text tokens, more than the policy's "
                         f"tokenizer_max_length {max_text}")
    return plan
