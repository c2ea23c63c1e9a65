"""GeoScaffold visual-token pruning for VLA policies.

``select`` picks the visual tokens to keep, ``keep_count`` turns a pruning ratio into a per-view budget,
``coverage_radius`` measures how well a kept set covers the view, ``METHODS`` names every preset.
The lerobot integration lives in ``geoscaffold_kernels.integrations.lerobot`` (imported on demand).
"""

# registers torch.ops.geoscaffold.text_visual_attention
from . import text_visual_attention as _text_visual_attention  # noqa: F401
from .api import keep_count, select
from .metrics import coverage_radius
from .presets import METHODS

__all__ = ["METHODS", "coverage_radius", "keep_count", "select"]
__version__ = "0.1.0"
