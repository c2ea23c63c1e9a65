"""GeoScaffold pruning inside lerobot's pi0.5 and pi0 policies.

    from geoscaffold_kernels.integrations.lerobot import enable_pruning
    with enable_pruning(policy, ratio=0.875):
        actions = policy.select_action(batch)

lerobot is imported lazily: importing this package does not import lerobot.
"""

from .patch import PruningHandle, enable_pruning
from .pi0_fast import Pi0FastPruningHandle, enable_pruning_fast
from .prefill import DropPlan

__all__ = ["DropPlan", "Pi0FastPruningHandle", "PruningHandle", "enable_pruning", "enable_pruning_fast"]
