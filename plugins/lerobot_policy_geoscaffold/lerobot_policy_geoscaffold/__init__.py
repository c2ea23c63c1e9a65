"""lerobot policy plugin: ``pi05_geoscaffold`` and ``pi0_geoscaffold``.

Each type is lerobot's own pi0.5 / pi0 (config, policy, processors) plus pruning fields
(``pruning_ratio``, ``pruning_keep``, ``pruning_layer``, ``pruning_method``, ``pruning_regions``,
``pruning_rho``, ``pruning_drop_padding``); the policy enables
``geoscaffold_kernels.integrations.lerobot.enable_pruning`` at construction. ``cuda_graph`` (and
``cuda_graph_compile_blocks``, ``cuda_graph_compile_layers``, ``cuda_graph_images_together``,
``cuda_graph_merge_projections``) replay the whole action call from CUDA graphs
(``capture_sample_actions``), the fast path without ``torch.compile``.

lerobot finds this package by itself: ``register_third_party_plugins()`` (lerobot-eval, lerobot-train,
lerobot-record, lerobot-rollout, the robot client) imports every installed distribution named
``lerobot_policy_*``. Importing it registers the two config types only: the modeling and processor
modules load when lerobot's factory asks for them.
"""

from .configuration_geoscaffold import PI0GeoScaffoldConfig, PI05GeoScaffoldConfig
from .pruning_fields import BASE_TYPES, PLUGIN_TYPES

__all__ = ["BASE_TYPES", "PLUGIN_TYPES", "PI0GeoScaffoldConfig", "PI05GeoScaffoldConfig"]
