"""``PI05GeoScaffoldPolicy`` / ``PI0GeoScaffoldPolicy``: lerobot's policies, pruning enabled at construction.

lerobot's ``from_pretrained`` builds the policy with ``cls(config)`` and then loads the weights into it, so
pruning (two instance attributes of the inner model, see ``enable_pruning``) is in place before the first
call whichever way the policy is made, and the state dict is lerobot's (checkpoints stay interchangeable).
With ``compile_model=True`` lerobot compiles the bound ``sample_actions`` in the model's constructor; the
compiled function is traced at its first call, after pruning was enabled, so it traces the pruned path. In
the compile modes that tune block sizes the policy applies ``inductor_fixes`` first, pruning on or off.
"""

from __future__ import annotations

import logging
from typing import Any

from lerobot.policies.pi0.modeling_pi0 import PI0Policy
from lerobot.policies.pi05.modeling_pi05 import PI05Policy

from geoscaffold_kernels.integrations.inductor_fixes import fix_for_compile_mode
from geoscaffold_kernels.integrations.lerobot import (
    PruningHandle,
    WholeCallGraph,
    capture_sample_actions,
    enable_pruning,
)

from .configuration_geoscaffold import PI0GeoScaffoldConfig, PI05GeoScaffoldConfig


def _enable_from_config(policy: Any) -> PruningHandle | None:
    config = policy.config
    # pruned or not (the stock baseline of a comparison too), a block-tuning compile mode needs inductor's
    # split-scan fix before lerobot's first compiled call; both sides of a comparison then compile alike
    fix_for_compile_mode(config)
    handle = enable_pruning(policy, **config.pruning_kwargs()) if config.pruning_enabled else None
    # lerobot-eval & co. log at INFO: this line says what an evaluation ran
    logging.getLogger(__name__).info("%s: %s", config.type, handle or "pruning off (stock policy)")
    return handle


def _graph_from_config(policy: Any) -> WholeCallGraph | None:
    config = policy.config
    if not config.cuda_graph:
        return None
    graphs = capture_sample_actions(policy, compile_blocks=config.cuda_graph_compile_blocks,
                                    encode_images_together=config.cuda_graph_images_together,
                                    merge_projections=config.cuda_graph_merge_projections,
                                    compile_layers=config.cuda_graph_compile_layers)
    logging.getLogger(__name__).info("%s: %s", config.type, graphs)
    return graphs


class PI05GeoScaffoldPolicy(PI05Policy):
    """lerobot's ``PI05Policy``; ``self.pruning`` is its :class:`PruningHandle` (None when not pruning),
    ``self.graphs`` its :class:`WholeCallGraph` (None without ``cuda_graph``)."""

    config_class = PI05GeoScaffoldConfig
    name = "pi05_geoscaffold"

    def __init__(self, config: PI05GeoScaffoldConfig, **kwargs: Any) -> None:
        super().__init__(config, **kwargs)
        self.pruning = _enable_from_config(self)
        self.graphs = _graph_from_config(self)


class PI0GeoScaffoldPolicy(PI0Policy):
    """lerobot's ``PI0Policy``; ``self.pruning`` is its :class:`PruningHandle` (None when not pruning),
    ``self.graphs`` its :class:`WholeCallGraph` (None without ``cuda_graph``)."""

    config_class = PI0GeoScaffoldConfig
    name = "pi0_geoscaffold"

    def __init__(self, config: PI0GeoScaffoldConfig, **kwargs: Any) -> None:
        super().__init__(config, **kwargs)
        self.pruning = _enable_from_config(self)
        self.graphs = _graph_from_config(self)
