"""GeoScaffold pruning inside any transformers rotary decoder with a visual span (OpenVLA-OFT's Llama).

    from geoscaffold_kernels.integrations.transformers import enable_pruning
    with enable_pruning(vla, visual_start=1, num_views=2, grid=(16, 16), ratio=0.875):
        actions, _ = vla.predict_action(**inputs, ...)

transformers is imported lazily: importing this package does not import it.
"""

from .patch import PruningHandle, enable_pruning

__all__ = ["PruningHandle", "enable_pruning"]
