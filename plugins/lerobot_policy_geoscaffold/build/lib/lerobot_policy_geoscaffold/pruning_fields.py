"""The pruning fields shared by both plugin configs, and how they become ``enable_pruning`` arguments."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

# plugin type -> the lerobot type it extends (wrap-checkpoint and the server launcher read this)
BASE_TYPES: dict[str, str] = {"pi05_geoscaffold": "pi05", "pi0_geoscaffold": "pi0"}
PLUGIN_TYPES: dict[str, str] = {base: plugin for plugin, base in BASE_TYPES.items()}


@dataclass
class PruningFields:
    """Config fields of visual-token pruning (``--policy.pruning_ratio=0.875`` on lerobot's command line).

    Pruning is enabled at construction when ``pruning_ratio > 0``, ``pruning_keep`` is set or
    ``pruning_drop_padding`` is true; otherwise the policy is lerobot's stock policy, bit for bit.
    The fields map one to one onto ``enable_pruning(ratio=, keep=, layer=, method=, regions=, rho=,
    drop_padding=)``; ``pruning_keep`` (tokens kept per camera) is the alternative to ``pruning_ratio``
    and needs ``pruning_ratio=0``.
    """

    pruning_ratio: float = 0.0
    pruning_keep: int | None = None
    pruning_layer: int = 2
    pruning_method: str = "geoscaffold"
    pruning_regions: tuple[int, int] = (4, 4)
    pruning_rho: float = 0.2
    pruning_drop_padding: bool = False

    def validate_pruning_fields(self) -> None:
        """Raise TypeError / ValueError naming the field; the model-dependent ranges (``pruning_layer``
        below the backbone depth, ``pruning_keep`` up to the tokens of a view) are checked by
        ``enable_pruning`` when the policy is built."""
        from geoscaffold_kernels.validation import check_method, check_pair, check_ratio, check_rho

        for name, check in (
            ("pruning_ratio", check_ratio),
            ("pruning_rho", check_rho),
            ("pruning_method", check_method),
        ):
            try:
                check(getattr(self, name))
            except (TypeError, ValueError) as error:
                raise type(error)(f"{name}: {error}") from None
        # draccus decodes a JSON list; the config keeps the tuple form either way
        self.pruning_regions = check_pair("pruning_regions", self.pruning_regions)
        for name in ("pruning_layer", "pruning_keep"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
                raise TypeError(f"{name} must be an int, got {value!r}")
            if value is not None and value < 1:
                raise ValueError(f"{name} must be at least 1, got {value}")
        if not isinstance(self.pruning_drop_padding, bool):
            raise TypeError(f"pruning_drop_padding must be a bool, got {self.pruning_drop_padding!r}")
        if self.pruning_keep is not None and self.pruning_ratio != 0:
            raise ValueError(
                f"give pruning_ratio or pruning_keep, not both (pruning_ratio={self.pruning_ratio}, "
                f"pruning_keep={self.pruning_keep}): set pruning_ratio=0 to use pruning_keep"
            )

    @property
    def pruning_enabled(self) -> bool:
        return self.pruning_ratio > 0 or self.pruning_keep is not None or self.pruning_drop_padding

    def pruning_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``enable_pruning`` for these fields."""
        budget = (
            {"keep": self.pruning_keep} if self.pruning_keep is not None else {"ratio": self.pruning_ratio}
        )
        return {
            **budget,
            "layer": self.pruning_layer,
            "method": self.pruning_method,
            "regions": tuple(self.pruning_regions),
            "rho": self.pruning_rho,
            "drop_padding": self.pruning_drop_padding,
        }
