"""``pi05_geoscaffold`` / ``pi0_geoscaffold``: lerobot's ``PI05Config`` / ``PI0Config`` + the pruning fields.

lerobot's factory resolves the policy class and processors by naming convention from this module's path:
``<X>Config`` here -> ``<X>Policy`` in ``modeling_geoscaffold`` and ``make_<type>_pre_post_processors`` in
``processor_geoscaffold``.
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.pi0.configuration_pi0 import PI0Config
from lerobot.policies.pi05.configuration_pi05 import PI05Config

from .graph_fields import GraphFields
from .pruning_fields import PruningFields


@PreTrainedConfig.register_subclass("pi05_geoscaffold")
@dataclass
class PI05GeoScaffoldConfig(GraphFields, PruningFields, PI05Config):
    """Every ``PI05Config`` field, then the pruning fields of :class:`PruningFields` and the whole-call graph
    fields of :class:`GraphFields`."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.validate_pruning_fields()
        self.validate_graph_fields()


@PreTrainedConfig.register_subclass("pi0_geoscaffold")
@dataclass
class PI0GeoScaffoldConfig(GraphFields, PruningFields, PI0Config):
    """Every ``PI0Config`` field, then the pruning fields of :class:`PruningFields` and the whole-call graph
    fields of :class:`GraphFields`."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.validate_pruning_fields()
        self.validate_graph_fields()
