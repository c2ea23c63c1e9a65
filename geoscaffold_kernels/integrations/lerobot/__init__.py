"""GeoScaffold pruning inside lerobot's pi0.5 and pi0 policies.

    from geoscaffold_kernels.integrations.lerobot import enable_pruning
    with enable_pruning(policy, ratio=0.875):
        actions = policy.select_action(batch)

lerobot is imported lazily: importing this package does not import lerobot.
"""

from .config import PruningConfig
from .padding import DropPlan
from .seam import PruningHandle, enable_pruning, pruning_handle

__all__ = ["DropPlan", "PruningConfig", "PruningHandle", "enable_pruning", "pruning_handle"]
