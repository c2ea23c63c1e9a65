"""GeoScaffold pruning inside lerobot's pi0.5 and pi0 policies.

    from geoscaffold_kernels.integrations.lerobot import enable_pruning
    with enable_pruning(policy, ratio=0.875):
        actions = policy.select_action(batch)

    graphs = capture_sample_actions(policy)    # the whole call replayed from CUDA graphs (no torch.compile)

lerobot is imported lazily: importing this package does not import lerobot.
"""

from .config import PruningConfig
from .graphs import WholeCallGraph, capture_sample_actions
from .padding import DropPlan
from .pi0_fast import Pi0FastPruningHandle, enable_pruning_fast
from .seam import PruningHandle, enable_pruning, pruning_handle

__all__ = [
    "DropPlan", "Pi0FastPruningHandle", "PruningConfig", "PruningHandle", "WholeCallGraph", "capture_sample_actions",
    "enable_pruning", "enable_pruning_fast", "pruning_handle",
]
